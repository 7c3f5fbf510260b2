"""Failure-detection metrics that neither episode length nor post-success states can decide (docs/design.md §6).

Failure is the positive class. A rollout's score is the maximum of its per-query monitor scores over a *fixed*
window of its first ``W`` queries, the same ``W`` for every rollout of a setting, and the rollouts run to the
horizon (so every rollout has the same number of queries). Two traps this closes, both measured on this suite:

* episodes that stop on success give failures more queries, and the episode length alone then separates them;
* states after success never occur in the demonstrations (which end at success), so a monitor scoring them would
  flag *successful* rollouts once the window reaches past the first success.

:func:`default_window` therefore ends the window before the earliest success among the setting's successful ID
calibration rollouts. Every detection table carries three reference rows (:func:`reference_scores`): the length
the episode would have had had it stopped on success, a perfect "is OOD" label and a seeded random score.
AUPRC is scikit-learn's ``average_precision_score`` (the step-wise precision-recall area), AUROC its
``roc_auc_score``.

Beyond the paper, for stage-triggered variants whose shift onset step is known: :func:`detection_delay` (queries
from onset to the first alarm) and the false alarms before onset; and :func:`false_alarm_rate`, the empirical
share of successful ID rollouts that a threshold gamma_B flags, to set against its alpha; and
:func:`metric_intervals`, bootstrap intervals of AUPRC and AUROC and the AUROC among OOD rollouts alone.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sklearn.metrics import average_precision_score, roc_auc_score

from tdagger_dist.core._validate import positive_int
from tdagger_dist.evaluation.monitors import QueryRecord
from tdagger_dist.rollouts.recorded import RecordedRollout
from tdagger_dist.storage.rollout_set import StoredRollout

#: Names of the reference rows of a detection table.
LENGTH_ONLY, IS_OOD, RANDOM = "length_only", "is_ood", "random"


@dataclass(frozen=True)
class Detection:
    """AUPRC and AUROC of one score over a set of rollouts (failure = positive)."""

    auprc: float
    auroc: float
    n_id: int
    n_ood: int
    failures: int

    @property
    def chance(self) -> float:
        """The AUPRC of an uninformative score: the share of failures."""
        return self.failures / (self.n_id + self.n_ood)


def query_record(rollout: RecordedRollout, key: str, execute: int) -> QueryRecord:
    """The monitors' view of a recorded detection rollout (fewer than 2 stochastic samples: no ``samples``)."""
    return QueryRecord(
        key=key,
        condition=rollout.condition,
        success=rollout.success,
        length=rollout.length,
        execute=execute,
        query_steps=rollout.query_steps,
        obs=rollout.obs,
        bridge=rollout.bridge,
        chunk=rollout.chunk,
        samples=rollout.samples if rollout.samples.shape[1] >= 2 else None,
        loss=rollout.loss,
        tokens=rollout.tokens,
    )


def stored_query_record(rollout: StoredRollout, execute: int) -> QueryRecord:
    """The monitors' view of a rollout read back from a :class:`~tdagger_dist.storage.rollout_set.RolloutSet`."""
    a = rollout.arrays
    return QueryRecord(
        key=rollout.key,
        condition=rollout.condition,
        success=rollout.success,
        length=rollout.length,
        execute=execute,
        query_steps=a["query_steps"],
        obs=a["obs"],
        bridge=a["bridge"],
        chunk=a["chunk"],
        samples=a["samples"] if a["samples"].shape[1] >= 2 else None,
        loss=a["loss"],
        tokens=a["tokens"],
    )


def window_scores(per_query: Sequence[np.ndarray], window: int) -> np.ndarray:
    """(n,) the maximum of each rollout's first ``window`` per-query scores; every rollout needs that many."""
    window = positive_int("window", window)
    out = np.empty(len(per_query))
    for i, scores in enumerate(per_query):
        s = np.asarray(scores, dtype=np.float64)
        if s.ndim != 1 or s.shape[0] < window:
            raise ValueError(
                f"rollout {i} has {s.shape[0] if s.ndim == 1 else s.shape} query scores, fewer than window={window}: "
                "detection rollouts run to the horizon so that every one has the same queries"
            )
        if not np.all(np.isfinite(s[:window])):
            raise ValueError(f"rollout {i} has non-finite scores in its first {window} queries")
        out[i] = s[:window].max()
    return out


