"""Autonomous policy rollouts: query a chunk every Δ steps, execute Δ of its H actions (docs/design.md §3, §5)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from tdagger_dist.sim.factory import TaskEnv, camera_kwargs, run_seed_block

#: Evaluation seeds start here; demonstrations use seeds from 1,000,000 (sim.demos), so they never overlap.
EVAL_SEED_BASE = 0


class ChunkPolicy(Protocol):
    """What a rollout needs of a policy: a raw action chunk (H, A) and bridge feature (d,) per observation."""

    def act_chunk(self, obs: Any, deterministic: bool = True, rng_seed: int | None = None) -> tuple[Any, Any]:
        """Return (actions (H, A), bridge (d,)); a camera policy also takes ``image=`` (H, W, 3) uint8."""
        ...


def image_size_of(policy: Any) -> int:
    """The camera frame size a policy takes (``config.image_size``), 0 for a state policy."""
    return int(getattr(getattr(policy, "config", None), "image_size", 0) or 0)


def query(
    env: TaskEnv, policy: ChunkPolicy, obs: Any, *, frame: np.ndarray | None = None
) -> tuple[Any, Any, np.ndarray | None]:
    """One policy query at the env's current state: (chunk, bridge, the frame it saw or None).

    A camera policy is shown a frame rendered now (the env must be a camera env of its size), or ``frame`` when
    the caller already rendered this state; a state policy renders nothing.
    """
    size = image_size_of(policy)
    if not size:
        chunk, z = policy.act_chunk(obs)
        return chunk, z, None
    if getattr(env, "obs_mode", "state") != "rgb" or getattr(env, "camera_size", None) != size:
        raise ValueError(
            f"the policy takes {size}x{size} camera frames but the env has obs_mode="
            f"{getattr(env, 'obs_mode', None)!r}, camera_size={getattr(env, 'camera_size', None)!r}"
        )
    frame = env.image() if frame is None else frame
    chunk, z = policy.act_chunk(obs, image=frame)  # type: ignore[call-arg]
    return chunk, z, frame


@dataclass
class Rollout:
    """One autonomous episode: per-step arrays (T, ...) and per-query bridge features (Q, d)."""

    seed: int
    obs: np.ndarray  # (T, obs_dim)
    action: np.ndarray  # (T, A)
    bridge: np.ndarray  # (Q, d), one per policy query
    query_steps: np.ndarray  # (Q,) env step of each query
    success: bool
    success_step: int  # first step at which the task was solved, -1 if never

    @property
    def length(self) -> int:
        """Number of actions executed."""
        return int(self.action.shape[0])


#: ``on_query(step, obs, chunk, bridge, frame)``: called at every policy query, before its block is executed
#: (``frame``: the camera frame a camera policy saw, None for a state policy).
OnQuery = Callable[[int, np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None"], None]


def run_rollout(
    env: TaskEnv,
    policy: ChunkPolicy,
    seed: int,
    *,
    execute: int,
    full_horizon: bool = False,
    on_query: OnQuery | None = None,
) -> Rollout:
    """Run ``policy`` from ``env.reset(seed)``; stops at success unless ``full_horizon`` (then runs to the limit).

    ``on_query(step, obs (obs_dim,), chunk (H, A), bridge (d,), frame)`` sees every query before its block runs
    (e.g. a rule's scorer during calibration); it does not change the rollout.
    """
    if execute < 1:
        raise ValueError(f"execute={execute} must be >= 1")
    obs = env.reset(seed)
    observations, actions, bridges, queries = [], [], [], []
    success_step = -1
    while env.steps < env.horizon and (full_horizon or success_step < 0):
        chunk, z, frame = query(env, policy, obs)
        if on_query is not None:
            on_query(env.steps, np.asarray(obs), np.asarray(chunk), np.asarray(z), frame)
        bridges.append(z)
        queries.append(env.steps)
        for a in np.asarray(chunk)[:execute]:
            observations.append(obs)
            actions.append(a)
            obs, success = env.step(a)
            if success and success_step < 0:
                success_step = env.steps
            if env.steps >= env.horizon or (success_step >= 0 and not full_horizon):
                break
    return Rollout(
        seed=seed,
        obs=np.asarray(observations, dtype=np.float32),
        action=np.asarray(actions, dtype=np.float32),
        bridge=np.asarray(bridges, dtype=np.float32),
        query_steps=np.asarray(queries, dtype=np.int64),
        success=success_step >= 0,
        success_step=success_step,
    )


@dataclass(frozen=True)
class SuccessSummary:
    """Autonomous success over a block of held-out seeds."""

    task: str
    condition: str
    episodes: int
    successes: int
    mean_length: float
    seconds: float

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes."""
        return self.successes / self.episodes


def evaluate_success(
    policy: ChunkPolicy,
    task: str,
    condition: str,
    episodes: int,
    *,
    execute: int,
    seed: int = EVAL_SEED_BASE,
    on_episode: Callable[[Rollout], None] | None = None,
) -> SuccessSummary:
    """Success rate of ``policy`` without assistance on seeds ``seed .. seed + episodes - 1``."""
    successes, lengths, seconds = run_seed_block(
        task, condition, episodes, seed, lambda env, s: run_rollout(env, policy, s, execute=execute), on_episode,
        env_kwargs=camera_kwargs(image_size_of(policy)),
    )  # fmt: skip
    return SuccessSummary(task, condition, episodes, successes, float(np.mean(lengths)), seconds)
