"""The campaign report: ``run_dir/report.md`` and its plots, built from the files a campaign leaves behind.

Inputs, all optional (the report shows what exists and says "no data yet" for the rest)::

    <run_dir>/
      config.yaml            the resolved config tree; only ``name``, ``task`` and ``rounds`` are read
      phases.jsonl           one JSON object per completed phase, in order (``storage.run_dir``)
      threshold_log.jsonl    the threshold server's log
      store/                 the EpisodeStore (opened read-only); score traces of committed corrections

Outputs (overwritten on every call; a plot whose input is missing is removed, so the directory matches the text)::

      report.md              title, per-round table, FTA feedback counts and agreement tolerance, plots, phase log
      plots/gamma.png        gamma_after per feedback update across the campaign, one colour per round
      plots/scores.png       gate score at query steps of up to 6 committed corrections of the last round
      plots/budget.png       retained and wasted (by reason) expert actions per round, budget marked
      plots/success.png      ID and OOD autonomous success per policy version

The table comes from ``phases.jsonl`` alone (completed phases), so a round still collecting shows its gate and
"—" elsewhere. The report is a pure function of the run directory: no clock is read, so rerunning it on the same
files gives the same markdown. Plots use matplotlib's Agg canvas on their own ``Figure`` (no pyplot state).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter

from tdagger_dist.core.budget import WasteReason
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir, read_phases

logger = logging.getLogger(__name__)

PLOTS_DIR: Final = RunDir.PLOTS
PHASES_NAME: Final = RunDir.PHASES
LOG_NAME: Final = RunDir.THRESHOLD_LOG
STORE_DIR: Final = RunDir.STORE
#: Score traces drawn from the last round, spread evenly over its committed corrections in commit order.
MAX_SCORE_TRACES: Final = 6
MISSING: Final = "—"
_WASTE_REASONS: Final = tuple(r.value for r in WasteReason)
_WASTE_COLOURS: Final = {"failed": "C3", "budget_full": "C7", "truncated_tail": "C1", "dropped": "C4"}

_ByRound = dict[int | None, dict[str, dict[str, Any]]]  # round (None: before round 0) -> phase kind -> entry


# -------------------------------------------------------------------- inputs
def _by_round(phases: list[dict[str, Any]]) -> _ByRound:
    """Group entries by round; a phase repeated within a round keeps its first entry (what the driver resumes on)."""
    out: _ByRound = {}
    for entry in phases:
        out.setdefault(entry.get("round"), {}).setdefault(entry["phase"], entry)
    return out


def _read_config(path: Path) -> dict[str, Any]:
    """The string/int keys of ``config.yaml`` the report uses (empty when absent)."""
    if not path.is_file():
        return {}
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise ValueError(f"{path} is not valid YAML: {err}") from None
    if not isinstance(tree, dict):
        return {}
    kinds = {"name": str, "task": str, "rounds": int}
    return {k: tree[k] for k, kind in kinds.items() if isinstance(tree.get(k), kind)}


@dataclass(frozen=True)
class _ScoreTrace:
    """The gate scores of one stored correction: ``steps`` (Q,) where it scored, ``scores`` (Q,) there."""

    key: str
    round: int
    steps: np.ndarray  # (Q,) int, env steps with a finite gate score
    scores: np.ndarray  # (Q,) float32
    threshold: float | None  # gamma the collector read at episode start
    takeover_step: int


def _score_traces(
    store_dir: Path, limit: int = MAX_SCORE_TRACES, statuses: tuple[str, ...] = ("committed",)
) -> list[_ScoreTrace]:
    """Up to ``limit`` corrections of the last round with any, evenly spread in commit order.

    By default only status ``committed`` (stored whole); a ``truncated`` one lacks the end of its expert tail (its
    scores up to the takeover are whole), a rejected one has no rows.
    """
    if not (store_dir / "zarr.json").is_file():
        return []
    with EpisodeStore.open(store_dir, mode="r") as store:
        indices = store.episode_indices(source="correction")
        records = store.metadata(source="correction")
        committed = [(i, rec) for i, rec in zip(indices, records, strict=True) if rec["status"] in statuses]
        if not committed:
            return []
        last = max(rec["round"] for _, rec in committed)
        chosen = [i for i, rec in committed if rec["round"] == last]
        picks = sorted({int(round(x)) for x in np.linspace(0, len(chosen) - 1, min(limit, len(chosen)))})
        traces = []
        for j in picks:
            ep = store.episode(chosen[j])
            scored = np.flatnonzero(np.isfinite(ep.gate_score))
            takeover = int(ep.takeover_step or 0)  # never None: a correction has an expert suffix
            traces.append(_ScoreTrace(ep.episode_id.key, last, scored, ep.gate_score[scored], ep.threshold, takeover))
    return traces


# -------------------------------------------------------------------- formatting
def _number(value: Any, name: str) -> int | float | None:
    """``value`` unchanged if it is a finite int or float, None for None; else raise ``ValueError`` naming it."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be a finite number or null")
    return value


