"""Policy checkpoints (safetensors + JSON, no pickle) and plain-array weight transport for actors.

One checkpoint is a directory::

    <path_dir>/
      weights.safetensors   policy.state_dict() as float tensors (safetensors: no code runs on load)
      meta.json             {"format_version", "policy" (registry name), "version" (policy version, e.g. round),
                             "config" (PolicyConfig), "normalizer" (Normalizer.state_dict()),
                             "weights_sha256", "extra"}

Weights are written first and ``meta.json`` last, each through a temporary file and ``os.replace``; the weights'
SHA-256 in the meta catches a torn pair (weights of one save, meta of another) on load.

Weights travel to Ray actors as plain arrays (:func:`weights_to_numpy` / :func:`load_weights_numpy`) or as one
safetensors blob (:func:`weights_to_bytes` / :func:`load_weights_bytes`), never as pickled modules.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np
import safetensors.torch
import torch
from numpy.typing import ArrayLike
from torch import nn

from tdagger_dist.policy.config import PolicyConfig, make_policy
from tdagger_dist.policy.model import ChunkPolicy, PolicyRunner
from tdagger_dist.policy.normalize import Normalizer

FORMAT_VERSION = 1
WEIGHTS_FILE = "weights.safetensors"
META_FILE = "meta.json"
_MAX_LISTED = 5


# -- checkpoints -------------------------------------------------------------------------------------------
def save_checkpoint(
    path_dir: str | os.PathLike[str],
    policy: nn.Module,
    config: PolicyConfig,
    normalizer: Normalizer,
    *,
    version: int,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``policy`` (its config, normaliser and ``version``) to ``path_dir``; returns the directory.

    ``extra`` must be JSON-serialisable (e.g. round, campaign id, training step). An existing checkpoint in the
    directory is replaced.
    """
    name = getattr(policy, "policy_name", None)
    if name is None:
        raise ValueError(f"{type(policy).__name__} is not a registered policy (no policy_name); use @register_policy")
    if getattr(policy, "config", None) != config:
        raise ValueError(f"config {config!r} is not the policy's config {getattr(policy, 'config', None)!r}")
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise ValueError(f"version={version!r} must be an integer >= 0")
    if (normalizer.obs_dim, normalizer.act_dim) != (config.obs_dim, config.act_dim):
        raise ValueError(
            f"normaliser (obs_dim={normalizer.obs_dim}, act_dim={normalizer.act_dim}) does not match the config "
            f"(obs_dim={config.obs_dim}, act_dim={config.act_dim})"
        )
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    blob = safetensors.torch.save(tensors, metadata={"policy": name, "format_version": str(FORMAT_VERSION)})
    meta = {
        "format_version": FORMAT_VERSION,
        "policy": name,
        "version": version,
        "config": config.model_dump(mode="json"),
        "normalizer": normalizer.state_dict(),
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "extra": extra or {},
    }
    try:
        meta_text = json.dumps(meta, indent=2, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"checkpoint meta (extra={extra!r}) is not JSON-serialisable: {err}") from err
    out = Path(path_dir)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / WEIGHTS_FILE, blob)  # data first ...
    _atomic_write(out / META_FILE, meta_text.encode("utf-8"))  # ... index last
    return out


