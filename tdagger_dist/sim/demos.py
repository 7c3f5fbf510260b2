"""Oracle demonstrations as store episodes (ID demos for behaviour cloning, full OOD demos for Offline BC)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from tdagger_dist.core.episode import Episode, EpisodeId
from tdagger_dist.sim.factory import OracleEpisode, camera_kwargs, make_env, run_oracle_episode

#: Seeds of demonstrations start here, apart from evaluation seeds (which the evaluation code draws elsewhere).
DEMO_SEED_BASE = 1_000_000


def oracle_to_episode(
    ep: OracleEpisode,
    *,
    episode_id: EpisodeId,
    source: str,
    task: str,
    condition: str,
    seed: int,
    instruction: str,
) -> Episode:
    """Convert an oracle run (recorded with ``record_state=True``) into an all-expert :class:`Episode`."""
    if ep.env_state is None or ep.phase_id is None:
        raise ValueError("the oracle episode was run without record_state=True: it has no env_state to store")
    n = ep.length
    return Episode.from_arrays(
        episode_id=episode_id,
        source=source,
        task=task,
        condition=condition,
        seed=seed,
        obs=ep.obs,
        action=ep.action,
        expert=np.ones(n, dtype=bool),
        gate_score=np.full(n, np.nan, dtype=np.float32),
        phase=ep.phase_id,
        env_state=ep.env_state,
        takeover_step=0,
        policy_version=0,
        success=ep.success,
        instruction=instruction,
        image=ep.image,
        image_mask=ep.image_mask,
    )


def collect_oracle_demos(
    task: str,
    condition: str,
    episodes: int,
    *,
    campaign_id: str = "demos",
    seed: int = DEMO_SEED_BASE,
    source: str = "id_demo",
    successful_only: bool = True,
    on_attempt: Callable[[bool], None] | None = None,
    camera_size: int = 0,
    image_stride: int = 5,
    action_noise: float = 0.0,
) -> Iterator[Episode]:
    """Yield ``episodes`` oracle demonstrations, seeds ``seed, seed+1, ...`` (failed runs skipped by default).

    Episode ids are ``(campaign_id, round 0, actor 0, incarnation 0, episode_seq = seed offset)``, so a rerun with
    the same arguments yields the same ids (the store then reports duplicates instead of storing twice).
    ``camera_size`` > 0 records camera frames of that size every ``image_stride`` steps (a camera store's demos).
    ``action_noise`` > 0 executes noisy actions and records the oracle's clean ones (``run_oracle_episode``).
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    env = make_env(task, condition, **camera_kwargs(camera_size))
    stride = image_stride if camera_size else 0
    try:
        kept, offset = 0, 0
        while kept < episodes:
            if offset >= 2 * episodes + 10:
                raise RuntimeError(f"oracle failed too often on {task}/{condition}: {kept} of {offset} succeeded")
            run = run_oracle_episode(
                env, seed + offset, record_state=True, image_stride=stride, action_noise=action_noise
            )
            if on_attempt is not None:
                on_attempt(run.success)
            if run.success or not successful_only:
                kept += 1
                yield oracle_to_episode(
                    run,
                    episode_id=EpisodeId(campaign_id, 0, 0, 0, offset),
                    source=source,
                    task=task,
                    condition=condition,
                    seed=seed + offset,
                    instruction=env.spec.instruction,
                )
            offset += 1
    finally:
        env.close()