def _fmt(value: Any, name: str, spec: str = ".4g") -> str:
    """An int as is, a float with ``spec``, None as "—"."""
    v = _number(value, name)
    if v is None:
        return MISSING
    return str(v) if isinstance(v, int) else format(v, spec)


def _pct(value: Any, name: str) -> str:
    v = _number(value, name)
    return MISSING if v is None else f"{100 * v:.1f}%"


def _success(entry: dict[str, Any] | None, condition: str) -> Any:
    success = (entry or {}).get("success")
    return success.get(condition) if isinstance(success, dict) else None


def _wasted(ledger: dict[str, Any]) -> str:
    """``"85 (failed 65, truncated_tail 20)"``: the total and its non-zero reasons."""
    total = _fmt(ledger.get("wasted"), "ledger.wasted")
    by_reason = ledger.get("wasted_by_reason") or {}
    parts = [f"{r} {_fmt(by_reason[r], f'wasted_by_reason.{r}')}" for r in _WASTE_REASONS if by_reason.get(r)]
    return f"{total} ({', '.join(parts)})" if parts else total


# -------------------------------------------------------------------- markdown
_TABLE_HEAD: Final = (
    "| round | policy version | γ_B | final γ | episodes | takeovers | retained / budget | spent | wasted (by reason) "
    "| ID success | OOD success |",
    "|---|---|---|---|---|---|---|---|---|---|---|",
)


def _round_row(rnd: int, kinds: dict[str, dict[str, Any]]) -> str:
    """One round's row of the table.

    The ``retained / budget`` cell is e.g. ``"1000 / 1000"``, with ``" (truncated 20)"`` appended when
    ``ledger.retained_truncated`` (retained expert actions of the suffix cut at the budget edge, whose stored
    rows never reach success) is > 0, and ``" (truncated —)"`` when the ledger predates that key; a round that ended
    at ``max_episodes`` before its budget filled adds ``" (short: ended at N episodes)"``.
    """
    gate, collect = kinds.get("gate", {}), kinds.get("collect", {})
    evaluation = kinds.get("evaluate")
    version = kinds.get("finetune", evaluation or {}).get("policy_version")
    ledger = collect.get("ledger") or {}
    retained = f"{_fmt(ledger.get('retained'), 'ledger.retained')} / {_fmt(ledger.get('budget'), 'ledger.budget')}"
    cut = ledger.get("retained_truncated")
    if cut is None or _number(cut, "ledger.retained_truncated"):
        retained += f" (truncated {_fmt(cut, 'ledger.retained_truncated')})"
    if collect.get("stopped_by_expert_time") and collect.get("filled") is False:
        retained += " (short: the expert-time budget was spent)"
    elif collect.get("filled") is False:  # the round ended at max_episodes
        retained += f" (short: ended at {_fmt(collect.get('max_episodes'), 'max_episodes')} episodes)"
    cells = [
        str(rnd),
        _fmt(version, "policy_version"),
        _fmt(gate.get("gamma_B"), "gamma_B"),
        _fmt(collect.get("gamma_final"), "gamma_final"),
        _fmt(collect.get("episodes"), "episodes"),
        _fmt(collect.get("takeovers"), "takeovers"),
        MISSING if not ledger else retained,
        _fmt(ledger.get("spent"), "ledger.spent"),
        _wasted(ledger) if ledger else MISSING,
        _pct(_success(evaluation, "id"), "success.id"),
        _pct(_success(evaluation, "ood"), "success.ood"),
    ]
    return "| " + " | ".join(cells) + " |"


