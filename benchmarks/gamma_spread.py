"""How stable is gamma_B? Its spread over seeds and its out-of-sample ID false-alarm rate against alpha, at 30, 60 and
120 calibration rollouts, for the global threshold and the time-indexed one, with either quantile.

Reads the preparations of a bench run directory (``prep/<task>-s<seed>``: pi_0's checkpoint and round 0's gate, fitted
on D_ID), runs ``max(n) + held_out`` autonomous ID rollouts of pi_0 per setting on seeds of their own (block 4,000,000
of each campaign seed: disjoint from every other block, ``core.seeds``), and from the successful ones computes, for each
n, gamma_B on the first n successful rollouts (and on every disjoint group of n of them, the within-seed spread) and the
share of the held-out successful rollouts whose maximum score exceeds it (its false alarms; alpha is their target).

    .venv/bin/python benchmarks/gamma_spread.py --bench-dir runs/bench_v3 --tasks StackCube-Green PickCube-Goal-Late \\
        --seeds 0 1 2 3 4 --out benchmarks/results/gamma_spread

Writes ``rows.csv`` (one row per task, seed, n, group, threshold kind and quantile) and ``summary.md``. The rollouts'
scores are cached under ``--cache`` (default ``--out/cache``): give ``onset_gate.py`` the same one and both use the
same ID rollouts.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from onset_gate import scored_rollouts, split  # benchmarks/onset_gate.py: the same ID rollouts, one cache

from tdagger_dist.core.bridge_pca import upper_quantile
from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.core.time_threshold import TimeIndexedThreshold
from tdagger_dist.storage.run_dir import BenchDir

FIELDS = ("task", "seed", "n", "group", "threshold", "quantile", "gamma_b", "held_out", "false_alarms", "alpha")


def rollout_scores(bench: BenchDir, task: str, seed: int, count: int, cache: Path):
    """Per successful rollout: its per-query Bridge-PCA scores and those scores over the gate's profile.

    The rollouts are ``onset_gate.scored_rollouts``' ID ones (the same seeds), read from ``cache`` if there.
    """
    data = scored_rollouts(bench, task, task, "id", seed, count, cache)
    saved = bench.prep(bench.setting(task, seed)).load_gate(0)
    profile = None if saved.profile is None else TimeIndexedThreshold.of(saved.profile)
    raw = [s for (s, _), ok in zip(split(data), data["success"], strict=True) if ok]
    return raw, [] if profile is None else [profile.normalise(s) for s in raw]


def rows_of(task: str, seed: int, scores: list[np.ndarray], kind: str, ns: list[int], held_out: int, alpha: float):
    """gamma_B per n, group and quantile, and its false alarms on the held-out rollouts (the last ``held_out``)."""
    maxima = np.array([s.max() for s in scores])
    calib, test = maxima[:-held_out], maxima[-held_out:]
    out = []
    for n in ns:
        for g in range(len(calib) // n):
            group = calib[g * n : (g + 1) * n]
            for q in ("reference", "conformal"):
                try:
                    gamma = upper_quantile(group, alpha, q)
                except ValueError:
                    continue
                out.append({"task": task, "seed": seed, "n": n, "group": g, "threshold": kind, "quantile": q,
                            "gamma_b": round(gamma, 6), "held_out": test.size,
                            "false_alarms": round(float(np.mean(test > gamma)), 4), "alpha": alpha})  # fmt: skip
    return out


def summary(rows: list[dict]) -> list[str]:
    lines = ["# gamma_B's spread and out-of-sample ID false alarms", ""]
    lines += ["Group 0 of each seed (the first n successful calibration rollouts); the within-seed sd is over the",
              "disjoint groups of n of one seed, averaged over seeds.", "",
              "| task | threshold | quantile | n | seeds | gamma_B mean | sd over seeds | within-seed sd | "
              "false alarms mean (alpha) |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    keys = sorted({(r["task"], r["threshold"], r["quantile"], r["n"]) for r in rows})
    for task, kind, q, n in keys:
        sel = [r for r in rows if (r["task"], r["threshold"], r["quantile"], r["n"]) == (task, kind, q, n)]
        first = [r for r in sel if r["group"] == 0]
        g = np.array([r["gamma_b"] for r in first])
        within = [np.std([r["gamma_b"] for r in sel if r["seed"] == s], ddof=1)
                  for s in {r["seed"] for r in sel} if sum(r["seed"] == s for r in sel) > 1]  # fmt: skip
        fa = np.mean([r["false_alarms"] for r in first])
        sd = f"{np.std(g, ddof=1):.3f}" if g.size > 1 else "–"
        w = f"{np.mean(within):.3f}" if within else "–"
        lines.append(f"| {task} | {kind} | {q} | {n} | {g.size} | {g.mean():.3f} | {sd} | {w} | "
                     f"{fa:.3f} ({first[0]['alpha']}) |")  # fmt: skip
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bench-dir", required=True)
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--seeds", nargs="+", type=int, required=True)
    p.add_argument("--n", nargs="+", type=int, default=[30, 60, 120])
    p.add_argument("--held-out", type=int, default=100)
    p.add_argument("--alpha", type=float, default=0.05)
    p.add_argument("--rollouts", type=int, help="ID rollouts per setting (default: 1.15 x (max n + held out))")
    p.add_argument("--out", required=True)
    p.add_argument("--cache", help="where rollout scores are cached (default: OUT/cache; share it between the scripts)")
    args = p.parse_args()
    bench, out = BenchDir(args.bench_dir), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else out / "cache"
    rows: list[dict] = []
    for task in args.tasks:
        for seed in args.seeds:
            start = time.monotonic()
            # successes are fewer than rollouts: 15 % spare so that max(n) + held_out successful ones remain
            count = args.rollouts or int(1.15 * (max(args.n) + args.held_out))
            raw, norm = rollout_scores(bench, task, seed, count, cache)
            for kind, scores in (("global", raw), ("time_indexed", norm)):
                if len(scores) > args.held_out:
                    rows += rows_of(task, seed, scores, kind, args.n, args.held_out, args.alpha)
            print(f"{task} s{seed}: {len(raw)} successful rollouts, {time.monotonic() - start:.0f} s", flush=True)
            write_rows(out / "rows.csv", FIELDS, rows)
            (out / "summary.md").write_text("\n".join(summary(rows)) + "\n")


if __name__ == "__main__":
    main()
