"""The bench report's seed-level sections: per-seed values, paired tests, identical cells, the expert's effort.

Per-seed values come with bootstrap intervals (docs/design.md §6).

The seed is the unit of replication (:mod:`tdagger_dist.evaluation.stats`); the pooled Wilson interval of the other
sections stays as a secondary figure. Two cells of one (task, seed, budget) whose outcome columns are all equal
(e.g. ``timely`` and ``timely_no_fta`` wherever FTA changed nothing) are one result: they are flagged, and a paired
comparison of two rules identical on every seed says so instead of testing.

The expert's effort of a cell is ``spent + c * interventions``: every expert action it spent (retained + wasted) and
a cost ``c`` per takeover for the context switch a person pays to pick up a robot. ``c`` defaults to 10 expert
actions. That is a choice, not a measurement: ThriftyDAgger (Hoque et al., CoRL 2021) bounds the number of switches
to the human and Fleet-DAgger (Hoque et al., CoRL 2022) charges human time per assignment, but neither states a cost
in actions, so the report shows success against effort beside success against the retained budget.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import binomtest, false_discovery_control

from tdagger_dist.evaluation.stats import ALPHA, PairedResult, paired_test, seed_mean_ci

#: Context-switch cost per intervention, in expert actions (a choice, see the module docstring).
DEFAULT_SWITCH_COST = 10.0
#: The comparisons that matter, (a, b) read "a against b"; pairs with a rule the bench did not run are skipped.
PAIRS = (
    ("timely", "offline_bc"),
    ("timely", "hg_dagger"),
    ("timely", "timely_no_fta"),
    ("timely_t", "offline_bc"),
    ("timely_t", "hg_dagger"),
    ("timely_t", "timely_no_fta"),
    ("timely_t", "timely"),
)
#: The rules the matched-effort table sets against Offline BC, and how close two mean efforts must be (relative).
MATCHED_RULES = ("timely_no_fta", "timely", "timely_t")
MATCH_TOLERANCE = 0.1
#: The columns that make a cell's result; two cells equal in all of them are one result.
OUTCOME = ("retained", "wasted", "episodes", "takeovers", "takeover_steps", "ood_successes", "ood_episodes",
           "success_id", "tasr")  # fmt: skip

Cells = dict[tuple[str, str, int], dict[int, dict[str, Any]]]


def cells_by_point(rows: list[dict[str, Any]]) -> Cells:
    """(task, rule, budget) -> seed -> row; the timing study's fixed-step rules are left out."""
    out: Cells = defaultdict(dict)
    for r in rows:
        if not r["rule"].startswith("fixed_k"):
            out[(r["task"], r["rule"], r["budget"])][r["seed"]] = r
    return dict(out)


def effort(row: dict[str, Any], switch_cost: float = DEFAULT_SWITCH_COST) -> float:
    """Expert actions spent (retained + wasted) plus ``switch_cost`` per intervention."""
    return float(row["retained"] + row["wasted"] + switch_cost * row["takeovers"])


def identical_cells(cells: Cells) -> dict[tuple[str, int, str, int], str]:
    """(task, seed, rule, budget) -> the earlier rule (in row order) whose cell it equals in every outcome column."""
    seen: dict[tuple[str, int, int, tuple[Any, ...]], str] = {}
    same: dict[tuple[str, int, str, int], str] = {}
    for (task, rule, budget), by_seed in cells.items():
        for seed, r in by_seed.items():
            key = (task, seed, budget, tuple(str(r.get(c, "")) for c in OUTCOME))
            if key in seen:
                same[(task, seed, rule, budget)] = seen[key]
            else:
                seen[key] = rule
    return same


def _success(cells: Cells, key: tuple[str, str, int]) -> dict[int, float]:
    return {s: float(r["success_ood"]) for s, r in cells[key].items()}


