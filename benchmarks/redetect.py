"""A bench's detection tables recomputed from its kept rollouts with the held-out protocol (``evaluation.detect``).

Tables written before the protocol chose W and calibrated every threshold on the rollouts they scored. This reruns
``campaign.quality.detect_setting`` on each (task, seed)'s kept rollout set (``prep/<task>-s<seed>/rollouts``: no
new rollout) into ``--out/<task>-s<seed>/``, gathers ``--out/detection.csv`` and writes ``--out/summary.md`` (per
task and monitor, mean over seeds: AUPRC with the mean bootstrap interval, the AUROC within OOD, and the AUPRC of the
bench's own table beside it).

    .venv/bin/python benchmarks/redetect.py --bench-dir runs/bench_v3 --config configs/bench_v3.yaml \\
        --tasks StackCube-Green PickCube-Goal-Late --seeds 0 1 2 3 4 --out benchmarks/results/redetect_v3
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from tdagger_dist.campaign.bench import load_bench_config
from tdagger_dist.campaign.quality import detect_setting
from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.evaluation.detect import DETECTION_FIELDS
from tdagger_dist.storage.run_dir import BenchDir


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def summary(new: list[dict[str, str]], old: list[dict[str, str]]) -> list[str]:
    lines = ["# Detection recomputed with the held-out protocol (mean over seeds)", "",
             "| task | monitor | seeds | AUPRC [mean 95 % CI] | AUROC within OOD | AUPRC, bench's own table |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for task in dict.fromkeys(r["task"] for r in new):
        for name in dict.fromkeys(r["monitor"] for r in new if r["task"] == task and r["auprc"] != ""):
            sel = [r for r in new if r["task"] == task and r["monitor"] == name and r["auprc"] != ""]
            seeds = {r["seed"] for r in sel}
            before = [float(r["auprc"]) for r in old if r["task"] == task and r["monitor"] == name
                      and r["seed"] in seeds and r.get("auprc", "") != ""]  # fmt: skip

            def mean(key: str, rows=sel) -> str:
                v = [float(r[key]) for r in rows if r.get(key, "") != ""]
                return f"{np.mean(v):.2f}" if v else "–"

            lines.append(f"| {task} | {name} | {len(seeds)} | {mean('auprc')} [{mean('auprc_lo')}, "
                         f"{mean('auprc_hi')}] | {mean('auroc_ood')} | "
                         f"{f'{np.mean(before):.2f}' if before else '–'} |")  # fmt: skip
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bench-dir", required=True)
    p.add_argument("--config", required=True, help="the bench's config (its quality: section)")
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--seeds", nargs="+", type=int, required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    bench, out = BenchDir(args.bench_dir), Path(args.out)
    quality = load_bench_config(args.config, []).quality

    def no_new_rollouts(*_a, **_k):
        raise SystemExit("a setting has no kept rollout set: run its bench's detection first")

    rows, old = [], []
    for task in args.tasks:
        for seed in args.seeds:
            setting = bench.setting(task, seed)
            kept = bench.detection(setting) / "detection.csv"
            if not kept.is_file():
                print(f"{setting}: no detection yet, skipped", flush=True)
                continue
            old += _read(kept)
            found = detect_setting(bench, task, seed, quality, record=no_new_rollouts, out=out / setting)
            rows += _read(out / setting / "detection.csv")
            print(f"{setting}: W = {found['window']}", flush=True)
            write_rows(out / "detection.csv", DETECTION_FIELDS, rows)
            (out / "summary.md").write_text("\n".join(summary(rows, old)) + "\n")


if __name__ == "__main__":
    main()
