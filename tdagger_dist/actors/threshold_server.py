"""The threshold server: the single owner of the takeover threshold gamma, one value per task (docs/design.md §4).

A plain class (the backend's ``spawn`` makes it a Ray actor), so it also runs in-process. Each task's gamma is a
:class:`~tdagger_dist.core.fta.FeedbackGuidedThresholdAdaptation`; feedback from completed interventions goes through
its ``update`` one at a time, in arrival order; feedback for an episode id already applied is ignored. Every change is
appended to a JSON-lines log under the run directory *before* it takes effect in memory::

    {"seq": 0, "kind": "reset",    "task": ..., "round": 0, "gamma_after": 6.42}
    {"seq": 1, "kind": "feedback", "task": ..., "round": 0, "actor_id": 1, "episode_id": "camp/r0/a1/i0/e3",
     "c": true, "u": false, "cue": 1, "gamma_before": 6.42, "gamma_after": 6.107}

so a restarted server restores gamma, its version and the seen episode ids by applying the log again, through the same
class, as :func:`replay` does. A torn last line (a kill mid-write) is ignored on load: its update was never
acknowledged. The version of a task's gamma is the ``seq`` of the log entry that set it.
"""

from __future__ import annotations

import logging
import math
import os
import signal
from collections.abc import Sequence
from typing import Any, NamedTuple

from tdagger_dist.actors.backend import ActorOptions
from tdagger_dist.core.fta import DEFAULT_BETA, FeedbackGuidedThresholdAdaptation, TimingFeedback
from tdagger_dist.core.jsonl import append_jsonl_many, read_jsonl
from tdagger_dist.storage.run_dir import RunDir

logger = logging.getLogger(__name__)

LOG_NAME = RunDir.THRESHOLD_LOG


class ThresholdReading(NamedTuple):
    """gamma of a task and the log ``seq`` (version) that set it; ``applied`` is False for ignored duplicates."""

    gamma: float
    version: int
    applied: bool = True


def _check_gamma(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name}={value!r} must be finite and > 0")
    return v


