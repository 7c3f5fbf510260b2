"""TimelyDAgger's Algorithm 1 in one process: the reference the distributed campaign must reproduce.

Phases of one round (DESIGN §1): bridge features of D_ID -> Bridge-PCA fit -> gamma_B calibrated on successful ID
rollouts -> gated OOD collection with sequential FTA updates until the round's retained expert-action budget is
spent (the store decides retention) -> fine-tune on D_ID and the corrections at a fixed ratio.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tdagger_dist.core import BridgePCA, FeedbackGuidedThresholdAdaptation
from tdagger_dist.core.episode import EpisodeId
from tdagger_dist.evaluation.gated import GatedEpisode, bridge_pca_rule, run_gated_episode, to_episode
from tdagger_dist.evaluation.rollout import run_rollout
from tdagger_dist.policy import PolicyRunner
from tdagger_dist.sim import get_task
from tdagger_dist.sim.factory import make_env
from tdagger_dist.storage import EpisodeStore

logger = logging.getLogger(__name__)

#: Seed blocks of each phase (apart from demos at 1,000,000 and evaluation from 0).
CALIBRATION_SEED_BASE = 500_000
COLLECTION_SEED_BASE = 600_000


def fit_gate(runner: PolicyRunner, store: EpisodeStore, rank: int) -> BridgePCA:
    """Bridge-PCA fitted on the bridge features of every stored ID-demo observation."""
    index = store.episode_indices(source=["id_demo"])
    if len(index) == 0:
        raise ValueError(f"the store at {store.path} has no id_demo episodes to fit the gate on")
    obs = np.concatenate([store.episode(int(i)).obs for i in index])  # (N, obs_dim)
    return BridgePCA(rank).fit(runner.bridge(obs))


def calibrate_threshold(
    gate: BridgePCA, runner: PolicyRunner, task: str, rollouts: int, *, alpha: float, seed: int = CALIBRATION_SEED_BASE
) -> tuple[float, int]:
    """gamma_B from the successful ones of ``rollouts`` autonomous ID rollouts; returns (gamma_B, n successful)."""
    env = make_env(task, "id")
    try:
        features = [
            r.bridge
            for r in (run_rollout(env, runner, seed + i, execute=runner.config.execute) for i in range(rollouts))
            if r.success
        ]
    finally:
        env.close()
    if not features:
        raise RuntimeError(f"none of {rollouts} ID calibration rollouts on {task} succeeded: the base policy fails ID")
    return gate.calibrate(features, alpha=alpha), len(features)


@dataclass
class CollectionLog:
    """What a collection phase did: gamma after each update, takeover steps, episodes run."""

    gammas: list[float] = field(default_factory=list)
    takeover_steps: list[int] = field(default_factory=list)
    episodes: int = 0


def collect_corrections(
    runner: PolicyRunner,
    gate: BridgePCA,
    fta: FeedbackGuidedThresholdAdaptation,
    store: EpisodeStore,
    *,
    task: str,
    round: int,
    campaign_id: str,
    use_fta: bool = True,
    policy_version: int = 0,
    seed: int | Callable[[int], int] = COLLECTION_SEED_BASE,
    max_episodes: int = 1000,
    on_episode: Callable[[GatedEpisode], None] | None = None,
) -> CollectionLog:
    """Gated OOD episodes until the store's round-``round`` budget is full; FTA updates gamma after each takeover.

    ``seed`` is the first seed (episode ``k`` gets ``seed + k``) or a function of the episode index ``k``.
    """
    seed_of = seed if callable(seed) else (lambda k, base=seed: base + k)
    if store.round_budget(round) is None:
        raise ValueError(f"round {round} has no budget in the store: call store.set_round_budget first")
    spec = get_task(task)
    env = make_env(task, "ood")
    log = CollectionLog(gammas=[fta.threshold])
    try:
        while not store.ledger(round).is_full:
            if log.episodes >= max_episodes:
                raise RuntimeError(f"budget of round {round} not filled after {max_episodes} episodes")
            seq = log.episodes
            gamma, version = fta.threshold, len(log.gammas) - 1
            ep = run_gated_episode(
                env, runner, bridge_pca_rule(gate, gamma), seed_of(seq), execute=runner.config.execute
            )
            log.episodes += 1
            if on_episode is not None:
                on_episode(ep)
            if ep.takeover_step is None:
                continue  # no intervention: gamma unchanged, nothing to retain
            log.takeover_steps.append(ep.takeover_step)
            store.commit(
                to_episode(
                    ep,
                    episode_id=EpisodeId(campaign_id, round, 0, 0, seq),
                    task=task,
                    condition="ood",
                    instruction=spec.instruction,
                    policy_version=policy_version,
                    threshold=gamma,
                    threshold_version=version,
                )
            )
            if use_fta:
                log.gammas.append(fta.update(ep.timing_feedback(fta)))
    finally:
        env.close()
    return log
