"""``RunDir`` and ``BenchDir``: the one owners of a campaign's and of a bench's directory layout.

Every other module asks a :class:`RunDir` for a path instead of spelling a file name. The tree::

    <run_dir>/
      config.yaml            the resolved config tree (a rerun must match it)
      run.lock               flock held by the one campaign (or bench) running here; holds its pid
      phases.jsonl           one line per completed phase (the resume points), fsynced
      incarnations.jsonl     one line per collector start or restart (episode ids never collide)
      placement.jsonl        the node each actor ran on, at the start and after every collector restart
      threshold_log.jsonl    the threshold server's log (gamma per task, every FTA update)
      metrics.jsonl          what the campaign logger recorded (also sent to W&B)
      train_progress.jsonl   the learner's progress reports of the training in flight (emptied at each start)
      store/                 the EpisodeStore: D_ID demos and every round's corrections, budget ledgers
      gates/round_<r>.npz    the round's fitted and calibrated gate (:class:`GateFile`)
      checkpoints/v<k>/      policy version k (after k rounds)
      wandb/                 the offline W&B run
      report.md  plots/      the campaign report

A phase record is one JSON object ``{"phase": <name>, "round": <int or null>, ..., "at": <ISO time>}``; the names
are :class:`Phase`. Reading tolerates a torn last line (a kill mid-write); any other invalid line raises naming the
file and the line.

A bench's run directory (:class:`BenchDir`, its tree in the class docstring) holds many campaign run directories.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Any, ClassVar, Final

import numpy as np

from tdagger_dist.core import BridgePCA
from tdagger_dist.core.jsonl import append_jsonl, append_jsonl_many, parse_object, read_jsonl


class Phase(StrEnum):
    """The phases of a campaign: ``demos``, ``base`` and its ``evaluate`` once, then four per round."""

    DEMOS = "demos"
    BASE = "base"
    GATE = "gate"
    COLLECT = "collect"
    FINETUNE = "finetune"
    EVALUATE = "evaluate"


def _phase_entry(line: str) -> dict[str, Any]:
    """Parse one phases line; raise ``ValueError`` saying what is wrong with it."""
    entry = parse_object(line)
    if not isinstance(entry.get("phase"), str) or not entry["phase"]:
        raise ValueError(f"has phase={entry.get('phase')!r}; it must be a non-empty string")
    rnd = entry.get("round")
    if rnd is not None and (isinstance(rnd, bool) or not isinstance(rnd, int) or rnd < 0):
        raise ValueError(f"has round={rnd!r}; it must be null or an integer >= 0")
    return entry


def read_phases(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Entries of a ``phases.jsonl`` (empty if absent), in order.

    Each line must be a JSON object with a string ``phase`` and, if present, a ``round`` that is null or an
    integer >= 0; other keys are passed through. A torn last line is dropped; an invalid earlier line raises
    ``ValueError`` naming the file and line.
    """
    return read_jsonl(path, _phase_entry)


