"""Per-dimension standardisation of observations and actions, fitted on ID demonstrations.

``x_n = (x - mean) / max(std, floor)``. The floor matters because some state features are constant over the ID
demos (a cube's size or half-extent, a fixed goal height, padding zeros): their std is 0 (or float32 jitter of
~1e-8) and would otherwise divide by zero. With the floor, such a feature maps to 0 in ID, and an OOD value of it
maps far out (a 2 cm size change over a 1e-3 floor is 20 normalised units) — intended: the gate sees the change.

Floors (this project's choices, in raw units): observations ``OBS_STD_FLOOR`` = 1e-3 (state obs are metres,
radians, joint positions; 1 mm / 1 mrad is below anything the tasks vary on purpose); actions
``ACTION_STD_FLOOR`` = 1e-2 (actions live in [-1, 1]; a scripted oracle may keep a dimension, e.g. a rotation, at
exactly 0, and a tinier floor would blow differences of a hundredth of the action range up to whole units in the
policy's training target and in action comparisons made in normalised units).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdagger_dist.core._validate import finite_array

OBS_STD_FLOOR = 1e-3
ACTION_STD_FLOOR = 1e-2

FloatArray = NDArray[np.float64]


class Normalizer:
    """Per-dimension mean/std standardiser for observations (D,) and actions (A,).

    Fitted attributes end in ``_``: ``obs_mean_``, ``obs_std_`` (D,) and ``act_mean_``, ``act_std_`` (A,), float64,
    the stds already floored. Inputs may carry any leading shape (``(D,)``, ``(N, D)``, ``(N, H, A)``); outputs
    are float32.
    """

    def __init__(self, *, obs_std_floor: float = OBS_STD_FLOOR, action_std_floor: float = ACTION_STD_FLOOR) -> None:
        for name, v in (("obs_std_floor", obs_std_floor), ("action_std_floor", action_std_floor)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} must be finite and > 0")
        self.obs_std_floor = float(obs_std_floor)
        self.action_std_floor = float(action_std_floor)
        self.obs_mean_: FloatArray | None = None
        self.obs_std_: FloatArray | None = None
        self.act_mean_: FloatArray | None = None
        self.act_std_: FloatArray | None = None

    # -- fitting ---------------------------------------------------------------------------------------
    def fit(self, obs: ArrayLike, actions: ArrayLike) -> Normalizer:
        """Fit to ID observations (N, D) and actions (M, A) (usually N = M, one per step); returns ``self``."""
        o = finite_array("obs", obs, min_ndim=2)
        a = finite_array("actions", actions, min_ndim=2)
        if o.ndim != 2 or a.ndim != 2:
            raise ValueError(f"fit needs obs (N, D) and actions (N, A), got shapes {o.shape} and {a.shape}")
        if o.shape[0] < 2 or a.shape[0] < 2:
            raise ValueError(f"fit needs at least 2 rows, got obs {o.shape} and actions {a.shape}")
        self.obs_mean_ = o.mean(axis=0)
        self.obs_std_ = np.maximum(o.std(axis=0), self.obs_std_floor)
        self.act_mean_ = a.mean(axis=0)
        self.act_std_ = np.maximum(a.std(axis=0), self.action_std_floor)
        return self

    @property
    def obs_dim(self) -> int:
        """Observation width D."""
        return int(self._obs()[0].shape[0])

    @property
    def act_dim(self) -> int:
        """Action width A."""
        return int(self._act()[0].shape[0])

    def _obs(self) -> tuple[FloatArray, FloatArray]:
        if self.obs_mean_ is None or self.obs_std_ is None:
            raise RuntimeError("Normalizer is not fitted: call fit(obs, actions) or from_state_dict(...) first")
        return self.obs_mean_, self.obs_std_

    def _act(self) -> tuple[FloatArray, FloatArray]:
        if self.act_mean_ is None or self.act_std_ is None:
            raise RuntimeError("Normalizer is not fitted: call fit(obs, actions) or from_state_dict(...) first")
        return self.act_mean_, self.act_std_

    # -- transforms ------------------------------------------------------------------------------------
    def normalize_obs(self, obs: ArrayLike) -> NDArray[np.float32]:
        """Raw observations (..., D) -> normalised (..., D) float32."""
        mean, std = self._obs()
        o = finite_array("obs", obs, min_ndim=1, width=mean.shape[0])
        return ((o - mean) / std).astype(np.float32)

    def unnormalize_obs(self, obs_n: ArrayLike) -> NDArray[np.float32]:
        """Normalised observations (..., D) -> raw (..., D) float32."""
        mean, std = self._obs()
        o = finite_array("obs_n", obs_n, min_ndim=1, width=mean.shape[0])
        return (o * std + mean).astype(np.float32)

    def normalize_action(self, actions: ArrayLike) -> NDArray[np.float32]:
        """Raw actions (..., A) -> normalised (..., A) float32."""
        mean, std = self._act()
        a = finite_array("actions", actions, min_ndim=1, width=mean.shape[0])
        return ((a - mean) / std).astype(np.float32)

    def unnormalize_action(self, actions_n: ArrayLike) -> NDArray[np.float32]:
        """Normalised actions (..., A) -> raw (..., A) float32 (not clipped: the caller clips to the bounds)."""
        mean, std = self._act()
        a = finite_array("actions_n", actions_n, min_ndim=1, width=mean.shape[0])
        return (a * std + mean).astype(np.float32)

    # -- persistence -----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Plain JSON-ready state: floats and lists of floats (exact: Python floats round-trip through JSON)."""
        obs_mean, obs_std = self._obs()
        act_mean, act_std = self._act()
        return {
            "obs_mean": obs_mean.tolist(),
            "obs_std": obs_std.tolist(),
            "act_mean": act_mean.tolist(),
            "act_std": act_std.tolist(),
            "obs_std_floor": self.obs_std_floor,
            "action_std_floor": self.action_std_floor,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Normalizer:
        """Rebuild a fitted normaliser from :meth:`state_dict` output; validates shapes, finiteness and floors."""
        missing = {"obs_mean", "obs_std", "act_mean", "act_std"} - set(state)
        if missing:
            raise ValueError(f"normaliser state is missing {sorted(missing)}; got keys {sorted(state)}")
        norm = cls(
            obs_std_floor=state.get("obs_std_floor", OBS_STD_FLOOR),
            action_std_floor=state.get("action_std_floor", ACTION_STD_FLOOR),
        )
        for prefix, floor in (("obs", norm.obs_std_floor), ("act", norm.action_std_floor)):
            mean = finite_array(f"{prefix}_mean", state[f"{prefix}_mean"], min_ndim=1)
            std = finite_array(f"{prefix}_std", state[f"{prefix}_std"], min_ndim=1, width=mean.shape[-1])
            if mean.ndim != 1 or std.shape != mean.shape:
                raise ValueError(
                    f"{prefix}_mean and {prefix}_std must be 1-D of one length, got {mean.shape}, {std.shape}"
                )
            if np.any(std < floor):
                raise ValueError(f"{prefix}_std has values below its floor {floor}: min {std.min()}")
            setattr(norm, f"{prefix}_mean_", mean)
            setattr(norm, f"{prefix}_std_", std)
        return norm
