"""Bridge taps for lerobot policies (the lerobot route: ``make setup EXTRAS=dev,lerobot``).

lerobot is imported lazily, only when a tap is requested. Which tensor is the "bridge" (docs/design.md §3: what the
perception part hands to the action generator), read off lerobot's ``modeling_act.py`` / ``modeling_diffusion.py``:

- **ACT** (``ACTPolicy``, ``policy.name == "act"``): the output of the transformer encoder ``policy.model.encoder``
  (``ACTEncoder``), i.e. the memory the action decoder cross-attends to. lerobot's ACT runs its transformer
  *sequence-first*: the encoder output is (S, B, d) with S = [latent, (robot state), (env state), image feature
  pixels...], so it is mean-pooled over dim 0 (``reduce="mean_tokens_seq_first"``), giving (B, dim_model).
  The VAE encoder (``model.vae_encoder``, training only) is a different module and does not trigger the tap.
- **Diffusion Policy** (``DiffusionPolicy``, ``policy.name == "diffusion"``): the global conditioning vector
  (B, global_cond_dim) returned by ``policy.diffusion._prepare_global_conditioning`` (flattened over observation
  steps). It is not a module output, so the method is wrapped (:class:`~tdagger_dist.policy.taps.MethodTap`).
  Note it concatenates the normalised robot state with the image features: part of this "bridge" is the input.

Both read the features of the query that *built* a chunk; between chunk queries lerobot's ``select_action``
serves queued actions and the tap's ``.last`` is unchanged. Tested against lerobot 0.4.4 (``make test`` installs it).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

from tdagger_dist.extras.lerobot import INSTALL_HINT, import_lerobot
from tdagger_dist.policy.taps import BridgeTap, MethodTap

__all__ = ["INSTALL_HINT", "LEROBOT_BRIDGES", "lerobot_bridge_tap", "require_lerobot"]

#: lerobot policy name -> (tap kind, dotted path, reduce)
LEROBOT_BRIDGES: dict[str, tuple[str, str, str | None]] = {
    "act": ("module", "model.encoder", "mean_tokens_seq_first"),
    "diffusion": ("method", "diffusion._prepare_global_conditioning", None),
}


def require_lerobot() -> ModuleType:
    """Import lerobot (through the route's import) or raise an ImportError that says how to install it."""
    return import_lerobot()


def lerobot_bridge_tap(policy: Any) -> BridgeTap | MethodTap:
    """The documented bridge tap for a lerobot ``ACTPolicy`` or ``DiffusionPolicy`` (see the module docstring).

    Other policy types raise ``ValueError`` listing the supported names; tap them with
    ``BridgeTap(policy, "<module path>", reduce=...)`` directly.
    """
    require_lerobot()
    name = getattr(policy, "name", None)
    if name not in LEROBOT_BRIDGES:
        raise ValueError(
            f"no documented bridge for lerobot policy {name!r} ({type(policy).__name__}); supported: "
            f"{sorted(LEROBOT_BRIDGES)}; use BridgeTap(policy, path, reduce=...) directly"
        )
    kind, path, reduce = LEROBOT_BRIDGES[name]
    if kind == "module":
        return BridgeTap(policy, path, reduce=reduce)
    return MethodTap(policy, path, reduce=reduce)