@dataclass(frozen=True, eq=False)
class GateFile:
    """A round's fitted and calibrated gate, as ``gates/round_<r>.npz`` holds it.

    The file's arrays: the Bridge-PCA's ``state_dict`` (``rank``, ``mean``, ``components``, and ``threshold``,
    which is gamma_B), then ``agreement_tolerance`` (FTA's calibrated tolerance; absent when it was not
    calibrated, or for a cell with a fixed one) and ``rule_threshold`` (the acquisition rule's calibrated score
    threshold; absent when the rule calibrates none), ``profile_gamma_b`` and ``profile`` (K,) (the per-query
    threshold profile of a time-indexed rule, ``core.time_threshold``, and its gamma_B, the profile's scale; absent in
    gates saved before the profile existed). ``mean`` and ``components`` keep the dtype they were saved with, so a
    file loaded and saved again holds the same arrays (its ``npz_hash`` is a bench fingerprint).
    """

    rank: int
    mean: np.ndarray
    components: np.ndarray
    gamma_b: float
    agreement_tolerance: float | None = None
    rule_threshold: float | None = None
    profile: np.ndarray | None = None
    profile_gamma_b: float | None = None

    REQUIRED: ClassVar = ("rank", "mean", "components", "threshold")
    OPTIONAL: ClassVar = ("agreement_tolerance", "rule_threshold", "profile_gamma_b")
    ARRAYS: ClassVar = ("profile",)

    @classmethod
    def of(
        cls, gate: BridgePCA, *, agreement_tolerance: float | None = None, rule_threshold: float | None = None
    ) -> GateFile:
        """The file of a calibrated ``gate`` and what else its gate phase calibrated."""
        if gate.threshold_ is None:
            raise ValueError("the gate is not calibrated (no gamma_B): calibrate it before saving it")
        state = gate.state_dict()
        return cls(
            int(state["rank"]), state["mean"], state["components"], float(state["threshold"]),
            None if agreement_tolerance is None else float(agreement_tolerance),
            None if rule_threshold is None else float(rule_threshold),
        )  # fmt: skip

    @classmethod
    def from_npz(cls, path: str | os.PathLike[str]) -> GateFile:
        """Read a gate file; raises ``ValueError`` naming the file when an array is missing or unknown."""
        with np.load(path) as data:
            arrays = {key: data[key] for key in data.files}
        missing = [k for k in cls.REQUIRED if k not in arrays]
        unknown = sorted(set(arrays) - {*cls.REQUIRED, *cls.OPTIONAL, *cls.ARRAYS})
        if missing or unknown:
            raise ValueError(f"gate file {str(path)!r} lacks {missing} or holds unknown arrays {unknown}")
        tolerance, rule = arrays.get("agreement_tolerance"), arrays.get("rule_threshold")
        kappa = arrays.get("profile_gamma_b")
        return cls(
            int(arrays["rank"]), arrays["mean"], arrays["components"], float(arrays["threshold"]),
            None if tolerance is None else float(tolerance), None if rule is None else float(rule),
            arrays.get("profile"), None if kappa is None else float(kappa),
        )  # fmt: skip

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The file's arrays, in the order they are saved (the optional ones only when set)."""
        arrays = {
            "rank": np.asarray(self.rank, dtype=np.int64),
            "mean": np.asarray(self.mean),
            "components": np.asarray(self.components),
            "threshold": np.asarray(self.gamma_b, dtype=np.float64),
        }
        for key in self.OPTIONAL:
            value = getattr(self, key)
            if value is not None:
                arrays[key] = np.asarray(value, dtype=np.float64)
        if self.profile is not None:
            arrays["profile"] = np.asarray(self.profile, dtype=np.float64)
        return arrays

    def bridge_pca(self) -> BridgePCA:
        """The calibrated Bridge-PCA (validated: shapes, orthonormal components, a finite gamma_B)."""
        return BridgePCA.from_state_dict(
            {"rank": self.rank, "mean": self.mean, "components": self.components, "threshold": self.gamma_b}
        )

    def without_tolerance(self) -> GateFile:
        """The same gate without FTA's calibrated tolerance (for a cell with a fixed one)."""
        return dataclasses.replace(self, agreement_tolerance=None)


class RunDirLockedError(RuntimeError):
    """Another campaign holds the run directory (``RunDir.lock``)."""