def default_window(query_steps: Sequence[np.ndarray], success_steps: Sequence[int]) -> int:
    """Queries strictly before the earliest success among successful ID calibration rollouts.

    ``query_steps[i]`` (Q_i,) are rollout i's query steps and ``success_steps[i]`` its first success step (all
    rollouts here succeeded). A query at step s sees the state after s actions, so it precedes the success iff
    s < success step.
    """
    if len(query_steps) == 0 or len(query_steps) != len(success_steps):
        raise ValueError(
            f"need one success step per calibration rollout, got {len(query_steps)} rollouts and "
            f"{len(success_steps)} success steps"
        )
    if any(int(s) < 0 for s in success_steps):
        raise ValueError(f"success_steps={list(success_steps)} must all be >= 0: calibrate on successful rollouts")
    earliest = int(np.argmin(success_steps))
    window = int(np.sum(np.asarray(query_steps[earliest]) < int(success_steps[earliest])))
    if window < 1:
        raise ValueError(f"the earliest success (step {success_steps[earliest]}) precedes every query: no window")
    return window


def detection_metrics(failed: np.ndarray, scores: np.ndarray, conditions: Sequence[str]) -> Detection:
    """AUPRC and AUROC of ``scores`` (n,) for the failures ``failed`` (n,) bool; ``conditions``: "id"/"ood"."""
    y = np.asarray(failed, dtype=bool)
    s = np.asarray(scores, dtype=np.float64)
    if y.shape != s.shape or y.ndim != 1 or len(conditions) != y.shape[0]:
        raise ValueError(f"failed {y.shape}, scores {s.shape} and {len(conditions)} conditions must be one per rollout")
    if y.all() or not y.any():
        raise ValueError(f"{int(y.sum())} failures in {y.shape[0]} rollouts: AUPRC needs both outcomes")
    n_ood = sum(c == "ood" for c in conditions)
    return Detection(
        auprc=float(average_precision_score(y, s)),
        auroc=float(roc_auc_score(y, s)),
        n_id=y.shape[0] - n_ood,
        n_ood=n_ood,
        failures=int(y.sum()),
    )


def reference_scores(stop_lengths: np.ndarray, conditions: Sequence[str], *, seed: int = 0) -> dict[str, np.ndarray]:
    """The reference rows' scores: episode length under stop-on-success, a perfect "is OOD" label, random.

    ``stop_lengths`` (n,) are the lengths the episodes would have had had they stopped on success (first success
    step, or the horizon for failures): what length alone tells a detector when episodes end at success.
    """
    lengths = np.asarray(stop_lengths, dtype=np.float64)
    if lengths.ndim != 1 or lengths.shape[0] != len(conditions):
        raise ValueError(f"stop_lengths {lengths.shape} must be (n,) with n = {len(conditions)} conditions")
    bad = sorted({c for c in conditions if c not in ("id", "ood")})
    if bad:
        raise ValueError(f"conditions {bad} must be 'id' or 'ood'")
    return {
        LENGTH_ONLY: lengths,
        IS_OOD: np.asarray([c == "ood" for c in conditions], dtype=np.float64),
        RANDOM: np.random.default_rng(seed).random(lengths.shape[0]),
    }


def auprc_against_window(
    per_query: Sequence[np.ndarray], failed: np.ndarray, conditions: Sequence[str], windows: Sequence[int]
) -> list[tuple[int, float]]:
    """(W, AUPRC) for every ``W`` in ``windows`` (the report's AUPRC-against-W curve)."""
    return [(int(w), detection_metrics(failed, window_scores(per_query, int(w)), conditions).auprc) for w in windows]


def detection_delay(
    scores: np.ndarray, query_steps: np.ndarray, onset_step: int, threshold: float
) -> tuple[int | None, int]:
    """(delay, false alarms) of one stage-triggered rollout: ``threshold`` crossings (strict ``>``) against onset.

    The delay is the env steps from ``onset_step`` to the first query at or after it whose score is above
    ``threshold`` (None: never); false alarms count the queries before onset above it.
    """
    s, q = np.asarray(scores, dtype=np.float64), np.asarray(query_steps)
    if s.shape != q.shape or s.ndim != 1:
        raise ValueError(f"scores {s.shape} and query_steps {q.shape} must be one per query")
    if not np.isfinite(threshold):
        raise ValueError(f"threshold={threshold!r} must be finite")
    above = s > threshold
    after = np.flatnonzero(above & (q >= onset_step))
    delay = int(q[after[0]] - onset_step) if after.size else None
    return delay, int(np.sum(above & (q < onset_step)))


