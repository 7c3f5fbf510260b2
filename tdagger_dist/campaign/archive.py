"""A bench's results kept outside its run directory, so a grid longer than one machine's session can finish.

A bench run directory holds gigabytes of stores and checkpoints; what the report needs is a few text files. The
*archive* (``tdagger bench --archive DIR``, for example a directory under ``benchmarks/results/`` that is
committed as cells finish) keeps exactly those, in the bench's own tree
(:class:`~tdagger_dist.storage.run_dir.BenchDir`): ``bench.yaml``, ``results/`` (the rows, the report, the score
traces it drew), each setting's ``prep/<task>-s<seed>/detection/`` tables, and its own ``fingerprints.json`` (per
setting: pi_0's weight tensors, D_ID, round 0's gate; per task: the TASR references).

A bench started in a fresh run directory with the same archive first *restores* it (rows, score traces and
detection tables the run directory lacks), so archived cells are skipped and the report draws what it drew
before. A setting whose cells are all archived needs no preparation. A setting left half done is prepared again
when its next cell comes, and before any cell uses the new preparation its fingerprint is compared with the
archived one. Training is deterministic on one machine and install (a cell rerun gives the same row), but a fresh
install may resolve other package versions, and another machine's CPU rounds differently: two machines' camera
preparations of one setting had the same pi_0 tensors, the same D_ID and detection scores equal to 15 significant
digits, but gate files whose hashes differed. So the archive also keeps each setting's gate
(``prep/<setting>/gate.npz``, 20 kB), and a gate whose hash differs from the archived one is the same gate when
every array agrees with it to ``GATE_RTOL`` (PCA components compared as the subspace they span); the archived
fingerprint is then kept. On a difference, the setting's archived rows and detection tables are *superseded*: moved
to ``superseded/`` with the fingerprint they ran on, and rerun, so no setting mixes two base policies. Cells run
setting by setting, so at most one setting is rerun per interruption. The TASR references (``prep/<task>-tasr.npz``,
scripted oracle demos) are archived too and restored before any cell, so another machine scores TASR against the
same demos. A difference in them (an archive written before they were kept, and another machine or install whose
oracle demos came out different) is refused, since the archived TASR values could not be recomputed, unless the
bench is told to replace them (``tdagger bench --replace-tasr-references``): the task's archived TASR values then
move to ``superseded/tasr.csv`` with the references they were measured against, and are blank in the rows, so every
TASR left in a table was measured against one set of demos.

Several benches may share one archive at once (``tdagger bench --shard K/N``: each shard its own run directory, a
disjoint set of settings): every read-modify-write of the archive holds its ``archive.lock`` (an ``flock``, which
the OS releases when the holder dies), and a bench pulls the other shards' rows and tables into its run directory
(:meth:`Archive.restore`) before it writes its report and saves, so a save never drops what another shard saved.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import json
import os
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.evaluation.bench_report import TRACE_FIELDS, TRACES_CSV, cell_key
from tdagger_dist.policy.checkpoint import WEIGHTS_FILE
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import BenchDir, RunDir

#: The file name ending of a task's TASR references under ``prep/`` (``BenchDir.tasr_references``).
TASR_SUFFIX = "-tasr.npz"

#: Relative agreement at which a setting's new gate is its archived one: far above a CPU's rounding (two machines'
#: detection scores on one gate agreed to 1e-15) and far below any change a different calibration outcome makes.
GATE_RTOL = 1e-9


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


def gates_agree(archived: Path, new: Path, *, rtol: float = GATE_RTOL) -> bool:
    """Whether two gate files hold the same gate up to rounding.

    The same keys, shapes and integers, every float array within ``rtol`` of the archived one (relative to the
    array's largest magnitude), NaN where it has NaN, ``components`` as its projector (a basis of the same subspace
    with flipped signs is the same gate).
    """
    with np.load(archived) as a, np.load(new) as b:
        if sorted(a.files) != sorted(b.files):
            return False
        for key in a.files:
            x, y = np.asarray(a[key]), np.asarray(b[key])
            if x.shape != y.shape or x.dtype.kind != y.dtype.kind:
                return False
            if x.dtype.kind not in "fc":
                if not np.array_equal(x, y):
                    return False
                continue
            if key == "components" and x.ndim == 2:
                x, y = x @ x.T, y @ y.T
            if not np.array_equal(np.isnan(x), np.isnan(y)):
                return False
            finite = ~np.isnan(x)
            x, y = x[finite], y[finite]
            scale = max(float(np.max(np.abs(x), initial=0.0)), float(np.max(np.abs(y), initial=0.0)))
            if not np.all(np.abs(x - y) <= rtol * scale):
                return False
    return True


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


class _Held:
    """A process's hold on one archive's lock: a thread lock and how deeply ``Archive.locked`` nests."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.depth = 0  # the flock is taken by the outermost block


