"""A bench's results kept outside its run directory, so a grid longer than one machine's session can finish.

A bench run directory holds gigabytes of stores and checkpoints; what the report needs is a few text files. The
*archive* (``tdagger bench --archive DIR``, for example a directory under ``benchmarks/results/`` that is
committed as cells finish) keeps exactly those:

    bench.yaml                      the bench config the archived cells ran with
    results/*.csv, *.md, *.png       the result rows, the report, the score traces it drew (score_traces.csv)
    prep/<task>-s<seed>/detection/   each setting's failure-detection tables
    fingerprints.json                per setting: pi_0's weight tensors, D_ID, round 0's gate; per task: TASR references

A bench started in a fresh run directory with the same archive first *restores* it (rows, score traces and
detection tables the run directory lacks), so archived cells are skipped and the report draws what it drew
before. A setting whose cells are all archived needs no preparation. A setting left half done is prepared again
when its next cell comes, and before any cell uses the new preparation its fingerprint is compared with the
archived one. Training is deterministic on one machine and
install (a cell rerun gives the same row), but a fresh install may resolve other package versions. On a
difference, the setting's archived rows and detection tables are *superseded*: moved to ``superseded/`` with the
fingerprint they ran on, and rerun, so no setting mixes two base policies. Cells run setting by setting, so at
most one setting is rerun per interruption. A difference in a task's TASR references (scripted oracle demos) is
refused, since archived TASR values could not be recomputed.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.evaluation.bench_report import TRACE_FIELDS, TRACES_CSV, cell_key
from tdagger_dist.policy.checkpoint import WEIGHTS_FILE
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

FINGERPRINTS = "fingerprints.json"


def prep_fingerprint(prep: RunDir) -> dict[str, str]:
    """What every cell of a setting adopts, as hashes: pi_0's weights, D_ID's episodes, round 0's gate state."""
    with EpisodeStore.open(prep.store, mode="r") as store:
        episodes = sorted(str(r["data_hash"]) for r in store.records() if r.get("source") == "id_demo")
    return {
        "base_weights": weights_hash(prep.checkpoint(0) / WEIGHTS_FILE),
        "demos": _sha(" ".join(episodes).encode())[:16],
        "demo_episodes": str(len(episodes)),
        "gate": npz_hash(prep.gate(0)),
    }


def weights_hash(path: Path) -> str:
    """16 hex digits over a ``.safetensors`` file's tensors (names in order, dtype, shape, bytes), not its bytes.

    The file's bytes also hold its header. Two sessions' π₀ of one setting had different file SHA-256s but the
    same gate and byte-identical detection scores (measured), so the file hash superseded a setting whose policy
    had not changed.
    """
    from safetensors.numpy import load_file

    return _arrays_hash(load_file(str(path)))


def npz_hash(path: Path) -> str:
    """16 hex digits over the arrays of an ``.npz`` (keys in order, dtype, shape, bytes)."""
    with np.load(path) as data:
        return _arrays_hash({key: data[key] for key in data.files})


