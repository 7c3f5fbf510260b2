"""End to end, seeded and small: BC on ID demos fails OOD; one gated round of OOD corrections fixes much of it."""

import numpy as np
import pytest

from tdagger_dist.campaign.sequential import calibrate_threshold, collect_corrections, fit_gate
from tdagger_dist.core import FeedbackGuidedThresholdAdaptation
from tdagger_dist.evaluation import evaluate_success
from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.policy import PolicyConfig, PolicyRunner
from tdagger_dist.sim import get_task
from tdagger_dist.sim.demos import collect_oracle_demos
from tdagger_dist.sim.factory import task_dims
from tdagger_dist.storage import EpisodeStore

TASK = "StackCube-Green"
BUDGET = 1000


@pytest.mark.slow
def test_corrections_collected_on_ood_improve_ood_success(tmp_path):
    spec = get_task(TASK)
    dims = task_dims(TASK)
    store = EpisodeStore.create(tmp_path / "store", **dims)
    store.commit_many(collect_oracle_demos(TASK, "id", 80))
    pc = PolicyConfig(obs_dim=dims["obs_dim"])
    train = TrainConfig(steps=800, batch_size=128, seed=0)
    base = train_policy(store, pc, train, ratio=(1, 0))
    runner = PolicyRunner(base.policy, base.normalizer, spec.instruction)

    gate = fit_gate(runner, store, rank=8)
    threshold, n_ok = calibrate_threshold(gate, runner, TASK, 10, alpha=0.1)
    assert n_ok >= 7, f"base policy succeeded in only {n_ok}/10 ID calibration rollouts"
    store.set_round_budget(1, BUDGET, "truncate")
    fta = FeedbackGuidedThresholdAdaptation(threshold, pc.execute)
    log = collect_corrections(runner, gate, fta, store, task=TASK, round=1, campaign_id="e2e")
    ledger = store.ledger(1)
    assert ledger.retained == BUDGET and ledger.is_full
    assert len(log.gammas) == len(log.takeover_steps) + 1  # one FTA update per completed intervention
    np.testing.assert_allclose(log.gammas[-1], fta.threshold)

    tuned = train_policy(
        store, pc, train, ratio=(1, 1), init_weights=base.policy.state_dict(), normalizer=base.normalizer
    )
    tuned_runner = PolicyRunner(tuned.policy, base.normalizer, spec.instruction)
    before = evaluate_success(runner, TASK, "ood", 20, execute=pc.execute).success_rate
    after = evaluate_success(tuned_runner, TASK, "ood", 20, execute=pc.execute).success_rate
    print(
        f"OOD success before {before:.2f} after {after:.2f}; takeovers {len(log.takeover_steps)}, "
        f"gamma {threshold:.3f} -> {fta.threshold:.3f}"
    )
    assert before <= 0.6
    assert after >= before + 0.25
