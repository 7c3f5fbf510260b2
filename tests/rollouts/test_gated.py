"""Gated episodes with a stand-in policy: takeover timing, expert suffix, FTA inputs, store conversion."""

import numpy as np
import pytest

from tdagger_dist.core import BridgePCA, FeedbackGuidedThresholdAdaptation
from tdagger_dist.core.episode import EpisodeId
from tdagger_dist.rollouts.acquisition import Query, bridge_pca_rule, fixed_step_rule, never_rule
from tdagger_dist.rollouts.gated import env_progress, run_gated_episode, to_episode
from tdagger_dist.sim.factory import make_env

pytestmark = pytest.mark.xdist_group("test_gated")  # one xdist worker: module fixtures built once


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
    chunk = ConstantPolicy().act_chunk(obs)[0]
    assert bridge_pca_rule(gate, score)(Query(0, obs, z, chunk)) == (False, score)
    assert bridge_pca_rule(gate, score * 0.999)(Query(0, obs, z, chunk))[0] is True
    ep = run_gated_episode(env, ConstantPolicy(), bridge_pca_rule(gate, score * 0.999), seed=6, execute=5)
    assert ep.takeover_step == 0 and ep.gate_score[0] == pytest.approx(score, rel=1e-6)


_OBS_WEIGHTS = np.random.default_rng(7).normal(size=256)


class ObsDependentPolicy:
    """Moves along +x like ConstantPolicy, but ``action[1]`` is a fixed function of the whole observation."""

    def __init__(self, chunk=10):
        self.chunk = chunk

    @staticmethod
    def action_at(obs):
        o = np.asarray(obs, dtype=np.float64)
        a = np.zeros(7, dtype=np.float32)
        a[0] = 0.3
        a[1] = np.tanh(0.05 * o @ _OBS_WEIGHTS[: o.shape[0]])  # in (-1, 1), not saturated on these obs
        a[6] = 1.0
        return a

    def act_chunk(self, obs, deterministic=True, rng_seed=None):
        return np.tile(self.action_at(obs), (self.chunk, 1)), np.asarray(obs[:4], dtype=np.float32)


def test_fta_pairs_the_policy_prediction_with_the_observation_the_expert_acted_on(env):
    policy = ObsDependentPolicy()
    ep = run_gated_episode(env, policy, fixed_step_rule(10), seed=3, execute=5)
    t0 = ep.takeover_step
    assert t0 == 10 and ep.expert[t0] and not ep.expert[t0 - 1]
    assert ep.policy_actions.shape == ep.expert_actions.shape == (5, 7)
    for k in range(5):
        # row t0 + k of the episode is (the observation, the expert action taken at it)
        np.testing.assert_array_equal(ep.expert_actions[k], ep.action[t0 + k])
        np.testing.assert_array_equal(ep.policy_actions[k], policy.action_at(ep.obs[t0 + k]))
        # an off-by-one (predicting at the observation after the expert's action) would give a different action
        assert ep.policy_actions[k, 1] != policy.action_at(ep.obs[t0 + k + 1])[1]
        if k > 0:
            assert ep.policy_actions[k, 1] != policy.action_at(ep.obs[t0 + k - 1])[1]
    # the prefix executed the policy's own prediction at each observation of its blocks' starts
    np.testing.assert_array_equal(ep.action[0], policy.action_at(ep.obs[0]))
    np.testing.assert_array_equal(ep.action[5], policy.action_at(ep.obs[5]))


def test_takeover_that_ends_within_one_expert_block(env):
    horizon = env.horizon
    assert horizon == 100
    # execute=5: queries at 0, 5, ..., 95, so a takeover at horizon - 3 = 97 is never reached (no takeover), and
    # one at 95 leaves exactly 5 = Δ expert steps. execute=6: queries at 0, 6, ..., 96; 96 leaves 4 < Δ.
    late = run_gated_episode(env, ConstantPolicy(), fixed_step_rule(horizon - 3), seed=8, execute=5)
    assert late.takeover_step is None and late.length == horizon
    policy = ObsDependentPolicy()
    ep = run_gated_episode(env, policy, fixed_step_rule(horizon - 5), seed=8, execute=6)
    t0 = ep.takeover_step
    assert t0 == 96 and ep.length == horizon and not ep.success
    k = horizon - t0
    assert k == 4 < 6
    assert ep.expert[t0:].all() and ep.expert.sum() == k
    assert ep.policy_actions.shape == ep.expert_actions.shape == (k, 7)
    np.testing.assert_array_equal(ep.expert_actions, ep.action[t0:])
    for i in range(k):
        np.testing.assert_array_equal(ep.policy_actions[i], policy.action_at(ep.obs[t0 + i]))
    assert ep.initial_expert_motion is not None and ep.initial_expert_motion.shape == (3,)
    assert np.all(np.isfinite(ep.initial_expert_motion)) and np.linalg.norm(ep.initial_expert_motion) > 0
    assert ep.previous_robot_motion is not None
    fb = ep.timing_feedback(FeedbackGuidedThresholdAdaptation(1.0, 5))
    # After 96 steps of +x the TCP no longer moves (measured: zero motion over the last policy block), so there is
    # no reversal; the policy's +x at 0.3 is far from the oracle's first actions, so no agreement either: y = 0.
    assert np.linalg.norm(ep.previous_robot_motion) < 1e-3
    assert (fb.cue, fb.corrective_reversal, fb.policy_expert_agreement) == (0, False, False)
    assert fb == ep.timing_feedback(FeedbackGuidedThresholdAdaptation(1.0, 6))


