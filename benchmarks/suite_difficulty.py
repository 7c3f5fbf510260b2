"""Suite difficulty: each variant's Offline-BC learning curve (OOD success against retained expert actions).

    .venv/bin/python benchmarks/suite_difficulty.py --out runs/difficulty --label wide \
        [--variants configs/variants/narrow.yaml] [--tasks A B ...] [--budgets 100 200 400 800 1600] [--eval 100]

Per family (ID is shared by every variant of a family): D_ID = ``--demos`` successful ID oracle demos and a base
policy by behaviour cloning (``--base-steps``), as the quickstart campaign does. Per variant: the base policy's OOD
success, the oracle's OOD success (over the demo attempts), and for every budget B: Offline BC, i.e. full OOD
oracle demos in seed order retained up to exactly B expert actions (the last one truncated, as the campaign's
store does), the base fine-tuned ``--finetune-steps`` steps on D_ID + those demos at 1:1, evaluated on the
campaign's held-out seeds. Rows land in ``<out>/suite_difficulty_<label>.csv`` as they finish (a rerun skips the
rows present), and ``--plot`` draws ``suite_difficulty_<label>.png``. Not run in CI.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import time
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.policy import PolicyConfig, PolicyRunner, load_checkpoint, save_checkpoint
from tdagger_dist.rollouts.autonomous import evaluate_success
from tdagger_dist.sim import get_task, load_variants, register_variants, task_names
from tdagger_dist.sim.demos import collect_oracle_demos
from tdagger_dist.sim.factory import task_dims
from tdagger_dist.storage import EpisodeStore

OOD_DEMO_SEED_BASE = 2_000_000  # apart from ID demos (1e6), calibration (5e5) and evaluation (0) seeds
FIELDS = [
    "label", "task", "family", "kind", "budget", "retained", "demos_used", "success_ood", "ci_low", "ci_high",
    "episodes", "oracle_success_ood", "seconds",
]  # fmt: skip
log = logging.getLogger("suite_difficulty")


def wilson(k: int, n: int) -> tuple[float, float]:
    """95 % Wilson interval of k successes in n."""
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return float(ci.low), float(ci.high)


def base_policy(out: Path, task: str, demos: int, steps: int, seed: int) -> Path:
    """The family's base checkpoint (trained once per family and seed, on the family's ID demos)."""
    family = get_task(task).family
    root = out / "base" / f"{family}-s{seed}"
    ckpt = root / "ckpt"
    if (ckpt / "meta.json").exists():  # written last by save_checkpoint
        return ckpt
    store_dir = root / "store"
    if not (store_dir / "zarr.json").exists():
        with EpisodeStore.create(store_dir, **task_dims(task)) as store:
            store.commit_many(collect_oracle_demos(task, "id", demos))
    with EpisodeStore.open(store_dir) as store:
        pc = PolicyConfig(obs_dim=store.dims["obs_dim"], act_dim=store.dims["act_dim"])
        result = train_policy(store, pc, TrainConfig(steps=steps, seed=seed), ratio=(1, 0))
    save_checkpoint(ckpt, result.policy, pc, result.normalizer, version=0, extra={"family": family, "seed": seed})
    log.info("base %s seed %d: %.0f s", family, seed, result.seconds)
    return ckpt


def ood_demos(out: Path, task: str, actions: int) -> tuple[Path, float]:
    """A store of successful OOD oracle demos holding >= ``actions`` steps; (path, oracle success over attempts)."""
    root = out / "ood" / task
    info = root / "oracle.json"
    if info.exists() and json.loads(info.read_text())["steps"] >= actions:
        return root / "store", json.loads(info.read_text())["success"]
    attempts: list[bool] = []
    steps, kept = 0, []
    for ep in collect_oracle_demos(
        task, "ood", 10_000, campaign_id="ood", seed=OOD_DEMO_SEED_BASE, source="offline_bc", on_attempt=attempts.append
    ):
        kept.append(ep)
        steps += ep.length
        if steps >= actions and len(attempts) >= 50:
            break
    if (root / "store").exists():
        import shutil

        shutil.rmtree(root / "store")
    with EpisodeStore.create(root / "store", **task_dims(task)) as store:  # unbudgeted: every demo kept
        store.commit_many(kept)
    success = float(np.mean(attempts))
    info.write_text(json.dumps({"steps": steps, "demos": len(kept), "attempts": len(attempts), "success": success}))
    return root / "store", success


def offline_bc_store(path: Path, base_store: Path, demo_store: Path, budget: int) -> tuple[int, int]:
    """D_ID + OOD demos in order, retained up to exactly ``budget`` (truncate); (retained, demos used)."""
    with (
        EpisodeStore.open(base_store) as ids,
        EpisodeStore.open(demo_store) as ood,
        EpisodeStore.create(path, **ids.dims, budgeted_sources=("offline_bc",)) as store,
    ):
        store.set_round_budget(0, budget, "truncate")
        store.commit_many(ids.episode(i) for i in range(ids.n_episodes))
        used = 0
        for i in range(ood.n_episodes):
            if store.ledger(0).remaining == 0:
                break
            store.commit(ood.episode(i))
            used += 1
        return store.ledger(0).retained, used


def evaluate(ckpt_or_result: tuple, task: str, episodes: int) -> int:
    policy, pc, normalizer = ckpt_or_result
    runner = PolicyRunner(policy, normalizer, get_task(task).instruction)
    return evaluate_success(runner, task, "ood", episodes, execute=pc.execute).successes


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / f"suite_difficulty_{args.label}.csv"
    done = set()
    if csv_path.exists():
        with csv_path.open() as f:
            done = {(r["task"], int(r["budget"])) for r in csv.DictReader(f)}
    tasks = args.tasks or task_names()
    for task in tasks:
        spec = get_task(task)
        ckpt = base_policy(out, task, args.demos, args.base_steps, args.seed)
        base_store = ckpt.parent / "store"
        policy, pc, normalizer, _ = load_checkpoint(ckpt)
        demo_store, oracle = ood_demos(out, task, max(args.budgets))
        if (task, 0) not in done:  # B = 0: the base policy
            t0 = time.perf_counter()
            k = evaluate((policy, pc, normalizer), task, args.eval)
            _write(csv_path, args, spec, 0, 0, 0, k, time.perf_counter() - t0, oracle=oracle)
        for budget in args.budgets:
            if (task, budget) in done:
                continue
            t0 = time.perf_counter()
            path = out / "cells" / task / f"B{budget}"
            if path.exists():
                import shutil

                shutil.rmtree(path)
            retained, used = offline_bc_store(path, base_store, demo_store, budget)
            with EpisodeStore.open(path) as store:
                result = train_policy(
                    store,
                    pc,
                    TrainConfig(steps=args.finetune_steps, seed=args.seed + 1),
                    ratio=(1, 1),
                    init_weights=policy.state_dict(),
                    normalizer=normalizer,
                    correction_sources=("offline_bc",),
                )
            k = evaluate((result.policy, pc, normalizer), task, args.eval)
            _write(csv_path, args, spec, budget, retained, used, k, time.perf_counter() - t0, oracle=oracle)
            log.info("%s B=%d retained=%d demos=%d OOD %d/%d", task, budget, retained, used, k, args.eval)


def _write(csv_path, args, spec, budget, retained, used, k, seconds, *, oracle: float) -> None:
    lo, hi = wilson(k, args.eval)
    new = not csv_path.exists()
    with csv_path.open("a", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        if new:
            w.writeheader()
        w.writerow(
            {
                "label": args.label,
                "task": spec.name,
                "family": spec.family,
                "kind": spec.kind,
                "budget": budget,
                "retained": retained,
                "demos_used": used,
                "success_ood": k / args.eval,
                "ci_low": round(lo, 4),
                "ci_high": round(hi, 4),
                "episodes": args.eval,
                "oracle_success_ood": round(oracle, 4),
                "seconds": round(seconds, 1),
            }  # fmt: skip
        )


def plot(out: Path, labels: list[str]) -> Path:
    """Success against retained expert actions, one panel per variant, one line per label (before / after)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for label in labels:
        with (out / f"suite_difficulty_{label}.csv").open() as f:
            rows += list(csv.DictReader(f))
    for r in rows:  # the first suite's variants carry a "-Narrow" suffix: one panel per variant, both suites in it
        r["variant"] = r["task"].removesuffix("-Narrow")
    tasks = list(dict.fromkeys(r["variant"] for r in rows))
    cols = 4
    fig, axes = plt.subplots((len(tasks) + cols - 1) // cols, cols, figsize=(4 * cols, 3 * ((len(tasks) + 3) // 4)))
    for ax, task in zip(np.atleast_1d(axes).ravel(), tasks, strict=False):
        for i, label in enumerate(labels):
            pts = sorted((int(r["retained"]), float(r["success_ood"]), float(r["ci_low"]), float(r["ci_high"]))
                         for r in rows if r["variant"] == task and r["label"] == label)  # fmt: skip
            if not pts:
                continue
            x, y, lo, hi = map(np.array, zip(*pts, strict=True))
            ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o", capsize=2, color=f"C{i}")
        ax.axhline(0.9, color="grey", ls=":", lw=1)
        ax.axvline(800, color="grey", ls=":", lw=1)
        ax.set_title(task, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("retained expert actions", fontsize=8)
    for ax in np.atleast_1d(axes).ravel()[len(tasks) :]:
        ax.axis("off")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=f"C{i}", marker="o", label=label) for i, label in enumerate(labels)]
    fig.legend(handles=handles, loc="upper right", fontsize=8)
    fig.suptitle("Offline BC: OOD success against retained expert actions (95 % Wilson intervals)")
    fig.tight_layout()
    path = out / f"suite_difficulty_{'_'.join(labels)}.png"
    fig.savefig(path, dpi=110)
    return path


