"""The bench's supervision-quality phases: failure detection per (variant, seed), TASR per cell (docs/design.md §6).

**Detection.** For each (variant, seed), the base policy pi_0 of the preparation runs ``rollouts`` ID and
``rollouts`` OOD detection rollouts to the horizon (``tdagger rollouts``; held-out seeds from 2,000,000, stochastic
``samples`` per query for STAC), kept as ``prep/<task>-s<seed>/rollouts``; every monitor is fitted on the policy at
the preparation's ID-demo states and scored on those rollouts (``evaluation.detect``). The setting's tables go to
``prep/<task>-s<seed>/detection/`` (``detection.csv`` last: it marks the setting done) and are gathered into
``results/detection.csv``, ``results/scores.csv`` and ``results/auprc_vs_window.csv``. The rollouts run on the
collectors (the caller's ``record``: ``Campaign.record_rollouts``, one request per condition); the monitors are
fitted and scored in the bench's driver process. Paths are the bench's :class:`BenchDir`'s.

**TASR.** Per variant, ``references`` successful OOD oracle demonstrations on seeds held out from every other use
(from 3,000,000) are kept as ``prep/<task>-tasr.npz`` (states, phase ids, phase names). A cell's TASR is
:func:`~tdagger_dist.evaluation.tasr.cell_tasr` of its round-0 retained expert steps (every budgeted record with
stored rows: a correction's expert suffix, or an Offline-BC demonstration whole) against them.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.core.time_threshold import TimeIndexedThreshold
from tdagger_dist.evaluation.detect import DETECTION_FIELDS, SCORE_FIELDS, alarm_summary, detect, policy_reference
from tdagger_dist.evaluation.detection import (
    detection_metrics,
    metric_intervals,
    stored_query_record,
    window_scores,
)
from tdagger_dist.evaluation.tasr import TasrReference, cell_tasr, reference
from tdagger_dist.policy import load_runner
from tdagger_dist.rollouts.recorded import RecordedRollout
from tdagger_dist.sim import get_task
from tdagger_dist.sim.demos import collect_oracle_demos
from tdagger_dist.sim.oracle import ORACLES
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.rollout_set import RolloutSet, write_rollout_set
from tdagger_dist.storage.run_dir import BenchDir, Phase, RunDir

#: First seed of the TASR reference demonstrations (held out from evaluation, calibration, demos and detection).
TASR_SEED_BASE = 3_000_000
CURVE_FIELDS = ("task", "seed", "monitor", "window", "auprc")
TABLES = {"detection.csv": DETECTION_FIELDS, "scores.csv": SCORE_FIELDS, "auprc_vs_window.csv": CURVE_FIELDS}


class QualityConfig(BaseModel):
    """What the bench measures beyond success: detection (per variant and seed) and TASR (per cell)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    detection: bool = True
    rollouts: int = Field(default=30, ge=1)  # per condition
    samples: int = Field(default=4, ge=0)  # stochastic chunks per query (STAC needs >= 2)
    resamples: int = Field(default=1000, ge=10)  # bootstrap resamples of each AUPRC/AUROC interval
    monitors: list[str] | None = None  # None: every registered monitor
    params: dict[str, dict[str, Any]] = Field(default_factory=dict)  # monitor name -> constructor arguments
    tasr: bool = True
    references: int = Field(default=10, ge=2)  # OOD oracle demonstrations per variant


