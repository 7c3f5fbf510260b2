"""Detection rollouts: autonomous, to the horizon, recording at every query what every failure monitor needs.

One rollout per (checkpoint, variant, condition, seed) serves every monitor (docs/design.md §6): at each policy query
(every Δ = ``execute`` steps) it records the observation, the bridge feature, the executed deterministic chunk,
``samples`` extra stochastic chunks (STAC), the flow-matching loss of the policy on its own chunk (Diff-DAgger),
the trunk's output tokens (FIDeL) and the phase a *shadow* oracle would be in at that state (the oracle is
stateless, so asking it changes nothing). The rollout never stops on success — a window of queries must mean the
same for every rollout — but it records the first success step.

Seeds: the stochastic samples of query q of episode ``seed`` draw from ``sample_seed(seed, q)``, and the loss
noise from ``DIFF_DAGGER_NOISE_SEED`` as the Diff-DAgger rule does, so a recorded rollout is reproducible.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tdagger_dist.core.seeds import seed_block
from tdagger_dist.policy import PolicyRunner, image_kwargs
from tdagger_dist.policy.taps import BridgeTap
from tdagger_dist.rollouts.acquisition import DIFF_DAGGER_NOISE_SEED
from tdagger_dist.rollouts.autonomous import image_size_of, query
from tdagger_dist.sim.factory import TaskEnv, camera_kwargs, make_env
from tdagger_dist.sim.oracle import make_oracle


def sample_seed(seed: int, query: int) -> int:
    """The noise seed of the stochastic samples of query ``query`` of episode ``seed``."""
    return (int(seed) * 1_000_003 + int(query)) % (2**31 - 1)


@dataclass(frozen=True)
class RecordedRollout:
    """One detection rollout (Q queries, T executed steps)."""

    seed: int
    condition: str
    success: bool
    success_step: int  # first step at which the task was solved, -1 if never
    length: int  # T: executed actions (the horizon)
    query_steps: np.ndarray  # (Q,) env step of each query
    obs: np.ndarray  # (Q, obs_dim)
    bridge: np.ndarray  # (Q, d)
    chunk: np.ndarray  # (Q, H, A) the executed deterministic chunk
    samples: np.ndarray  # (Q, M, H, A) stochastic samples (M may be 0)
    loss: np.ndarray  # (Q,) the policy's flow-matching loss on its own chunk
    tokens: np.ndarray  # (Q, n_tokens, d_model) the trunk's output tokens
    phase: tuple[str, ...]  # (Q,) the shadow oracle's phase at each query
    shift_step: int = -1  # step at which a stage-triggered shift happened (-1: none, or a static variant)
    stage_step: int = -1  # step at which a stage-triggered variant's trigger stage was first reached (either condition)

    @property
    def stop_length(self) -> int:
        """The length the episode would have had had it stopped on success."""
        return self.success_step if self.success else self.length


def record_rollout(
    env: TaskEnv, runner: PolicyRunner, seed: int, *, condition: str, execute: int, samples: int = 0
) -> RecordedRollout:
    """Run ``runner`` from ``env.reset(seed)`` to the horizon, recording every query (module docstring)."""
    if execute < 1 or samples < 0:
        raise ValueError(f"execute={execute} must be >= 1 and samples={samples} >= 0")
    trunk = getattr(runner.policy, "trunk", None)
    if trunk is None:
        raise ValueError(f"policy {type(runner.policy).__name__} has no `trunk` module whose tokens FIDeL reads")
    oracle = make_oracle(env.spec.family, env.raw)
    obs = env.reset(seed)
    rec: dict[str, list] = {k: [] for k in ("steps", "obs", "bridge", "chunk", "samples", "loss", "tokens", "phase")}
    success_step = -1
    with BridgeTap(runner.policy, "trunk") as tap:
        while env.steps < env.horizon:
            chunk, z, frame = query(env, runner, obs)  # (H, A), (d,), the camera frame a camera policy saw
            rec["tokens"].append(tap.last[0].numpy().copy())  # (n_tokens, d_model) of this forward pass
            q = len(rec["steps"])
            seen = image_kwargs(frame)
            if samples:
                many_seen = image_kwargs(None if frame is None else np.repeat(frame[None], samples, axis=0))
                many, _ = runner.act_chunk(
                    np.repeat(np.asarray(obs)[None], samples, axis=0),
                    deterministic=False,
                    rng_seed=sample_seed(seed, q),
                    **many_seen,
                )
                rec["samples"].append(many)  # (M, H, A)
            loss = runner.denoising_loss(obs, chunk, rng_seed=DIFF_DAGGER_NOISE_SEED, **seen)
            rec["loss"].append(float(loss))
            oracle.act()  # the shadow oracle: its phase at this state
            rec["phase"].append(oracle.phase)
            rec["steps"].append(env.steps)
            rec["obs"].append(np.asarray(obs))
            rec["bridge"].append(z)
            rec["chunk"].append(chunk)
            for a in np.asarray(chunk)[:execute]:
                obs, success = env.step(a)
                if success and success_step < 0:
                    success_step = env.steps
                if env.steps >= env.horizon:
                    break
    h, a = runner.config.chunk, runner.config.act_dim
    return RecordedRollout(
        seed=seed,
        condition=condition,
        success=success_step >= 0,
        success_step=success_step,
        length=env.steps,
        query_steps=np.asarray(rec["steps"], dtype=np.int64),
        obs=np.asarray(rec["obs"], dtype=np.float32),
        bridge=np.asarray(rec["bridge"], dtype=np.float32),
        chunk=np.asarray(rec["chunk"], dtype=np.float32),
        samples=np.asarray(rec["samples"], dtype=np.float32).reshape(len(rec["steps"]), samples, h, a),
        loss=np.asarray(rec["loss"], dtype=np.float64),
        tokens=np.asarray(rec["tokens"], dtype=np.float32),
        phase=tuple(rec["phase"]),
        shift_step=int(getattr(env.raw, "shift_step", -1)),
        stage_step=int(getattr(env.raw, "stage_step", -1)),
    )


#: First seed of the detection rollouts: held out from evaluation (0...), calibration (500,000...) and demos
#: (1,000,000...) seeds.
DETECTION_SEED_BASE = 2_000_000


def record_rollouts(
    runner: PolicyRunner,
    task: str,
    episodes: int,
    *,
    conditions: tuple[str, ...] = ("id", "ood"),
    seed: int = 0,
    samples: int = 0,
    on_rollout: Callable[[RecordedRollout], None] | None = None,
) -> list[RecordedRollout]:
    """``episodes`` recorded rollouts per condition, one env per condition.

    Seeds are ``seed_block(DETECTION_SEED_BASE, seed) + i`` (``seed``: the campaign seed), the same for every
    condition.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    out: list[RecordedRollout] = []
    for condition in conditions:
        env = make_env(task, condition, **camera_kwargs(image_size_of(runner)))
        try:
            for i in range(episodes):
                r = record_rollout(
                    env, runner, seed_block(DETECTION_SEED_BASE, seed) + i, condition=condition,
                    execute=runner.config.execute, samples=samples,
                )  # fmt: skip
                out.append(r)
                if on_rollout is not None:
                    on_rollout(r)
        finally:
            env.close()
    return out
