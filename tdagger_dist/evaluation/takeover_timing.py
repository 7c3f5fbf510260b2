"""When the gate takes over, per rule, over seeds: does a gate let the policy act before the expert comes.

On a static shift with state observations the OOD factor is in the input, so a gate fires at the first query and a
gate rule becomes Offline BC by construction; a camera gate may let the policy act first. This module reads a
bench's result rows (``acquisition.csv``) and, per (rule, budget), summarises over seeds the takeover steps of the
retained corrections (a cell's ``takeover_steps``), beside its takeovers and collection episodes; two
benches of the same variant (e.g. camera against state) are compared by a two-sided Mann-Whitney U test over their
per-seed mean takeover steps (``scipy.stats.mannwhitneyu``), its null distribution by permutation: exact over every
split of the pooled seeds up to :data:`PERMUTATIONS` splits (8 + 8 seeds have 12,870), seeded resampling beyond. The
permutation handles ties, which a gate that fires at step 0 on every seed makes certain, where scipy's default
then falls back to the normal approximation (4 seeds against 5 all-equal ones: 0.010 instead of the exact 0.016).
The test is unpaired: the seeds of two benches are separate experiments (other policies, other states), not pairs.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np
from scipy.stats import PermutationMethod, mannwhitneyu

from tdagger_dist.evaluation.stats import SeedSummary, seed_mean_ci

#: Splits of the pooled seeds up to which the Mann-Whitney test enumerates every one (exact); resampled beyond.
PERMUTATIONS = 99_999


class Timing(NamedTuple):
    """One (rule, budget) of one bench over its seeds."""

    rule: str
    budget: int
    seeds: int  # seeds with at least one retained correction (the others have no takeover step)
    episodes: int  # collection episodes, summed over seeds
    takeovers: int  # the expert's takeovers, summed over seeds (retained or, past B, wasted)
    corrections: int  # retained corrections (each has a takeover step), summed over seeds
    at_first_query: float  # share of those corrections that began at step 0
    step: SeedSummary  # the mean over seeds of each seed's mean takeover step, bootstrap-over-seeds interval
    per_seed: dict[int, float]  # seed -> its mean takeover step


def takeover_steps(row: dict[str, Any]) -> list[int]:
    """A result row's takeover steps (space-separated in ``acquisition.csv``; empty when none was retained)."""
    text = str(row.get("takeover_steps", "") or "").strip()
    try:
        return [int(s) for s in text.split()]
    except ValueError:
        raise ValueError(f"takeover_steps={text!r} must be space-separated integers") from None


def takeover_timing(rows: Iterable[dict[str, Any]], task: str, rules: Iterable[str] | None = None) -> list[Timing]:
    """Per (rule, budget) of ``task``, in the rows' order: the takeover steps over seeds (see the module docstring)."""
    wanted = None if rules is None else set(rules)
    cells: dict[tuple[str, int], dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in rows:
        if r["task"] == task and (wanted is None or r["rule"] in wanted):
            cells[(r["rule"], int(r["budget"]))][int(r["seed"])] = r  # a cell in two parts is one result
    out = []
    for (rule, budget), by_seed in cells.items():
        steps = {seed: takeover_steps(r) for seed, r in sorted(by_seed.items())}
        per_seed = {seed: float(np.mean(s)) for seed, s in steps.items() if s}
        every = [x for s in steps.values() for x in s]
        out.append(
            Timing(
                rule=rule,
                budget=budget,
                seeds=len(per_seed),
                episodes=sum(int(r["episodes"]) for r in by_seed.values()),
                takeovers=sum(int(r["takeovers"]) for r in by_seed.values()),
                corrections=len(every),
                at_first_query=float(np.mean([x == 0 for x in every])) if every else float("nan"),
                step=seed_mean_ci(list(per_seed.values())) if per_seed else SeedSummary(np.nan, np.nan, np.nan, 0),
                per_seed=per_seed,
            )
        )
    return out


def compare_timing(a: Timing, b: Timing) -> float:
    """Two-sided Mann-Whitney U p-value of ``a``'s per-seed mean takeover steps against ``b``'s.

    NaN where a side has fewer than 2 seeds: one seed against n can give no p below 2 / (n + 1), and the permutation
    test needs two observations per side.
    """
    x, y = list(a.per_seed.values()), list(b.per_seed.values())
    if len(x) < 2 or len(y) < 2:
        return float("nan")
    if len(set(x) | set(y)) == 1:
        return 1.0  # every value the same: no difference to rank (scipy would return NaN)
    method = PermutationMethod(n_resamples=PERMUTATIONS, rng=0)
    return float(mannwhitneyu(x, y, alternative="two-sided", method=method).pvalue)


def timing_table(benches: dict[str, list[dict[str, Any]]], task: str, rules: Iterable[str] | None = None) -> str:
    """A Markdown table of :func:`takeover_timing` per bench, then each (rule, budget) compared to the first bench."""
    rules = list(rules) if rules is not None else None
    timings = {name: takeover_timing(rows, task, rules) for name, rows in benches.items()}
    lines = [
        f"### Takeover timing on {task}",
        "",
        "| bench | rule | B | seeds | takeovers / episodes | retained corrections | at step 0 | mean takeover step "
        "[95 % CI over seeds] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, ts in timings.items():
        for t in ts:
            share = "-" if np.isnan(t.at_first_query) else f"{100 * t.at_first_query:.0f} %"
            step = "-" if t.step.n == 0 else f"{t.step.mean:.1f} [{t.step.low:.1f}, {t.step.high:.1f}]"
            lines.append(
                f"| {name} | {t.rule} | {t.budget} | {t.seeds} | {t.takeovers} / {t.episodes} | {t.corrections} | "
                f"{share} | {step} |"
            )
    names = list(timings)
    if len(names) >= 2:
        ref = {(t.rule, t.budget): t for t in timings[names[0]]}
        head = (
            f"Against `{names[0]}` (Mann-Whitney U over per-seed mean takeover steps, two-sided, unpaired, p by "
            "permutation):"
        )
        lines += ["", head, ""]
        start = len(lines)
        for name in names[1:]:
            for t in timings[name]:
                base = ref.get((t.rule, t.budget))
                if base is None or t.step.n == 0 or base.step.n == 0:
                    continue
                p = compare_timing(t, base)
                lines.append(
                    f"- {t.rule}, B = {t.budget}: {name} {t.step.mean:.1f} against {base.step.mean:.1f} steps "
                    f"({t.step.mean - base.step.mean:+.1f}; {t.seeds} and {base.seeds} seeds), "
                    + ("no test (a side has one seed)" if np.isnan(p) else f"p = {p:.3g}")
                )
        if len(lines) == start:
            lines.append(f"- no (rule, budget) with takeovers in both `{names[0]}` and another bench")
    return "\n".join(lines) + "\n"