def _pct(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{100 * x:.0f}"


def _p(x: float) -> str:
    return "–" if not np.isfinite(x) else (f"{x:.3f}" if x >= 0.001 else "< 0.001")


def _interval(lo: float, hi: float) -> str:
    """`` [+3, +21]`` in points, or nothing when there is no interval (one seed)."""
    return f" [{100 * lo:+.0f}, {100 * hi:+.0f}]" if np.isfinite(lo) and np.isfinite(hi) else ""


def _p_is(x: float, name: str = "p") -> str:
    """``p = 0.012`` or ``p < 0.001`` (``name`` instead of p, e.g. q)."""
    return f"{name} < 0.001" if np.isfinite(x) and x < 0.001 else f"{name} = {_p(x)}"


def seed_sections(rows: list[dict[str, Any]], out: Path, *, switch_cost: float = DEFAULT_SWITCH_COST) -> list[str]:
    """Seed-level statistics, paired tests, verdicts, effort (and paired_differences.png, success_vs_effort.png)."""
    cells = cells_by_point(rows)
    if not cells:
        return []
    same = identical_cells(cells)
    lines = ["", "## Seed-level statistics (the seed is the unit)", ""]
    lines += [
        "Per-seed OOD success in %, their mean with a 95 % percentile bootstrap-over-seeds interval, and the pooled "
        "Wilson interval (secondary: it treats every episode as independent). `≡ r` marks a cell identical to rule "
        "r's cell of the same seed and budget in every outcome column (one result, counted once).",
        "",
        "| task | rule | B | per seed | mean [bootstrap 95 %] | pooled [Wilson] |",
        "|---|---|---|---|---|---|",
    ]
    for (task, rule, budget), by_seed in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][2])):
        per = " / ".join(
            f"s{s} {_pct(r['success_ood'])}" + (f" ≡ {same[(task, s, rule, budget)]}" if (task, s, rule, budget) in same
                                                 else "")
            for s, r in sorted(by_seed.items())
        )  # fmt: skip
        m = seed_mean_ci([r["success_ood"] for r in by_seed.values()])
        k = sum(r["ood_successes"] for r in by_seed.values())
        n = sum(r["ood_episodes"] for r in by_seed.values())
        ci = binomtest(k, n).proportion_ci(method="wilson")
        lines.append(
            f"| {task} | {rule} | {budget} | {per} | {_pct(m.mean)} [{_pct(m.low)}, {_pct(m.high)}] (n={m.n}) | "
            f"{_pct(k / n)} [{_pct(ci.low)}, {_pct(ci.high)}] |"
        )
    lines += ["", f"Identical cells: {len(same)} (each counted once above and in the tests below)."]
    q = adjusted_p(cells, same)
    lines += _paired_section(cells, same, q, out)
    lines += _verdicts(cells, same, q)
    lines += _effort_section(cells, out, switch_cost)
    return lines


def _comparisons(cells: Cells) -> list[tuple[str, int, str, str]]:
    tasks = list(dict.fromkeys(t for t, _, _ in cells))
    budgets = sorted({b for _, _, b in cells})
    return [(t, b, a, o) for t in tasks for b in budgets for a, o in PAIRS if (t, a, b) in cells and (t, o, b) in cells]


def _identical_on_every_seed(cells: Cells, same: dict, t: str, b: int, a: str, o: str) -> bool:
    seeds = set(cells[(t, a, b)]) & set(cells[(t, o, b)])
    return bool(seeds) and all(same.get((t, s, a, b)) == o or same.get((t, s, o, b)) == a for s in seeds)


def _verdict(res: PairedResult, a: str, o: str, q: float = math.nan) -> str:
    if res.n < 2:
        return "one seed: no test"
    if not res.decides:
        return f"{res.n} seeds: too few to decide"
    winner = a if res.win else o if res.loss else None
    if winner is None:
        return f"no difference detectable (MDD {_pct(res.mdd)})"
    if math.isfinite(q) and q >= ALPHA:
        return f"{winner} wins at p < 0.05, not after BH (q = {_p(q)})"
    return f"{winner} wins"


def adjusted_p(cells: Cells, same: dict) -> dict[tuple[str, int, str, str], float]:
    """Benjamini-Hochberg q of every tested comparison, over the comparisons of its task (``scipy.stats``).

    A variant's comparisons are one family: with 14 of them about 0.7 come out p < 0.05 when no rule differs.
    Identical-cell comparisons and those without a p-value are not tested, so not in the family.
    """
    tested: dict[str, list[tuple[tuple[str, int, str, str], float]]] = defaultdict(list)
    for t, b, a, o in _comparisons(cells):
        if _identical_on_every_seed(cells, same, t, b, a, o):
            continue
        res = paired_test(_success(cells, (t, a, b)), _success(cells, (t, o, b)))
        if res.decides and math.isfinite(res.p_t):
            tested[t].append(((t, b, a, o), res.p_t))
    q: dict[tuple[str, int, str, str], float] = {}
    for family in tested.values():
        adjusted = false_discovery_control([p for _, p in family], method="bh")
        q.update({key: float(v) for (key, _), v in zip(family, adjusted, strict=True)})
    return q


