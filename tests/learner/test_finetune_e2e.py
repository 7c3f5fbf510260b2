"""End to end, seeded and small, on the local backend: BC on ID demos fails OOD; one gated round fixes much of it.

PickCube-Yaw (the cube's yaw outside the ID range): the base policy fails OOD almost always, and a few hundred
expert actions fix most of it (measured: OOD 0/12 -> 11/12 with B = 500), so the test is cheap and its margin large.
"""

import pytest

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

SETTINGS = [
    "name=e2e",
    "task=PickCube-Yaw",
    "rounds=1",
    "demos.episodes=60",
    "base.steps=600",
    "base.batch_size=128",
    "finetune.steps=500",
    "finetune.batch_size=128",
    "gate.rank=8",
    "gate.alpha=0.1",
    "gate.calibration_rollouts=10",
    "collection.budget=500",
    "evaluation.episodes=12",
    "evaluation.conditions=[ood]",
    "resources.backend=local",
    "resources.collectors=1",
]


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_corrections_collected_on_ood_improve_ood_success(tmp_path):
    config = load_config(None, SETTINGS)
    Campaign(config, tmp_path / "run").run()
    rd = RunDir(tmp_path / "run")
    gate, collect = rd.done("gate", 0), rd.done("collect", 0)
    assert gate["calibration_successes"] >= 7, f"base policy succeeded in only {gate['calibration_successes']}/10"
    assert collect["ledger"]["retained"] == 500 and collect["ledger"]["is_full"]
    log = rd.read_threshold_log()
    assert sum(e["kind"] == "feedback" for e in log) == collect["takeovers"]  # one FTA update per intervention
    assert log[-1]["gamma_after"] == pytest.approx(collect["gamma_final"], rel=1e-12)
    with EpisodeStore.open(rd.store) as store:
        assert store.ledger(0).retained == 500
    before = rd.done("evaluate", None)["success"]["ood"]
    after = rd.done("evaluate", 0)["success"]["ood"]
    print(
        f"OOD success before {before:.2f} after {after:.2f}; {collect['takeovers']} takeovers, "
        f"gamma {gate['gamma_B']:.3f} -> {collect['gamma_final']:.3f}, FTA tolerance {gate['fta_tolerance']:.3f}"
    )
    assert before <= 0.6
    assert after >= before + 0.25
