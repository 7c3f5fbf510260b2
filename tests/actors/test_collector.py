"""The collector's acquisition wiring: rule context, calibration scores, FTA only for FTA rules (in-process).

The policy is small and untrained (seeded random weights); what is checked is what reaches the rule and the
threshold server, not the policy's quality.
"""

import numpy as np
import pytest
import torch

from tdagger_dist.actors.collector import Collector, CollectorSpec
from tdagger_dist.core import BridgePCA
from tdagger_dist.policy import Normalizer, PolicyConfig, make_policy
from tdagger_dist.policy import policy_message as make_message
from tdagger_dist.rollouts.acquisition import DIFF_DAGGER_NOISE_SEED
from tdagger_dist.rollouts.gate import calibration_seeds
from tdagger_dist.sim.factory import task_dims

pytestmark = pytest.mark.xdist_group("test_collector")  # one xdist worker: module fixtures built once

TASK = "PickCube-Goal"


class Server:
    """A threshold client with a fixed gamma that records every report."""

    def __init__(self, gamma=1.0):
        self.gamma, self.reports = gamma, []

    def start_episode(self, task, round):
        return self.gamma, 0, True

    def report(self, task, **kwargs):
        self.reports.append(kwargs)


def _collector(rule, params=None, **kwargs):
    spec = CollectorSpec(TASK, "ood", "t", 0, acquisition=rule, acquisition_params=params or {}, **kwargs)
    return Collector(spec, actor_id=0, incarnation=0, threshold_client=Server())


@pytest.fixture(scope="module")
def policy_message():
    torch.manual_seed(0)
    obs_dim = task_dims(TASK)["obs_dim"]
    config = PolicyConfig(obs_dim=obs_dim, d_model=32, n_heads=2, instruction_dim=16, flow_steps=2)
    policy = make_policy("vla_flow", config).eval()
    rng = np.random.default_rng(0)
    normalizer = Normalizer().fit(rng.normal(size=(50, obs_dim)), rng.uniform(-0.5, 0.5, size=(50, 7)))
    gate = BridgePCA(rank=2).fit(rng.normal(size=(40, config.d_model)))
    message = make_message(policy, "vla_flow", config, normalizer, 0)
    return message, gate.state_dict()


def _ready(rule, message, params=None, rule_threshold=None, **kwargs):
    collector = _collector(rule, params, **kwargs)
    policy, gate = message
    assert collector.set_state({"policy": policy, "gate": gate, "rule_threshold": rule_threshold}) == 0
    return collector


def test_an_unknown_rule_raises_at_construction():
    with pytest.raises(ValueError, match=r"unknown acquisition rule 'nope'; choose one of \["):
        _collector("nope")


def test_calibration_scores_are_the_denoising_loss_at_every_query(policy_message):
    collector = _ready("diff_dagger", policy_message)
    seed = calibration_seeds(0, 1)[0]
    out = collector.rollout("id", seed, with_bridge=True, with_scores=True)
    assert out["scores"].shape == (out["bridge"].shape[0],) and out["scores"].dtype == np.float64
    assert np.all(np.isfinite(out["scores"])) and np.all(out["scores"] >= 0)
    obs = collector._fresh_env("id").reset(seed)  # the fresh env rebuilds the scene: the same first observation
    chunk, _ = collector.runner.act_chunk(obs)
    expected = collector.runner.denoising_loss(obs, chunk, rng_seed=DIFF_DAGGER_NOISE_SEED)
    assert out["scores"][0] == pytest.approx(float(expected), rel=1e-6)
    assert "scores" not in collector.rollout("id", seed)


def test_diff_dagger_takes_over_after_patience_queries_and_reports_no_fta(policy_message):
    collector = _ready("diff_dagger", policy_message, {"patience": 2})
    with pytest.raises(ValueError, match=r"'diff_dagger' needs its calibrated threshold"):
        collector.run_episode(0, 0)
    collector.set_state({"rule_threshold": -1.0})  # every loss (>= 0) exceeds it: queries 0 and 5, fire at 5
    assert collector.rule_threshold == -1.0
    result = collector.run_episode(0, 1)
    ep = result.episode
    assert ep.takeover_step == collector.runner.config.execute
    assert result.feedback is None and collector.server.reports == []  # use_fta=True, but the rule has no FTA
    assert np.isfinite(ep.gate_score[0]) and ep.gate_score[0] > -1.0  # the rule's score: the denoising loss


