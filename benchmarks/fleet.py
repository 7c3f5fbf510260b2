"""The fleet bench: N collectors share M pool oracles acting at 10 Hz (docs/experts.md, "A fleet").

Every cell is a one-round campaign on one Ray instance, adopting one preparation (D_ID, pi_0, round 0's gate), with
``resources.collectors = N`` (no CPU reserved per collector: N may exceed the cores), ``experts: {kind: oracle,
count: M, allocation}`` and the rule's overrides; it collects to the same retained budget B, fine-tunes and
evaluates. Per cell: robot wait, expert utilisation, queue length, interventions, expert time, ROHE (successful
episodes per minute of expert time), wall time of the collection, and OOD/ID success after fine-tuning. Cells are
matched on retained expert actions (B); the expert time each spent is reported beside it.

    .venv/bin/python benchmarks/fleet.py --config configs/tiny.yaml --run-dir runs/fleet \\
        --collectors 4 8 16 --experts 1 2 4 --rules timely offline_bc --allocation fifo priority \\
        --budget 100 --out benchmarks/results/fleet

Resumable: a finished cell (its evaluate phase recorded) is read back, not run again. Writes ``fleet.csv``,
``fleet.md`` and ``fleet.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from tdagger_dist.actors.backend import make_backend
from tdagger_dist.campaign.bench import ADOPTED, KNOWN_RULES, adopt
from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.storage.run_dir import Phase, RunDir

FIELDS = (
    "collectors", "experts", "rule", "allocation", "budget", "retained", "spent", "wasted", "episodes", "takeovers",
    "wait_s_mean", "wait_s_max", "robot_wait_s", "utilization", "queue_mean", "queue_max", "expert_busy_s",
    "rohe_per_min", "collect_s", "success_ood", "success_id", "successes",
)  # fmt: skip


def prepare(config_path: str, overrides: list[str], root: Path, backend: Any) -> RunDir:
    """D_ID, pi_0 and round 0's gate, once, in ``root/prep``."""
    prep = RunDir(root / "prep")
    if prep.done(Phase.GATE, 0) is None:
        config = load_config(config_path, [*overrides, "rounds=1", "name=fleet-prep", "wandb.mode=disabled"])
        Campaign(config, prep.root, backend=backend).prepare(gate=True)
        prep.reload()
    return prep


def run_cell(
    config_path: str, overrides: list[str], prep: RunDir, root: Path, backend: Any, cell: dict[str, Any]
) -> dict[str, Any]:
    """One (N, M, rule, allocation) campaign; its row."""
    n, m, rule, allocation, budget = (cell[k] for k in ("collectors", "experts", "rule", "allocation", "budget"))
    run_dir = RunDir(root / "cells" / f"N{n}-M{m}-{rule}-{allocation}")
    rule_sets = [f"{section}.{k}={v}" for section, d in KNOWN_RULES[rule].items() for k, v in d.items()]
    config = load_config(config_path, [
        *overrides, *rule_sets, "rounds=1", f"name=fleet-N{n}-M{m}-{rule}-{allocation}", "wandb.mode=disabled",
        "resources.backend=ray", f"resources.collectors={n}", "resources.collector_cpus=0",
        "experts.kind=oracle", f"experts.count={m}", f"experts.allocation={allocation}", "experts.rate_hz=10",
        f"collection.budget={budget}",
    ])  # fmt: skip
    if run_dir.done(Phase.EVALUATE, 0) is None:
        if run_dir.done(Phase.GATE, 0) is None:
            shutil.rmtree(run_dir.root, ignore_errors=True)
            adopt(prep, run_dir, ADOPTED, keep_tolerance=config.fta.tolerance == "calibrated")
        Campaign(config, run_dir.root, backend=backend).run()
        run_dir.reload()
    return row_of(cell, run_dir)


def row_of(cell: dict[str, Any], run_dir: RunDir) -> dict[str, Any]:
    """A finished cell's row: the pool's figures, the ledger and the evaluation after fine-tuning."""
    collect, ev = run_dir.done(Phase.COLLECT, 0), run_dir.done(Phase.EVALUATE, 0)
    ex, ledger = collect["experts"], collect["ledger"]
    return {
        **cell,
        **{k: ledger[k] for k in ("retained", "spent", "wasted")},
        "episodes": collect["episodes"],
        "takeovers": collect["takeovers"],
        **{
            k: ex[k]
            for k in (
                "wait_s_mean",
                "wait_s_max",
                "robot_wait_s",
                "utilization",
                "queue_mean",
                "queue_max",
                "expert_busy_s",
                "rohe_per_min",
                "successes",
            )
        },  # fmt: skip
        "collect_s": collect["seconds"],
        "success_ood": ev["success"].get("ood"),
        "success_id": ev["success"].get("id"),
    }


