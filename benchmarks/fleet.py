"""The fleet bench: N collectors share M pool oracles acting at 10 Hz (docs/experts.md, "A fleet").

Every cell is a one-round campaign on one Ray instance, adopting its seed's preparation (D_ID, pi_0, round 0's
gate), with ``resources.collectors = N`` (no CPU reserved per collector: N may exceed the cores), ``experts: {kind:
oracle, count: M, allocation}`` and the arm's rule; it collects, fine-tunes and evaluates. An *arm* is a rule and an
allocation (``timely:priority``). Cells are matched either on retained expert actions (``--budget B``) or, with
``--expert-seconds T``, on the scarce resource itself: the round ends once the pool's experts were busy T seconds
(``experts.time_budget_s``; the retained budget is then out of reach). Per cell: robot wait, expert utilisation,
queue length, interventions, expert time, ROHE (successful collection episodes per minute of expert time), wall time
of the collection, retained actions, and OOD/ID success after fine-tuning.

    .venv/bin/python benchmarks/fleet.py --config configs/tiny.yaml --run-dir runs/fleet_time \\
        --collectors 4 8 16 --experts 1 2 4 --arms offline_bc:fifo timely:fifo timely:priority \\
        --expert-seconds 30 --seeds 0 --out benchmarks/results/fleet

Resumable: a finished cell (its evaluate phase recorded) is read back, not run again. Writes ``fleet.csv`` (a row
per cell and seed), ``fleet.md`` (the rows and, with several seeds, each arm's mean and spread over seeds) and
``fleet.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tdagger_dist.actors.backend import make_backend
from tdagger_dist.campaign.bench import ADOPTED, KNOWN_RULES, adopt
from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.experts.pool import ALLOCATION_RULES
from tdagger_dist.storage.run_dir import Phase, RunDir

FIELDS = (
    "collectors", "experts", "rule", "allocation", "seed", "budget", "expert_seconds", "retained", "spent", "wasted",
    "episodes", "takeovers", "gave_up",
    "wait_s_mean", "wait_s_max", "robot_wait_s", "utilization", "queue_mean", "queue_max", "expert_busy_s",
    "rohe_per_min", "collect_s", "success_ood", "success_id", "successes",
)  # fmt: skip


def prepare(config_path: str, overrides: list[str], root: Path, backend: Any, seed: int) -> RunDir:
    """D_ID, pi_0 and round 0's gate of campaign seed ``seed``, once, in ``root/prep-s<seed>``."""
    prep = RunDir(root / f"prep-s{seed}")
    if prep.done(Phase.GATE, 0) is None:
        config = load_config(config_path, [*overrides, "rounds=1", f"seed={seed}", f"name=fleet-prep-s{seed}",
                                           "wandb.mode=disabled"])  # fmt: skip
        Campaign(config, prep.root, backend=backend).prepare(gate=True)
        prep.reload()
    return prep


def cell_name(cell: dict[str, Any]) -> str:
    """``N4-M1-timely-fifo-s0``: the cell's run directory under ``root/cells``."""
    return f"N{cell['collectors']}-M{cell['experts']}-{cell['rule']}-{cell['allocation']}-s{cell['seed']}"


