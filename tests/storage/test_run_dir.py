"""RunDir: every path of a run directory in one place, and the phase records the driver resumes on."""

import json
import os

import pytest

from tdagger_dist.storage.run_dir import Phase, RunDir, read_phases


def test_paths_follow_the_documented_tree(tmp_path):
    rd = RunDir(tmp_path / "run")
    assert rd.root == (tmp_path / "run").resolve()
    assert rd.config.name == "config.yaml" and rd.phases_path.name == "phases.jsonl"
    assert rd.threshold_log.name == "threshold_log.jsonl" and rd.metrics.name == "metrics.jsonl"
    assert rd.gate(2) == rd.root / "gates" / "round_2.npz"
    assert rd.checkpoint(3) == rd.root / "checkpoints" / "v3"
    assert rd.store == rd.root / "store" and not rd.has_store
    assert rd.report == rd.root / "report.md" and rd.plots == rd.root / "plots"


def test_phases_are_recorded_once_durably_and_read_back(tmp_path):
    rd = RunDir(tmp_path)
    assert rd.done(Phase.DEMOS, None) is None
    rec = rd.record(Phase.DEMOS, None, {"episodes": 3})
    assert rec["phase"] == "demos" and rec["round"] is None and rec["episodes"] == 3 and "at" in rec
    rd.record("gate", 0, {"gamma_B": 1.5})
    assert rd.done("gate", 0)["gamma_B"] == 1.5 and rd.done("gate", 1) is None
    with pytest.raises(ValueError, match="already recorded"):
        rd.record("gate", 0, {"gamma_B": 2.0})
    with pytest.raises(ValueError, match="'nope' is not a valid Phase"):
        rd.done("nope", 0)
    again = RunDir(tmp_path)  # a new process reads what the first wrote
    assert [(e["phase"], e["round"]) for e in again.phases] == [("demos", None), ("gate", 0)]
    assert read_phases(rd.phases_path) == again.phases


def test_a_torn_last_line_is_ignored_and_a_corrupt_one_raises(tmp_path):
    rd = RunDir(tmp_path)
    rd.record("demos", None, {})
    with rd.phases_path.open("a") as f:
        f.write('{"phase": "base", "rou')  # a kill mid-write
    assert [e["phase"] for e in RunDir(tmp_path).phases] == ["demos"]
    rd.phases_path.write_text(json.dumps({"phase": "base", "round": -1}) + "\n" + json.dumps({"phase": "x"}) + "\n")
    with pytest.raises(ValueError, match="round=-1"):
        _ = RunDir(tmp_path).phases


def test_incarnations_count_per_collector(tmp_path):
    rd = RunDir(tmp_path)
    assert [rd.next_incarnation(0), rd.next_incarnation(1), rd.next_incarnation(0)] == [0, 0, 1]
    assert RunDir(tmp_path).next_incarnation(0) == 2


def test_one_runner_per_run_dir_and_the_lock_is_released(tmp_path):
    from tdagger_dist.storage.run_dir import RunDirLockedError

    run = RunDir(tmp_path / "run")
    with run.lock():
        assert (tmp_path / "run" / "run.lock").read_text().strip() == str(os.getpid())
        busy = pytest.raises(RunDirLockedError, match=rf"in use by another campaign \(pid {os.getpid()}\)")
        with busy, RunDir(tmp_path / "run").lock():
            pass
    with run.lock():  # released at the end of the block
        pass