def _table(by_round: _ByRound) -> list[str]:
    """The per-round table, a base row first (success only), or a sentence when there is nothing yet."""
    rounds = sorted(r for r in by_round if r is not None)
    base = by_round.get(None, {}).get("evaluate")
    if base is None and not rounds:
        return ["No phase completed yet."]
    lines = list(_TABLE_HEAD)
    if base is not None:
        version = _fmt(base.get("policy_version"), "policy_version")
        success = [_pct(_success(base, c), f"success.{c}") for c in ("id", "ood")]
        lines.append("| " + " | ".join(["base", version, *[MISSING] * 7, *success]) + " |")
    lines += [_round_row(r, by_round[r]) for r in rounds]
    if not rounds:
        lines += ["", "No collection round yet."]
    return lines


def _feedback_lines(log: list[dict[str, Any]]) -> list[str]:
    """Per round: FTA feedback updates by cue, and gamma at the round's reset and after its last update."""
    rounds = sorted({int(e["round"]) for e in log})
    if not rounds:
        return ["No threshold log yet."]
    lines = [
        "| round | updates | advance (+1) | postpone (−1) | keep (0) | γ at reset | γ after last update |",
        "|---|---|---|---|---|---|---|",
    ]
    for rnd in rounds:
        entries = [e for e in log if e["round"] == rnd]
        cues = [int(e["cue"]) for e in entries if e["kind"] == "feedback"]
        resets = [e for e in entries if e["kind"] == "reset"]
        start = _fmt(resets[0]["gamma_after"], "gamma_after") if resets else MISSING
        end = _fmt(entries[-1]["gamma_after"], "gamma_after")
        counts = [str(len(cues)), str(cues.count(1)), str(cues.count(-1)), str(cues.count(0))]
        lines.append("| " + " | ".join([str(rnd), *counts, start, end]) + " |")
    return lines