_PROCESS_LOCKS: dict[str, _Held] = {}
_PROCESS_LOCKS_GUARD = threading.Lock()


class Archive:
    """The archive directory of one bench (see the module docstring)."""

    #: The lock file every writer of the archive holds (see the module docstring); not part of the results.
    LOCK = "archive.lock"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.dir = BenchDir(path)
        self.root = self.dir.root

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the archive's lock for the block; waits for another process's save.

        Re-entrant within a process, whichever :class:`Archive` of the directory takes it (an ``flock`` taken
        twice by one process on two descriptors would wait for itself).
        """
        with _PROCESS_LOCKS_GUARD:
            held = _PROCESS_LOCKS.setdefault(str(self.root.resolve()), _Held())
        with held.lock:
            fd = None
            if held.depth == 0:
                self.root.mkdir(parents=True, exist_ok=True)
                fd = os.open(self.root / self.LOCK, os.O_RDWR | os.O_CREAT, 0o644)
                fcntl.flock(fd, fcntl.LOCK_EX)
            held.depth += 1
            try:
                yield
            finally:
                held.depth -= 1
                if fd is not None:
                    os.close(fd)  # releases the flock

    # -- fingerprints ------------------------------------------------------------------------------------
    def fingerprints(self) -> dict[str, dict[str, str]]:
        """The archived fingerprints by setting (``<task>-s<seed>``) and task (``<task>-tasr``)."""
        path = self.dir.fingerprints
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
        run: BenchDir | None = None,
        replace_tasr: bool = False,
        gate: Path | None = None,
    ) -> int:
        """Record ``name``'s fingerprint; returns how many archived rows a different one superseded.

        With ``task``/``seed``/``run`` (a setting and the bench's run dir), a different archived fingerprint
        supersedes the setting's rows and detection tables (module docstring); without a seed (TASR references) a
        difference raises, unless ``replace_tasr`` (with ``task`` and ``run``): then the task's archived TASR values
        are superseded. ``gate`` (the setting's gate file) is archived with the fingerprint it belongs to, and a
        ``gate`` hash that differs alone is no difference when the file agrees with the archived one
        (:func:`gates_agree`).
        """
        with self.locked():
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
            kept = self.dir.archived_gate(name)
            if differ == ["gate"] and gate is not None and kept.is_file() and gates_agree(kept, gate):
                differ = []  # the archived cells' gate, rounded otherwise: the archived fingerprint stays
                fingerprint = held
            if held == fingerprint:
                if gate is not None and not kept.is_file():  # an entry archived before gates were kept
                    _copy(gate, kept)
                return 0
            moved = 0
            if differ:
                detail = ", ".join(f"{k}: archived {held.get(k)!r}, now {fingerprint.get(k)!r}" for k in differ)
                if seed is None and replace_tasr and task is not None and run is not None:
                    moved = self._supersede_tasr(task, held or {}, run)
                elif task is None or seed is None or run is None:
                    raise ValueError(
                        f"the preparation of {name} differs from the one archived in {self.root} ({detail}); the "
                        "archived rows' values depend on it and cannot be recomputed: start a new archive, or (TASR "
                        "references) rerun with --replace-tasr-references to set the archived TASR values aside"
                    )
                else:
                    moved = self._supersede(name, task, seed, held or {}, run)
            prints[name] = fingerprint
            self.root.mkdir(parents=True, exist_ok=True)
            if gate is not None:
                _copy(gate, kept)
            _write_text(self.dir.fingerprints, json.dumps(prints, indent=2, sort_keys=True) + "\n")
            return moved

    def _supersede(self, name: str, task: str, seed: int, held: dict[str, str], run: BenchDir) -> int:
        """Move the setting's archived rows and detection tables to ``superseded/``; returns the rows moved.

        The rows leave the run dir's results too (they were restored there), and so does its detection.
        """

        def mine(r: dict[str, Any]) -> bool:
            return (r["task"], int(r["seed"])) == (task, seed)

        archived = self.rows()
        moved = [r for r in archived if mine(r)]
        fields = list(archived[0]) if archived else []
        if moved:
            out = self.dir.superseded_rows
            out.parent.mkdir(parents=True, exist_ok=True)
            new = not out.exists()
            with out.open("a", newline="") as f:
                w = csv.DictWriter(f, [*fields, "superseded_fingerprint"], extrasaction="ignore")
                if new:
                    w.writeheader()
                w.writerows({**r, "superseded_fingerprint": json.dumps(held, sort_keys=True)} for r in moved)
        for path in (self.dir.acquisition, run.acquisition):
            rows = _rows(path)
            if rows and any(mine(r) for r in rows):
                write_rows(path, list(rows[0]), [r for r in rows if not mine(r)])
        kept = self.dir.archived_gate(name)
        if kept.is_file():  # the gate the moved rows ran with goes with them
            dst = self.dir.superseded_detection(name).parent / kept.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(kept, dst)
        det = self.dir.detection(name)
        if det.is_dir():
            dst = self.dir.superseded_detection(name)
            shutil.rmtree(dst, ignore_errors=True)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(det), str(dst))
        # the setting's detection runs again in the run dir
        (run.detection(name) / BenchDir.DETECTION_DONE).unlink(missing_ok=True)
        return len(moved)

    def _supersede_tasr(self, task: str, held: dict[str, str], run: BenchDir) -> int:
        """Move ``task``'s archived TASR values to ``superseded/tasr.csv`` and blank them; returns the rows changed."""

        def mine(r: dict[str, Any]) -> bool:
            return r["task"] == task and r.get("tasr", "") != ""

        moved = [r for r in self.rows() if mine(r)]
        if moved:
            out = self.dir.superseded_tasr
            out.parent.mkdir(parents=True, exist_ok=True)
            new = not out.exists()
            keys = ["task", "seed", "rule", "budget", "tasr", "tasr_tolerance"]
            with out.open("a", newline="") as f:
                w = csv.DictWriter(f, [*keys, "superseded_references"], extrasaction="ignore")
                if new:
                    w.writeheader()
                w.writerows({**r, "superseded_references": held.get("references", "")} for r in moved)
        for path in (self.dir.acquisition, run.acquisition):
            rows = _rows(path)
            if rows and any(mine(r) for r in rows):
                write_rows(
                    path, list(rows[0]), [{**r, "tasr": "", "tasr_tolerance": ""} if mine(r) else r for r in rows]
                )
        return len(moved)

    def rows(self) -> list[dict[str, Any]]:
        """The archived result rows."""
        return _rows(self.dir.acquisition)

    # -- restore and save --------------------------------------------------------------------------------
    def restore(self, run: BenchDir, fields: list[str]) -> int:
        """Copy into the bench's run dir the archived rows and detection tables it lacks; returns the rows added."""
        with self.locked():
            added = 0
            src = self.dir.acquisition
            if src.is_file():
                dst = run.acquisition
                have = _rows(dst)
                keys = {cell_key(r) for r in have}
                new = [r for r in _rows(src) if cell_key(r) not in keys]
                if new:
                    write_rows(dst, fields, [*have, *new])
                    added = len(new)
            src = self.dir.result(TRACES_CSV)  # the report's score traces: the archived cells have no store
            if src.is_file():
                dst = run.result(TRACES_CSV)
                have = _rows(dst)
                cells = {cell_key(r) for r in have}
                new = [r for r in _rows(src) if cell_key(r) not in cells]
                if new:
                    write_rows(dst, TRACE_FIELDS, [*have, *new])
            for src_npz in sorted((self.root / BenchDir.PREP).glob(f"*{TASR_SUFFIX}")):  # before any cell scores TASR
                dst_npz = run.root / BenchDir.PREP / src_npz.name
                if not dst_npz.exists():
                    _copy(src_npz, dst_npz)
            for setting in self.dir.detected():
                if run.detection_done(setting):
                    continue
                det, dst_dir = self.dir.detection(setting), run.detection(setting)
                dst_dir.mkdir(parents=True, exist_ok=True)
                for f in sorted(det.iterdir()):
                    if f.name != BenchDir.DETECTION_DONE and f.is_file():
                        shutil.copy2(f, dst_dir / f.name)
                shutil.copy2(det / BenchDir.DETECTION_DONE, dst_dir / BenchDir.DETECTION_DONE)  # last: the setting done
            return added

    def save(self, run: BenchDir) -> None:
        """Copy the bench run dir's config, results and detection tables into the archive."""
        with self.locked():
            self.root.mkdir(parents=True, exist_ok=True)
            if run.config.is_file():
                _copy(run.config, self.dir.config)
            if run.results.is_dir():
                for f in sorted(run.results.iterdir()):
                    if f.is_file() and f.suffix in (".csv", ".md", ".png", ".json"):
                        _copy(f, self.dir.result(f.name))
            for npz in sorted((run.root / BenchDir.PREP).glob(f"*{TASR_SUFFIX}")):  # TASR references (states only)
                _copy(npz, self.root / BenchDir.PREP / npz.name)
            for setting in run.detected():
                for f in sorted(run.detection(setting).iterdir()):
                    if f.is_file() and f.suffix in (".csv", ".json", ".md"):
                        _copy(f, self.dir.detection(setting) / f.name)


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
