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


def test_a_gate_file_saves_atomically_and_loads_back_the_same_arrays(tmp_path):
    import numpy as np

    from tdagger_dist.core import BridgePCA
    from tdagger_dist.storage.run_dir import GateFile

    rng = np.random.default_rng(0)
    gate = BridgePCA(2).fit(rng.normal(size=(20, 4)))
    gate.calibrate([rng.normal(size=(3, 4)) for _ in range(5)], alpha=0.2)
    rd = RunDir(tmp_path)
    saved = GateFile.of(gate, agreement_tolerance=0.25)
    assert rd.save_gate(1, saved) == rd.gate(1) and [p.name for p in rd.gate(1).parent.iterdir()] == ["round_1.npz"]
    with np.load(rd.gate(1)) as data:  # the on-disk arrays an archived run dir holds
        assert data.files == ["rank", "mean", "components", "threshold", "agreement_tolerance"]
        assert data["rank"].dtype == np.int64 and data["threshold"].dtype == np.float64
        assert float(data["threshold"]) == gate.threshold_ and float(data["agreement_tolerance"]) == 0.25
    loaded = rd.load_gate(1)
    assert (loaded.rank, loaded.gamma_b, loaded.agreement_tolerance, loaded.rule_threshold) == (2, gate.threshold_,
                                                                                                0.25, None)  # fmt: skip
    assert np.array_equal(loaded.bridge_pca().components_, gate.components_)
    again = {k: v for k, v in loaded.to_arrays().items()}
    assert list(again) == ["rank", "mean", "components", "threshold", "agreement_tolerance"]
    assert all(np.array_equal(again[k], v) and again[k].dtype == v.dtype for k, v in saved.to_arrays().items())
    assert "agreement_tolerance" not in loaded.without_tolerance().to_arrays()
    np.savez(rd.gate(2), **saved.to_arrays(), extra=np.zeros(1))
    with pytest.raises(ValueError, match=r"round_2.npz.*unknown arrays \['extra'\]"):
        rd.load_gate(2)
    with pytest.raises(ValueError, match="not calibrated"):
        GateFile.of(BridgePCA(2).fit(rng.normal(size=(20, 4))))
    import dataclasses

    timed = dataclasses.replace(saved, profile=np.array([1.0, 2.0, 3.0]), profile_gamma_b=1.5)  # + its profile
    rd.save_gate(3, timed)
    with np.load(rd.gate(3)) as data:
        assert data.files == ["rank", "mean", "components", "threshold", "agreement_tolerance", "profile_gamma_b",
                              "profile"]  # fmt: skip
    back = rd.load_gate(3)
    assert np.array_equal(back.profile, [1.0, 2.0, 3.0]) and back.profile_gamma_b == 1.5
    assert rd.load_gate(1).profile is None


def test_bench_paths_follow_the_documented_tree(tmp_path):
    from tdagger_dist.storage.run_dir import BenchDir

    bench = BenchDir(tmp_path / "bench")
    root = bench.root
    assert bench.config == root / "bench.yaml" and not bench.is_bench
    setting = bench.setting("PickCube-Yaw", 1)
    assert setting == "PickCube-Yaw-s1"
    assert bench.prep(setting).root == root / "prep" / "PickCube-Yaw-s1"
    assert bench.rollouts(setting) == root / "prep" / "PickCube-Yaw-s1" / "rollouts"
    assert bench.detection(setting) == root / "prep" / "PickCube-Yaw-s1" / "detection"
    assert bench.tasr_references("PickCube-Yaw") == root / "prep" / "PickCube-Yaw-tasr.npz"
    cell = bench.cell("PickCube-Yaw", 1, "timely", 400)
    assert cell.root == root / "cells" / "PickCube-Yaw" / "s1" / "timely" / "B400"
    assert bench.acquisition == root / "results" / "acquisition.csv" and bench.table == root / "results" / "table.json"
    assert bench.fingerprints == root / "fingerprints.json"
    assert bench.superseded_rows == root / "superseded" / "acquisition.csv"
    assert bench.superseded_detection(setting) == root / "superseded" / "prep" / "PickCube-Yaw-s1" / "detection"
    assert bench.detected() == [] and bench.run_dirs() == []
    for name in ("PickCube-Yaw-s1", "PickCube-Yaw-s0", "StackCube-Green-s0"):
        bench.detection(name).mkdir(parents=True)
    (bench.detection("PickCube-Yaw-s1") / "detection.csv").write_text("task\n")
    (bench.detection("PickCube-Yaw-s0") / "detection.csv").write_text("task\n")
    assert bench.detected() == ["PickCube-Yaw-s0", "PickCube-Yaw-s1"] and not bench.detection_done("StackCube-Green-s0")
    cell.record("demos", None, {})
    bench.prep(setting).record("demos", None, {})
    assert bench.run_dirs() == [cell.root, bench.prep(setting).root]