def finished_rows(root: Path) -> list[dict[str, Any]]:
    """The rows of every finished cell under ``root`` (its evaluate phase recorded), by (N, M, rule, allocation)."""
    rows = []
    for path in sorted((root / "cells").glob("N*-M*-*")):
        n, m, rest = path.name.split("-", 2)
        rule, allocation = rest.rsplit("-", 1)
        run_dir = RunDir(path)
        if run_dir.done(Phase.EVALUATE, 0) is None:
            continue
        budget = run_dir.done(Phase.COLLECT, 0)["ledger"]["budget"]
        cell = {"collectors": int(n[1:]), "experts": int(m[1:]), "rule": rule, "allocation": allocation,
                "budget": budget}  # fmt: skip
        rows.append(row_of(cell, run_dir))
    return sorted(rows, key=lambda r: (r["collectors"], r["experts"], r["rule"], r["allocation"]))


def write_results(rows: list[dict[str, Any]], out: Path, command: str) -> None:
    """``fleet.csv``, ``fleet.md`` (the table) and ``fleet.png`` (wait and utilisation against N, per M)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    write_rows(out / "fleet.csv", list(FIELDS), rows)
    head = ("N", "M", "rule", "alloc", "wait mean s", "wait max s", "util", "queue", "interventions", "expert s",
            "ROHE /min", "collect s", "OOD", "ID")  # fmt: skip
    lines = [f"# Fleet bench\n\n`{command}`\n", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = (r["collectors"], r["experts"], r["rule"], r["allocation"], f"{r['wait_s_mean']:.2f}",
                 f"{r['wait_s_max']:.1f}", f"{r['utilization']:.2f}", f"{r['queue_mean']:.2f}", r["takeovers"],
                 f"{r['expert_busy_s']:.0f}", f"{r['rohe_per_min']:.2f}", f"{r['collect_s']:.0f}",
                 f"{r['success_ood']:.2f}", f"{r['success_id']:.2f}")  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    (out / "fleet.md").write_text("\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for (m, rule, alloc), group in itertools.groupby(
        sorted(rows, key=lambda r: (r["experts"], r["rule"], r["allocation"], r["collectors"])),
        key=lambda r: (r["experts"], r["rule"], r["allocation"]),
    ):
        g = list(group)
        label = f"M={m} {rule} {alloc}"
        axes[0].plot([r["collectors"] for r in g], [r["wait_s_mean"] for r in g], marker="o", label=label)
        axes[1].plot([r["collectors"] for r in g], [r["utilization"] for r in g], marker="o", label=label)
    axes[0].set(xlabel="collectors N", ylabel="robot wait per request (s)")
    axes[1].set(xlabel="collectors N", ylabel="expert utilisation", ylim=(0, 1.05))
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fleet.png", dpi=120)
    plt.close(fig)


def main() -> None:
    """Run (or resume) the grid and write its results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/tiny.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--run-dir", default="runs/fleet")
    ap.add_argument("--collectors", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--experts", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--rules", nargs="+", default=["timely", "offline_bc"])
    ap.add_argument("--allocation", nargs="+", default=["fifo", "priority"])
    ap.add_argument("--budget", type=int, default=100)
    ap.add_argument("--out", default="benchmarks/results/fleet")
    ap.add_argument("--report-only", action="store_true", help="write the results of the finished cells, run none")
    args = ap.parse_args()
    unknown = [r for r in args.rules if r not in KNOWN_RULES]
    if unknown:
        raise SystemExit(f"error: rules {unknown} are not known; choose from {list(KNOWN_RULES)}")
    root = Path(args.run_dir)
    command = " ".join(["python benchmarks/fleet.py", *sys.argv[1:]])
    if args.report_only:
        write_results(finished_rows(root), Path(args.out), command)
        return
    backend = make_backend("ray")
    prep = prepare(args.config, args.set, root, backend)
    cells = [
        {"collectors": n, "experts": m, "rule": rule, "allocation": alloc, "budget": args.budget}
        for n, m, rule, alloc in itertools.product(args.collectors, args.experts, args.rules, args.allocation)
        if m < n
    ]
    rows = []
    for i, cell in enumerate(cells):
        start = time.perf_counter()
        rows.append(run_cell(args.config, args.set, prep, root, backend, cell))
        print(f"[{i + 1}/{len(cells)}] {cell} {time.perf_counter() - start:.0f} s", flush=True)  # noqa: T201
        write_results(rows, Path(args.out), command)
    backend.shutdown()


if __name__ == "__main__":
    main()