def _arrays_hash(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class Archive:
    """The archive directory of one bench (see the module docstring)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.root = Path(path).resolve()

    # -- fingerprints ------------------------------------------------------------------------------------
    def fingerprints(self) -> dict[str, dict[str, str]]:
        """The archived fingerprints by setting (``<task>-s<seed>``) and task (``<task>-tasr``)."""
        path = self.root / FINGERPRINTS
        if not path.is_file():
            return {}
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise ValueError(f"archive {str(path)!r} is not JSON ({err}): restore it from version control") from None
        if not isinstance(data, dict):
            raise ValueError(f"archive {str(path)!r} must hold a JSON object of settings")
        return data

    def check(
        self,
        name: str,
        fingerprint: dict[str, str],
        *,
        task: str | None = None,
        seed: int | None = None,
        run_root: Path | None = None,
    ) -> int:
        """Record ``name``'s fingerprint; returns how many archived rows a different one superseded.

        With ``task``/``seed``/``run_root`` (a setting), a different archived fingerprint supersedes the setting's
        rows and detection tables (module docstring); without them (TASR references) a difference raises.
        """
        prints = self.fingerprints()
        held = prints.get(name)
        # Only the entries both hold are compared: an archive written before an entry existed (or with one since
        # retired, like the weights file's SHA-256) is checked on the rest, unless nothing is left to compare.
        common = sorted(set(held or {}) & set(fingerprint))
        if held is None:
            differ = []
        elif common:
            differ = [k for k in common if held[k] != fingerprint[k]]
        else:
            differ = sorted(set(held) | set(fingerprint))
        if held == fingerprint:
            return 0
        moved = 0
        if differ:
            detail = ", ".join(f"{k}: archived {held.get(k)!r}, now {fingerprint.get(k)!r}" for k in differ)
            if task is None or seed is None or run_root is None:
                raise ValueError(
                    f"the preparation of {name} differs from the one archived in {self.root} ({detail}); the "
                    "archived rows' values depend on it and cannot be recomputed: start a new archive"
                )
            moved = self._supersede(name, task, seed, held or {}, Path(run_root))
        prints[name] = fingerprint
        self.root.mkdir(parents=True, exist_ok=True)
        _write_text(self.root / FINGERPRINTS, json.dumps(prints, indent=2, sort_keys=True) + "\n")
        return moved

    def _supersede(self, name: str, task: str, seed: int, held: dict[str, str], run_root: Path) -> int:
        """Move the setting's archived rows and detection tables to ``superseded/``; returns the rows moved.

        The rows leave the run dir's results too (they were restored there), and so does its detection.
        """

        def mine(r: dict[str, Any]) -> bool:
            return (r["task"], int(r["seed"])) == (task, seed)

        archived = self.rows()
        moved = [r for r in archived if mine(r)]
        fields = list(archived[0]) if archived else []
        if moved:
            out = self.root / "superseded" / "acquisition.csv"
            out.parent.mkdir(parents=True, exist_ok=True)
            new = not out.exists()
            with out.open("a", newline="") as f:
                w = csv.DictWriter(f, [*fields, "superseded_fingerprint"], extrasaction="ignore")
                if new:
                    w.writeheader()
                w.writerows({**r, "superseded_fingerprint": json.dumps(held, sort_keys=True)} for r in moved)
        for path in (self.root / "results" / "acquisition.csv", run_root / "results" / "acquisition.csv"):
            rows = _rows(path)
            if rows and any(mine(r) for r in rows):
                write_rows(path, list(rows[0]), [r for r in rows if not mine(r)])
        for root in (self.root, run_root):
            det = root / "prep" / name / "detection"
            if det.is_dir():
                if root == self.root:
                    dst = self.root / "superseded" / "prep" / name / "detection"
                    shutil.rmtree(dst, ignore_errors=True)
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(str(det), str(dst))
                else:
                    (det / "detection.csv").unlink(missing_ok=True)  # the setting's detection runs again
        return len(moved)

    def rows(self) -> list[dict[str, Any]]:
        """The archived result rows."""
        return _rows(self.root / "results" / "acquisition.csv")

    # -- restore and save --------------------------------------------------------------------------------
    def restore(self, run_root: Path, fields: list[str]) -> int:
        """Copy into ``run_root`` the archived rows and detection tables it lacks; returns the rows added."""
        run_root = Path(run_root)
        added = 0
        src = self.root / "results" / "acquisition.csv"
        if src.is_file():
            dst = run_root / "results" / "acquisition.csv"
            have = _rows(dst)
            keys = {cell_key(r) for r in have}
            new = [r for r in _rows(src) if cell_key(r) not in keys]
            if new:
                write_rows(dst, fields, [*have, *new])
                added = len(new)
        src = self.root / "results" / TRACES_CSV  # the report's score traces: the archived cells have no store
        if src.is_file():
            dst = run_root / "results" / TRACES_CSV
            have = _rows(dst)
            cells = {cell_key(r) for r in have}
            new = [r for r in _rows(src) if cell_key(r) not in cells]
            if new:
                write_rows(dst, TRACE_FIELDS, [*have, *new])
        for det in sorted((self.root / "prep").glob("*/detection")):
            dst_dir = run_root / "prep" / det.parent.name / "detection"
            if (dst_dir / "detection.csv").is_file() or not (det / "detection.csv").is_file():
                continue
            dst_dir.mkdir(parents=True, exist_ok=True)
            for f in sorted(det.iterdir()):
                if f.name != "detection.csv" and f.is_file():
                    shutil.copy2(f, dst_dir / f.name)
            shutil.copy2(det / "detection.csv", dst_dir / "detection.csv")  # last: it marks the setting done
        return added

    def save(self, run_root: Path) -> None:
        """Copy the run directory's bench config, results and detection tables into the archive."""
        run_root = Path(run_root)
        self.root.mkdir(parents=True, exist_ok=True)
        if (run_root / "bench.yaml").is_file():
            _copy(run_root / "bench.yaml", self.root / "bench.yaml")
        results = run_root / "results"
        if results.is_dir():
            for f in sorted(results.iterdir()):
                if f.is_file() and f.suffix in (".csv", ".md", ".png", ".json"):
                    _copy(f, self.root / "results" / f.name)
        for det in sorted((run_root / "prep").glob("*/detection")):
            if not (det / "detection.csv").is_file():
                continue
            for f in sorted(det.iterdir()):
                if f.is_file() and f.suffix in (".csv", ".json", ".md"):
                    _copy(f, self.root / "prep" / det.parent.name / "detection" / f.name)


def _rows(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".partial")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