def _agreement_lines(by_round: _ByRound, log: list[dict[str, Any]]) -> list[str]:
    """Per round: FTA's agreement tolerance, the ID-demo block distances it came from, and agreements at takeover.

    The distances are the frozen policy's max paired L2 to the oracle over Δ-blocks of the ID demos (gate phase's
    ``agreement``); "u at takeover" counts the feedback entries whose paired block was within the tolerance.
    """
    rounds = sorted(r for r, kinds in by_round.items() if r is not None and "gate" in kinds)
    if not rounds:
        return ["No gate constructed yet."]
    lines = [
        "| round | tolerance | ID blocks | ID median | ID 0.9 quantile | ID blocks ≤ 0.05 | u at takeover |",
        "|---|---|---|---|---|---|---|",
    ]
    for rnd in rounds:
        gate = by_round[rnd]["gate"]
        agreement = gate.get("agreement") if isinstance(gate.get("agreement"), dict) else {}
        tolerance = gate.get("fta_tolerance")
        feedback = [e for e in log if e["kind"] == "feedback" and e["round"] == rnd]
        cells = [
            str(rnd),
            tolerance if isinstance(tolerance, str) else _fmt(tolerance, "fta_tolerance"),
            _fmt(agreement.get("blocks"), "agreement.blocks"),
            _fmt(agreement.get("median"), "agreement.median"),
            _fmt(agreement.get("q90"), "agreement.q90"),
            _pct(agreement.get("below_0.05"), "agreement.below_0.05"),
            f"{sum(bool(e['u']) for e in feedback)} / {len(feedback)}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _phase_details(e: dict[str, Any]) -> str:
    """A one-line summary of the known keys of a phase entry (empty for an unknown kind)."""
    kind = e["phase"]
    if kind == "demos":
        return f"{_fmt(e.get('episodes'), 'episodes')} episodes, {_fmt(e.get('steps'), 'steps')} steps"
    if kind == "base" and e.get("adopted_checkpoint"):
        return f"v0: adopted from {e['adopted_checkpoint']} (tensors {e.get('base_weights', MISSING)})"
    if kind in ("base", "finetune"):
        version, steps = _fmt(e.get("policy_version"), "policy_version"), _fmt(e.get("train_steps"), "train_steps")
        return f"v{version}: {steps} train steps, final loss {_fmt(e.get('final_loss'), 'final_loss')}"
    if kind == "gate":
        calib = "/".join(_fmt(e.get(k), k) for k in ("calibration_successes", "calibration_rollouts"))
        return (
            f"γ_B {_fmt(e.get('gamma_B'), 'gamma_B')} from {calib} successful calibration rollouts, "
            f"rank {_fmt(e.get('rank'), 'rank')}, α {_fmt(e.get('alpha'), 'alpha')}"
        )
    if kind == "collect":
        return (
            f"{_fmt(e.get('episodes'), 'episodes')} episodes, {_fmt(e.get('takeovers'), 'takeovers')} takeovers, "
            f"{_fmt(e.get('env_steps'), 'env_steps')} env steps"
        )
    if kind == "evaluate":
        return (
            f"v{_fmt(e.get('policy_version'), 'policy_version')}: ID {_pct(_success(e, 'id'), 'success.id')}, "
            f"OOD {_pct(_success(e, 'ood'), 'success.ood')} over {_fmt(e.get('episodes'), 'episodes')} episodes"
        )
    return ""


def _phase_log(phases: list[dict[str, Any]]) -> list[str]:
    if not phases:
        return ["No phase completed yet."]
    lines = ["| # | phase | round | finished at | seconds | details |", "|---|---|---|---|---|---|"]
    for i, e in enumerate(phases):
        rnd = MISSING if e.get("round") is None else str(e["round"])
        at, seconds = str(e.get("at", MISSING)), _fmt(e.get("seconds"), "seconds", ".1f")
        lines.append(f"| {i} | {e['phase']} | {rnd} | {at} | {seconds} | {_phase_details(e)} |")
    return lines


_PLOT_TITLES: Final = {
    "gamma": "Threshold γ across feedback updates",
    "scores": "Gate score traces (last round)",
    "budget": "Expert-action budget per round",
    "success": "Autonomous success per policy version",
}


def _plot_lines(name: str, written: bool, why_missing: str) -> list[str]:
    title = _PLOT_TITLES[name]
    body = f"![{title}]({PLOTS_DIR}/{name}.png)" if written else f"_No data yet_: {why_missing}."
    return [f"### {title}", "", body, ""]


def _trace_lines(traces: list[_ScoreTrace]) -> list[str]:
    if not traces:
        return []
    lines = [
        f"Committed corrections of round {traces[0].round} shown:",
        "",
        "| episode | γ at start | takeover step | score at takeover |",
        "|---|---|---|---|",
    ]
    for t in traces:
        at = t.scores[t.steps == t.takeover_step]
        score = format(float(at[0]), ".4g") if at.size else MISSING
        lines.append(f"| `{t.key}` | {_fmt(t.threshold, 'threshold')} | {t.takeover_step} | {score} |")
    return lines + [""]


# -------------------------------------------------------------------- plots
def _save(fig: Figure, path: Path) -> None:
    """Render ``fig`` with Agg and write it to ``path`` atomically."""
    FigureCanvasAgg(fig)
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, format="png", dpi=100)
    os.replace(tmp, path)