def detect_setting(
    bench: BenchDir,
    task: str,
    seed: int,
    config: QualityConfig,
    *,
    record: Callable[..., list[RecordedRollout]],
    out: Path | None = None,
) -> dict[str, Any]:
    """Rollouts (once) and every monitor's tables for one (variant, seed); returns a summary for progress lines.

    ``record(version, episodes, samples=samples)`` runs pi_0's detection rollouts (``episodes`` per condition, ID
    first, in seed order) when the setting has none yet. ``out``: where the tables go (default: the setting's
    ``detection/``; another folder recomputes them from the kept rollouts without touching the bench's).
    """
    spec = get_task(task)
    setting = bench.setting(task, seed)
    prep = bench.prep(setting)
    with EpisodeStore.open(prep.store, mode="r") as store:
        dims = store.dims
    runner, meta = load_runner(prep.checkpoint(0), spec.instruction, obs_dim=dims["obs_dim"], act_dim=dims["act_dim"])
    set_path = bench.rollouts(setting)
    if not (set_path / "zarr.json").is_file():  # the store is closed: the rollouts' campaign opens it
        rollouts = record(int(meta["version"]), config.rollouts, samples=config.samples)
        write_rollout_set(
            set_path, rollouts, task=task, family=spec.family, checkpoint=str(prep.checkpoint(0)),
            policy_version=int(meta["version"]), execute=runner.config.execute, samples=config.samples,
        )  # fmt: skip
    with EpisodeStore.open(prep.store, mode="r") as store:
        ref = policy_reference(runner, store)
    rollout_set = RolloutSet(set_path)
    params = {k: dict(v) for k, v in config.params.items()}
    if runner.config.image_size:  # FIDeL on the frame's patches (the reference image tokens), unless set
        params.setdefault("fidel", {}).setdefault("first_token", runner.config.image_token_slice.start)
    result = detect(rollout_set, ref, monitors=config.monitors, params=params, resamples=config.resamples)
    if result.rows and prep.gate(0).is_file():
        rows, scores = gate_rows(prep, rollout_set, result.window, exclude=set(result.calibration),
                                 resamples=config.resamples)  # fmt: skip
        result.rows += rows
        result.scores += scores
    out = bench.detection(setting) if out is None else out
    out.mkdir(parents=True, exist_ok=True)
    curves = [{"monitor": m, "window": w, "auprc": a} for m, c in result.curves.items() for w, a in c]
    skipped = [
        {"monitor": m, "kind": "skipped", "window": result.window, "note": why} for m, why in result.skipped.items()
    ]
    tables = (("scores.csv", result.scores), ("auprc_vs_window.csv", curves), ("detection.csv", result.rows + skipped))
    for name, rows in tables:
        write_rows(out / name, TABLES[name], [{"task": task, "seed": seed, **r} for r in rows])  # detection last
    best = max((r for r in result.rows if r["kind"] == "monitor"), key=lambda r: r["auprc"], default=None)
    return {"window": result.window, "best": best, "skipped": result.skipped}


