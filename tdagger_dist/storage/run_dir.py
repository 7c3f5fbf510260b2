"""``RunDir``: the one owner of a campaign's run-directory layout and of its phase records.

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
      gates/round_<r>.npz    the round's fitted and calibrated gate
      checkpoints/v<k>/      policy version k (after k rounds)
      wandb/                 the offline W&B run
      report.md  plots/      the campaign report

A phase record is one JSON object ``{"phase": <name>, "round": <int or null>, ..., "at": <ISO time>}``; the names
are :class:`Phase`. Reading tolerates a torn last line (a kill mid-write); any other invalid line raises naming the
file and the line.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Any, Final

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
        """The fitted and calibrated gate of ``round``."""
        return self.root / self.GATES / f"round_{int(round)}.npz"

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

    def record_placement(self, nodes: dict[str, str | None], event: str) -> None:
        """Append where each actor runs (label -> node id) for ``event`` (``start``, ``restart``)."""
        at = datetime.now(UTC).isoformat(timespec="seconds")
        entries = [{"event": event, "actor": actor, "node": node, "at": at} for actor, node in nodes.items()]
        append_jsonl_many(self.placement, entries)
