"""The default policy: a small VLA-shaped transformer with an explicit bridge and a flow-matching action expert.

Shaped like π0.5 / SmolVLA, scaled down to state observations and, optionally, one small camera frame::

    obs_n (B, D) ──Linear──► n_obs_tokens tokens ──┐
    instr (B, I) ──Linear──► 1 instruction token ──┤  (concatenated in this order: token indices
    image (B, S, S, 3) ──image stem──► P image tokens ┘  0 .. n_obs_tokens, then config.image_token_slice)
        ─► + learned positions ─► TransformerEncoder trunk (B, T, d)      ◄── the trunk tokens (FIDeL's patches)
        ─► mean over tokens ─► self.bridge (LayerNorm) ─► z (B, d)          ◄── the bridge feature (docs/design.md §3)
    z, t, x_t (B, H·A) ─► action expert (FiLM residual MLP) ─► velocity (B, H·A)  ◄── "action expert"

The image branch exists only when ``config.image_size`` S > 0; with S = 0 the policy is the state policy, parameter
for parameter. Its stem is :class:`ImageStem` (``image_encoder: patch``, P = (S / image_patch)² patch tokens) or
:class:`KeypointStem` (``keypoints``, P = ``image_tokens`` tokens of spatial-softmax keypoints); T = n_tokens.

Flow matching (rectified-flow convention): ``x_t = (1 - t)·x0 + t·x1`` with noise ``x0 ~ N(0, I)`` and the
normalised action chunk ``x1``; the target velocity is ``x1 - x0``; sampling integrates ``dx/dt = v`` from t = 0
to 1 with ``flow_steps`` Euler steps. Training draws t from π0's Beta schedule (:func:`sample_flow_time`).
All module inputs and outputs are in *normalised* units; :class:`PolicyRunner` wraps the module with the
:class:`~tdagger_dist.policy.normalize.Normalizer` and the instruction embedding for numpy callers.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor, nn

from tdagger_dist.policy.config import PolicyConfig, register_policy
from tdagger_dist.policy.instruction import embed_instruction
from tdagger_dist.policy.normalize import Normalizer

TIME_EMBED_DIM = 64
# Residual blocks of the action expert: 2 fit as well as 3 in the overfit test at 3/4 of the query time (measured).
EXPERT_BLOCKS = 2
# Channels of the image stem's first (4x4, stride-4) convolution (this project's choice).
IMAGE_STEM_CHANNELS = 32
# Channels of the keypoint stem's convolutions (half resolution, then quarter resolution; this project's choice).
KEYPOINT_CHANNELS = (32, 64)


class Bridge(nn.Module):
    """The bridge: LayerNorm of the token-pooled trunk output. Its output is the bridge feature z (B, d).

    A module of its own so that a forward hook on ``policy.bridge`` fires on every policy query
    (see :class:`~tdagger_dist.policy.taps.BridgeTap`).
    """

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model)

    def forward(self, pooled: Tensor) -> Tensor:
        """(B, d) pooled trunk output -> (B, d) bridge feature z."""
        return self.norm(pooled)


class ImageStem(nn.Module):
    """Camera frames -> image patch tokens: a 4x4 stride-4 conv + GELU, then a strided "patchify" conv.

    Frames (B, S, S, 3), uint8 0..255 or float32 already in [0, 1], are scaled to [0, 1] and centred (- 0.5); then
    ``Conv2d(3, 32, 4, stride=4)`` + GELU and ``Conv2d(32, d_model, kernel=stride=patch/4)`` give one token per
    non-overlapping patch: (B, P, d), P = (S / patch)², row-major over the patch grid. Trained from scratch, no
    pretrained weights (a project choice for small simulated frames). Inputs are checked by the policy.

    Not a full-resolution first convolution: a 3x3 one at 64 x 64 made a training step 2.3-3x slower (measured
    here, one thread: 101 against 432 samples/s at 16-pixel patches).
    """

    def __init__(self, d_model: int, patch: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, IMAGE_STEM_CHANNELS, kernel_size=4, stride=4)
        self.act = nn.GELU()
        self.patchify = nn.Conv2d(IMAGE_STEM_CHANNELS, d_model, kernel_size=patch // 4, stride=patch // 4)

    def forward(self, image: Tensor) -> Tensor:
        """(B, S, S, 3) uint8 or [0, 1] float32 frames -> (B, P, d) patch tokens."""
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image  # (B, S, S, 3) in [0, 1]
        # (B, 3, S, S) channels first, made contiguous: on the permuted (channels-last) view both convolutions run
        # about 1.7x slower on CPU (measured, torch 2.13, one thread).
        x = (x - 0.5).permute(0, 3, 1, 2).contiguous()
        x = self.patchify(self.act(self.conv(x)))  # (B, d, S/patch, S/patch)
        return x.flatten(2).transpose(1, 2)  # (B, P, d)


class KeypointStem(nn.Module):
    """Camera frames -> keypoint tokens: convolutions, a spatial softmax, the expected coordinates, a projection.

    Frames (B, S, S, 3) as :class:`ImageStem` takes them go through ``Conv2d(3, 32, 3, stride=2)`` + GELU,
    ``Conv2d(32, 64, 3, stride=2)`` + GELU, ``Conv2d(64, 64, 3)`` + GELU (all padded: S/4 x S/4 maps) and a 1x1
    convolution to K = ``keypoints`` maps. Each map's softmax over its S/4 x S/4 positions (with a learned
    temperature) gives a keypoint, the expected (x, y) in [-1, 1]; the 2K coordinates are projected into
    ``tokens`` tokens of width d: (B, tokens, d). This is the spatial-softmax design of robomimic's image policies
    (Mandlekar et al. 2021, after Levine et al. 2016), with a small trunk instead of a ResNet-18 so that it trains
    on one CPU core. Coordinates, not pooled features, reach the trunk: where a cube is, not what the frame looks
    like on average.
    """

    def __init__(self, d_model: int, keypoints: int, tokens: int) -> None:
        super().__init__()
        c1, c2 = KEYPOINT_CHANNELS
        self.convs = nn.Sequential(
            nn.Conv2d(3, c1, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(c2, c2, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(c2, keypoints, 1),
        )
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.keypoints, self.tokens, self.d_model = keypoints, tokens, d_model
        self.project = nn.Linear(2 * keypoints, tokens * d_model)

    def keypoints_of(self, image: Tensor) -> Tensor:
        """(B, S, S, 3) frames -> (B, K, 2) expected (x, y) image coordinates in [-1, 1] (x right, y down)."""
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image
        x = (x - 0.5).permute(0, 3, 1, 2).contiguous()  # (B, 3, S, S): contiguous, as in ImageStem
        maps = self.convs(x)  # (B, K, h, w)
        b, k, h, w = maps.shape
        attention = torch.softmax(maps.flatten(2) / self.log_temperature.exp(), dim=2).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, dtype=maps.dtype, device=maps.device)  # (h,)
        xs = torch.linspace(-1.0, 1.0, w, dtype=maps.dtype, device=maps.device)  # (w,)
        ex = (attention.sum(dim=2) * xs).sum(dim=2)  # (B, K): expected x over the columns
        ey = (attention.sum(dim=3) * ys).sum(dim=2)  # (B, K): expected y over the rows
        return torch.stack([ex, ey], dim=2)  # (B, K, 2)

    def forward(self, image: Tensor) -> Tensor:
        """(B, S, S, 3) uint8 or [0, 1] float32 frames -> (B, tokens, d) keypoint tokens."""
        points = self.keypoints_of(image)  # (B, K, 2)
        self.last_points = points  # for an auxiliary head (VLAFlowPolicy.aux_prediction)
        return self.project(points.flatten(1)).view(-1, self.tokens, self.d_model)


def make_image_stem(config: PolicyConfig) -> nn.Module | None:
    """The image stem ``config.image_encoder`` names, or None for a state policy (``image_size`` 0)."""
    if config.image_size == 0:
        return None
    if config.image_encoder == "keypoints":
        return KeypointStem(config.d_model, config.image_keypoints, config.image_tokens)
    return ImageStem(config.d_model, config.image_patch)


def flow_time_embedding(t: Tensor, dim: int = TIME_EMBED_DIM) -> Tensor:
    """Sinusoidal embedding of flow times t (B,) in [0, 1] -> (B, dim); periods from 2π down to 2π/1000."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), half, dtype=t.dtype, device=t.device))  # (half,)
    angles = t[:, None] * freqs[None, :]  # (B, half)
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1)  # (B, 2·half)