def _plot_gamma(log: list[dict[str, Any]], path: Path) -> bool:
    """gamma_after (log scale) vs feedback index; each (task, round) a segment from its reset, one colour per round."""
    if not any(e["kind"] == "feedback" for e in log):
        return False
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.subplots()
    n_feedback, segments, resets = 0, {}, []
    for e in log:
        key = (e["task"], int(e["round"]))
        if e["kind"] == "reset":
            resets.append((n_feedback, float(e["gamma_after"]), key[1]))
            segments[key] = ([n_feedback], [float(e["gamma_after"])])
            continue
        n_feedback += 1
        xs, ys = segments.setdefault(key, ([], []))
        xs.append(n_feedback)
        ys.append(float(e["gamma_after"]))
    for (_, rnd), (xs, ys) in segments.items():
        ax.plot(xs, ys, ".-", color=f"C{rnd % 10}", ms=3, lw=1)
    for x, y, rnd in resets:
        ax.axvline(x, color=f"C{rnd % 10}", ls=":", lw=1)
        ax.plot([x], [y], "D", color=f"C{rnd % 10}", label=f"round {rnd} reset (γ_B={y:.3g})")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FormatStrFormatter("%.3g"))
    ax.yaxis.set_minor_formatter(FormatStrFormatter("%.3g"))
    ax.set(xlabel="feedback updates applied (whole campaign)", ylabel="γ after update", title=_PLOT_TITLES["gamma"])
    ax.legend(fontsize="small")
    _save(fig, path)
    return True


