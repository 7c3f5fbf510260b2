"""The collector: one simulated robot (env + policy copy + gate + oracle) running whole gated episodes.

A plain class; the actor factory wraps it with ``ray.remote``. The collector reads ``(gamma, version)`` from the
threshold server at each episode start and, after a takeover, reports its FTA feedback to the server *before*
returning, so the next episode it runs already sees the updated gamma: with one collector the system is the
paper's sequential loop. The episode is returned to the caller (who hands it to the store writer).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from tdagger_dist.core import BridgePCA, FeedbackGuidedThresholdAdaptation, TimingFeedback
from tdagger_dist.core.episode import Episode, EpisodeId
from tdagger_dist.core.seeds import episode_seed
from tdagger_dist.evaluation.gated import bridge_pca_rule, run_gated_episode, to_episode
from tdagger_dist.sim import get_task
from tdagger_dist.sim.factory import make_env


class ThresholdClient(Protocol):
    """What a collector needs of the threshold server (in-process: the server itself)."""

    def get(self, task: str) -> Any:
        """(gamma, version) of ``task``."""
        ...

    def report(self, task: str, *, round: int, actor_id: int, episode_id: str, feedback: TimingFeedback) -> Any:
        """Apply one completed intervention's feedback."""
        ...


@dataclass
class CollectedEpisode:
    """A finished episode with the FTA feedback it reported (None without takeover) and its env steps."""

    episode: Episode
    feedback: TimingFeedback | None
    env_steps: int


class Collector:
    """Runs gated episodes on ``task``/``condition`` with the policy and gate it was last given."""

    def __init__(
        self,
        task: str,
        condition: str,
        *,
        actor_id: int,
        incarnation: int,
        campaign_id: str,
        campaign_seed: int,
        threshold_client: ThresholdClient,
        fta_block_length: int = 5,
        use_fta: bool = True,
    ) -> None:
        self.spec = get_task(task)
        self.env = make_env(task, condition)
        self.condition = condition
        self.actor_id, self.incarnation = actor_id, incarnation
        self.campaign_id, self.campaign_seed = campaign_id, campaign_seed
        self.server = threshold_client
        self.use_fta = use_fta
        # Only the feedback rule is used here (gamma lives in the server); 1.0 is a placeholder threshold.
        self._fta = FeedbackGuidedThresholdAdaptation(1.0, fta_block_length)
        self.runner: Any = None
        self.policy_version = -1
        self.gate: BridgePCA | None = None

    def set_policy(self, version: int, weights: dict[str, np.ndarray], config: dict, normalizer: dict) -> int:
        """Install versioned policy weights (plain arrays); returns the version."""
        from tdagger_dist.policy import Normalizer, PolicyConfig, PolicyRunner, load_weights_numpy, make_policy

        policy = make_policy("vla_flow", PolicyConfig.model_validate(config))
        load_weights_numpy(policy, weights)
        self.runner = PolicyRunner(policy.eval(), Normalizer.from_state_dict(normalizer), self.spec.instruction)
        self.policy_version = int(version)
        return self.policy_version

    def set_gate(self, state: dict[str, Any]) -> None:
        """Install the round's fitted Bridge-PCA (its ``state_dict``)."""
        self.gate = BridgePCA.from_state_dict(state)

    def run_episode(self, round: int, episode_seq: int) -> CollectedEpisode:
        """One gated episode with seed ``(campaign_seed, round, actor_id, episode_seq)``."""
        if self.runner is None or self.gate is None:
            raise RuntimeError(f"collector {self.actor_id}: set_policy and set_gate before run_episode")
        gamma, version = self.server.get(self.spec.name)[:2]
        seed = episode_seed(self.campaign_seed, round, self.actor_id, episode_seq)
        ep = run_gated_episode(
            self.env, self.runner, bridge_pca_rule(self.gate, gamma), seed, execute=self.runner.config.execute
        )
        eid = EpisodeId(self.campaign_id, round, self.actor_id, self.incarnation, episode_seq)
        feedback = None
        if ep.takeover_step is not None and self.use_fta:
            feedback = ep.timing_feedback(self._fta)
            self.server.report(
                self.spec.name, round=round, actor_id=self.actor_id, episode_id=eid.key, feedback=feedback
            )
        episode = to_episode(
            ep,
            episode_id=eid,
            task=self.spec.name,
            condition=self.condition,
            instruction=self.spec.instruction,
            policy_version=self.policy_version,
            threshold=gamma,
            threshold_version=version,
        )
        return CollectedEpisode(episode, feedback, ep.length)