class ThresholdServer:
    """Owns gamma per task (one FTA each); sequential FTA updates; persisted append-only log under ``run_dir``."""

    #: No CPU (it does arithmetic and appends a log line). Ray restarts it after a crash (it restores itself from its
    #: log) and retries the calls in flight: every command is idempotent (feedback by episode id, a round's reset
    #: once), so a retried call changes nothing twice. Collectors find it by name.
    actor_options = ActorOptions(max_restarts=-1, retry_calls=True, named=True, kills=("kill_after_seq",))

    def __init__(
        self, run_dir: str | os.PathLike[str], *, beta: float = DEFAULT_BETA, kill_after_seq: Sequence[int] = ()
    ) -> None:
        self.beta = _check_gamma("beta", beta)
        #: Injected faults (``faults.server_kill_after_seq``): SIGKILL after appending these log entries, before
        #: the reply. A restart restores them from the log, so each kills once.
        self.kill_after_seq = frozenset(int(k) for k in kill_after_seq)
        self._resets: dict[tuple[str, int], ThresholdReading] = {}
        self.path = RunDir(run_dir).threshold_log
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fta: dict[str, FeedbackGuidedThresholdAdaptation] = {}
        self._version: dict[str, int] = {}
        self._seen: set[str] = set()
        self._closed: set[tuple[str, int]] = set()
        self._seq = 0
        for entry in read_log(self.path):
            self._apply(entry)
        if self._seq:
            logger.info("threshold server restored %d log entries from %s", self._seq, self.path)

    # -- commands ------------------------------------------------------------------------------------
    def reset(self, task: str, gamma: float, *, round: int) -> ThresholdReading:
        """Start a round for ``task`` at gamma_B (the calibrated threshold); once per (task, round).

        A repeated reset of a round (a call retried after a restart) returns the first one's reading and logs nothing.
        """
        done = self._resets.get((task, int(round)))
        if done is not None:
            return ThresholdReading(done.gamma, done.version, applied=False)
        entry = {
            "seq": self._seq,
            "kind": "reset",
            "task": task,
            "round": int(round),
            "gamma_after": _check_gamma("gamma", gamma),
        }
        return self._commit([entry])[0]

    def report(
        self, task: str, *, round: int, actor_id: int, episode_id: str, feedback: TimingFeedback
    ) -> ThresholdReading:
        """Apply one completed intervention's feedback (ignored if ``episode_id`` was already applied)."""
        report = {"round": round, "actor_id": actor_id, "episode_id": episode_id, "feedback": feedback}
        return self.report_many(task, [report])[0]

    def report_many(self, task: str, reports: list[dict[str, Any]]) -> list[ThresholdReading]:
        """:meth:`report` for several interventions in the given order, logged with one sync (a group commit).

        Each of ``reports`` holds ``round``, ``actor_id``, ``episode_id`` and ``feedback``. Every update sees the
        gamma the one before it left, exactly as the same reports one at a time would; the readings come back only
        once all of them are on disk.
        """
        readings: list[ThresholdReading] = []
        entries: list[dict[str, Any]] = []
        current = self.get(task)
        # what the task's FTA will go through once the entries are on disk (the live one changes only after that)
        pending = FeedbackGuidedThresholdAdaptation(current.gamma, beta=self.beta)
        seen, version = set(self._seen), current.version
        for r in reports:
            if r["episode_id"] in seen:  # already applied (before, or earlier in this batch)
                readings.append(ThresholdReading(pending.threshold, version, applied=False))
                continue
            seq, gamma_before = self._seq + len(entries), pending.threshold
            entries.append(_feedback_entry(task, seq, gamma_before, pending.update(r["feedback"]), **r))
            seen.add(r["episode_id"])
            version = seq
            readings.append(ThresholdReading(pending.threshold, version))
        self._commit(entries)
        return readings

    def close_round(self, task: str, round: int) -> None:
        """The round's budget is full: episodes that have not started yet are not run (see :meth:`start_episode`).

        Kept in memory only: after a server restart a closed round reads as open, which costs at most the episodes
        then in flight (they run and are counted as wasted), never a wrong gamma.
        """
        self._closed.add((task, int(round)))

    # -- queries -------------------------------------------------------------------------------------
    def start_episode(self, task: str, round: int) -> tuple[float, int, bool]:
        """What a collector reads at an episode start: (gamma, version, open); ``open`` is False once closed."""
        reading = self.get(task)
        return reading.gamma, reading.version, (task, int(round)) not in self._closed

    def get(self, task: str) -> ThresholdReading:
        """Current (gamma, version) of ``task``; collectors read it at every episode start."""
        try:
            return ThresholdReading(self._fta[task].threshold, self._version[task])
        except KeyError:
            raise ValueError(
                f"no threshold for task {task!r}: reset(task, gamma_B, round=...) first; "
                f"known tasks: {sorted(self._fta)}"
            ) from None

    def log(self) -> list[dict[str, Any]]:
        """Every log entry, in order."""
        return read_log(self.path)

    # -- internals -----------------------------------------------------------------------------------
    def _commit(self, entries: list[dict[str, Any]]) -> list[ThresholdReading]:
        """Log ``entries`` with one sync (on disk first), then apply them in memory; their readings."""
        append_jsonl_many(self.path, entries)
        killed = [e["seq"] for e in entries if e["seq"] in self.kill_after_seq]
        if killed:
            logger.warning("threshold server: injected kill after log entry %d", killed[0])
            os.kill(os.getpid(), signal.SIGKILL)
        return [self._apply(entry) for entry in entries]

    def _apply(self, entry: dict[str, Any]) -> ThresholdReading:
        """One log entry through the task's FTA (a restart restores the log this way); raises if it disagrees."""
        if entry["seq"] != self._seq:
            raise ValueError(f"{self.path}: log entry seq={entry['seq']} where {self._seq} was expected")
        task, gamma = entry["task"], _apply_entry(self._fta, entry, self.beta)
        if gamma != float(entry["gamma_after"]):
            raise ValueError(
                f"{self.path}: log entry seq={entry['seq']} has gamma_after={entry['gamma_after']!r}, but FTA with "
                f"beta={self.beta} gives {gamma!r}: the log was written with another beta or edited"
            )
        if entry["kind"] == "feedback":
            self._seen.add(entry["episode_id"])
        self._version[task] = int(entry["seq"])
        reading = ThresholdReading(gamma, int(entry["seq"]))
        if entry["kind"] == "reset":
            self._resets.setdefault((task, int(entry["round"])), reading)
        self._seq += 1
        return reading


def _feedback_entry(
    task: str,
    seq: int,
    gamma_before: float,
    gamma_after: float,
    *,
    round: int,
    actor_id: int,
    episode_id: str,
    feedback: TimingFeedback,
) -> dict[str, Any]:
    """The log entry of one feedback that took ``task``'s gamma from ``gamma_before`` to ``gamma_after``."""
    return {
        "seq": seq,
        "kind": "feedback",
        "task": task,
        "round": int(round),
        "actor_id": int(actor_id),
        "episode_id": episode_id,
        "c": feedback.corrective_reversal,
        "u": feedback.policy_expert_agreement,
        "cue": feedback.cue,
        "gamma_before": gamma_before,
        "gamma_after": gamma_after,
    }


def _apply_entry(fta: dict[str, FeedbackGuidedThresholdAdaptation], entry: dict[str, Any], beta: float) -> float:
    """``entry`` applied to the FTA of its task in ``fta`` (a reset starts a new one at its gamma); the new gamma."""
    if entry["kind"] == "reset":
        fta[entry["task"]] = FeedbackGuidedThresholdAdaptation(float(entry["gamma_after"]), beta=beta)
        return fta[entry["task"]].threshold
    return fta[entry["task"]].update(int(entry["cue"]))


def read_log(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Log entries of ``path`` (empty if absent); a torn final line is dropped, a corrupt earlier one raises."""
    return read_jsonl(path)


def replay(entries: list[dict[str, Any]], *, beta: float = DEFAULT_BETA) -> dict[str, float]:
    """Every task's gamma after ``entries``, recomputed through FTA (a check that the log explains the state)."""
    fta: dict[str, FeedbackGuidedThresholdAdaptation] = {}
    for e in entries:
        _apply_entry(fta, e, beta)
    return {task: f.threshold for task, f in fta.items()}