def _plot_scores(traces: list[_ScoreTrace], path: Path) -> bool:
    """Small multiples: gate score at query steps, the episode's gamma (dashed) and its takeover step (red)."""
    if not traces:
        return False
    cols = min(3, len(traces))
    rows = math.ceil(len(traces) / cols)
    fig = Figure(figsize=(4 * cols, 3 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, t in zip(axes, traces, strict=False):
        ax.plot(t.steps, t.scores, "o-", ms=3, lw=1, label="gate score")
        if t.threshold is not None:
            ax.axhline(t.threshold, color="k", ls="--", lw=1, label=f"γ={t.threshold:.3g}")
        ax.axvline(t.takeover_step, color="C3", lw=1, label=f"takeover @ {t.takeover_step}")
        ax.set(title=t.key, xlabel="env step", ylabel="score")
        ax.title.set_fontsize("small")
        ax.legend(fontsize="x-small")
    for ax in axes[len(traces) :]:
        ax.set_axis_off()
    fig.suptitle(_PLOT_TITLES["scores"])
    _save(fig, path)
    return True


def _plot_budget(by_round: _ByRound, path: Path) -> bool:
    """Per round: retained expert actions with wasted ones stacked on top by reason; the budget as a black bar."""
    ledgers = {
        r: k["collect"]["ledger"] for r, k in by_round.items() if r is not None and "ledger" in k.get("collect", {})
    }
    if not ledgers:
        return False
    rounds = sorted(ledgers)
    x = np.arange(len(rounds))
    fig = Figure(figsize=(1.5 * len(rounds) + 4, 4), layout="constrained")
    ax = fig.subplots()
    bottom = np.asarray([_number(ledgers[r].get("retained"), "ledger.retained") or 0.0 for r in rounds])
    ax.bar(x, bottom, color="C2", label="retained")
    for reason in _WASTE_REASONS:
        h = np.asarray([_number((ledgers[r].get("wasted_by_reason") or {}).get(reason), reason) or 0 for r in rounds])
        if h.any():
            ax.bar(x, h, bottom=bottom, color=_WASTE_COLOURS[reason], label=f"wasted: {reason}")
            bottom = bottom + h
    budgets = [_number(ledgers[r].get("budget"), "ledger.budget") for r in rounds]
    ax.hlines([b or 0.0 for b in budgets], x - 0.45, x + 0.45, colors="k", lw=2, label="budget B")
    ax.set_xticks(x, [f"round {r}" for r in rounds])
    ax.set(ylabel="expert actions", title=_PLOT_TITLES["budget"])
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    _save(fig, path)
    return True


def _plot_success(by_round: _ByRound, path: Path) -> bool:
    """ID and OOD success (%) of each evaluated policy version; ticks name the round that produced it."""
    evals = {}
    for rnd, kinds in by_round.items():
        e = kinds.get("evaluate")
        if e is not None:
            version = _number(e.get("policy_version", 0 if rnd is None else rnd + 1), "policy_version")
            evals[int(version or 0)] = (rnd, e)
    if not evals:
        return False
    versions = sorted(evals)
    fig = Figure(figsize=(max(4, 1.2 * len(versions) + 2), 4), layout="constrained")
    ax = fig.subplots()
    for condition, marker in (("id", "o"), ("ood", "s")):
        ys = [_number(_success(evals[v][1], condition), f"success.{condition}") for v in versions]
        pts = [(v, 100 * y) for v, y in zip(versions, ys, strict=True) if y is not None]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker=marker, label=condition.upper())
    labels = [f"v{v}\n" + ("base" if evals[v][0] is None else f"after r{evals[v][0]}") for v in versions]
    ax.set_xticks(versions, labels)
    ax.set_xlim(versions[0] - 0.5, versions[-1] + 0.5)
    ax.set_ylim(-5, 105)
    ax.set(xlabel="policy version", ylabel="success (%)", title=_PLOT_TITLES["success"])
    ax.legend(fontsize="small")
    _save(fig, path)
    return True


# -------------------------------------------------------------------- the report
def write_report(run_dir: str | os.PathLike[str]) -> Path:
    """Build ``run_dir/report.md`` and ``run_dir/plots/*.png`` from the run directory; return the report's path."""
    rd = RunDir(run_dir)
    run = rd.root
    if not run.is_dir():
        raise ValueError(f"run_dir={str(run_dir)!r} is not a directory")
    config = _read_config(rd.config)
    phases = read_phases(rd.phases_path)
    by_round = _by_round(phases)
    log = rd.read_threshold_log()
    traces = _score_traces(rd.store)
    plots_dir = rd.plots
    plots_dir.mkdir(exist_ok=True)
    drawers: dict[str, tuple[Callable[[Path], bool], str]] = {
        "gamma": (lambda p: _plot_gamma(log, p), f"no feedback update in {LOG_NAME}"),
        "scores": (lambda p: _plot_scores(traces, p), f"no committed correction in {STORE_DIR}/"),
        "budget": (lambda p: _plot_budget(by_round, p), f"no collect phase in {PHASES_NAME}"),
        "success": (lambda p: _plot_success(by_round, p), f"no evaluate phase in {PHASES_NAME}"),
    }
    sections: list[str] = []
    for name, (draw, why_missing) in drawers.items():
        path = plots_dir / f"{name}.png"
        written = draw(path)
        if not written:
            path.unlink(missing_ok=True)  # a stale plot from an earlier call must not outlive its data
        sections += _plot_lines(name, written, why_missing)
        if name == "scores":
            sections += _trace_lines(traces)
    text = "\n".join([*_header(run, config, by_round, log), *_body(by_round, log, phases, sections)]) + "\n"
    out = rd.report
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    logger.info("wrote %s (%d phases, %d threshold log entries)", out, len(phases), len(log))
    return out


def _header(run: Path, config: dict[str, Any], by_round: _ByRound, log: list[dict[str, Any]]) -> list[str]:
    name = config.get("name", run.name)
    task = config.get("task") or next((str(e["task"]) for e in log), None)
    done = sum(1 for r, kinds in by_round.items() if r is not None and "evaluate" in kinds)
    planned = f" of {config['rounds']}" if "rounds" in config else ""
    lines = [f"# Campaign report: {name}", ""]
    if task is not None:
        lines.append(f"- task: `{task}`")
    lines += [f"- rounds completed (evaluated): {done}{planned}", ""]
    return lines


def _body(by_round: _ByRound, log: list[dict[str, Any]], phases: list[dict[str, Any]], plots: list[str]) -> list[str]:
    return [
        "## Rounds",
        "",
        *_table(by_round),
        "",
        "## FTA feedback",
        "",
        *_feedback_lines(log),
        "",
        "### Agreement tolerance",
        "",
        *_agreement_lines(by_round, log),
        "",
        "## Plots",
        "",
        *plots,
        "## Phase log",
        "",
        *_phase_log(phases),
    ]