class RunDir:
    """Paths of one run directory and its completed-phase records (``phases.jsonl``)."""

    CONFIG: Final = "config.yaml"
    LOCK: Final = "run.lock"
    PHASES: Final = "phases.jsonl"
    INCARNATIONS: Final = "incarnations.jsonl"
    PLACEMENT: Final = "placement.jsonl"
    THRESHOLD_LOG: Final = "threshold_log.jsonl"
    METRICS: Final = "metrics.jsonl"
    TRAIN_PROGRESS: Final = "train_progress.jsonl"
    STORE: Final = "store"
    GATES: Final = "gates"
    CHECKPOINTS: Final = "checkpoints"
    REPORT: Final = "report.md"
    PLOTS: Final = "plots"
    TELEOP: Final = "teleop.json"

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).resolve()
        self._phases: list[dict[str, Any]] | None = None

    def __repr__(self) -> str:
        return f"RunDir({str(self.root)!r})"

    def make(self) -> None:
        """Create the run directory; raise ``ValueError`` naming it when it is a file or cannot be written."""
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"run dir {str(self.root)!r} is a file, not a directory: choose another --run-dir")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ValueError(f"cannot create run dir {str(self.root)!r}: {err.strerror}") from None
        if not os.access(self.root, os.W_OK | os.X_OK):
            raise ValueError(f"run dir {str(self.root)!r} is not writable: choose another --run-dir")

    # -- the one runner --------------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold ``run.lock`` for the block: a second campaign on this run dir is refused at once.

        An ``flock``, so the OS releases it when the holder dies (a killed driver leaves nothing to clean up).
        """
        self.make()
        fd = os.open(self.root / self.LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirLockedError(
                f"run dir {str(self.root)!r} is in use by another campaign (pid {holder}): wait for it to end, "
                "or use another --run-dir"
            ) from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            yield
        finally:
            os.close(fd)  # releases the flock

    # -- paths -----------------------------------------------------------------------------------------
    @property
    def config(self) -> Path:
        """The resolved config tree."""
        return self.root / self.CONFIG

    @property
    def phases_path(self) -> Path:
        """The completed-phase records."""
        return self.root / self.PHASES

    @property
    def incarnations(self) -> Path:
        """One line per collector start or restart."""
        return self.root / self.INCARNATIONS

    @property
    def placement(self) -> Path:
        """The node each actor ran on (one line per actor start or restart)."""
        return self.root / self.PLACEMENT

    @property
    def threshold_log(self) -> Path:
        """The threshold server's append-only log."""
        return self.root / self.THRESHOLD_LOG

    @property
    def metrics(self) -> Path:
        """The logger's JSON-lines record."""
        return self.root / self.METRICS

    @property
    def train_progress(self) -> Path:
        """The learner's progress reports of the training in flight."""
        return self.root / self.TRAIN_PROGRESS

    @property
    def store(self) -> Path:
        """The episode store."""
        return self.root / self.STORE

    @property
    def has_store(self) -> bool:
        """True once the store was created."""
        return (self.store / "zarr.json").is_file()

    def gate(self, round: int) -> Path:
        """The file of ``round``'s fitted and calibrated gate (read and written as a :class:`GateFile`)."""
        return self.root / self.GATES / f"round_{int(round)}.npz"

    def load_gate(self, round: int) -> GateFile:
        """``round``'s gate."""
        return GateFile.from_npz(self.gate(round))

    def save_gate(self, round: int, gate: GateFile) -> Path:
        """Write ``round``'s gate atomically (a temporary file, fsynced, then renamed); returns its path."""
        path = self.gate(round)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.npz")
        with tmp.open("wb") as f:
            np.savez(f, **gate.to_arrays())
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
        return path

    def checkpoint(self, version: int) -> Path:
        """Policy version ``version`` (after ``version`` rounds)."""
        return self.root / self.CHECKPOINTS / f"v{int(version)}"

    @property
    def wandb(self) -> Path:
        """The parent of W&B's own ``wandb/`` folder (W&B appends ``wandb`` to the directory it is given)."""
        return self.root

    @property
    def report(self) -> Path:
        """The campaign report (markdown)."""
        return self.root / self.REPORT

    @property
    def plots(self) -> Path:
        """The report's figures."""
        return self.root / self.PLOTS

    # -- phase records ---------------------------------------------------------------------------------
    @property
    def phases(self) -> list[dict[str, Any]]:
        """Every completed-phase record, in order (read once, then kept current by :meth:`record`)."""
        if self._phases is None:
            self._phases = read_phases(self.phases_path)
        return self._phases

    def done(self, phase: Phase | str, round: int | None) -> dict[str, Any] | None:
        """The record of phase ``(phase, round)`` if it completed, else None."""
        name = Phase(phase).value
        for entry in self.phases:
            if entry["phase"] == name and entry.get("round") == round:
                return entry
        return None

    def record(self, phase: Phase | str, round: int | None, payload: dict[str, Any]) -> dict[str, Any]:
        """Mark ``(phase, round)`` completed, durably (fsynced), with its results; returns the record."""
        name = Phase(phase).value
        if self.done(name, round) is not None:
            raise ValueError(f"phase {name!r} of round {round} is already recorded in {self.phases_path}")
        entry = {"phase": name, "round": round, **payload, "at": datetime.now(UTC).isoformat(timespec="seconds")}
        self.root.mkdir(parents=True, exist_ok=True)
        append_jsonl(self.phases_path, entry)
        self.phases.append(entry)
        return entry

    def reload(self) -> None:
        """Forget the cached records (another process may have appended)."""
        self._phases = None

    # -- other logs ------------------------------------------------------------------------------------
    def read_threshold_log(self) -> list[dict[str, Any]]:
        """The threshold server's log entries (empty if absent; a torn last line is dropped)."""
        return read_jsonl(self.threshold_log)

    def next_incarnation(self, actor_id: int) -> int:
        """Record one more start of collector ``actor_id`` and return its incarnation number (0, 1, ...)."""
        n = sum(1 for e in read_jsonl(self.incarnations) if e["actor_id"] == actor_id)
        self.root.mkdir(parents=True, exist_ok=True)
        append_jsonl(self.incarnations, {"actor_id": int(actor_id), "incarnation": n})
        return n

    @property
    def teleop(self) -> Path:
        """``teleop.json``: where a running campaign serves the people's page (its URL holds the token: mode 0600)."""
        return self.root / self.TELEOP

    def write_teleop(self, info: dict[str, Any]) -> Path:
        """Write ``teleop.json`` readable by its owner only (the URL's token lets a page drive a robot)."""
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.teleop.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(info, f, indent=1)
        os.replace(tmp, self.teleop)
        return self.teleop

    def record_placement(self, nodes: dict[str, str | None], event: str) -> None:
        """Append where each actor runs (label -> node id) for ``event`` (``start``, ``restart``)."""
        at = datetime.now(UTC).isoformat(timespec="seconds")
        entries = [{"event": event, "actor": actor, "node": node, "at": at} for actor, node in nodes.items()]
        append_jsonl_many(self.placement, entries)