def run_cell(
    config_path: str, overrides: list[str], prep: RunDir, root: Path, backend: Any, cell: dict[str, Any]
) -> dict[str, Any]:
    """One (N, M, rule, allocation, seed) campaign; its row."""
    n, m, rule, allocation = (cell[k] for k in ("collectors", "experts", "rule", "allocation"))
    name = cell_name(cell)
    run_dir = RunDir(root / "cells" / name)
    rule_sets = [f"{section}.{k}={v}" for section, d in KNOWN_RULES[rule].items() for k, v in d.items()]
    timed = cell["expert_seconds"] is not None
    config = load_config(config_path, [
        *overrides, *rule_sets, "rounds=1", f"seed={cell['seed']}", f"name=fleet-{name}", "wandb.mode=disabled",
        "resources.backend=ray", f"resources.collectors={n}", "resources.collector_cpus=0",
        "experts.kind=oracle", f"experts.count={m}", f"experts.allocation={allocation}", "experts.rate_hz=10",
        f"collection.budget={cell['budget']}",
        *([f"experts.time_budget_s={cell['expert_seconds']}"] if timed else []),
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
        "gave_up": ex.get("gave_up", 0),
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
    """The rows of every finished cell under ``root`` (its evaluate phase recorded)."""
    rows = []
    for path in sorted((root / "cells").glob("N*-M*-*-s*")):
        n, m, rest = path.name.split("-", 2)
        rest, seed = rest.rsplit("-s", 1)
        rule, allocation = rest.rsplit("-", 1)
        run_dir = RunDir(path)
        if run_dir.done(Phase.EVALUATE, 0) is None:
            continue
        collect = run_dir.done(Phase.COLLECT, 0)
        budget_s = collect["experts"].get("time_budget_s")
        cell = {"collectors": int(n[1:]), "experts": int(m[1:]), "rule": rule, "allocation": allocation,
                "seed": int(seed), "budget": collect["ledger"]["budget"],
                "expert_seconds": budget_s if budget_s == budget_s else None}  # fmt: skip
        rows.append(row_of(cell, run_dir))
    return sorted(rows, key=_order)


def _order(r: dict[str, Any]) -> tuple:
    return (r["collectors"], r["experts"], r["rule"], r["allocation"], r["seed"])


def arm_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (N, M, rule, allocation): the mean of each figure over its seeds, and OOD success's per-seed values."""
    out = []
    for key, group in itertools.groupby(sorted(rows, key=_order), key=lambda r: _order(r)[:4]):
        g = list(group)
        mean = {k: float(np.mean([r[k] for r in g])) for k in ("wait_s_mean", "utilization", "expert_busy_s",
                                                               "rohe_per_min", "retained", "success_ood",
                                                               "success_id")}  # fmt: skip
        out.append({**dict(zip(("collectors", "experts", "rule", "allocation"), key, strict=True)), **mean,
                    "seeds": len(g), "ood_per_seed": [r["success_ood"] for r in g]})  # fmt: skip
    return out


def write_results(rows: list[dict[str, Any]], out: Path, command: str) -> None:
    """``fleet.csv``, ``fleet.md`` (the table) and ``fleet.png`` (wait and utilisation against N, per M)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    write_rows(out / "fleet.csv", list(FIELDS), rows)
    head = ("N", "M", "rule", "alloc", "seed", "wait mean s", "wait max s", "util", "queue", "interventions",
            "gave up", "expert s", "retained", "ROHE /min", "collect s", "OOD", "ID")  # fmt: skip
    lines = [f"# Fleet bench\n\n`{command}`\n", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = (r["collectors"], r["experts"], r["rule"], r["allocation"], r["seed"], f"{r['wait_s_mean']:.2f}",
                 f"{r['wait_s_max']:.1f}", f"{r['utilization']:.2f}", f"{r['queue_mean']:.2f}", r["takeovers"],
                 r["gave_up"], f"{r['expert_busy_s']:.0f}", r["retained"], f"{r['rohe_per_min']:.2f}",
                 f"{r['collect_s']:.0f}", f"{r['success_ood']:.2f}", f"{r['success_id']:.2f}")  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    summary = arm_summary(rows)
    if any(a["seeds"] > 1 for a in summary):
        head = ("N", "M", "rule", "alloc", "seeds", "wait mean s", "util", "expert s", "retained", "ROHE /min",
                "OOD mean", "OOD per seed", "ID mean")  # fmt: skip
        lines += [
            "",
            "## Each arm over its seeds (means)",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "---|" * len(head),
        ]
        for a in summary:
            cells = (a["collectors"], a["experts"], a["rule"], a["allocation"], a["seeds"], f"{a['wait_s_mean']:.2f}",
                     f"{a['utilization']:.2f}", f"{a['expert_busy_s']:.0f}", f"{a['retained']:.0f}",
                     f"{a['rohe_per_min']:.2f}", f"{a['success_ood']:.2f}",
                     " / ".join(f"{v:.2f}" for v in a["ood_per_seed"]), f"{a['success_id']:.2f}")  # fmt: skip
            lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    (out / "fleet.md").write_text("\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    for (m, rule, alloc), group in itertools.groupby(
        sorted(summary, key=lambda r: (r["experts"], r["rule"], r["allocation"], r["collectors"])),
        key=lambda r: (r["experts"], r["rule"], r["allocation"]),
    ):
        g = list(group)
        label = f"M={m} {rule} {alloc}"
        for ax, k in zip(axes, ("wait_s_mean", "utilization", "rohe_per_min"), strict=True):
            ax.plot([r["collectors"] for r in g], [r[k] for r in g], marker="o", label=label)
    axes[0].set(xlabel="collectors N", ylabel="robot wait per request (s)")
    axes[1].set(xlabel="collectors N", ylabel="expert utilisation", ylim=(0, 1.05))
    axes[2].set(xlabel="collectors N", ylabel="ROHE (successes / expert min)")
    axes[2].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "fleet.png", dpi=120)
    plt.close(fig)


def parse_arm(text: str) -> tuple[str, str]:
    """``rule:allocation`` (``timely:priority``); the allocation defaults to ``fifo``."""
    rule, _, alloc = text.partition(":")
    alloc = alloc or "fifo"
    if rule not in KNOWN_RULES:
        raise ValueError(f"arm {text!r}: rule {rule!r} is not known; choose from {list(KNOWN_RULES)}")
    if alloc not in ALLOCATION_RULES:
        raise ValueError(f"arm {text!r}: allocation {alloc!r} must be one of {list(ALLOCATION_RULES)}")
    return rule, alloc


def main() -> None:
    """Run (or resume) the grid and write its results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/tiny.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--run-dir", default="runs/fleet")
    ap.add_argument("--collectors", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--experts", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument(
        "--arms", nargs="+", default=["offline_bc:fifo", "timely:fifo", "timely:priority"], help="rule:allocation pairs"
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="campaign seeds (each its own preparation)")
    ap.add_argument("--budget", type=int, default=100, help="retained expert actions per cell")
    ap.add_argument(
        "--expert-seconds",
        type=float,
        default=None,
        help="match cells on expert time instead: the round ends after this many busy expert seconds",
    )
    ap.add_argument("--out", default="benchmarks/results/fleet")
    ap.add_argument("--report-only", action="store_true", help="write the results of the finished cells, run none")
    args = ap.parse_args()
    try:
        arms = [parse_arm(a) for a in args.arms]
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    if args.expert_seconds is not None and not args.expert_seconds > 0:
        raise SystemExit(f"error: --expert-seconds {args.expert_seconds} must be > 0")
    budget = args.budget if args.expert_seconds is None else 1_000_000  # the expert time binds, not B
    root = Path(args.run_dir)
    command = " ".join(["python benchmarks/fleet.py", *(a for a in sys.argv[1:] if a != "--report-only")])
    if args.report_only:
        write_results(finished_rows(root), Path(args.out), command)
        return
    backend = make_backend("ray")
    cells = [
        {"collectors": n, "experts": m, "rule": rule, "allocation": alloc, "seed": seed, "budget": budget,
         "expert_seconds": args.expert_seconds}
        for seed, n, m, (rule, alloc) in itertools.product(args.seeds, args.collectors, args.experts, arms)
        if m < n
    ]  # fmt: skip
    rows, preps = [], {}
    for i, cell in enumerate(cells):
        start = time.perf_counter()
        if cell["seed"] not in preps:
            preps[cell["seed"]] = prepare(args.config, args.set, root, backend, cell["seed"])
        rows.append(run_cell(args.config, args.set, preps[cell["seed"]], root, backend, cell))
        print(f"[{i + 1}/{len(cells)}] {cell_name(cell)} {time.perf_counter() - start:.0f} s", flush=True)  # noqa: T201
        write_results(finished_rows(root), Path(args.out), command)
    backend.shutdown()


if __name__ == "__main__":
    main()
