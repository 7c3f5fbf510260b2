"""The bench archive: π₀ hashed by its tensors, archives that predate an entry, the restored score traces."""

import csv

import numpy as np
import pytest
from safetensors.numpy import save_file

from tdagger_dist.campaign.archive import Archive, weights_hash
from tdagger_dist.storage.run_dir import BenchDir


def test_the_weights_hash_reads_the_tensors_not_the_files_bytes(tmp_path):
    tensors = {"b": np.arange(6, dtype=np.float32).reshape(2, 3), "a": np.ones(4, dtype=np.float32)}
    save_file(tensors, str(tmp_path / "one.safetensors"))
    save_file(tensors, str(tmp_path / "two.safetensors"), metadata={"written_by": "another version"})
    one, two = (tmp_path / "one.safetensors").read_bytes(), (tmp_path / "two.safetensors").read_bytes()
    assert one != two  # the header differs ...
    assert weights_hash(tmp_path / "one.safetensors") == weights_hash(tmp_path / "two.safetensors")  # ... not π₀
    changed = {
        **tensors,
        "a": np.array([1, 1, 1, np.nextafter(np.float32(1), np.float32(2))], dtype=np.float32),
    }  # one bit
    save_file(changed, str(tmp_path / "three.safetensors"))
    assert weights_hash(tmp_path / "three.safetensors") != weights_hash(tmp_path / "one.safetensors")


def test_only_the_entries_both_fingerprints_hold_are_compared(tmp_path):
    archive = Archive(tmp_path)
    assert archive.check("T-tasr", {"references": "r1", "base_weights_sha256": "old"}) == 0
    # an entry retired since (the weights file's SHA-256) and one added since are not differences
    assert archive.check("T-tasr", {"references": "r1", "base_weights": "new"}) == 0
    assert archive.fingerprints()["T-tasr"] == {"references": "r1", "base_weights": "new"}
    with pytest.raises(ValueError, match="references: archived 'r1', now 'r2'"):
        archive.check("T-tasr", {"references": "r2", "base_weights": "new"})
    with pytest.raises(ValueError, match="differs from the one archived"):  # nothing in common: a difference
        archive.check("T-tasr", {"gate": "g"})


def test_restore_adds_the_archived_score_traces_of_the_cells_the_run_dir_lacks(tmp_path):
    from tdagger_dist.core.csv_file import write_rows
    from tdagger_dist.evaluation.bench_report import TRACE_FIELDS, TRACES_CSV

    def trace_rows(seed, score):
        return [{"task": "T", "seed": seed, "rule": "timely", "budget": 400, "episode": f"s{seed}/e0", "round": 0,
                 "threshold": 2.0, "takeover_step": 5, "step": step, "score": score} for step in (0, 5)]  # fmt: skip

    archive = Archive(tmp_path / "archive")
    write_rows(archive.root / "results" / TRACES_CSV, TRACE_FIELDS, trace_rows(0, 1.0) + trace_rows(1, 1.0))
    run = tmp_path / "run"
    write_rows(run / "results" / TRACES_CSV, TRACE_FIELDS, trace_rows(1, 9.0))  # drawn here from its store
    archive.restore(BenchDir(run), fields=["task", "seed", "rule", "budget"])
    with (run / "results" / TRACES_CSV).open() as f:
        got = [(r["seed"], r["score"]) for r in csv.DictReader(f)]
    assert got == [("1", "9.0"), ("1", "9.0"), ("0", "1.0"), ("0", "1.0")]  # the run dir's own rows win


def test_the_tasr_references_are_archived_and_restored_before_any_cell(tmp_path):
    run, fresh = BenchDir(tmp_path / "run"), BenchDir(tmp_path / "fresh")
    path = run.tasr_references("T")
    path.parent.mkdir(parents=True)
    np.savez(path, states_0=np.arange(6.0))
    archive = Archive(tmp_path / "archive")
    archive.save(run)
    assert (archive.root / "prep" / "T-tasr.npz").read_bytes() == path.read_bytes()
    archive.restore(fresh, fields=["task", "seed", "rule", "budget"])  # a new machine's run dir
    assert fresh.tasr_references("T").read_bytes() == path.read_bytes()  # the same demos: nothing is collected again