def gate_rows(
    prep: RunDir, rollout_set: RolloutSet, window: int, *, exclude: set[str] = frozenset(), resamples: int = 1000
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The campaign's own gates on the rollout set: AUPRC at ``window`` and the out-of-sample ID false-alarm rate.

    ``exclude``: keys of rollouts not scored (the monitors' calibration rollouts, so every row ranks the same ones).

    ``gate_bridge_pca`` is round 0's Bridge-PCA at its global gamma_B; ``gate_bridge_pca_t`` (when the gate file has
    a profile) the same score against the time-indexed threshold gamma_B_t * profile[k] (``timely_t``): its alarms
    and delays are those of ``score_k / profile[k]`` against gamma_B_t. Both are calibrated on seeds held out from
    the detection rollouts, so their ID false-alarm rates are out of sample. Returns the rows and the score rows.
    """
    saved = prep.load_gate(0)
    gate = saved.bridge_pca()
    stored = [r for r in rollout_set.rollouts() if r.key not in exclude]
    records = [stored_query_record(r, rollout_set.execute) for r in stored]
    per_query = [gate.score_batch(r.bridge) for r in records]
    alpha = (prep.done(Phase.GATE, 0) or {}).get("alpha", "")
    rows, score_rows = [], []
    gates = [("gate_bridge_pca", per_query, saved.gamma_b, f"round 0's gate at gamma_B (alpha {alpha})")]
    if saved.profile is not None and saved.profile_gamma_b is not None:
        profile = TimeIndexedThreshold.of(saved.profile)
        normalised = [profile.normalise(s) for s in per_query]
        gates.append(("gate_bridge_pca_t", normalised, saved.profile_gamma_b,
                      f"round 0's time-indexed gate: score / profile[k] at gamma_B_t (alpha {alpha})"))  # fmt: skip
    for name, scores_k, threshold, note in gates:
        row, scores = _gate_row(name, records, stored, scores_k, threshold, window, resamples)
        row["n_calibration"] = len(exclude)
        rows.append({**row, "note": note})
        score_rows += scores
    return rows, score_rows


def _gate_row(
    name: str,
    records: list[Any],
    stored: list[Any],
    per_query: list[np.ndarray],
    threshold: float,
    window: int,
    resamples: int,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    failed = np.asarray([not r.success for r in records])
    scores = window_scores(per_query, window)
    conditions = [r.condition for r in records]
    metrics = detection_metrics(failed, scores, conditions)
    onsets = {r.key: r.shift_step for r in stored if r.condition == "ood" and r.shift_step >= 0}
    steps = {r.key: r.success_step for r in stored if r.condition == "id"}
    score_rows = [
        {"rollout": r.key, "condition": r.condition, "success": r.success, "length": r.length,
         "monitor": name, "score": float(v)}
        for r, v in zip(records, scores, strict=True)
    ]  # fmt: skip
    return {
        "monitor": name, "kind": "gate", "window": window, "auprc": metrics.auprc,
        "auroc": metrics.auroc, "chance": metrics.chance, "n_id": metrics.n_id, "n_ood": metrics.n_ood,
        "failures": metrics.failures, **alarm_summary(records, per_query, threshold, onsets, steps),
        **metric_intervals(failed, scores, conditions, resamples=resamples),
    }, score_rows  # fmt: skip


def gather_detection(bench: BenchDir) -> None:
    """``results/{detection,scores,auprc_vs_window}.csv``: every finished setting's tables, in name order."""
    done = bench.detected()
    if not done:
        return
    for name, fields in TABLES.items():
        rows: list[dict[str, Any]] = []
        for setting in done:
            path = bench.detection(setting) / name
            if path.is_file():
                with path.open(newline="") as f:
                    rows += list(csv.DictReader(f))
        write_rows(bench.result(name), fields, rows)


def tasr_references(bench: BenchDir, task: str, n: int) -> list[TasrReference]:
    """The variant's TASR references (collected once into ``prep/<task>-tasr.npz``)."""
    spec = get_task(task)
    path = bench.tasr_references(task)
    phases = tuple(ORACLES[spec.family].phases)
    if not path.is_file():
        demos = list(collect_oracle_demos(task, "ood", n, campaign_id="tasr", seed=TASR_SEED_BASE, source="offline_bc"))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".partial.npz")
        arrays = {f"states_{i}": d.env_state for i, d in enumerate(demos)}
        arrays |= {f"phase_{i}": d.phase for i, d in enumerate(demos)}
        np.savez(tmp, n=len(demos), phases=np.asarray(phases), **arrays)
        os.replace(tmp, path)
    with np.load(path) as data:
        count = int(data["n"])
        return [reference(data[f"states_{i}"], data[f"phase_{i}"], phases, spec.affected_phases) for i in range(count)]


def retained_suffixes(run_dir: RunDir, round: int = 0) -> list[np.ndarray]:
    """The states (n_i, s) of every retained expert step of ``round``, one array per budgeted record."""
    with EpisodeStore.open(run_dir.store, mode="r") as store:
        data = store.load_data(["expert", "env_state"])
        out = []
        for r in store.records():
            if r.get("round") != round or not r.get("budgeted") or r["n_steps"] == 0:
                continue
            lo, hi = int(r["start"]), int(r["end"])
            states = data["env_state"][lo:hi][data["expert"][lo:hi]]
            if len(states):
                out.append(states)
    return out


def tasr_of_cell(run_dir: RunDir, references: list[TasrReference]) -> tuple[float, float]:
    """(TASR, state tolerance) of a finished cell's round-0 supervision."""
    suffixes = retained_suffixes(run_dir)
    if not suffixes:
        return float("nan"), float("nan")
    value, tolerance, _ = cell_tasr(suffixes, references)
    return value, tolerance
