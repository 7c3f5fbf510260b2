"""A bench's results kept outside its run directory, so a grid longer than one machine's session can finish.

A bench run directory holds gigabytes of stores and checkpoints; what the report needs is a few text files. The
*archive* (``tdagger bench --archive DIR``, for example a directory under ``benchmarks/results/`` that is
committed as cells finish) keeps exactly those:

    bench.yaml                      the bench config the archived cells ran with
    results/*.csv, *.md, *.png       the result rows and the report
    prep/<task>-s<seed>/detection/   each setting's failure-detection tables
    fingerprints.json                per setting: pi_0's weights, D_ID, round 0's gate; per task: TASR references

A bench started in a fresh run directory with the same archive first *restores* it (rows and detection tables
the run directory lacks), so archived cells are skipped. Its preparation is recomputed where the run directory
lacks it; before any new cell uses it, its fingerprint is compared with the archived one, and a difference is
refused: the new cells would not share pi_0 and the gate with the archived cells of their setting.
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

from tdagger_dist.policy.checkpoint import META_FILE
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

FINGERPRINTS = "fingerprints.json"


def prep_fingerprint(prep: RunDir) -> dict[str, str]:
    """What every cell of a setting adopts, as hashes: pi_0's weights, D_ID's episodes, round 0's gate state."""
    meta = json.loads((prep.checkpoint(0) / META_FILE).read_text(encoding="utf-8"))
    with EpisodeStore.open(prep.store, mode="r") as store:
        episodes = sorted(str(r["data_hash"]) for r in store.records() if r.get("source") == "id_demo")
    return {
        "base_weights_sha256": str(meta["weights_sha256"]),
        "demos": _sha(" ".join(episodes).encode())[:16],
        "demo_episodes": str(len(episodes)),
        "gate": npz_hash(prep.gate(0)),
    }


def npz_hash(path: Path) -> str:
    """16 hex digits over the arrays of an ``.npz`` (keys in order, dtype, shape, bytes)."""
    h = hashlib.sha256()
    with np.load(path) as data:
        for key in sorted(data.files):
            a = np.ascontiguousarray(data[key])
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

    def check(self, name: str, fingerprint: dict[str, str]) -> None:
        """Record ``name``'s fingerprint, or raise if the archive holds a different one (cells would mix)."""
        prints = self.fingerprints()
        held = prints.get(name)
        if held is None:
            prints[name] = fingerprint
            self.root.mkdir(parents=True, exist_ok=True)
            _write_text(self.root / FINGERPRINTS, json.dumps(prints, indent=2, sort_keys=True) + "\n")
            return
        differ = [k for k in sorted(set(held) | set(fingerprint)) if held.get(k) != fingerprint.get(k)]
        if differ:
            detail = ", ".join(f"{k}: archived {held.get(k)!r}, now {fingerprint.get(k)!r}" for k in differ)
            raise ValueError(
                f"the preparation of {name} differs from the one archived in {self.root} ({detail}); cells run on "
                "it would not share what the archived cells of that setting shared. Run the bench in the run dir "
                "that prepared it, or start a new archive"
            )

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
            keys = {_key(r) for r in have}
            new = [r for r in _rows(src) if _key(r) not in keys]
            if new:
                dst.parent.mkdir(parents=True, exist_ok=True)
                tmp = dst.with_name(dst.name + ".partial")
                with tmp.open("w", newline="") as f:
                    w = csv.DictWriter(f, fields, extrasaction="ignore")
                    w.writeheader()
                    w.writerows({k: r.get(k, "") for k in fields} for r in [*have, *new])
                os.replace(tmp, dst)
                added = len(new)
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


def _key(row: dict[str, Any]) -> tuple[str, int, str, int]:
    return (row["task"], int(row["seed"]), row["rule"], int(row["budget"]))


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
