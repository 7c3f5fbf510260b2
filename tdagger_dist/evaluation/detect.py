"""Scoring every failure monitor on one rollout set: the detection table, per-rollout scores, AUPRC against W.

One setting is one (task, checkpoint) and its :class:`~tdagger_dist.storage.rollout_set.RolloutSet` (ID and OOD
rollouts run to the horizon). Every monitor is fitted on the same :class:`~tdagger_dist.evaluation.monitors.Reference`
(the policy at every ID-demo state of the store), calibrated on the set's successful ID rollouts, and scored on
every rollout of the set. Choices this module makes (the paper leaves them open):

- the set's successful ID rollouts are split in seed order: the first ``calibration_share`` of them (default half)
  are **calibration** rollouts, never scored. They choose the window ``W``
  (:func:`~tdagger_dist.evaluation.detection.default_window`: the queries strictly before the earliest of their
  first successes) and every monitor's alarm threshold, on their queries before success: the stop-on-success
  rollouts a gate's gamma_B is calibrated on. Everything else is **scored**, so the ID false-alarm rates are out
  of sample and W is not fitted on the rollouts it ranks;
- the per-rollout score is the maximum of the first ``W`` per-query scores; AUPRC/AUROC with failure as the
  positive class, over the scored ID and OOD rollouts together (both conditions hold successes and failures), each
  with a percentile-bootstrap 95 % interval over rollouts, and the AUROC among the OOD rollouts alone ("failure
  within OOD": does the score rank OOD failures above OOD successes?);
- the reference rows (length alone under stop-on-success, a perfect "is OOD" label, a seeded random score) are
  computed on the same rollouts, not assumed;
- a monitor whose input the set lacks (STAC without stochastic samples) is skipped and named in ``skipped``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tdagger_dist.evaluation.detection import (
    anchored_window_scores,
    default_window,
    detection_delay,
    detection_metrics,
    metric_intervals,
    reference_scores,
    stored_query_record,
    window_scores,
)
from tdagger_dist.evaluation.monitors import Monitor, QueryRecord, Reference, make_monitor, monitor_names
from tdagger_dist.policy import PolicyRunner, image_kwargs
from tdagger_dist.policy.taps import BridgeTap
from tdagger_dist.rollouts.gate import demo_rows
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.rollout_set import RolloutSet

#: Detection-table columns (``results/detection.csv``); ``kind`` is ``monitor``, ``reference``, ``gate`` (the
#: campaign's own Bridge-PCA gate at its gamma_B) or ``skipped`` (then ``note`` says why and the numbers are empty).
#: ``threshold`` is the calibrated one; ``id_false_alarms`` the share of scored successful ID rollouts with a query
#: before their success above it; ``n_calibration`` the ID rollouts held out to calibrate (``n_id`` counts the scored
#: ones); ``*_lo``/``*_hi`` the bootstrap interval, ``auroc_ood`` the AUROC among OOD rollouts; the onset columns
#: cover OOD rollouts whose stage-triggered shift happened (delay in env steps from the shift to the first query at
#: or after it above the threshold, over the rollouts detected); ``*_onset`` the AUPRC / AUROC of the window anchored
#: where a stage-triggered variant's trigger stage is first reached (``detection.anchored_window_scores``), over the
#: ``n_onset`` scored rollouts that reached it (blank on static variants and on rollouts recorded without the step).
DETECTION_FIELDS = (
    "task", "seed", "monitor", "kind", "window", "auprc", "auroc", "chance", "n_id", "n_ood", "failures",
    "threshold", "id_false_alarms", "onset_rollouts", "detected_after_onset", "mean_delay",
    "false_alarms_before_onset", "note", "n_calibration", "auprc_lo", "auprc_hi", "auroc_lo", "auroc_hi", "auroc_ood",
    "auprc_onset", "auroc_onset", "n_onset",
)  # fmt: skip
#: Per-rollout score columns (``results/scores.csv``).
SCORE_FIELDS = ("task", "seed", "rollout", "condition", "success", "length", "monitor", "score")


@dataclass
class SetDetection:
    """What :func:`detect` finds on one rollout set."""

    window: int
    calibration: list[str]  # keys of the ID rollouts that calibrated (not scored)
    rows: list[dict[str, Any]]  # DETECTION_FIELDS (task and seed left for the caller)
    scores: list[dict[str, Any]]  # SCORE_FIELDS
    curves: dict[str, list[tuple[int, float]]]  # monitor -> [(W, AUPRC)] for W = 1 .. max
    per_query: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # monitor -> rollout key -> (Q,)
    thresholds: dict[str, float] = field(default_factory=dict)  # monitor -> calibrated threshold
    skipped: dict[str, str] = field(default_factory=dict)  # monitor -> why


def policy_reference(runner: PolicyRunner, store: EpisodeStore, *, batch: int = 512) -> Reference:
    """The policy at every ID-demo state of ``store``: observation, bridge feature, chunk and trunk tokens.

    A camera policy sees frames only where the demos rendered one, so its reference holds only those states.
    """
    obs, frames = demo_rows(runner, store)
    bridges, chunks, tokens = [], [], []
    with BridgeTap(runner.policy, "trunk") as tap:
        for lo in range(0, obs.shape[0], batch):
            seen = image_kwargs(None if frames is None else frames[lo : lo + batch])
            chunk, bridge = runner.act_chunk(obs[lo : lo + batch], **seen)
            chunks.append(chunk)
            bridges.append(bridge)
            tokens.append(tap.last.numpy().copy())
    return Reference(
        obs=obs, bridge=np.concatenate(bridges), chunk=np.concatenate(chunks), tokens=np.concatenate(tokens)
    )


def detect(
    rollout_set: RolloutSet,
    reference: Reference,
    *,
    monitors: Sequence[str] | None = None,
    params: Mapping[str, Mapping[str, Any]] | None = None,
    window: int | None = None,
    alpha: float = 0.05,
    calibration_share: float = 0.5,
    resamples: int = 1000,
) -> SetDetection:
    """Fit, calibrate (on the held-out calibration rollouts) and score ``monitors`` (default: every registered one).

    ``resamples``: bootstrap resamples of each interval.
    """
    if not 0.0 < calibration_share < 1.0:
        raise ValueError(f"calibration_share={calibration_share!r} must lie in (0, 1): some ID rollouts calibrate")
    records = [stored_query_record(r, rollout_set.execute) for r in rollout_set.rollouts()]
    successes = [r for r in records if r.condition == "id" and r.success]
    if not successes:
        raise ValueError(f"{rollout_set.path}: no successful ID rollout to calibrate the monitors and the window on")
    calibration = successes[: max(1, int(np.ceil(calibration_share * len(successes))))]
    held = {r.key for r in calibration}
    scored = [r for r in records if r.key not in held]
    success_step = {r["key"]: int(r["success_step"]) for r in rollout_set.records}
    if window is None:
        window = default_window([r.query_steps for r in calibration], [success_step[r.key] for r in calibration])
    failed = np.asarray([not r.success for r in scored])
    conditions = [r.condition for r in scored]
    out = SetDetection(window=int(window), calibration=sorted(held), rows=[], scores=[], curves={})
    if failed.all() or not failed.any():  # AUPRC needs both outcomes: nothing to rank
        out.skipped["every monitor"] = f"{int(failed.sum())} of {len(scored)} scored rollouts failed: AUPRC needs both"
        return out
    q_min = min(r.query_steps.shape[0] for r in scored)
    # from the set's records (no array read): shift onsets of OOD rollouts
    onsets = {
        r["key"]: int(r.get("shift_step", -1))
        for r in rollout_set.records
        if r["condition"] == "ood" and int(r.get("shift_step", -1)) >= 0
    }

    # where the trigger's stage was first reached, in both conditions (stage-triggered variants, recorded since then)
    stage_step = {x["key"]: int(x.get("stage_step", -1)) for x in rollout_set.records}
    anchors = [stage_step[r.key] for r in scored]
    anchored = bool(onsets) and any(a >= 0 for a in anchors)

    def onset_columns(per_query: list[np.ndarray]) -> dict[str, Any]:
        if not anchored:
            return {}
        s = anchored_window_scores(per_query, [r.query_steps for r in scored], anchors, out.window)
        keep = np.isfinite(s)
        f = failed[keep]
        if f.all() or not f.any():
            return {"n_onset": int(keep.sum())}
        d = detection_metrics(f, s[keep], [c for c, k in zip(conditions, keep, strict=True) if k])
        return {"auprc_onset": d.auprc, "auroc_onset": d.auroc, "n_onset": int(keep.sum())}

    def row(name: str, kind: str, scores: np.ndarray) -> dict[str, Any]:
        metrics = detection_metrics(failed, scores, conditions)
        intervals = metric_intervals(failed, scores, conditions, resamples=resamples)
        return {**_row(name, kind, out.window, metrics), "n_calibration": len(calibration), **intervals}

    for name in list(monitors) if monitors is not None else monitor_names():
        monitor = make_monitor(name, **dict((params or {}).get(name, {})))
        missing = _missing(monitor, records[0])
        if missing:
            out.skipped[name] = f"the rollout set has no {missing} (record them: tdagger rollouts --samples M >= 2)"
            continue
        monitor.fit(reference)
        out.per_query[name] = {r.key: monitor.score(r) for r in records}
        own = [out.per_query[name][r.key][r.query_steps < success_step[r.key]] for r in calibration]
        out.thresholds[name] = threshold = monitor.calibrate(calibration, alpha=alpha, scores=own)
        per_query = [out.per_query[name][r.key] for r in scored]
        scores = window_scores(per_query, out.window)
        alarms = alarm_summary(scored, per_query, threshold, onsets, success_step)
        out.rows.append(row(name, "monitor", scores) | alarms | onset_columns(per_query))
        out.scores += _score_rows(scored, name, scores)
        out.curves[name] = [
            (w, detection_metrics(failed, window_scores(per_query, w), conditions).auprc) for w in range(1, q_min + 1)
        ]
    stop = np.asarray([_stop_length(rollout_set, r) for r in scored], dtype=np.float64)
    for name, scores in reference_scores(stop, conditions).items():
        out.rows.append(row(name, "reference", scores))
        out.scores += _score_rows(scored, name, scores)
    return out


def alarm_summary(
    records: Sequence[QueryRecord],
    per_query: Sequence[np.ndarray],
    threshold: float,
    onsets: Mapping[str, int],
    success_steps: Mapping[str, int],
) -> dict[str, Any]:
    """False alarms on successful ID rollouts and detection delays after a known shift onset, at ``threshold``.

    ``onsets`` maps OOD rollout keys to their shift step; ``success_steps`` ID rollout keys to their first success.
    """
    alarms = [
        bool(np.any(s[r.query_steps < success_steps[r.key]] > threshold))
        for r, s in zip(records, per_query, strict=True)
        if r.condition == "id" and r.success and r.key in success_steps
    ]
    delays, before = [], []
    for r, s in zip(records, per_query, strict=True):
        if r.key in onsets:
            delay, fa = detection_delay(s, r.query_steps, onsets[r.key], threshold)
            before.append(fa)
            if delay is not None:
                delays.append(delay)
    return {
        "threshold": float(threshold),
        "id_false_alarms": float(np.mean(alarms)) if alarms else "",
        "onset_rollouts": len(before),
        "detected_after_onset": len(delays),
        "mean_delay": float(np.mean(delays)) if delays else "",
        "false_alarms_before_onset": float(np.mean(before)) if before else "",
    }


def _missing(monitor: Monitor, record: QueryRecord) -> str:
    return ", ".join(sorted(n for n in monitor.needs if getattr(record, n, None) is None))


def _stop_length(rollout_set: RolloutSet, record: QueryRecord) -> int:
    step = next(int(r["success_step"]) for r in rollout_set.records if r["key"] == record.key)
    return step if record.success else record.length


def _row(monitor: str, kind: str, window: int, d: Any) -> dict[str, Any]:
    return {"monitor": monitor, "kind": kind, "window": window, "auprc": d.auprc, "auroc": d.auroc,
            "chance": d.chance, "n_id": d.n_id, "n_ood": d.n_ood, "failures": d.failures}  # fmt: skip


def _score_rows(records: Sequence[QueryRecord], monitor: str, scores: np.ndarray) -> list[dict[str, Any]]:
    return [
        {"rollout": r.key, "condition": r.condition, "success": r.success, "length": r.length, "monitor": monitor,
         "score": float(s)}
        for r, s in zip(records, scores, strict=True)
    ]  # fmt: skip
