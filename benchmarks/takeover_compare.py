"""When the gate takes over, two (or more) benches side by side on one variant, e.g. camera against state.

    python benchmarks/takeover_compare.py --bench state=benchmarks/results/bench_v2 \
        --bench camera=benchmarks/results/bench_cam --task PickCube-Yaw --rules timely_no_fta timely timely_t \
        --out benchmarks/results/bench_cam/takeover_vs_state.md

Each ``--bench NAME=DIR`` is a bench run dir or archive holding ``results/acquisition.csv``. Per bench, rule and
budget: the retained corrections' takeover steps over seeds (share at step 0, the mean with a bootstrap-over-seeds
interval); then every (rule, budget) of the later benches against the first one's, by a two-sided Mann-Whitney U test
over per-seed means (``tdagger_dist.evaluation.takeover_timing``).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from tdagger_dist.evaluation.takeover_timing import timing_table


def _bench(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"--bench {text!r} must be NAME=DIR")
    return name, Path(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bench", type=_bench, action="append", required=True, help="NAME=DIR; the first is the reference")
    p.add_argument("--task", required=True)
    p.add_argument("--rules", nargs="+", help="default: every rule of the benches")
    p.add_argument("--out", help="also write the table here")
    args = p.parse_args(argv)
    benches = {}
    for name, root in args.bench:
        path = root / "results" / "acquisition.csv"
        if not path.is_file():
            print(f"error: --bench {name}={root}: {path} does not exist", file=sys.stderr)
            return 2
        with path.open(newline="") as f:
            benches[name] = list(csv.DictReader(f))
    text = timing_table(benches, args.task, args.rules)
    print(text, end="")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