def table(out: Path, labels: list[str]) -> str:
    """Markdown: per variant and label, OOD success (%) at each retained budget (B = 0 is the base policy)."""
    rows = []
    for label in labels:
        with (out / f"suite_difficulty_{label}.csv").open() as f:
            rows += list(csv.DictReader(f))
    budgets = sorted({int(r["budget"]) for r in rows})
    lines = ["| variant | suite | oracle | " + " | ".join("base" if b == 0 else f"B={b}" for b in budgets) + " |"]
    lines.append("|---|---|---|" + "---|" * len(budgets))
    for task in dict.fromkeys(r["task"].removesuffix("-Narrow") for r in rows):
        for label in labels:
            mine = {
                int(r["budget"]): r for r in rows if r["task"].removesuffix("-Narrow") == task and r["label"] == label
            }
            if not mine:
                continue
            oracle = float(next(iter(mine.values()))["oracle_success_ood"])
            cells = [f"{100 * float(mine[b]['success_ood']):.0f}" if b in mine else "" for b in budgets]
            lines.append(f"| {task} | {label} | {100 * oracle:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--label", default="suite")
    parser.add_argument("--variants", nargs="*", default=[], help="variant files to register first")
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--budgets", nargs="*", type=int, default=[100, 200, 400, 800, 1600])
    parser.add_argument("--eval", type=int, default=100, help="OOD evaluation seeds per point")
    parser.add_argument("--demos", type=int, default=150)
    parser.add_argument("--base-steps", type=int, default=1500)
    parser.add_argument("--finetune-steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", nargs="*", default=None, help="only plot these labels' CSVs")
    parser.add_argument("--table", nargs="*", default=None, help="only print these labels' CSVs as markdown")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.table is not None:
        print(table(Path(args.out), args.table or [args.label]))  # noqa: T201
        return
    if args.plot is not None:
        print(plot(Path(args.out), args.plot or [args.label]))  # noqa: T201
        return
    if args.variants:
        register_variants(load_variants(args.variants))
    run(args)


if __name__ == "__main__":
    main()