def checkpoint_config(path_dir: str | os.PathLike[str]) -> tuple[PolicyConfig, dict[str, Any]]:
    """``(config, meta)`` of the checkpoint at ``path_dir`` without its weights (format checked)."""
    src = Path(path_dir)
    meta_path, weights_path = src / META_FILE, src / WEIGHTS_FILE
    if not meta_path.is_file() or not weights_path.is_file():
        raise FileNotFoundError(f"no checkpoint in {src}: need {META_FILE} and {WEIGHTS_FILE}")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{meta_path}: format_version={meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    return PolicyConfig.model_validate(meta["config"]), meta


def load_checkpoint(
    path_dir: str | os.PathLike[str], *, obs_dim: int | None = None, act_dim: int | None = None
) -> tuple[nn.Module, PolicyConfig, Normalizer, dict[str, Any]]:
    """Load ``(policy, config, normalizer, meta)`` from ``path_dir``; the policy is returned in eval mode.

    ``obs_dim`` / ``act_dim``, when given, are the dimensions the caller's environment produces/consumes; a
    checkpoint for other dimensions, or weights that do not fit the stored config, raise ``ValueError`` naming both.
    """
    src = Path(path_dir)
    config, meta = checkpoint_config(src)
    for label, expected, stored in (("obs_dim", obs_dim, config.obs_dim), ("act_dim", act_dim, config.act_dim)):
        if expected is not None and expected != stored:
            raise ValueError(f"checkpoint {src} has {label}={stored}, but the caller expects {label}={expected}")
    normalizer = Normalizer.from_state_dict(meta["normalizer"])
    if (normalizer.obs_dim, normalizer.act_dim) != (config.obs_dim, config.act_dim):
        raise ValueError(
            f"checkpoint {src}: normaliser has obs_dim={normalizer.obs_dim}, act_dim={normalizer.act_dim} but the "
            f"config has obs_dim={config.obs_dim}, act_dim={config.act_dim}"
        )
    weights_path = src / WEIGHTS_FILE
    blob = weights_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != meta.get("weights_sha256"):
        raise ValueError(f"checkpoint {src}: {WEIGHTS_FILE} does not match the SHA-256 recorded in {META_FILE}")
    policy = make_policy(meta["policy"], config)
    load_weights_bytes(policy, blob, source=f"{weights_path}")
    return policy.eval(), config, normalizer, meta


def load_runner(
    path_dir: str | os.PathLike[str],
    instruction: str | ArrayLike,
    *,
    obs_dim: int | None = None,
    act_dim: int | None = None,
) -> tuple[PolicyRunner, dict[str, Any]]:
    """A :class:`PolicyRunner` for the checkpoint at ``path_dir`` and ``instruction``, and the checkpoint meta."""
    policy, _, normalizer, meta = load_checkpoint(path_dir, obs_dim=obs_dim, act_dim=act_dim)
    return PolicyRunner(cast(ChunkPolicy, policy), normalizer, instruction), meta


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


# -- plain-array weights -----------------------------------------------------------------------------------
def weights_to_numpy(policy: nn.Module) -> dict[str, np.ndarray]:
    """``policy.state_dict()`` as a dict name -> numpy array (copies; plain arrays for the Ray object store)."""
    return {k: v.detach().cpu().numpy().copy() for k, v in policy.state_dict().items()}


def policy_message(policy: nn.Module, name: str, config: Any, normalizer: Any, version: int) -> dict[str, Any]:
    """A policy as collectors install it (``Collector.set_state``'s ``policy``): plain arrays and JSON only.

    ``config`` is the policy's pydantic config, ``normalizer`` its ``Normalizer``, ``name`` its registered name.
    """
    return {
        "version": int(version),
        "name": name,
        "weights": weights_to_numpy(policy),
        "config": config.model_dump(mode="json"),
        "normalizer": normalizer.state_dict(),
    }


def load_weights_numpy(policy: nn.Module, weights: Mapping[str, ArrayLike], *, source: str = "weights") -> None:
    """Load a dict name -> array into ``policy`` after checking names, shapes and finiteness (raises ValueError)."""
    arrays = {k: np.asarray(v) for k, v in weights.items()}
    # np.ascontiguousarray would turn a 0-d array (a scalar parameter) into shape (1,): only copy what needs it
    tensors = {k: torch.from_numpy(a if a.flags.c_contiguous else np.ascontiguousarray(a)) for k, a in arrays.items()}
    _load_checked(policy, tensors, source)


def weights_to_bytes(policy: nn.Module) -> bytes:
    """``policy.state_dict()`` serialised as one safetensors blob."""
    return safetensors.torch.save({k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()})


def load_weights_bytes(policy: nn.Module, blob: bytes, *, source: str = "weights") -> None:
    """Load a :func:`weights_to_bytes` blob into ``policy`` (names, shapes and finiteness checked)."""
    _load_checked(policy, safetensors.torch.load(blob), source)


def _load_checked(policy: nn.Module, tensors: Mapping[str, torch.Tensor], source: str) -> None:
    expected = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    config = getattr(policy, "config", None)
    target = f"{type(policy).__name__}({config!r})" if config is not None else type(policy).__name__
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{source} does not match {target}: missing {missing[:_MAX_LISTED]}, unexpected {unexpected[:_MAX_LISTED]}"
        )
    wrong = [f"{k}: {got[k]} in {source} vs {expected[k]} expected" for k in expected if got[k] != expected[k]]
    if wrong:
        raise ValueError(f"{source} shapes do not match {target}: " + "; ".join(wrong[:_MAX_LISTED]))
    for k, v in tensors.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise ValueError(f"{source}: tensor {k!r} has non-finite values")
    policy.load_state_dict(dict(tensors), strict=True)
