"""Gated episodes with a stand-in policy: takeover timing, expert suffix, FTA inputs, store conversion."""

import numpy as np
import pytest

from tdagger_dist.core import BridgePCA, FeedbackGuidedThresholdAdaptation
from tdagger_dist.core.episode import EpisodeId
from tdagger_dist.rollouts.acquisition import Query, bridge_pca_rule, fixed_step_rule, never_rule
from tdagger_dist.rollouts.gated import run_gated_episode, to_episode
from tdagger_dist.sim.factory import make_env


class ConstantPolicy:
    """Moves the TCP along +x; its bridge feature is the observation's first 4 entries."""

    def __init__(self, chunk=10):
        self.chunk = chunk
        self.calls = 0

    def act_chunk(self, obs, deterministic=True, rng_seed=None):
        self.calls += 1
        actions = np.zeros((self.chunk, 7), dtype=np.float32)
        actions[:, 0] = 0.3
        actions[:, 6] = 1.0
        return actions, np.asarray(obs[:4], dtype=np.float32)


@pytest.fixture(scope="module")
def env():
    e = make_env("StackCube-Green", "ood")
    yield e
    e.close()


def test_fixed_step_takeover_gives_an_expert_suffix(env):
    ep = run_gated_episode(env, ConstantPolicy(), fixed_step_rule(10), seed=3, execute=5)
    assert ep.takeover_step == 10 and ep.success
    assert not ep.expert[:10].any() and ep.expert[10:].all()
    assert (ep.phase[:10] == -1).all() and (ep.phase[10:] >= 0).all()
    assert ep.env_state.shape[0] == ep.length == ep.obs.shape[0]
    # the policy moved +x for a block (0.3 * 0.1 m per step, partly tracked), the oracle's first moves differ
    assert ep.previous_robot_motion[0] > 0.005
    assert ep.policy_actions.shape == ep.expert_actions.shape == (5, 7)
    np.testing.assert_allclose(ep.policy_actions[:, 0], 0.3)
    np.testing.assert_array_equal(ep.expert_actions, ep.action[10:15])
    fb = ep.timing_feedback(FeedbackGuidedThresholdAdaptation(1.0, 5))
    assert fb.policy_expert_agreement is False  # the oracle does not push +x at 0.3 with the gripper open
    episode = to_episode(
        ep,
        episode_id=EpisodeId("t", 0, 0, 0, 0),
        task="StackCube-Green",
        condition="ood",
        instruction="x",
        policy_version=1,
        threshold=2.0,
        threshold_version=0,
    )
    assert episode.source == "correction" and episode.n_expert_actions == ep.length - 10


def test_takeover_at_the_first_query_has_no_previous_motion(env):
    ep = run_gated_episode(env, ConstantPolicy(), fixed_step_rule(0), seed=4, execute=5)
    assert ep.takeover_step == 0 and ep.previous_robot_motion is None and ep.success
    assert ep.timing_feedback(FeedbackGuidedThresholdAdaptation(1.0, 5)).corrective_reversal is False


def test_never_rule_is_an_autonomous_rollout(env):
    policy = ConstantPolicy()
    ep = run_gated_episode(env, policy, never_rule(), seed=5, execute=5)
    assert ep.takeover_step is None and not ep.expert.any() and ep.length == env.horizon
    assert policy.calls == env.horizon // 5
    with pytest.raises(ValueError, match="had no takeover"):
        ep.timing_feedback(FeedbackGuidedThresholdAdaptation(1.0, 5))
    episode = to_episode(
        ep,
        episode_id=EpisodeId("t", 0, 0, 0, 1),
        task="StackCube-Green",
        condition="ood",
        instruction="x",
        policy_version=0,
    )
    assert episode.source == "rollout"


def test_bridge_pca_rule_fires_strictly_above_threshold(env):
    rng = np.random.default_rng(0)
    gate = BridgePCA(rank=1).fit(rng.normal(size=(20, 4)))
    obs = env.reset(6)
    z = obs[:4]
    score = gate.score(z)
    assert bridge_pca_rule(gate, score)(Query(0, obs, z)) == (False, score)
    assert bridge_pca_rule(gate, score * 0.999)(Query(0, obs, z))[0] is True
    ep = run_gated_episode(env, ConstantPolicy(), bridge_pca_rule(gate, score * 0.999), seed=6, execute=5)
    assert ep.takeover_step == 0 and ep.gate_score[0] == pytest.approx(score, rel=1e-6)