def metric_intervals(
    failed: np.ndarray,
    scores: np.ndarray,
    conditions: Sequence[str],
    *,
    resamples: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, float | str]:
    """Percentile-bootstrap intervals of AUPRC and AUROC, and the AUROC among the OOD rollouts alone.

    ``scipy.stats.bootstrap`` resamples the rollouts (failure flag and score paired) ``resamples`` times; a resample
    with one outcome only has no AUPRC and is left out of the percentiles. ``auroc_ood``: does the score rank the OOD
    failures above the OOD successes (not only OOD above ID)? "" where a quantity is undefined (one outcome only).
    """
    from scipy.stats import DegenerateDataWarning, bootstrap

    y = np.asarray(failed, dtype=bool)
    s = np.asarray(scores, dtype=np.float64)
    if y.shape != s.shape or y.ndim != 1 or len(conditions) != y.shape[0]:
        raise ValueError(f"failed {y.shape}, scores {s.shape} and {len(conditions)} conditions must be one per rollout")
    out: dict[str, float | str] = {}
    for name, metric in (("auprc", average_precision_score), ("auroc", roc_auc_score)):

        def statistic(f: np.ndarray, v: np.ndarray, metric=metric) -> float:
            f = f.astype(bool)
            return float(metric(f, v)) if f.any() and not f.all() else np.nan

        with warnings.catch_warnings():  # a perfect ranking resamples to one value: scipy warns, nothing is wrong
            warnings.simplefilter("ignore", DegenerateDataWarning)
            dist = bootstrap((y, s), statistic, paired=True, vectorized=False, n_resamples=int(resamples),
                             method="percentile", rng=np.random.default_rng(seed)).bootstrap_distribution  # fmt: skip
        dist = dist[np.isfinite(dist)]
        out[f"{name}_lo"], out[f"{name}_hi"] = "", ""
        if dist.size:
            lo, hi = np.percentile(dist, [50 * (1 - level), 50 * (1 + level)])
            out[f"{name}_lo"], out[f"{name}_hi"] = round(float(lo), 4), round(float(hi), 4)
    ood = np.asarray([c == "ood" for c in conditions])
    yo = y[ood]
    out["auroc_ood"] = float(roc_auc_score(yo, s[ood])) if yo.any() and not yo.all() else ""
    return out


def anchored_window_scores(
    per_query: Sequence[np.ndarray], query_steps: Sequence[np.ndarray], anchors: Sequence[int], window: int
) -> np.ndarray:
    """(n,) the maximum of each rollout's first ``window`` per-query scores at or after its anchor step.

    The window of a stage-triggered variant anchored where the trigger's stage is first reached (in OOD the shift
    follows within its delay), instead of at the episode's start. NaN for a rollout without an anchor (< 0) or with
    no query at or after it. Queries after a success count as any other (the rollouts run to the horizon), so a
    success does not shorten its window.
    """
    if window < 1:
        raise ValueError(f"window={window} must be >= 1")
    if not len(per_query) == len(query_steps) == len(anchors):
        raise ValueError(f"{len(per_query)} score rows, {len(query_steps)} query-step rows, {len(anchors)} anchors")
    out = np.full(len(per_query), np.nan)
    for i, (s, q, a) in enumerate(zip(per_query, query_steps, anchors, strict=True)):
        after = np.asarray(s)[np.asarray(q) >= a][:window] if a >= 0 else np.empty(0)
        if after.size:
            out[i] = float(np.max(after))
    return out


def false_alarm_rate(id_window_scores: np.ndarray, threshold: float) -> float:
    """Share of (successful, held-out) ID rollouts whose window score is above ``threshold`` (strict)."""
    s = np.asarray(id_window_scores, dtype=np.float64)
    if s.ndim != 1 or s.shape[0] == 0:
        raise ValueError(f"id_window_scores {s.shape} must be a non-empty (n,)")
    return float(np.mean(s > threshold))