def _paired_section(cells: Cells, same: dict, q: dict, out: Path) -> list[str]:
    comps = _comparisons(cells)
    if not comps:
        return []
    lines = ["", "### Paired tests over seeds (a against b)", ""]
    lines += [
        "Primary: paired t-test over the seeds both rules have (two-sided); Wilcoxon signed-rank beside it (exact; it "
        "cannot reach p < 0.05 below 6 seeds). a − b is the mean paired difference with the paired t's 95 % interval "
        "(it excludes 0 exactly when p < 0.05). MDD = the smallest true difference in points the design detects with "
        "power 0.8 at α = 0.05, from the observed spread of the paired differences. A win needs p < 0.05. q = the "
        "paired t's p adjusted by "
        "Benjamini-Hochberg over the variant's tested comparisons (one family: at α = 0.05 one in twenty comparisons "
        "of equal rules comes out p < 0.05); a win with q ≥ 0.05 says so.",
        "",
        "| task | B | a | b | seeds | a − b (points) [95 %] | p (paired t) | q (BH) | p (Wilcoxon) | "
        "MDD (points) | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    forest: list[tuple[str, str, float, float, float, bool]] = []
    for t, b, a, o in comps:
        if _identical_on_every_seed(cells, same, t, b, a, o):
            n = len(set(cells[(t, a, b)]) & set(cells[(t, o, b)]))
            lines.append(f"| {t} | {b} | {a} | {o} | {n} | 0 | – | – | – | – | identical cells |")
            continue
        res = paired_test(_success(cells, (t, a, b)), _success(cells, (t, o, b)))
        qv = q.get((t, b, a, o), math.nan)
        lines.append(
            f"| {t} | {b} | {a} | {o} | {res.n} | {100 * res.diff:+.1f}{_interval(res.low, res.high)} | "
            f"{_p(res.p_t)} | {_p(qv)} | {_p(res.p_wilcoxon)} | {_pct(res.mdd)} | {_verdict(res, a, o, qv)} |"
        )
        if res.decides:
            forest.append((t, f"{a} − {o}, B = {b}", res.diff, res.low, res.high, qv < ALPHA))
    if forest:
        _plot_differences(out / "paired_differences.png", forest)
        lines += ["", "![paired differences over seeds](paired_differences.png)"]
    return lines


def _plot_differences(path: Path, rows: list[tuple[str, str, float, float, float, bool]]) -> None:
    """Per task, each comparison's mean paired difference and its 95 % interval; filled where BH q < 0.05."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r[0] for r in rows))
    most = max(sum(r[0] == t for r in rows) for t in tasks)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.6 * len(tasks), 0.9 + 0.28 * most), squeeze=False)
    for ax, t in zip(axes[0], tasks, strict=True):
        sel = [r for r in rows if r[0] == t]
        for i, (_, _, diff, lo, hi, decided) in enumerate(sel):
            y = most - 1 - i  # from the top, every panel on one scale
            ax.plot([100 * lo, 100 * hi], [y, y], color="C0", lw=1.2)
            ax.plot(100 * diff, y, "o", color="C0", mfc="C0" if decided else "white", ms=5)
        ax.axvline(0, color="0.5", lw=0.8, ls="--")
        ax.set_yticks([most - 1 - i for i in range(len(sel))], [r[1] for r in sel], fontsize=6)
        ax.set_ylim(-0.5, most - 0.5)
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("a − b, OOD success points (paired t, 95 %)", fontsize=7)
    fig.suptitle("filled: BH q < 0.05 over the variant's comparisons", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _verdicts(cells: Cells, same: dict, adjusted: dict) -> list[str]:
    """One sentence per task: the gate rules against Offline BC at the largest budget both have (``adjusted``: q)."""
    lines = ["", "### Verdicts (the gate rules against Offline BC at the largest budget)", ""]
    for t in dict.fromkeys(t for t, _, _ in cells):
        for a in ("timely", "timely_t"):
            budgets = [b for (tt, r, b) in cells if tt == t and r == a and (t, "offline_bc", b) in cells]
            if not budgets:
                continue
            b = max(budgets)
            if _identical_on_every_seed(cells, same, t, b, a, "offline_bc"):
                lines.append(f"- {t}: {a} and offline_bc are the same cells at B = {b} (the gate fires at step 0).")
                continue
            res = paired_test(_success(cells, (t, a, b)), _success(cells, (t, "offline_bc", b)))
            if not res.decides:
                lines.append(f"- {t}: {res.n} seed(s) at B = {b}, too few to decide ({a} − offline_bc = "
                             f"{100 * res.diff:+.1f} points so far).")  # fmt: skip
            elif res.win or res.loss:
                winner, loser = (a, "offline_bc") if res.win else ("offline_bc", a)
                q = adjusted.get((t, b, a, "offline_bc"), math.nan)
                after = ("" if not math.isfinite(q) else f"; BH {_p_is(q, 'q')}" if q < ALPHA else
                         f"; not after BH over the variant's comparisons, {_p_is(q, 'q')}")  # fmt: skip
                lines.append(f"- {t}: {winner} beats {loser} at B = {b} by {100 * abs(res.diff):.1f} points, "
                             f"{_p_is(res.p_t)} (paired t, {res.n} seeds{after}).")  # fmt: skip
            else:
                mdd = _pct(res.mdd)
                lines.append(
                    f"- {t}: no difference between {a} and offline_bc detectable at B = {b} with {res.n} seeds "
                    f"({a} − offline_bc = {100 * res.diff:+.1f} points, {_p_is(res.p_t)}); the design detects "
                    f"≥ {mdd} points."
                )
    return lines if len(lines) > 3 else []


def _effort_section(cells: Cells, out: Path, switch_cost: float) -> list[str]:
    lines = ["", f"## Success against the expert's whole effort (c = {switch_cost:g} actions per intervention)", ""]
    lines += [
        "Effort = expert actions spent (retained + wasted) + c × interventions, mean over seeds. Beside it the "
        "retained budget B the other sections plot.",
        "",
        "| task | rule | B | retained | wasted | interventions | effort | OOD success |",
        "|---|---|---|---|---|---|---|---|",
    ]
    series: dict[tuple[str, str], list[tuple[float, float]]] = defaultdict(list)
    for (task, rule, budget), by_seed in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2])):
        rs = list(by_seed.values())
        e = float(np.mean([effort(r, switch_cost) for r in rs]))
        s = float(np.mean([r["success_ood"] for r in rs]))
        lines.append(
            f"| {task} | {rule} | {budget} | {np.mean([r['retained'] for r in rs]):.0f} | "
            f"{np.mean([r['wasted'] for r in rs]):.0f} | {np.mean([r['takeovers'] for r in rs]):.1f} | {e:.0f} | "
            f"{_pct(s)} |"
        )
        series[(task, rule)].append((e, s))
    _plot_effort(out / "success_vs_effort.png", series)
    return [*lines, "", "![success vs effort](success_vs_effort.png)", *_matched_effort(cells, switch_cost)]


def _matched_effort(cells: Cells, switch_cost: float) -> list[str]:
    """Each gate rule's cell against an Offline BC cell of no less effort.

    The nearest within MATCH_TOLERANCE, else the cheapest that spent more: a rule ahead of that one is ahead at
    matched effort too, as long as Offline BC does not do worse for more effort.
    """
    mean_effort = {k: float(np.mean([effort(r, switch_cost) for r in v.values()])) for k, v in cells.items()}
    order = list(dict.fromkeys(t for t, _, _ in cells))
    rows = []
    for t, a, b in sorted(cells, key=lambda k: (order.index(k[0]), k[1], k[2])):
        if a not in MATCHED_RULES:
            continue
        ea = mean_effort[(t, a, b)]
        options = [k for k in cells if k[0] == t and k[1] == "offline_bc"]
        near = [k for k in options if abs(mean_effort[k] - ea) <= MATCH_TOLERANCE * mean_effort[k]]
        more = [k for k in options if mean_effort[k] > ea]
        if near:
            o, match = min(near, key=lambda k: abs(mean_effort[k] - ea)), f"within {100 * MATCH_TOLERANCE:.0f} %"
        elif more:
            o = min(more, key=lambda k: mean_effort[k])
            match = f"Offline BC {100 * (mean_effort[o] / ea - 1):.0f} % more"
        else:
            continue
        res = paired_test(_success(cells, (t, a, b)), _success(cells, o))
        if res.n < 2:
            continue
        rows.append(
            f"| {t} | {a} | {b} | {ea:.0f} | {o[2]} | {mean_effort[o]:.0f} | {match} | {res.n} | "
            f"{100 * res.diff:+.1f}{_interval(res.low, res.high)} | {_p(res.p_t)} |"
        )
    if not rows:
        return []
    return [
        "",
        "### At matched effort",
        "",
        f"Each gate rule's cell against the Offline BC cell whose mean effort is nearest, where the two are within "
        f"{100 * MATCH_TOLERANCE:.0f} % (the budgets may differ); where none is, the cheapest Offline BC cell that "
        "spent more than the rule (a rule ahead of it is ahead at matched effort too, provided Offline BC does not "
        "get worse with more effort). Paired t over seeds with its 95 % interval; a check beside the matched-budget "
        "tests, not one of their family.",
        "",
        "| task | rule | B | effort | Offline BC B | its effort | match | seeds | rule − offline_bc (points) [95 %] | "
        "p (paired t) |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]


def _plot_effort(path: Path, series: dict[tuple[str, str], list[tuple[float, float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(t for t, _ in series))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    for ax, t in zip(axes[0], tasks, strict=True):
        for (tt, rule), pts in series.items():
            if tt != t:
                continue
            pts = sorted(pts)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=rule)
        ax.set_xscale("log", base=2)
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("expert effort (actions + c × interventions)")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("OOD success (mean over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