class FlowActionExpert(nn.Module):
    """Velocity field ``v(x_t, t | z)``: a residual MLP on [x_t, time embedding], FiLM-conditioned on (z, t).

    Each of ``n_blocks`` residual blocks computes ``h + MLP(LayerNorm(h)·(1 + scale) + shift)`` with (scale, shift)
    a linear function of z and the time embedding (adaLN, as in DiT-style action experts). When sampling, the z
    part (:meth:`condition`) is computed once per chunk and the time parts (:meth:`time_terms`) once for the whole
    Euler grid, so a step costs only the residual MLP.
    """

    def __init__(self, d_model: int, flat_chunk_dim: int, hidden: int, n_blocks: int = EXPERT_BLOCKS) -> None:
        super().__init__()
        self.hidden, self.n_blocks = hidden, n_blocks
        self.x_in = nn.Linear(flat_chunk_dim, hidden)
        self.t_in = nn.Linear(TIME_EMBED_DIM, hidden, bias=False)
        self.z_film = nn.Linear(d_model, 2 * hidden * n_blocks)
        self.t_film = nn.Linear(TIME_EMBED_DIM, 2 * hidden * n_blocks, bias=False)
        self.norms = nn.ModuleList([nn.LayerNorm(hidden, elementwise_affine=False) for _ in range(n_blocks)])
        self.blocks = nn.ModuleList(
            [nn.Sequential(nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden)) for _ in range(n_blocks)]
        )
        self.out = nn.Linear(hidden, flat_chunk_dim)

    def condition(self, z: Tensor) -> Tensor:
        """Map z (B, d) to its share of the FiLM parameters (B, 2·hidden·n_blocks)."""
        return self.z_film(z)

    def time_terms(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """Flow times (N,) -> their input shift (N, hidden) and FiLM share (N, 2·hidden·n_blocks)."""
        t_emb = flow_time_embedding(t)  # (N, 64)
        return self.t_in(t_emb), self.t_film(t_emb)

    def velocity(self, z_cond: Tensor, t_terms: tuple[Tensor, Tensor], x_t: Tensor) -> Tensor:
        """Velocity (B, H·A) from z conditioning (B, F), time terms ((B|1, hidden), (B|1, F)) and x_t (B, H·A)."""
        t_shift, t_film = t_terms
        h = self.x_in(x_t) + t_shift  # (B, hidden)
        film = (z_cond + t_film).view(-1, self.n_blocks, 2, self.hidden)  # (B, n_blocks, 2, hidden)
        for i, (norm, block) in enumerate(zip(self.norms, self.blocks, strict=True)):
            h = h + block(norm(h) * (1.0 + film[:, i, 0]) + film[:, i, 1])
        return self.out(h)

    def forward(self, z: Tensor, t: Tensor, x_t: Tensor) -> Tensor:
        """Velocity (B, H·A) at x_t (B, H·A), time t (B,), bridge feature z (B, d)."""
        return self.velocity(self.condition(z), self.time_terms(t), x_t)


@register_policy("vla_flow")
class VLAFlowPolicy(nn.Module):
    """VLA-style transformer trunk + explicit :class:`Bridge` + flow-matching action-chunk expert (module docstring)."""

    policy_name: str  # set by @register_policy

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.obs_encoder = nn.Linear(c.obs_dim, c.n_obs_tokens * c.d_model)
        self.instruction_proj = nn.Linear(c.instruction_dim, c.d_model)
        # Built only for a camera policy, so a state policy has exactly the parameters (and RNG draws) it had before.
        self.image_stem = make_image_stem(c)
        self.pos_embed = nn.Parameter(0.02 * torch.randn(1, c.n_tokens, c.d_model))  # (1, T, d)
        layer = nn.TransformerEncoderLayer(
            c.d_model, c.n_heads, c.ff_dim, c.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        # enable_nested_tensor is moot with norm_first (torch warns and disables it); say so explicitly.
        self.trunk = nn.TransformerEncoder(layer, c.n_layers, enable_nested_tensor=False)
        self.bridge = Bridge(c.d_model)
        # Training-time auxiliary head (config.aux_dim > 0): keypoints -> targets such as object positions.
        self.aux_head = nn.Linear(2 * c.image_keypoints, c.aux_dim) if c.aux_dim else None
        self.action_expert = FlowActionExpert(c.d_model, c.flat_chunk_dim, c.expert_hidden)

    # -- perception ("VLM") side -----------------------------------------------------------------------
    def _check_inputs(self, obs_n: Tensor, instr: Tensor, image: Tensor | None) -> Tensor:
        c = self.config
        if obs_n.ndim != 2 or obs_n.shape[1] != c.obs_dim:
            raise ValueError(f"obs_n must have shape (B, obs_dim={c.obs_dim}), got {tuple(obs_n.shape)}")
        if instr.ndim != 2 or instr.shape[1] != c.instruction_dim or instr.shape[0] not in (1, obs_n.shape[0]):
            raise ValueError(
                f"instr must have shape (B={obs_n.shape[0]} or 1, instruction_dim={c.instruction_dim}), "
                f"got {tuple(instr.shape)}"
            )
        check_image(c, obs_n.shape[0], image)
        return instr.expand(obs_n.shape[0], -1)

    def _input_tokens(self, obs_n: Tensor, instr: Tensor, image: Tensor | None) -> Tensor:
        """The trunk's input (B, T, d): obs tokens, the instruction token, image patch tokens, plus positions."""
        instr = self._check_inputs(obs_n, instr, image)
        b, c = obs_n.shape[0], self.config
        tokens = [
            self.obs_encoder(obs_n).view(b, c.n_obs_tokens, c.d_model),  # (B, n_obs_tokens, d)
            self.instruction_proj(instr).unsqueeze(1),  # (B, 1, d)
        ]
        if self.image_stem is not None and image is not None:  # checked above: both or neither
            tokens.append(self.image_stem(image))  # (B, P, d)
        return torch.cat(tokens, dim=1) + self.pos_embed  # (B, T, d)

    def bridge_features(self, obs_n: Tensor, instr: Tensor, *, image: Tensor | None = None) -> Tensor:
        """Bridge feature z (B, d) of normalised observations (B, D) and instruction embeddings (B or 1, I).

        A camera policy (``image_size`` S > 0) also takes ``image`` (B, S, S, 3), uint8 or float32 in [0, 1]; a
        state policy takes none.
        """
        hidden = self.trunk(self._input_tokens(obs_n, instr, image))  # (B, T, d)
        return self.bridge(hidden.mean(dim=1))  # (B, d)

    def aux_prediction(self) -> Tensor:
        """(B, aux_dim) the auxiliary head on the keypoints of the last forward pass (``config.aux_dim`` > 0)."""
        if self.aux_head is None or self.image_stem is None:
            raise ValueError("aux_prediction needs a keypoint camera policy with config.aux_dim > 0")
        return self.aux_head(self.image_stem.last_points.flatten(1))

    # -- action expert ---------------------------------------------------------------------------------
    def integrate(self, z: Tensor, x0: Tensor) -> Tensor:
        """Euler-integrate dx/dt = v(x, t | z) from x0 (B, H·A) at t = 0 to t = 1 in ``flow_steps`` steps."""
        steps = self.config.flow_steps
        expert = self.action_expert
        z_cond = expert.condition(z)  # (B, F), computed once for all steps
        grid = torch.arange(steps, dtype=x0.dtype, device=x0.device) / steps  # (steps,) t_k = k / steps
        t_shift, t_film = expert.time_terms(grid)  # (steps, hidden), (steps, F)
        x, dt = x0, 1.0 / steps
        for k in range(steps):
            x = x + dt * expert.velocity(z_cond, (t_shift[k : k + 1], t_film[k : k + 1]), x)
        return x

    def predict_chunk(
        self,
        obs_n: Tensor,
        instr: Tensor,
        *,
        image: Tensor | None = None,
        deterministic: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Normalised action chunk (B, H, A) and bridge feature z (B, d); ``image`` as in :meth:`bridge_features`.

        ``deterministic`` starts the flow from x0 = 0; otherwise x0 ~ N(0, I) is drawn from ``generator`` (the
        global torch RNG when None).
        """
        c = self.config
        z = self.bridge_features(obs_n, instr, image=image)  # (B, d)
        shape = (obs_n.shape[0], c.flat_chunk_dim)
        if deterministic:
            x0 = torch.zeros(shape, dtype=z.dtype, device=z.device)
        else:
            x0 = torch.randn(shape, generator=generator, dtype=z.dtype, device=z.device)
        chunk = self.integrate(z, x0)  # (B, H·A)
        return chunk.view(-1, c.chunk, c.act_dim), z

    def forward(self, obs_n: Tensor, instr: Tensor, image: Tensor | None = None) -> Tensor:
        """Deterministic normalised action chunk (B, H, A)."""
        return self.predict_chunk(obs_n, instr, image=image, deterministic=True)[0]

    def flow_loss(
        self,
        obs_n: Tensor,
        instr: Tensor,
        chunk: Tensor,
        mask: Tensor,
        *,
        image: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Per-sample masked flow-matching loss (B,): MSE of the velocity, mean over valid steps and action dims.

        ``chunk`` (B, H, A) normalised target actions; ``mask`` (B, H) bool, True where the step is real (False
        for padding past an episode's end). Masked steps never enter the computation: before noising, each
        masked step is replaced by the last valid action before it (zeros if none), and its error is excluded,
        so the loss does not depend on the values stored there. A row without valid steps has loss 0. Noise x0
        and times t are drawn (in that order) from ``generator``; ``image`` as in :meth:`bridge_features`.
        """
        c = self.config
        b = obs_n.shape[0]
        check_chunk_and_mask(c, b, chunk, mask)
        z = self.bridge_features(obs_n, instr, image=image)  # (B, d)
        x1 = _hold_last_valid(chunk, mask).reshape(b, c.flat_chunk_dim)  # (B, H·A)
        x0 = torch.randn(x1.shape, generator=generator, dtype=x1.dtype, device=x1.device)  # (B, H·A)
        t = sample_flow_time(b, generator=generator, dtype=x1.dtype)  # (B,)
        x_t = (1.0 - t[:, None]) * x0 + t[:, None] * x1  # (B, H·A)
        err = (self.action_expert(z, t, x_t) - (x1 - x0)).square().view(b, c.chunk, c.act_dim).mean(dim=2)  # (B, H)
        valid = mask.to(err.dtype)  # (B, H)
        return (err * valid).sum(dim=1) / valid.sum(dim=1).clamp(min=1.0)  # (B,)


def check_chunk_and_mask(config: PolicyConfig, b: int, chunk: Tensor, mask: Tensor) -> None:
    """Raise unless ``chunk`` is (B, H, A) and ``mask`` bool (B, H): the targets every policy's ``flow_loss`` takes."""
    c = config
    if chunk.shape != (b, c.chunk, c.act_dim):
        raise ValueError(f"chunk must have shape (B={b}, H={c.chunk}, A={c.act_dim}), got {tuple(chunk.shape)}")
    if mask.shape != (b, c.chunk) or mask.dtype != torch.bool:
        raise ValueError(f"mask must be bool of shape (B={b}, H={c.chunk}), got {mask.dtype} {tuple(mask.shape)}")


def check_image(config: PolicyConfig, b: int, image: Tensor | None) -> None:
    """Raise unless ``image`` fits ``config``: None for a state policy, (B, S, S, 3) uint8 or [0, 1] float32 else."""
    s = config.image_size
    if s == 0:
        if image is not None:
            raise ValueError(f"image must be None for a state policy (image_size=0), got shape {tuple(image.shape)}")
        return
    if image is None or tuple(image.shape) != (b, s, s, 3):
        got = None if image is None else tuple(image.shape)
        raise ValueError(f"image must have shape (B={b}, {s}, {s}, 3) (image_size={s}), got {got}")
    if image.dtype == torch.float32 and image.numel() > 0:
        lo, hi = (float(v) for v in image.aminmax())
        if not (lo >= 0.0 and hi <= 1.0):  # also refuses NaN
            raise ValueError(f"a float32 image must lie in [0, 1] (uint8 frames are scaled here), got [{lo}, {hi}]")
    elif image.dtype not in (torch.uint8, torch.float32):
        raise ValueError(f"image must be uint8 (0..255) or float32 in [0, 1], got {image.dtype}")


def sample_flow_time(n: int, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
    """Training flow times (n,) in [0, 0.999]: π0's schedule, mapped to this module's convention (t = 1 is data).

    π0 draws its noise level s ~ Beta(1.5, 1), scaled to [0.001, 1], which favours noisy inputs; here t = 1 - s.
    Beta(1.5, 1) has CDF s^1.5, so s = u^(2/3) with u ~ U(0, 1) (inverse-CDF sampling keeps ``generator`` usable).
    """
    u = torch.rand((n,), generator=generator, dtype=dtype)
    return 1.0 - (0.001 + 0.999 * u.pow(2.0 / 3.0))


def _hold_last_valid(chunk: Tensor, mask: Tensor) -> Tensor:
    """Replace masked steps of chunk (B, H, A) by the last valid step before them (zeros if there is none)."""
    h = chunk.shape[1]
    steps = torch.arange(h, device=chunk.device).expand_as(mask)  # (B, H)
    last = torch.where(mask, steps, torch.full_like(steps, -1)).cummax(dim=1).values  # (B, H) index or -1
    held = chunk.gather(1, last.clamp(min=0).unsqueeze(-1).expand_as(chunk))  # (B, H, A)
    return torch.where((last >= 0).unsqueeze(-1), held, torch.zeros_like(chunk))


class ChunkPolicy(Protocol):
    """What :class:`PolicyRunner` (and the learner) need of a registered policy module."""

    config: PolicyConfig
    training: bool

    def bridge_features(self, obs_n: Tensor, instr: Tensor, *, image: Tensor | None = None) -> Tensor: ...  # noqa: D102

    def predict_chunk(  # noqa: D102
        self,
        obs_n: Tensor,
        instr: Tensor,
        *,
        image: Tensor | None = None,
        deterministic: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]: ...

    def flow_loss(  # noqa: D102
        self,
        obs_n: Tensor,
        instr: Tensor,
        chunk: Tensor,
        mask: Tensor,
        *,
        image: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor: ...

    def eval(self) -> Any: ...  # noqa: D102

    def train(self, mode: bool = True) -> Any: ...  # noqa: D102


def image_kwargs(image: Any) -> dict[str, Any]:
    """The ``image=`` keyword of a policy call: none for ``image`` None, so runners that take no image work too."""
    return {} if image is None else {"image": image}


class PolicyRunner:
    """Numpy-facing inference: policy + normaliser + instruction embedding, in eval mode under ``torch.inference_mode``.

    ``obs`` may be one raw observation (D,) or a batch (B, D); outputs follow (no batch axis for a single obs).
    A camera policy (``image_size`` S > 0) also takes ``image``: one frame (S, S, 3) for a single obs, (B, S, S, 3)
    for a batch, uint8 0..255 (the module also accepts float32 in [0, 1]). Actions come back in raw units, clipped
    to the action bounds [-1, 1]. The wrapped policy's train/eval mode is restored after each call, so a runner may
    share a module with a learner in-process.
    """

    ACTION_LOW, ACTION_HIGH = -1.0, 1.0

    def __init__(self, policy: ChunkPolicy, normalizer: Normalizer, instruction: str | ArrayLike) -> None:
        config = policy.config
        if normalizer.obs_dim != config.obs_dim or normalizer.act_dim != config.act_dim:
            raise ValueError(
                f"normaliser (obs_dim={normalizer.obs_dim}, act_dim={normalizer.act_dim}) does not match the policy "
                f"config (obs_dim={config.obs_dim}, act_dim={config.act_dim})"
            )
        if isinstance(instruction, str):
            emb = embed_instruction(instruction, config.instruction_dim)
        else:
            emb = np.asarray(instruction, dtype=np.float32)
            if emb.shape != (config.instruction_dim,) or not np.all(np.isfinite(emb)):
                raise ValueError(f"instruction embedding must be finite with shape ({config.instruction_dim},)")
        self.policy = policy
        self.normalizer = normalizer
        self.config = config
        self.instruction = instruction if isinstance(instruction, str) else None
        self._instr = torch.from_numpy(emb).unsqueeze(0)  # (1, I)

    def _obs_tensor(self, obs: ArrayLike) -> tuple[Tensor, bool]:
        arr = np.asarray(obs)
        single = arr.ndim == 1
        if arr.ndim not in (1, 2):
            raise ValueError(f"obs must have shape (obs_dim,) or (B, obs_dim), got {arr.shape}")
        obs_n = self.normalizer.normalize_obs(arr.reshape(-1, arr.shape[-1]))  # (B, D) float32
        return torch.from_numpy(obs_n), single

    def _image_tensor(self, image: ArrayLike | None, b: int, single: bool) -> Tensor | None:
        """Frames as the module takes them, (B, S, S, 3), sharing ``image``'s memory if contiguous and writeable."""
        s = self.config.image_size
        arr = None if image is None else np.asarray(image)
        if s == 0:
            if arr is not None:
                raise ValueError(f"image must be None for a state policy (image_size=0), got shape {arr.shape}")
            return None
        expected, what = ((s, s, 3), "a single obs") if single else ((b, s, s, 3), f"a batch of B={b} obs")
        if arr is None or arr.shape != expected:
            got = None if arr is None else arr.shape
            raise ValueError(f"image must have shape {expected} for {what} (image_size={s}), got {got}")
        arr = np.ascontiguousarray(arr)
        if not arr.flags.writeable:  # torch.from_numpy warns on read-only memory (e.g. a frame read from a store)
            arr = arr.copy()
        frames = torch.from_numpy(arr)
        return frames.unsqueeze(0) if single else frames  # (B, S, S, 3)

    def act_chunk(
        self, obs: ArrayLike, deterministic: bool = True, rng_seed: int | None = None, *, image: ArrayLike | None = None
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Raw action chunk (H, A) clipped to [-1, 1] and bridge feature (d,) (batched: (B, H, A), (B, d)).

        Sampled chunks (``deterministic=False``) draw their noise from ``torch.Generator().manual_seed(rng_seed)``,
        or from the global torch RNG when ``rng_seed`` is None. ``rng_seed`` is ignored when deterministic.
        """
        obs_t, single = self._obs_tensor(obs)
        image_t = self._image_tensor(image, obs_t.shape[0], single)
        generator = None
        if not deterministic and rng_seed is not None:
            generator = torch.Generator().manual_seed(int(rng_seed))
        with _inference(self.policy):
            chunk_n, z = self.policy.predict_chunk(
                obs_t, self._instr, image=image_t, deterministic=deterministic, generator=generator
            )
        actions = np.clip(self.normalizer.unnormalize_action(chunk_n.numpy()), self.ACTION_LOW, self.ACTION_HIGH)
        bridge = z.numpy()
        return (actions[0], bridge[0]) if single else (actions, bridge)

    def bridge(self, obs: ArrayLike, *, image: ArrayLike | None = None) -> NDArray[np.float32]:
        """Bridge feature (d,) of one raw observation, or (B, d) of a batch."""
        obs_t, single = self._obs_tensor(obs)
        image_t = self._image_tensor(image, obs_t.shape[0], single)
        with _inference(self.policy):
            z = self.policy.bridge_features(obs_t, self._instr, image=image_t).numpy()
        return z[0] if single else z

    def denoising_loss(
        self,
        obs: ArrayLike,
        actions: ArrayLike,
        *,
        rng_seed: int = 0,
        mask: ArrayLike | None = None,
        image: ArrayLike | None = None,
    ) -> NDArray[np.float32]:
        """Flow loss of raw action chunks under the policy: () for obs (D,) + actions (H, A), else (B,).

        The Diff-DAgger monitor's score ("denoising loss of the policy's own chunk"); the noise is seeded by
        ``rng_seed`` so repeated scoring of the same chunk is reproducible.
        """
        obs_t, single = self._obs_tensor(obs)
        image_t = self._image_tensor(image, obs_t.shape[0], single)
        c = self.config
        act_n = self.normalizer.normalize_action(actions).reshape(-1, c.chunk, c.act_dim)  # (B, H, A)
        m = np.ones(act_n.shape[:2], bool) if mask is None else np.asarray(mask, bool).reshape(act_n.shape[:2])
        generator = torch.Generator().manual_seed(int(rng_seed))
        with _inference(self.policy):
            loss = self.policy.flow_loss(
                obs_t, self._instr, torch.from_numpy(act_n), torch.from_numpy(m), image=image_t, generator=generator
            ).numpy()
        return loss[0] if single else loss


class _inference:  # noqa: N801 - used like a function: `with _inference(policy):`
    """Eval mode + inference mode (no autograd) for the duration of a block, restoring the module's previous mode."""

    def __init__(self, module: ChunkPolicy) -> None:
        self.module = module
        self.no_grad = torch.inference_mode()

    def __enter__(self) -> None:
        # Module.train()/eval() walk every submodule (~0.5 ms here): only toggle when the root is training.
        self.was_training = self.module.training
        if self.was_training:
            self.module.eval()
        self.no_grad.__enter__()

    def __exit__(self, *exc: object) -> None:
        self.no_grad.__exit__(*exc)
        if self.was_training:
            self.module.train(True)