def test_the_rule_sees_the_policys_chunk_and_the_tasks_progress(env):
    seen = []

    def rule(query):
        seen.append(query)
        return query.step >= 10, float("nan")

    policy = ObsDependentPolicy()
    ep = run_gated_episode(env, policy, rule, seed=3, execute=5)
    assert ep.takeover_step == 10 and [q.step for q in seen] == [0, 5, 10]
    for q, t in zip(seen, (0, 5, 10), strict=True):
        np.testing.assert_array_equal(q.obs, ep.obs[t])  # row 10 is the expert's first, at the takeover obs
        np.testing.assert_array_equal(q.chunk, np.tile(policy.action_at(q.obs), (10, 1)))  # (H, A), as predicted
        assert isinstance(q.progress, frozenset) and all(isinstance(s, str) for s in q.progress)
    assert seen[0].progress == frozenset()  # nothing is reached at reset


def test_progress_is_empty_for_an_env_without_it():
    class NoProgress:
        pass

    class Staged:
        def progress(self):
            return {"grasp"}

    assert env_progress(NoProgress()) == frozenset()
    assert env_progress(Staged()) == frozenset({"grasp"})


class NaNAfter(ConstantPolicy):
    """ConstantPolicy whose bridge feature is NaN from its ``bad``-th call on."""

    def __init__(self, bad):
        super().__init__()
        self.bad = bad

    def act_chunk(self, obs, deterministic=True, rng_seed=None):
        actions, z = super().act_chunk(obs)
        return actions, (np.full_like(z, np.nan) if self.calls >= self.bad else z)


def _all_finite(ep):
    return all(np.isfinite(getattr(ep, k)).all() for k in ("obs", "action", "env_state"))


def test_a_non_finite_bridge_feature_hands_over_to_the_expert_without_asking_the_rule(env):
    asked = []

    def rule(query):
        asked.append(query.step)
        return False, 1.0

    ep = run_gated_episode(env, NaNAfter(bad=3), rule, seed=3, execute=5)
    assert asked == [0, 5] and ep.takeover_step == 10 and ep.nonfinite == "policy"
    assert np.isnan(ep.gate_score[10]) and ep.expert[10:].all() and _all_finite(ep)
    to_episode(ep, episode_id=EpisodeId("t", 0, 0, 0, 0), task="StackCube-Green", condition="ood",
               instruction="x", policy_version=0)  # fmt: skip  # the store would take it


def test_a_non_finite_observation_or_expert_action_ends_the_episode_failed_unrecorded(env, monkeypatch):
    real_step = env.step

    def step_nan_at_4(a):
        obs, success = real_step(a)
        return (np.full_like(obs, np.nan) if env.steps == 4 else obs), success

    monkeypatch.setattr(env, "step", step_nan_at_4)
    ep = run_gated_episode(env, ConstantPolicy(), never_rule(), seed=3, execute=5)
    assert ep.nonfinite == "observation" and not ep.success and ep.length == 4 and _all_finite(ep)
    monkeypatch.undo()

    import tdagger_dist.experts.takeover as takeover

    real_oracle = takeover.make_oracle

    def broken_oracle(family, raw):
        oracle = real_oracle(family, raw)
        act, n = oracle.act, [0]

        def act_nan():
            n[0] += 1
            a = act()
            return np.full_like(a, np.nan) if n[0] > 3 else a

        oracle.act = act_nan
        return oracle

    monkeypatch.setattr(takeover, "make_oracle", broken_oracle)
    ep = run_gated_episode(env, ConstantPolicy(), fixed_step_rule(5), seed=3, execute=5)
    assert ep.nonfinite == "expert" and not ep.success and ep.length == 5 + 3 and _all_finite(ep)