class BenchDir:
    """Paths of one bench run directory (``tdagger bench``), or of its archive (``campaign.archive``).

    The tree::

        <bench>/
          bench.yaml                  the resolved bench config (a rerun may grow the grid, not change a cell)
          run.lock                    flock held by the one bench running here (as a campaign's, RunDir.lock)
          prep/<family>-s<seed>/      D_ID + pi_0 of a family (a campaign run dir)
          prep/<task>-s<seed>/        + pi_0's evaluation and round 0's gate on that variant (a campaign run dir):
            rollouts/                   its detection rollouts (a rollout set)
            detection/                  its failure-detection tables (detection.csv written last: the setting done)
          prep/<task>-tasr.npz        the variant's TASR reference demonstrations
          cells/<task>/s<seed>/<rule>/B<budget>/   one campaign round per cell (a campaign run dir)
          results/acquisition.csv     one row per finished cell (a rerun skips them)
          results/table.json          the Table I budget and tasks (once the sweep is done)
          results/detection.csv, scores.csv, auprc_vs_window.csv   every setting's detection tables, gathered
          results/score_traces.csv    the gate score traces the report drew
          results/results.md, *.png   the report (``evaluation.bench_report``)
          wandb/                      the bench's W&B run

    An archive holds the same tree's text files (bench.yaml, results/, prep/<setting>/detection/) and its own::

          fingerprints.json           per setting, what its cells adopted; per task, its TASR references
          superseded/acquisition.csv  archived rows whose preparation changed, with the fingerprint they ran on
          superseded/prep/<setting>/detection/, gate.npz   their detection tables and gate
          prep/<setting>/gate.npz     round 0's gate the setting's archived cells ran with (compared to rounding)

    A *setting* is a (variant or family, seed), named ``<task>-s<seed>`` (:meth:`setting`).
    """

    CONFIG: Final = "bench.yaml"
    PREP: Final = "prep"
    CELLS: Final = "cells"
    RESULTS: Final = "results"
    ROLLOUTS: Final = "rollouts"
    DETECTION: Final = "detection"
    #: The detection table written last: its presence marks a setting's detection done.
    DETECTION_DONE: Final = "detection.csv"
    ACQUISITION: Final = "acquisition.csv"
    TABLE: Final = "table.json"
    FINGERPRINTS: Final = "fingerprints.json"
    SUPERSEDED: Final = "superseded"

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).resolve()

    def __repr__(self) -> str:
        return f"BenchDir({str(self.root)!r})"

    def make(self) -> None:
        """Create the directory (see :meth:`RunDir.make`)."""
        RunDir(self.root).make()

    def lock(self) -> contextlib.AbstractContextManager[None]:
        """Hold ``run.lock`` for the block: a second bench on this directory is refused at once."""
        return RunDir(self.root).lock()

    @property
    def config(self) -> Path:
        """The resolved bench config."""
        return self.root / self.CONFIG

    @property
    def is_bench(self) -> bool:
        """True when the directory holds a bench (its config)."""
        return self.config.is_file()

    # -- preparations ----------------------------------------------------------------------------------
    @staticmethod
    def setting(name: str, seed: int) -> str:
        """The name of the setting of task (or family) ``name`` and ``seed``."""
        return f"{name}-s{int(seed)}"

    def prep(self, setting: str) -> RunDir:
        """The preparation run dir of ``setting`` (a family's: D_ID + pi_0; a variant's: + evaluation and gate)."""
        return RunDir(self.root / self.PREP / setting)

    def rollouts(self, setting: str) -> Path:
        """The detection rollouts of ``setting``."""
        return self.root / self.PREP / setting / self.ROLLOUTS

    def detection(self, setting: str) -> Path:
        """The failure-detection tables of ``setting``."""
        return self.root / self.PREP / setting / self.DETECTION

    def detection_done(self, setting: str) -> bool:
        """The detection tables of ``setting`` are written."""
        return (self.detection(setting) / self.DETECTION_DONE).is_file()

    def detected(self) -> list[str]:
        """Every setting whose detection tables are written, by name."""
        return sorted(
            p.parent.parent.name for p in (self.root / self.PREP).glob(f"*/{self.DETECTION}/{self.DETECTION_DONE}")
        )

    def tasr_references(self, task: str) -> Path:
        """The TASR reference demonstrations of variant ``task``."""
        return self.root / self.PREP / f"{task}-tasr.npz"

    # -- cells -----------------------------------------------------------------------------------------
    def cell(self, task: str, seed: int, rule: str, budget: int) -> RunDir:
        """The campaign run dir of the cell of ``rule`` at budget ``budget`` on ``task`` with ``seed``."""
        return RunDir(self.root / self.CELLS / task / f"s{int(seed)}" / rule / f"B{int(budget)}")

    def run_dirs(self) -> list[Path]:
        """Every campaign run dir under ``prep/`` and ``cells/`` (one with a phases record), sorted."""
        return sorted({p.parent for sub in (self.PREP, self.CELLS) for p in (self.root / sub).rglob(RunDir.PHASES)})

    # -- results ---------------------------------------------------------------------------------------
    @property
    def results(self) -> Path:
        """The results directory (rows, gathered tables, report)."""
        return self.root / self.RESULTS

    def result(self, name: str) -> Path:
        """The results file ``name`` (``acquisition.csv``, ``detection.csv``, ...)."""
        return self.results / name

    @property
    def acquisition(self) -> Path:
        """One row per finished cell."""
        return self.result(self.ACQUISITION)

    @property
    def table(self) -> Path:
        """The Table I budget and tasks."""
        return self.result(self.TABLE)

    # -- an archive's own files ------------------------------------------------------------------------
    @property
    def fingerprints(self) -> Path:
        """The archived fingerprints of every setting and every task's TASR references."""
        return self.root / self.FINGERPRINTS

    @property
    def superseded_rows(self) -> Path:
        """The superseded rows."""
        return self.root / self.SUPERSEDED / self.ACQUISITION

    @property
    def superseded_tasr(self) -> Path:
        """The TASR values set aside when a task's references were replaced (``campaign.archive``)."""
        return self.root / self.SUPERSEDED / "tasr.csv"

    def archived_gate(self, setting: str) -> Path:
        """The gate an archive keeps for ``setting`` (``campaign.archive``)."""
        return self.root / self.PREP / setting / "gate.npz"

    def superseded_detection(self, setting: str) -> Path:
        """The superseded detection tables of ``setting``."""
        return self.root / self.SUPERSEDED / self.PREP / setting / self.DETECTION
