"""The campaign logger: metrics.jsonl always, an offline W&B run under the run dir, clear errors."""

import json

import pytest

from tdagger_dist.actors.logger import METRICS_NAME, CampaignLogger


def test_disabled_mode_writes_metrics_jsonl_only(tmp_path):
    """With W&B disabled (the tests' mode) every logged dict still lands in metrics.jsonl, in order."""
    log = CampaignLogger(tmp_path, name="t", config={"a": 1}, mode="disabled")
    log.log({"event": "phase", "x": 1.5})
    log.episode("PickCube-Goal", 0, 2.5, True, {"retained": 10, "spent": 12, "wasted": 2})
    log.finish()
    lines = [json.loads(x) for x in (tmp_path / METRICS_NAME).read_text().splitlines()]
    assert lines[0] == {"event": "phase", "x": 1.5}
    assert lines[1]["gamma"] == 2.5 and lines[1]["budget/wasted"] == 2 and lines[1]["takeover"] is True
    assert not (tmp_path / "wandb").exists()


def test_offline_mode_keeps_the_run_under_the_run_dir_with_a_stable_id(tmp_path, monkeypatch):
    """Offline W&B writes its run files into run_dir/wandb; the same run dir gives the same run id (resume)."""
    pytest.importorskip("wandb")
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    first = CampaignLogger(tmp_path, name="t", config={"task": "PickCube-Goal"})
    assert first.mode == "offline"  # no key configured: offline
    run_id = first._run.id
    first.log({"gamma": 3.0})
    first.finish()
    runs = list((tmp_path / "wandb").glob(f"offline-run-*-{run_id}"))
    assert runs, sorted(p.name for p in (tmp_path / "wandb").iterdir())
    again = CampaignLogger(tmp_path, name="t", config={"task": "PickCube-Goal"}, mode="offline")
    assert again._run.id == run_id
    again.finish()


def test_bad_mode_is_rejected(tmp_path):
    """An unknown W&B mode names the value and the choices."""
    with pytest.raises(ValueError, match="mode='sometimes'"):
        CampaignLogger(tmp_path, name="t", config={}, mode="sometimes")


def test_a_wandb_that_does_not_start_leaves_the_campaign_running(tmp_path, monkeypatch, caplog):
    """W&B's service not answering (seen on a saturated machine) is a warning; metrics.jsonl still gets it all."""
    wandb = pytest.importorskip("wandb")

    def init(**kwargs):
        raise RuntimeError("Failed to read port info after 30.0 seconds")

    monkeypatch.setattr(wandb, "init", init)
    log = CampaignLogger(tmp_path, name="t", config={}, mode="offline")
    log.log({"event": "phase", "x": 1})
    log.finish()
    assert "W&B did not start" in caplog.text and "port info" in caplog.text
    assert json.loads((tmp_path / METRICS_NAME).read_text()) == {"event": "phase", "x": 1}
