"""The acquisition benchmark's report: ``results/results.md`` and its figures, from the CSVs under ``results/``.

The cells' rows are ``acquisition.csv``; the gate score traces are drawn from a cell's store when it is there and
from ``score_traces.csv`` (written with them) when it is not.

Success of a (task, rule, budget) point pools its seeds: k OOD successes out of n evaluation episodes over all
seeds, with a 95 % Wilson interval. Each seed's policy is a different draw, so the pooled interval understates the
seed-to-seed spread: with two or more seeds a point also shows the standard deviation of its per-seed successes
(``sd``), and the claim checks count on how many seeds one rule beat another (the cells of a seed share its base
checkpoint and evaluation seeds, so they pair). The area under a success-vs-budget curve is the
trapezoid over log2(B), divided by the log2 range: the mean success over the sweep on a log-budget axis.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import binomtest

from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.evaluation.seed_report import DEFAULT_SWITCH_COST, seed_sections
from tdagger_dist.evaluation.takeover_timing import takeover_steps
from tdagger_dist.storage.run_dir import BenchDir

PARTS = ("sweep", "timing", "table")
#: The score traces the report drew, kept so that it can draw them again without the cells' stores.
TRACES_CSV = "score_traces.csv"
TRACE_FIELDS = ("task", "seed", "rule", "budget", "episode", "round", "threshold", "takeover_step", "step", "score")


def read_rows(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """``acquisition.csv`` as dicts with numbers parsed."""
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for key in ("seed", "budget", "retained", "wasted", "episodes", "takeovers", "ood_successes", "ood_episodes"):
            r[key] = int(r[key])
        for key in ("success_ood", "ci_low", "ci_high", "seconds"):
            r[key] = float(r[key])
        r["mean_takeover_step"] = float(r["mean_takeover_step"]) if r["mean_takeover_step"] != "" else math.nan
        r["success_id"] = float(r["success_id"]) if r["success_id"] != "" else math.nan
    return rows


def pooled(rows: list[dict[str, Any]]) -> tuple[float, float, float, int]:
    """(success, ci_low, ci_high, seeds) pooled over ``rows``."""
    k, n = sum(r["ood_successes"] for r in rows), sum(r["ood_episodes"] for r in rows)
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return k / n, float(ci.low), float(ci.high), len(rows)


def seed_sd(rows: list[dict[str, Any]]) -> float:
    """Sample standard deviation of the per-seed OOD successes of a point; NaN below two seeds."""
    if len(rows) < 2:
        return math.nan
    return float(np.std([r["success_ood"] for r in rows], ddof=1))


def paired_wins(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> tuple[int, int]:
    """(seeds on which ``a`` has the higher OOD success than ``b``, seeds both have)."""
    sa, sb = {r["seed"]: r["success_ood"] for r in a}, {r["seed"]: r["success_ood"] for r in b}
    common = sorted(set(sa) & set(sb))
    return sum(sa[s] > sb[s] for s in common), len(common)


def _points(rows: list[dict[str, Any]]) -> dict[tuple[str, str, int], list[dict[str, Any]]]:
    """Rows per (task, rule, budget), one row per seed (a cell in two parts counts once)."""
    out: dict[tuple[str, str, int], dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in rows:
        out[(r["task"], r["rule"], r["budget"])][r["seed"]] = r
    return {k: list(v.values()) for k, v in out.items()}


def curve_area(budgets: list[int], success: list[float]) -> float:
    """Normalised area under success-vs-log2(B); a single budget gives its success."""
    if len(budgets) == 1:
        return float(success[0])
    x = np.log2(np.asarray(budgets, dtype=float))
    return float(np.trapezoid(success, x) / (x[-1] - x[0]))


def _fmt(p: tuple[float, float, float, int], sd: float = math.nan) -> str:
    s, lo, hi, n = p
    spread = f" sd {100 * sd:.0f}" if math.isfinite(sd) else ""
    return f"{100 * s:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]{spread} (n={n})"


def _cell(points: dict, key: tuple[str, str, int]) -> str:
    """A point as ``success [interval] sd (seeds)``, or ``-`` when it was not run."""
    if key not in points:
        return "-"
    return _fmt(pooled(points[key]), seed_sd(points[key]))


def write_bench_report(root: str | os.PathLike[str], *, switch_cost: float = DEFAULT_SWITCH_COST) -> Path:
    """Write ``<root>/results/results.md`` and ``<root>/results/*.png`` from ``<root>/results/acquisition.csv``.

    Without cells (a detection-only bench) the report is the failure-detection section alone. ``switch_cost`` is the
    effort charged per intervention, in expert actions (:mod:`tdagger_dist.evaluation.seed_report`).
    """
    out = Path(root) / "results"
    csv_path = out / "acquisition.csv"
    if not csv_path.exists():
        if not (out / "detection.csv").exists():
            raise ValueError(f"{csv_path} does not exist: no finished cell (and no detection table) to report")
        path = out / "results.md"  # a detection-only bench (``detection_only``)
        path.write_text("\n".join(["# Failure detection (no acquisition cells)", *_detection_section(out)]) + "\n")
        return path
    rows = read_rows(csv_path)
    points = _points(rows)
    rules = list(dict.fromkeys(r["rule"] for r in rows if not r["rule"].startswith("fixed_k")))
    lines = [f"# Acquisition benchmark ({len(rows)} cells)", ""]
    lines += [
        "OOD success in % [95 % Wilson interval over the pooled episodes], sd of the per-seed successes (seeds); "
        "the seed-level statistics (bootstrap over seeds, paired tests) follow Table I and decide the claims."
    ]
    spec_path = out / "table.json"
    spec = json.loads(spec_path.read_text()) if spec_path.exists() else None
    lines += _table_section(rows, points, rules, spec)
    lines += seed_sections(rows, out, switch_cost=switch_cost)
    lines += _sweep_section(rows, points, rules, out)
    lines += _timing_section(rows, points, out)
    lines += _fta_section(rows, points)
    lines += _takeover_section(rows, out)
    lines += _detection_section(out)
    lines += _trace_section(rows, Path(root), out)
    lines += _tasr_section(rows)
    lines += _targets_section(rows, points, rules, spec)
    path = out / "results.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _table_section(rows: list[dict[str, Any]], points: dict, rules: list[str], spec: dict | None) -> list[str]:
    if spec is None:
        return ["", "## Table I", "", "(the sweep has not finished: no Table I budget yet)"]
    budget, tasks = int(spec["budget"]), list(spec["tasks"])
    table = [r for r in rows if r["budget"] == budget and r["task"] in tasks]
    lines = ["", f"## Table I (B = {budget} retained expert actions)", ""]
    lines += ["| task | base | " + " | ".join(rules) + " |", "|---|---|" + "---|" * len(rules)]
    for t in tasks:
        base = [float(r["base_success_ood"]) for r in table if r["task"] == t and r["base_success_ood"] != ""]
        if not base:
            continue
        base_ood = np.mean(base)
        cells = [_cell(points, (t, rule, budget)) for rule in rules]
        lines.append(f"| {t} | {100 * base_ood:.0f} | " + " | ".join(cells) + " |")
    return lines


def _task_panels(path: Path, tasks: list[str], draw: Any, *, xlabel: str, ylabel: str, xlog: bool = False) -> None:
    """One panel per task side by side, ``draw(ax, task)`` filling each; saved as ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    for ax, t in zip(axes[0], tasks, strict=True):
        draw(ax, t)
        if xlog:
            ax.set_xscale("log", base=2)
        ax.set_title(t, fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel(ylabel)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sweep_section(rows: list[dict[str, Any]], points: dict, rules: list[str], out: Path) -> list[str]:
    sweep = [r for r in rows if r["part"] == "sweep"]
    if not sweep:
        return []
    tasks = list(dict.fromkeys(r["task"] for r in sweep))
    budgets = sorted({r["budget"] for r in sweep})
    lines = ["", "## Success against budget (sweep)", "", f"Budgets {budgets}; area = mean success over log2 B.", ""]
    lines += [
        "| task | rule | " + " | ".join(f"B={b}" for b in budgets) + " | area |",
        "|---|---|" + "---|" * (len(budgets) + 1),
    ]

    def draw(ax: Any, t: str) -> None:
        for rule in rules:
            have = [b for b in budgets if (t, rule, b) in points]
            if not have:
                continue
            ps = [pooled(points[(t, rule, b)]) for b in have]
            s = [p[0] for p in ps]
            area = curve_area(have, s)
            cells = [_cell(points, (t, rule, b)) for b in budgets]
            lines.append(f"| {t} | {rule} | " + " | ".join(cells) + f" | {100 * area:.1f} |")
            ax.errorbar(have, s, yerr=[[p[0] - p[1] for p in ps], [p[2] - p[0] for p in ps]], marker="o", capsize=2,
                        label=f"{rule} ({100 * area:.0f})")  # fmt: skip

    _task_panels(out / "success_vs_budget.png", tasks, draw, xlabel="retained expert actions B",
                 ylabel="OOD success", xlog=True)  # fmt: skip
    return [*lines, "", "![success vs budget](success_vs_budget.png)"]


def _timing_section(rows: list[dict[str, Any]], points: dict, out: Path) -> list[str]:
    timing = [r for r in rows if r["rule"].startswith("fixed_k")]
    if not timing:
        return []
    tasks = list(dict.fromkeys(r["task"] for r in timing))
    budget = timing[0]["budget"]
    ks = sorted({int(r["rule"][len("fixed_k") :]) for r in timing})

    def key(t: str, k: int) -> tuple[str, str, Any] | None:
        # takeover at step 0 of every OOD episode is Offline BC: its cell is the k = 0 point unless one was run
        for rule in (f"fixed_k{k}", "offline_bc") if k == 0 else (f"fixed_k{k}",):
            if (t, rule, budget) in points:
                return (t, rule, budget)
        return None

    if 0 not in ks and any(key(t, 0) for t in tasks):
        ks = [0, *ks]
    lines = ["", f"## Timing study (fixed takeover step k, B = {budget})", ""]
    if 0 in ks and not any(r["rule"] == "fixed_k0" for r in timing):
        lines += ["k = 0 is the Offline-BC cell (takeover at step 0 of every OOD episode).", ""]
    lines += ["| task | " + " | ".join(f"k={k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4))
    for t in tasks:
        cells = {k: key(t, k) for k in ks}
        ps = {k: pooled(points[c]) for k, c in cells.items() if c is not None}
        row = [_cell(points, c) if c is not None else "–" for c in cells.values()]
        lines.append(f"| {t} | " + " | ".join(row) + " |")
        ax.plot(list(ps), [p[0] for p in ps.values()], marker="o", label=t)
    ax.set_xlabel("takeover step k")
    ax.set_ylabel("OOD success")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "timing.png", dpi=110)
    plt.close(fig)
    return [*lines, "", "![timing](timing.png)"]


def _fta_section(rows: list[dict[str, Any]], points: dict) -> list[str]:
    names = [n for n in ("timely_no_fta", "timely", "timely_ref_tol") if any(r["rule"] == n for r in rows)]
    if len(names) < 2:
        return []
    lines = ["", "## FTA ablation (per task and budget: success, mean takeover step)", ""]
    lines += ["| task | B | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    keys = sorted({(r["task"], r["budget"]) for r in rows if r["rule"] in names})
    for t, b in keys:
        cells = []
        for n in names:
            pts = points.get((t, n, b))
            if pts is None:
                cells.append("-")
                continue
            step = np.nanmean([r["mean_takeover_step"] for r in pts]) if pts else math.nan
            cells.append(f"{100 * pooled(pts)[0]:.0f} %, step {step:.1f}")
        lines.append(f"| {t} | {b} | " + " | ".join(cells) + " |")
    return lines


def _takeover_section(rows: list[dict[str, Any]], out: Path) -> list[str]:
    by_rule: dict[str, list[float]] = defaultdict(list)
    for r in rows:
        by_rule[r["rule"]].extend(takeover_steps(r))
    by_rule = {k: v for k, v in by_rule.items() if v}
    if not by_rule:
        return []
    lines = ["", "## Takeover step per rule (every retained correction of every cell)", ""]
    lines += ["| rule | corrections | mean | q10 | median | q90 |", "|---|---|---|---|---|---|"]
    for rule, v in by_rule.items():
        q10, q50, q90 = np.quantile(v, [0.1, 0.5, 0.9])
        lines.append(f"| {rule} | {len(v)} | {np.mean(v):.1f} | {q10:.0f} | {q50:.0f} | {q90:.0f} |")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(by_rule)), 3.4))
    ax.boxplot(list(by_rule.values()), tick_labels=list(by_rule))
    ax.set_ylabel("takeover step")
    ax.tick_params(axis="x", labelrotation=45, labelsize=7)
    fig.tight_layout()
    fig.savefig(out / "takeover_steps.png", dpi=110)
    plt.close(fig)
    return [*lines, "", "![takeover steps](takeover_steps.png)"]


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _detection_section(out: Path) -> list[str]:
    """AUPRC per monitor and task (mean over seeds, with the reference rows), and AUPRC against the window W."""
    det = _read_csv(out / "detection.csv")
    if not det:
        return []
    tasks = list(dict.fromkeys(r["task"] for r in det))
    names = list(dict.fromkeys(r["monitor"] for r in det if r["kind"] in ("monitor", "gate", "reference")))
    lines = ["", "## Failure detection (pi_0 of each setting; AUPRC, mean over seeds [min, max])", ""]
    lines += ["Failure is the positive class; each rollout's score is its maximum over the first W queries (W before "
              "the earliest ID success); `length_only`, `is_ood` and `random` are the reference rows.", ""]  # fmt: skip
    lines += ["| monitor | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for name in names:
        cells = []
        for t in tasks:
            v = [float(r["auprc"]) for r in det if r["task"] == t and r["monitor"] == name and r["auprc"] != ""]
            cells.append(f"{np.mean(v):.2f} [{min(v):.2f}, {max(v):.2f}]" if v else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    chance = [f"{t}: {np.mean([float(r['chance']) for r in det if r['task'] == t and r['chance'] != '']):.2f}"
              for t in tasks if any(r["task"] == t and r["chance"] != "" for r in det)]  # fmt: skip
    if chance:
        lines += ["", "Chance (share of failed rollouts): " + ", ".join(chance) + "."]
    lines += ["", *_detection_claims(det, tasks), *_within_ood_section(det, tasks, names), *_onset_section(det, tasks)]
    lines += _alarm_section(det, tasks)
    windows = sorted({(r["task"], r["seed"], r["window"]) for r in det})
    lines += ["", "Windows W (task, seed, W): " + ", ".join(f"{t} s{s} {w}" for t, s, w in windows) + "."]
    skipped = sorted({(r["task"], r["seed"], r["monitor"], r["note"]) for r in det if r["kind"] == "skipped"})
    lines += [f"- skipped on {t} s{s}: {m} ({n})" for t, s, m, n in skipped]
    lines += _pr_curves(out, tasks)
    curves = _read_csv(out / "auprc_vs_window.csv")
    if curves:

        def draw(ax: Any, t: str) -> None:
            for name in dict.fromkeys(r["monitor"] for r in curves if r["task"] == t):
                by_w: dict[int, list[float]] = defaultdict(list)
                for r in curves:
                    if r["task"] == t and r["monitor"] == name:
                        by_w[int(r["window"])].append(float(r["auprc"]))
                ws = sorted(by_w)
                ax.plot(ws, [np.mean(by_w[w]) for w in ws], label=name)
            for _, _seed, w in (x for x in windows if x[0] == t):
                ax.axvline(int(w), color="grey", lw=0.6, ls=":")

        _task_panels(out / "auprc_vs_window.png", tasks, draw, xlabel="window W (queries)",
                     ylabel="AUPRC (mean over seeds)")  # fmt: skip
        lines += ["", "![AUPRC against W](auprc_vs_window.png)"]
    return lines


def _pr_curves(out: Path, tasks: list[str]) -> list[str]:
    """``pr_curves.png``: precision-recall of every score per task (rollouts of all seeds pooled)."""
    from sklearn.metrics import precision_recall_curve

    scores = _read_csv(out / "scores.csv")
    if not scores:
        return []

    def draw(ax: Any, t: str) -> None:
        for name in dict.fromkeys(r["monitor"] for r in scores if r["task"] == t):
            sel = [r for r in scores if r["task"] == t and r["monitor"] == name]
            failed = np.asarray([r["success"] != "True" for r in sel])
            if failed.all() or not failed.any():
                continue
            precision, recall, _ = precision_recall_curve(failed, [float(r["score"]) for r in sel])
            ax.step(recall, precision, where="post", label=name, lw=1)

    _task_panels(out / "pr_curves.png", tasks, draw, xlabel="recall (failures)", ylabel="precision")
    return ["", "![precision-recall per monitor](pr_curves.png)"]


def _within_ood_section(det: list[dict[str, str]], tasks: list[str], names: list[str]) -> list[str]:
    """AUROC among OOD rollouts alone and the seeds' bootstrap intervals (tables with those columns only)."""
    if not any(r.get("auroc_ood", "") != "" for r in det):
        return []
    lines = ["", "### Failure within OOD, and intervals (mean over seeds)", ""]
    lines += ["AUROC among the OOD rollouts alone: does the score rank OOD failures above OOD successes (0.5: it "
              "only tells OOD from ID)? AUPRC with the mean of the seeds' 95 % bootstrap intervals over rollouts "
              "(per seed in `detection.csv`). The window and every threshold come from half of the successful ID "
              "rollouts, which are not scored.", ""]  # fmt: skip
    lines += ["| monitor | " + " | ".join(f"{t}: AUROC within OOD | AUPRC [95 % CI]" for t in tasks) + " |",
              "|---|" + "---|---|" * len(tasks)]  # fmt: skip
    for name in names:
        cells = []
        for t in tasks:
            sel = [r for r in det if r["task"] == t and r["monitor"] == name and r.get("auroc_ood", "") != ""]
            ood = f"{np.mean([float(r['auroc_ood']) for r in sel]):.2f}" if sel else "-"
            ci = [r for r in det if r["task"] == t and r["monitor"] == name and r.get("auprc_lo", "") != ""]
            m = {k: np.mean([float(r[k]) for r in ci]) for k in ("auprc", "auprc_lo", "auprc_hi")} if ci else {}
            auprc = f"{m['auprc']:.2f} [{m['auprc_lo']:.2f}, {m['auprc_hi']:.2f}]" if ci else "-"
            cells += [ood, auprc]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _onset_section(det: list[dict[str, str]], tasks: list[str]) -> list[str]:
    """AUPRC / AUROC of the window anchored at the trigger stage (stage-triggered variants, tables with the columns)."""
    rows = [r for r in det if r.get("auprc_onset", "") != ""]
    late = [t for t in tasks if any(r["task"] == t for r in rows)]
    if not late:
        return []
    lines = ["", "### Stage-triggered variants: the window anchored at the trigger stage (mean over seeds)", ""]
    lines += ["A window of W queries from the episode's start ends before the earliest ID success and sees few "
              "queries after a stage-triggered shift; here it starts where the trigger's stage (e.g. the grasp) is "
              "first reached, in ID and OOD rollouts alike (in OOD the shift follows within its delay). Rollouts "
              "that never reach the stage are left out (n).", ""]  # fmt: skip
    lines += ["| monitor | " + " | ".join(f"{t}: AUPRC from start | AUPRC anchored | AUROC anchored | n" for t in late)
              + " |", "|---|" + "---|---|---|---|" * len(late)]  # fmt: skip
    for name in dict.fromkeys(r["monitor"] for r in rows):
        cells = []
        for t in late:
            sel = [r for r in rows if r["task"] == t and r["monitor"] == name]
            if not sel:
                cells += ["-"] * 4
                continue
            cells += [f"{np.mean([float(r[k]) for r in sel]):.2f}" for k in ("auprc", "auprc_onset", "auroc_onset")]
            cells.append(f"{np.mean([float(r['n_onset']) for r in sel]):.0f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _alarm_section(det: list[dict[str, str]], tasks: list[str]) -> list[str]:
    """False alarms on successful ID rollouts at each threshold, and delays after a stage-triggered shift."""
    rows = [r for r in det if r["kind"] in ("monitor", "gate") and r.get("threshold", "") != ""]
    if not rows:
        return []

    def mean(key: str, sel: list[dict[str, str]]) -> str:
        v = [float(r[key]) for r in sel if r.get(key, "") != ""]
        return f"{np.mean(v):.2f}" if v else "-"

    lines = ["", "### Alarms at the calibrated threshold (mean over seeds)", ""]
    lines += [
        "`gate_bridge_pca` is the campaign's gate at γ_B, calibrated on seeds held out from these rollouts: its ID "
        "false-alarm rate is out of sample (compare α). "
        + (
            "The monitors' thresholds are calibrated on the held-out half of the ID successes, on their queries "
            "before success (the kind of rollout γ_B is calibrated on), so their rates are out of sample too. "
            if any(r.get("n_calibration", "") != "" for r in rows)
            else "The monitors' thresholds are calibrated on these ID rollouts (in sample). "
        )
        + "Delay: env steps from a stage-triggered shift to the first alarm.",
        "",
    ]
    lines += ["| task | monitor | ID false alarms | shifted rollouts | detected | mean delay | alarms before shift |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for t in tasks:
        for name in dict.fromkeys(r["monitor"] for r in rows if r["task"] == t):
            sel = [r for r in rows if r["task"] == t and r["monitor"] == name]
            onset = sum(int(r["onset_rollouts"] or 0) for r in sel)
            found = sum(int(r["detected_after_onset"] or 0) for r in sel)
            shift = (f"{onset} | {found} | {mean('mean_delay', sel)} | {mean('false_alarms_before_onset', sel)}"
                     if onset else "- | - | - | -")  # fmt: skip
            lines.append(f"| {t} | {name} | {mean('id_false_alarms', sel)} | {shift} |")
    return lines


def _detection_claims(det: list[dict[str, str]], tasks: list[str]) -> list[str]:
    """The paper's detection claim per task: Bridge-PCA AUPRC >= 0.9, best or tied, above the reference rows."""
    out = []
    for t in tasks:
        mean = {}
        for r in det:
            if r["task"] == t and r["auprc"] != "":
                mean.setdefault(r["monitor"], []).append(float(r["auprc"]))
        mean = {k: float(np.mean(v)) for k, v in mean.items()}
        if "bridge_pca" not in mean:
            continue
        monitors = {k: v for k, v in mean.items() if k not in ("length_only", "is_ood", "random")}
        best = max(monitors.values())
        bp = mean["bridge_pca"]
        refs = ", ".join(f"{k} {mean[k]:.2f}" for k in ("length_only", "is_ood") if k in mean)
        top = max(monitors, key=lambda k: monitors[k])
        rank = "best or tied" if bp >= best - 1e-9 else f"below the best ({top} {best:.2f})"
        out.append(
            f"- {t}: Bridge-PCA AUPRC {bp:.2f} ({'>=' if bp >= 0.9 else '<'} 0.9), {rank}; reference rows {refs}."
        )
    return out


def _trace_section(rows: list[dict[str, Any]], root: Path, out: Path) -> list[str]:
    """``score_traces_<task>.png``: gate scores of a few committed corrections with gamma and the takeover step.

    Per sweep task, the cell of the first timely rule at its largest budget, lowest seed. The traces drawn are kept
    in ``score_traces.csv``, so a cell whose store is gone (restored from an archive, ``campaign.archive``) is
    drawn from that file; only when neither exists does the pick fall back to a cell that has its store.
    """
    from tdagger_dist.evaluation.report import _plot_scores, _score_traces

    def stored(row: dict[str, Any]) -> Path | None:
        store = BenchDir(root).cell(row["task"], row["seed"], row["rule"], row["budget"]).store
        return store if store.is_dir() else None

    kept = read_traces(out / TRACES_CSV)
    lines = ["", "## Gate score traces", ""]
    drawn, written = [], {}
    for t in dict.fromkeys(r["task"] for r in rows if r["part"] == "sweep"):
        cands = [r for r in rows if r["task"] == t and r["part"] == "sweep" and r["rule"].startswith("timely")]
        if not cands:
            continue
        pick = _trace_pick(cands)
        if stored(pick) is None and cell_key(pick) in kept:
            traces = kept[cell_key(pick)]
        else:
            if stored(pick) is None:
                with_store = [r for r in cands if stored(r) is not None]
                if not with_store:
                    continue
                pick = _trace_pick(with_store)
            # scores are whole in committed and truncated corrections
            traces = _score_traces(stored(pick), limit=6, statuses=("committed", "truncated"))
        name = f"score_traces_{t}.png"
        if _plot_scores(traces, out / name):
            written[cell_key(pick)] = traces
            drawn.append(f"{t}: {pick['rule']}, B = {pick['budget']}, seed {pick['seed']}")
            lines.append(f"![score traces {t}]({name})")
    write_traces(out / TRACES_CSV, written)
    if not drawn:
        return []
    return lines[:3] + ["Committed corrections of " + "; ".join(drawn) + " (γ dashed, takeover red).", ""] + lines[3:]


def _trace_pick(cands: list[dict[str, Any]]) -> dict[str, Any]:
    """The cell a task's score traces come from: the largest budget, then the lowest seed, then the rule name."""
    top = max(int(r["budget"]) for r in cands)
    return min((r for r in cands if int(r["budget"]) == top), key=lambda r: (int(r["seed"]), r["rule"]))


def cell_key(row: dict[str, Any]) -> tuple[str, int, str, int]:
    """A bench cell's identity in any of its tables: (task, seed, rule, budget)."""
    return (row["task"], int(row["seed"]), row["rule"], int(row["budget"]))


def read_traces(path: Path) -> dict[tuple[str, int, str, int], list[Any]]:
    """``score_traces.csv`` by cell (task, seed, rule, budget): its corrections' traces, in file order."""
    from tdagger_dist.evaluation.report import _ScoreTrace

    if not path.is_file():
        return {}
    by_episode: dict[tuple[tuple[str, int, str, int], str], list[dict[str, str]]] = {}
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            by_episode.setdefault((cell_key(r), r["episode"]), []).append(r)
    out: dict[tuple[str, int, str, int], list[Any]] = defaultdict(list)
    for (cell, key), steps in by_episode.items():
        first = steps[0]
        out[cell].append(
            _ScoreTrace(
                key=key,
                round=int(first["round"]),
                steps=np.asarray([int(r["step"]) for r in steps]),
                scores=np.asarray([float(r["score"]) for r in steps], dtype=np.float32),
                threshold=float(first["threshold"]) if first["threshold"] != "" else None,
                takeover_step=int(first["takeover_step"]),
            )
        )
    return dict(out)


def write_traces(path: Path, traces: dict[tuple[str, int, str, int], list[Any]]) -> None:
    """``score_traces.csv``: one row per scored query of each drawn correction."""
    out = []
    for (task, seed, rule, budget), cell in traces.items():
        for t in cell:
            head = {"task": task, "seed": seed, "rule": rule, "budget": budget, "episode": t.key, "round": t.round}
            head |= {"threshold": "" if t.threshold is None else float(t.threshold), "takeover_step": t.takeover_step}
            out += [head | {"step": s, "score": v} for s, v in zip(t.steps.tolist(), t.scores.tolist(), strict=True)]
    write_rows(path, TRACE_FIELDS, out)


def _tasr_section(rows: list[dict[str, Any]]) -> list[str]:
    """TASR per rule (mean over cells) and its Spearman rank correlation with OOD success per (task, budget)."""
    from scipy.stats import spearmanr

    have = [r for r in rows if str(r.get("tasr", "")) not in ("", "nan")]
    if not have:
        return []
    lines = ["", "## TASR (share of retained expert actions in the shift's target interval)", ""]
    lines += ["| rule | cells | mean TASR | min | max |", "|---|---|---|---|---|"]
    for rule in dict.fromkeys(r["rule"] for r in have):
        v = [float(r["tasr"]) for r in have if r["rule"] == rule]
        lines.append(f"| {rule} | {len(v)} | {np.mean(v):.3f} | {min(v):.3f} | {max(v):.3f} |")
    lines += ["", "Spearman(TASR, OOD success) over the rules of each setting (task, seed, budget):", ""]
    lines += ["| task | seed | B | cells | rho | p |", "|---|---|---|---|---|---|"]
    positive = total = 0
    for key in sorted({(r["task"], r["seed"], r["budget"]) for r in have}):
        pts = [r for r in have if (r["task"], r["seed"], r["budget"]) == key]
        if len(pts) < 3:
            continue
        x, y = [float(r["tasr"]) for r in pts], [r["success_ood"] for r in pts]
        if len(set(x)) < 2 or len(set(y)) < 2:  # a constant side: no rank correlation is defined
            lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {len(pts)} | – (constant) | – |")
            continue
        res = spearmanr(x, y)
        rho, p = float(res.statistic), float(res.pvalue)
        total += 1
        positive += bool(rho > 0)
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {len(pts)} | {rho:.2f} | {p:.2f} |")
    if total:
        lines += ["", f"TASR positively rank-correlated with success in {positive} of {total} settings."]
    return lines


def _targets_section(rows: list[dict[str, Any]], points: dict, rules: list[str], spec: dict | None) -> list[str]:
    """The paper's claims as checks on the numbers: what holds, what does not, and on how many tasks."""
    lines = ["", "## The paper's claims on these numbers", ""]
    if spec is not None and "timely" in rules:
        budget = int(spec["budget"])
        for other in ("offline_bc", "hg_dagger"):
            tasks = [t for t in spec["tasks"] if (t, "timely", budget) in points and (t, other, budget) in points]
            if not tasks:
                continue
            above = [
                t for t in tasks if pooled(points[(t, "timely", budget)])[0] > pooled(points[(t, other, budget)])[0]
            ]
            apart = [
                t for t in above if pooled(points[(t, "timely", budget)])[1] > pooled(points[(t, other, budget)])[2]
            ]
            wins = [paired_wins(points[(t, "timely", budget)], points[(t, other, budget)]) for t in tasks]
            lines.append(
                f"- TimelyDAgger above {other} at B = {budget}: on {len(above)} of {len(tasks)} tasks, with intervals "
                f"that do not overlap on {len(apart)}"
                + (f" ({', '.join(apart)})" if apart else "")
                + f"; higher on {sum(w for w, _ in wins)} of {sum(n for _, n in wins)} (task, seed) pairs."
            )
    sweep = [r for r in rows if r["part"] == "sweep"]
    for t in dict.fromkeys(r["task"] for r in sweep):
        budgets = sorted({r["budget"] for r in sweep if r["task"] == t})
        areas = {
            rule: curve_area(budgets, [pooled(points[(t, rule, b)])[0] for b in budgets])
            for rule in rules
            if all((t, rule, b) in points for b in budgets)
        }
        if len(areas) > 1:
            best = max(areas, key=lambda k: areas[k])
            lines.append(f"- Largest area under success-vs-budget on {t}: {best} ({100 * areas[best]:.1f}).")
    timing = [r for r in rows if r["rule"].startswith("fixed_k")]
    for t in dict.fromkeys(r["task"] for r in timing):
        budget = next(r["budget"] for r in timing if r["task"] == t)
        ks = sorted({int(r["rule"][len("fixed_k") :]) for r in timing if r["task"] == t})
        curve = {k: pooled(points[(t, f"fixed_k{k}", budget)])[0] for k in ks}
        if 0 not in curve and (t, "offline_bc", budget) in points:
            curve = {0: pooled(points[(t, "offline_bc", budget)])[0], **curve}
        best = max(curve, key=lambda k: curve[k])
        shape = ", ".join(f"k={k}: {100 * v:.0f}" for k, v in curve.items())
        lines.append(f"- Timing on {t}: best fixed takeover step k = {best} ({shape}).")
    static = {r["task"] for r in rows if r["kind"] == "static"}
    pairs = [
        (np.nanmean([r["mean_takeover_step"] for r in points[(t, "timely", b)]]),
         np.nanmean([r["mean_takeover_step"] for r in points[(t, "timely_no_fta", b)]]))
        for (t, rule, b) in points
        if rule == "timely" and t in static and (t, "timely_no_fta", b) in points
    ]  # fmt: skip
    pairs = [(a, b) for a, b in pairs if np.isfinite(a) and np.isfinite(b)]
    if pairs:
        later = sum(a > b for a, b in pairs)
        mean = float(np.mean([a - b for a, b in pairs]))
        lines.append(
            f"- FTA moves takeovers later than the gate alone on static shifts: on {later} of {len(pairs)} "
            f"(task, budget) points; mean shift {mean:+.1f} steps."
        )
    return lines if len(lines) > 3 else []
