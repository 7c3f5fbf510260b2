"""Failure detection of two benches side by side: AUPRC (AUROC) per monitor and variant, e.g. state against camera.

    python benchmarks/detection_compare.py benchmarks/results/bench_detection benchmarks/results/bench_detection_rgb \
        --names state rgb --out benchmarks/results/detection_state_vs_rgb.md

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("benches", nargs="+", type=Path, help="bench run dirs or archives")
    parser.add_argument("--names", nargs="+", help="a column label per bench (default: the directory names)")
    parser.add_argument("--out", type=Path, help="also write the Markdown here")
    args = parser.parse_args()
    names = args.names or [b.name for b in args.benches]
    if len(names) != len(args.benches):
        raise SystemExit(f"error: --names has {len(names)} labels for {len(args.benches)} benches")
    tables = [read_detection(b) for b in args.benches]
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
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
