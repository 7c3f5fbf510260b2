"""A tiny campaign whose policy is lerobot's ACT (``policy.name=lerobot_act``), on the local backend.

Needs the lerobot route (``make setup EXTRAS=dev,lerobot``; ``make test`` installs it). What it shows: lerobot's own
ACT is trained by the learner on the store, gated through its documented bridge tap, fine-tuned on the round's
corrections and evaluated, with the campaign's invariants intact.
"""

import importlib.util
import json
from pathlib import Path

import pytest

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.campaign.verify import verify_run_dir
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import Phase, RunDir

TINY = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"
NO_ROUTE = "the lerobot route is not installed (make setup EXTRAS=dev,lerobot)"
pytestmark = [pytest.mark.skipif(importlib.util.find_spec("lerobot") is None, reason=NO_ROUTE), pytest.mark.slow]


@pytest.mark.timeout(900)
def test_a_tiny_campaign_with_lerobots_act(tmp_path):
    overrides = ["policy.name=lerobot_act", "resources.backend=local", "rounds=1", "demos.episodes=10",
                 "evaluation.episodes=2", "policy.d_model=64"]  # fmt: skip
    config = load_config(TINY, overrides)
    run_dir = tmp_path / "run"
    Campaign(config, run_dir).run()
    phases = [(e["phase"], e["round"]) for e in RunDir(run_dir).phases]
    assert phases == [("demos", None), ("base", None), ("evaluate", None), ("gate", 0), ("collect", 0),
                      ("finetune", 0), ("evaluate", 0)]  # fmt: skip
    for version in (0, 1):
        meta = json.loads((run_dir / "checkpoints" / f"v{version}" / "meta.json").read_text())
        assert meta["policy"] == "lerobot_act", meta
    gate = RunDir(run_dir).done(Phase.GATE, 0)
    assert gate["gamma_B"] > 0  # calibrated on ACT's bridge (its encoder output)
    with EpisodeStore.open(run_dir / "store") as store:
        assert store.ledger(0).retained == config.collection.budget and store.ledger(0).is_full
    result = verify_run_dir(run_dir)
    assert result.ok, result.violations
