"""Failure detection of two benches side by side: AUPRC (AUROC) per monitor and variant, e.g. state against camera.

    python benchmarks/detection_compare.py benchmarks/results/bench_detection benchmarks/results/bench_detection_rgb \
        --names state rgb --out benchmarks/results/detection_state_vs_rgb.md

``--intervals`` adds, per variant, a table of every monitor with the AUPRC and AUROC 95 % bootstrap intervals and
the AUROC within OOD (the held-out protocol's columns; ``-`` where a bench's table predates them).

Each argument is a bench run dir or archive holding ``results/detection.csv`` (``tdagger bench``, e.g. with
``detection_only: true``). Values are means over the seeds each bench has; the reference rows (``length_only``,
``is_ood``, ``random``) and the chance level (share of failed rollouts) come with them, since a weak policy that
fails often raises every AUPRC, a random score's included.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import numpy as np


def read_detection(root: Path) -> list[dict[str, str]]:
    path = root / "results" / "detection.csv"
    if not path.is_file():
        raise SystemExit(f"error: {path} does not exist (run the bench's detection first)")
    with path.open(newline="") as f:
        return [r for r in csv.DictReader(f) if r["kind"] != "skipped" and r["auprc"] != ""]


def mean_by(rows: list[dict[str, str]], key: str) -> dict[tuple[str, str], float]:
    values: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in rows:
        values[(r["task"], r["monitor"])].append(float(r[key]))
    return {k: float(np.mean(v)) for k, v in values.items()}


def _mean_or_none(rows: list[dict[str, str]], task: str, monitor: str, key: str) -> float | None:
    values = [float(r[key]) for r in rows if r["task"] == task and r["monitor"] == monitor and r.get(key, "") != ""]
    return float(np.mean(values)) if values else None


def _fmt(value: float | None, lo: float | None = None, hi: float | None = None) -> str:
    if value is None:
        return "-"
    return f"{value:.2f}" + (f" [{lo:.2f}, {hi:.2f}]" if lo is not None and hi is not None else "")


def interval_tables(
    tables: list[list[dict[str, str]]], names: list[str], tasks: list[str], monitors: list[str]
) -> list[str]:
    """Per variant: each monitor's AUPRC [95 % CI], AUROC [95 % CI] and AUROC within OOD, bench by bench."""
    lines = []
    for t in tasks:
        head = [f"{n}: {c}" for n in names for c in ("AUPRC [CI]", "AUROC [CI]", "AUROC in OOD")]
        lines += ["", f"### {t}", "", "| monitor | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
        for m in monitors:
            cells = []
            for rows in tables:
                get = [_mean_or_none(rows, t, m, k) for k in ("auprc", "auprc_lo", "auprc_hi", "auroc", "auroc_lo",
                                                               "auroc_hi", "auroc_ood")]  # fmt: skip
                cells += [_fmt(*get[0:3]), _fmt(*get[3:6]), _fmt(get[6])]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        counts = []
        for n, rows in zip(names, tables, strict=True):
            r = next((r for r in rows if r["task"] == t), None)
            if r is not None:
                counts.append(f"{n}: {r['failures']} failed of {int(r['n_id']) + int(r['n_ood'])} rollouts "
                              f"({r['n_id']} ID, {r['n_ood']} OOD)")  # fmt: skip
        lines += ["", "Rollouts (each bench's first seed): " + "; ".join(counts) + "."]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("benches", nargs="+", type=Path, help="bench run dirs or archives")
    parser.add_argument(
        "--names", nargs="+", help="a column label per bench (default: the directory names; a repeated label merges)"
    )
    parser.add_argument("--out", type=Path, help="also write the Markdown here")
    parser.add_argument("--intervals", action="store_true", help="add the per-variant tables with intervals")
    args = parser.parse_args()
    names = args.names or [b.name for b in args.benches]
    if len(names) != len(args.benches):
        raise SystemExit(f"error: --names has {len(names)} labels for {len(args.benches)} benches")
    merged: dict[str, list[dict[str, str]]] = {}  # benches with one label are one column (e.g. one per family)
    for name, bench in zip(names, args.benches, strict=True):
        merged.setdefault(name, []).extend(read_detection(bench))
    names, tables = list(merged), list(merged.values())
    auprc = [mean_by(t, "auprc") for t in tables]
    auroc = [mean_by(t, "auroc") for t in tables]
    chance = [mean_by([{**r, "monitor": "chance"} for r in t], "chance") for t in tables]
    tasks = list(dict.fromkeys(r["task"] for t in tables for r in t))
    monitors = list(dict.fromkeys(r["monitor"] for t in tables for r in t))
    head = [f"{t} {n}" for t in tasks for n in names]
    lines = ["AUPRC (AUROC) per monitor, mean over seeds; failure is the positive class.", ""]
    lines += ["| monitor | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for m in monitors:
        cells = []
        for t in tasks:
            for p, r in zip(auprc, auroc, strict=True):
                cells.append(f"{p[(t, m)]:.2f} ({r[(t, m)]:.2f})" if (t, m) in p else "-")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    cells = [f"{c[(t, 'chance')]:.2f}" if (t, "chance") in c else "-" for t in tasks for c in chance]
    lines.append("| chance (share failed) | " + " | ".join(cells) + " |")
    if args.intervals:
        lines += interval_tables(tables, names, tasks, monitors)
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
