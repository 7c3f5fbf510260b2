"""The policy's typed config and the policy registry (``@register_policy(name)``, ``make_policy(name, config)``).

The registry imports the policy modules (and so torch) only when a policy is looked up or built.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

if TYPE_CHECKING:
    from torch import nn


class PolicyConfig(BaseModel):
    """Shape and size of the default VLA-style flow-matching policy (:class:`~tdagger_dist.policy.model.VLAFlowPolicy`).

    Defaults are this project's choices for ManiSkill3 state observations, not values from the paper, except
    ``chunk`` = 10 / ``execute`` = 5, which follow the public TimelyDAgger reference implementation
    (docs/design.md §3; a scratch prototype measured H = 10 executing 5 as best, docs/design.md §5).

    Fields: ``obs_dim`` flat state-observation width; ``act_dim`` action width (7: ``pd_ee_delta_pose`` dx, dy, dz,
    drx, dry, drz, gripper); ``chunk`` H actions predicted per query; ``execute`` Δ of them executed before the next
    query (1 ≤ Δ ≤ H); ``d_model`` token width, which is also the bridge-feature width d; ``n_layers`` /
    ``n_heads`` of the transformer trunk; ``n_obs_tokens`` tokens the observation is linearly projected into;
    ``instruction_dim`` width of the instruction embedding; ``flow_steps`` Euler steps when sampling a chunk;
    ``dropout`` in the trunk; ``image_size`` side in pixels of the one square RGB camera frame (image_size x
    image_size x 3, uint8 0..255) the policy takes per sample, 0 for a state-only policy (the default, identical to
    a config without the camera fields: same parameters, outputs and checkpoint keys); ``image_patch`` pixels per
    side of one image patch, i.e. of one image token (image_size must be a multiple of it, and it a multiple of 4:
    the stem's first convolution has stride 4). The camera defaults are this project's choices: 16-pixel patches
    give a 64-pixel frame 16 tokens, which trains at about 430 samples/s on one CPU thread where 8-pixel patches (64
    tokens) train at about 150 (``benchmarks/bench_policy.py``).

    ``image_encoder`` picks the image stem: ``patch`` (the default above: one token per patch) or ``keypoints``
    (:class:`~tdagger_dist.policy.model.KeypointStem`: a small convolutional trunk at half and quarter resolution,
    then a spatial softmax giving ``image_keypoints`` expected (x, y) image coordinates, projected into
    ``image_tokens`` tokens; the image BC design of robomimic, Mandlekar et al. 2021, scaled down). With
    ``keypoints``, ``image_size`` must be a multiple of 4 and ``image_patch`` is unused. ``aux_dim`` > 0 (keypoints
    only) adds a linear head from the keypoints to that many training targets (``aux_prediction``; the learner's
    auxiliary loss, ``TrainConfig.aux_weight``); it never reaches the bridge or the actions.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    obs_dim: int = Field(ge=1)
    act_dim: int = Field(default=7, ge=1)
    chunk: int = Field(default=10, ge=1)
    execute: int = Field(default=5, ge=1)
    d_model: int = Field(default=128, ge=1)
    n_layers: int = Field(default=2, ge=1)
    n_heads: int = Field(default=4, ge=1)
    n_obs_tokens: int = Field(default=4, ge=1)
    instruction_dim: int = Field(default=64, ge=1)
    flow_steps: int = Field(default=10, ge=1)
    dropout: float = Field(default=0.0, ge=0.0, lt=1.0)
    image_size: int = Field(default=0, ge=0)
    image_patch: int = Field(default=16, ge=4, multiple_of=4)
    image_encoder: Literal["patch", "keypoints"] = "patch"
    image_keypoints: int = Field(default=32, ge=1)
    image_tokens: int = Field(default=4, ge=1)
    aux_dim: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _check_consistency(self) -> PolicyConfig:
        if self.execute > self.chunk:
            raise ValueError(f"execute={self.execute} must be <= chunk={self.chunk}")
        if self.d_model % self.n_heads != 0:
            raise ValueError(
                f"d_model={self.d_model} must be divisible by n_heads={self.n_heads} (d_model % n_heads = "
                f"{self.d_model % self.n_heads})"
            )
        if self.aux_dim and not (self.image_encoder == "keypoints" and self.image_size > 0):
            raise ValueError(f"aux_dim={self.aux_dim} needs a camera policy with image_encoder='keypoints'")
        if self.image_encoder == "keypoints":
            if self.image_size % 4 != 0:
                raise ValueError(
                    f"image_size={self.image_size} must be a multiple of 4 for image_encoder='keypoints' (two "
                    f"stride-2 convolutions; image_size % 4 = {self.image_size % 4})"
                )
        elif self.image_size > 0 and (self.image_size < self.image_patch or self.image_size % self.image_patch != 0):
            raise ValueError(
                f"image_size={self.image_size} must be 0 (no camera) or a multiple of image_patch={self.image_patch} "
                f"that is >= image_patch (image_size % image_patch = {self.image_size % self.image_patch})"
            )
        return self

    @property
    def n_image_tokens(self) -> int:
        """Image tokens per frame: ``(image_size // image_patch) ** 2`` patches, or ``image_tokens`` keypoint tokens.

        0 for a state policy.
        """
        if self.image_size == 0:
            return 0
        if self.image_encoder == "keypoints":
            return self.image_tokens
        return (self.image_size // self.image_patch) ** 2

    @property
    def n_tokens(self) -> int:
        """Trunk sequence length: the observation tokens, one instruction token, then the image patch tokens."""
        return self.n_obs_tokens + 1 + self.n_image_tokens

    @property
    def image_token_slice(self) -> slice:
        """Where the image patch tokens sit in the trunk's sequence: ``slice(n_obs_tokens + 1, n_tokens)``.

        Patches are in row-major order over the (image_size // image_patch)² grid; the slice is empty for a state
        policy.
        """
        return slice(self.n_obs_tokens + 1, self.n_tokens)

    @property
    def head_dim(self) -> int:
        """Per-head attention width ``d_model // n_heads``."""
        return self.d_model // self.n_heads

    @property
    def bridge_dim(self) -> int:
        """Width d of the bridge feature z (= ``d_model``)."""
        return self.d_model

    @property
    def ff_dim(self) -> int:
        """Trunk feed-forward width, 4·d_model (the transformer convention)."""
        return 4 * self.d_model

    @property
    def expert_hidden(self) -> int:
        """Hidden width of the flow-matching action expert MLP, 2·d_model (this project's choice)."""
        return 2 * self.d_model

    @property
    def flat_chunk_dim(self) -> int:
        """Width H·A of a flattened action chunk, the flow head's state."""
        return self.chunk * self.act_dim


# -- registry --------------------------------------------------------------------------------------------
POLICIES: dict[str, type[nn.Module]] = {}
_P = TypeVar("_P", bound=type)


def register_policy(name: str) -> Callable[[_P], _P]:
    """Class decorator: record a policy class under ``name`` and stamp ``cls.policy_name = name``.

    A registered class is built as ``cls(config)`` and must expose ``bridge_features``, ``predict_chunk`` and
    ``flow_loss`` (see :class:`~tdagger_dist.policy.model.VLAFlowPolicy`).
    """

    def wrap(cls: _P) -> _P:
        if name in POLICIES:
            raise ValueError(f"policy {name!r} is already registered (by {POLICIES[name].__qualname__})")
        POLICIES[name] = cls
        cls.policy_name = name  # type: ignore[attr-defined]
        return cls

    return wrap


def policy_names() -> list[str]:
    """All registered policy names, in registration order."""
    _ensure_loaded()
    return list(POLICIES)


def make_policy(name: str, config: PolicyConfig, **kwargs: Any) -> nn.Module:
    """Build the registered policy ``name`` from ``config``; unknown names raise with the list of choices."""
    _ensure_loaded()
    try:
        cls = POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown policy {name!r}; choose one of {sorted(POLICIES)}") from None
    return cls(config, **kwargs)


def _ensure_loaded() -> None:
    # Importing the model modules registers the built-in policies (they import torch, so it is deferred); the
    # lerobot ones import lerobot only when built.
    from tdagger_dist.policy import lerobot_policies, model  # noqa: F401
