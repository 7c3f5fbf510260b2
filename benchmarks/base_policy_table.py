"""Base-policy table: for each suite variant, oracle ID demos -> behaviour cloning -> ID/OOD autonomous success.

    .venv/bin/python benchmarks/base_policy_table.py --out runs/base_table [--tasks A B ...] [--demos 200]

Writes one store and checkpoint per task under --out and prints (and saves) the table as JSON lines. Not run in CI.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tdagger_dist.evaluation import evaluate_success
from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.policy import PolicyConfig, PolicyRunner, load_checkpoint, save_checkpoint
from tdagger_dist.sim import get_task, task_names
from tdagger_dist.sim.demos import collect_oracle_demos
from tdagger_dist.sim.factory import task_dims
from tdagger_dist.storage import EpisodeStore


def train_base(task: str, out: Path, demos: int, steps: int) -> dict:
    """Oracle ID demos and behaviour cloning for ``task``; writes ``out/task/{store,ckpt}``."""
    t0 = time.perf_counter()
    store_dir = out / task / "store"
    if not (store_dir / "zarr.json").exists():
        with EpisodeStore.create(store_dir, **task_dims(task)) as store:
            store.commit_many(collect_oracle_demos(task, "id", demos))
    t_demos = time.perf_counter() - t0
    with EpisodeStore.open(store_dir) as store:
        n_steps = store.n_steps
        pc = PolicyConfig(obs_dim=store.dims["obs_dim"], act_dim=store.dims["act_dim"])
        result = train_policy(store, pc, TrainConfig(steps=steps), ratio=(1, 0))
    save_checkpoint(out / task / "ckpt", result.policy, pc, result.normalizer, version=0, extra={"task": task})
    return {
        "demos": demos,
        "demo_steps": n_steps,
        "demo_s": round(t_demos, 1),
        "train_steps": steps,
        "train_s": round(result.seconds, 1),
        "final_loss": round(result.losses[-1], 4),
    }


def evaluate(task: str, ckpt: Path, episodes: int, conditions: tuple[str, ...]) -> dict:
    """Autonomous success of a checkpoint on ``task`` per condition, 50 held-out seeds by default."""
    policy, pc, normalizer, _ = load_checkpoint(ckpt)
    runner = PolicyRunner(policy, normalizer, get_task(task).instruction)
    return {
        f"{c}_success": evaluate_success(runner, task, c, episodes, execute=pc.execute).success_rate for c in conditions
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--demos", type=int, default=200)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument(
        "--share-base",
        action="store_true",
        help="the tasks share one ID setting (e.g. the StackPyramid variants): train once, on the first",
    )
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = args.tasks or task_names()
    shared: dict = {}
    for task in tasks:
        if args.share_base and shared:  # same ID setting as tasks[0]: its policy and ID success carry over
            row = {
                "task": task,
                "base": tasks[0],
                **shared,
                **evaluate(task, out / tasks[0] / "ckpt", args.episodes, ("ood",)),
            }
        else:
            row = {"task": task, **train_base(task, out, args.demos, args.steps)}
            row.update(evaluate(task, out / task / "ckpt", args.episodes, ("id", "ood")))
            if args.share_base:
                shared = {"id_success": row["id_success"]}
        print(json.dumps(row), flush=True)
        with (out / "table.jsonl").open("a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