def test_offline_bc_is_a_full_oracle_episode_without_feedback(policy_message):
    collector = _ready("offline_bc", policy_message)
    result = collector.run_episode(0, 0)
    ep = result.episode
    assert ep.takeover_step == 0 and ep.source == "correction" and ep.n_expert_actions == ep.length
    assert result.feedback is None and collector.server.reports == []
    with pytest.raises(ValueError, match=r"'offline_bc' calibrates nothing"):
        collector.rollout("id", 0, with_scores=True)


def test_milestone_params_override_the_tasks_milestone(policy_message):
    params = {"milestone_stage": "__never_reached__", "milestone_step": 12}
    collector = _ready("milestone", policy_message, params)
    ep = collector.run_episode(0, 0).episode
    assert ep.takeover_step == 15  # the first query (every 5 steps) at or after step 12
    assert collector.server.reports == []


def test_timely_reports_its_fta_feedback(policy_message):
    collector = _ready("timely", policy_message)
    collector.server.gamma = 1e-9  # every gate score exceeds it: takeover at the first query
    result = collector.run_episode(0, 0)
    assert result.episode.takeover_step == 0 and result.feedback is not None
    assert [r["episode_id"] for r in collector.server.reports] == [result.episode.episode_id.key]


def test_a_simulator_that_raises_is_retried_on_a_fresh_env_then_the_seed_is_skipped(policy_message):
    # offline_bc: the oracle runs the whole episode (about 40 steps), so p = 0.02 per call often raises once
    collector = _ready("offline_bc", policy_message, faults={"sim_error_p": 0.02, "seed": 1}, sim_retries=10)
    results = [collector.run_episode(0, seq) for seq in range(4)]
    assert all(r.episode is not None and r.skipped_seed is None for r in results)
    assert sum(len(r.errors) for r in results) >= 1  # at least one attempt raised and ran again
    assert all(e.startswith("InjectedFault: injected simulator fault") for r in results for e in r.errors)
    doomed = _ready("offline_bc", policy_message, faults={"sim_error_p": 0.9, "seed": 0}, sim_retries=1)
    result = doomed.run_episode(0, 0)
    assert result.episode is None and result.skipped_seed is not None and len(result.errors) == 2
    assert doomed.server.reports == []  # nothing reached the threshold
    with pytest.raises(ValueError, match="sim_retries=-1"):
        _collector("offline_bc", sim_retries=-1)


def test_state_round_trips_and_set_state_changes_only_what_it_holds(policy_message):
    collector = _ready("timely", policy_message, fta={"tolerance": 0.2})
    assert collector.feedback_rule().agreement_tolerance == 0.2  # the configured one: none calibrated
    collector.set_state({"agreement_tolerance": 0.07, "incarnation": 3})
    state = collector.get_state()
    assert state["incarnation"] == 3 and state["agreement_tolerance"] == 0.07 and state["rule_threshold"] is None
    assert state["policy"]["version"] == 0 and collector.feedback_rule().agreement_tolerance == 0.07
    other = _collector("timely", fta={"tolerance": 0.2})
    assert other.get_state() == {"incarnation": 0}  # nothing installed yet
    assert other.set_state(state) == 0
    again = other.get_state()
    assert sorted(again) == sorted(state) and again["incarnation"] == 3 and again["agreement_tolerance"] == 0.07
    assert all(np.array_equal(again["gate"][k], v, equal_nan=True) for k, v in state["gate"].items())
    other.set_state({"agreement_tolerance": None})  # None: back to the configured tolerance
    assert other.feedback_rule().agreement_tolerance == 0.2 and other.policy_version == 0
    with pytest.raises(ValueError, match=r"unknown collector state keys \['gamma'\]"):
        other.set_state({"gamma": 1.0})