def test_new_tasr_references_set_the_archived_values_aside_only_when_asked(tmp_path):
    from tdagger_dist.core.csv_file import write_rows

    fields = ["task", "seed", "rule", "budget", "success_ood", "tasr", "tasr_tolerance"]
    rows = [{"task": t, "seed": 0, "rule": "timely", "budget": 100, "success_ood": 0.5, "tasr": 0.4,
             "tasr_tolerance": 1.0} for t in ("T", "U")]  # fmt: skip
    archive, run = Archive(tmp_path / "archive"), BenchDir(tmp_path / "run")
    for path in (archive.dir.acquisition, run.acquisition):
        write_rows(path, fields, rows)
    archive.check("T-tasr", {"references": "old"})
    with pytest.raises(ValueError, match="--replace-tasr-references"):
        archive.check("T-tasr", {"references": "new"}, task="T", run=run)
    moved = archive.check("T-tasr", {"references": "new"}, task="T", run=run, replace_tasr=True)
    assert moved == 1 and archive.fingerprints()["T-tasr"] == {"references": "new"}
    for path in (archive.dir.acquisition, run.acquisition):
        with path.open() as f:
            got = {r["task"]: (r["success_ood"], r["tasr"], r["tasr_tolerance"]) for r in csv.DictReader(f)}
        assert got == {"T": ("0.5", "", ""), "U": ("0.5", "0.4", "1.0")}  # the row stays; only T's TASR goes
    with archive.dir.superseded_tasr.open() as f:
        (kept,) = list(csv.DictReader(f))
    assert (kept["task"], kept["tasr"], kept["superseded_references"]) == ("T", "0.4", "old")


def _gate_file(path, *, noise=0.0, flip=False, gamma=5.14):
    rng = np.random.default_rng(0)
    components = np.linalg.qr(rng.normal(size=(12, 4)))[0]
    if flip:
        components[:, 1] *= -1  # another basis of the same subspace
    mean = rng.normal(size=12)
    np.savez(
        path, rank=np.int64(4), mean=mean * (1 + noise), components=components * (1 + noise),
        threshold=np.float64(gamma), profile=np.array([2.3, 2.1, np.nan]),
    )  # fmt: skip
    return path


def test_gates_agree_to_rounding_and_not_beyond(tmp_path):
    from tdagger_dist.campaign.archive import gates_agree

    archived = _gate_file(tmp_path / "a.npz")

    def agree(**kw):
        return gates_agree(archived, _gate_file(tmp_path / "b.npz", **kw))

    assert agree() and agree(noise=1e-15) and agree(flip=True)  # NaN where NaN, a basis of the same subspace
    assert not agree(noise=1e-6)
    assert not agree(gamma=5.14 * (1 + 1e-3))  # another calibration outcome
    np.savez(tmp_path / "c.npz", rank=np.int64(4))
    assert not gates_agree(archived, tmp_path / "c.npz")  # other keys


def test_a_setting_whose_gate_differs_only_by_rounding_keeps_its_archived_cells(tmp_path):
    archive, run = Archive(tmp_path / "archive"), BenchDir(tmp_path / "run")
    row = {"task": "T", "seed": "0", "rule": "timely", "budget": "100", "success_ood": "0.5"}
    archived_rows = archive.dir.acquisition
    archived_rows.parent.mkdir(parents=True)
    with archived_rows.open("w", newline="") as f:
        w = csv.DictWriter(f, list(row))
        w.writeheader()
        w.writerow(row)
    first = _gate_file(tmp_path / "g1.npz")
    prints = {"base_weights": "w", "demos": "d", "gate": "h1"}
    assert archive.check("T-s0", prints, task="T", seed=0, run=run, gate=first) == 0
    assert archive.dir.archived_gate("T-s0").read_bytes() == first.read_bytes()  # kept beside its fingerprint
    rounded = _gate_file(tmp_path / "g2.npz", noise=1e-15)
    assert archive.check("T-s0", {**prints, "gate": "h2"}, task="T", seed=0, run=run, gate=rounded) == 0
    assert archive.fingerprints()["T-s0"]["gate"] == "h1" and len(archive.rows()) == 1  # nothing superseded
    other = _gate_file(tmp_path / "g3.npz", gamma=6.0)
    assert archive.check("T-s0", {**prints, "gate": "h3"}, task="T", seed=0, run=run, gate=other) == 1
    assert archive.rows() == [] and archive.fingerprints()["T-s0"]["gate"] == "h3"
    assert archive.dir.archived_gate("T-s0").read_bytes() == other.read_bytes()
    moved = archive.dir.superseded_detection("T-s0").parent / "gate.npz"
    assert moved.read_bytes() == first.read_bytes()  # the superseded rows' gate goes with them


def test_an_entry_archived_before_gates_were_kept_gets_its_gate_and_without_one_the_hash_decides(tmp_path):
    archive, run = Archive(tmp_path / "archive"), BenchDir(tmp_path / "run")
    prints = {"base_weights": "w", "demos": "d", "gate": "h1"}
    archive.check("T-s0", prints)  # an older bench: no gate file
    assert not archive.dir.archived_gate("T-s0").exists()
    gate = _gate_file(tmp_path / "g.npz")
    assert archive.check("T-s0", prints, task="T", seed=0, run=run, gate=gate) == 0
    assert archive.dir.archived_gate("T-s0").is_file()
    archive.dir.archived_gate("T-s0").unlink()  # no archived gate to compare with: the hash decides
    assert archive.check("T-s0", {**prints, "gate": "h2"}, task="T", seed=0, run=run, gate=gate) == 0
    assert archive.fingerprints()["T-s0"]["gate"] == "h2"
