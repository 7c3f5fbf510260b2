"""The camera pi_0 recipe, one lever at a time: demos, encoder, augmentation, EMA, chunking, training length.

Each run trains a camera policy by behaviour cloning on oracle demos rendered at ``--size`` pixels (every
``--stride``-th step), evaluates it on ``--eval`` held-out ID episodes (evaluation seeds, never demo seeds) and, if
asked, OOD episodes of the variant, and appends one row to ``<out>/levers.csv``: what was set, training time and
throughput, ID (and OOD) success. Demos are cached under ``--cache`` by (family, size, stride) and extended when a
run asks for more; a run with fewer uses the first ones. ``--keep`` saves the checkpoint under
``<out>/checkpoints/<name>`` (adoptable as ``base.checkpoint``).

    python benchmarks/camera_recipe.py --name kp_shift --task PickCube-Goal --size 64 --demos 300 \\
        --encoder keypoints --shift 4 --steps 6000 --eval 100

One torch thread unless ``--threads``; pin the process (``taskset -c 0``) when something else runs beside it.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from tdagger_dist.learner.train import TrainConfig, TrainProgress, train_policy
from tdagger_dist.policy import PolicyConfig, PolicyRunner
from tdagger_dist.policy.checkpoint import save_checkpoint
from tdagger_dist.rollouts.autonomous import EVAL_SEED_BASE, evaluate_success
from tdagger_dist.sim.demos import DEMO_SEED_BASE, collect_oracle_demos
from tdagger_dist.sim.factory import camera_kwargs, env_dims, make_env, object_position_columns
from tdagger_dist.sim.registry import get_task
from tdagger_dist.storage import EpisodeStore

FIELDS = [
    "name", "task", "size", "stride", "demos", "demo_noise", "demo_steps", "encoder", "patch", "keypoints",
    "image_tokens", "chunk", "execute", "steps", "batch_size", "lr", "shift", "ema", "aux_weight", "seed", "train_s",
    "samples_per_s",
    "final_loss", "id_episodes", "id_successes", "id_success", "ood_episodes", "ood_successes", "ood_success",
    "eval_s",
]  # fmt: skip


def demo_store(cache: Path, task: str, size: int, stride: int, n: int, noise: float = 0.0) -> Path:
    """A store of exactly ``n`` ID oracle demos of ``task``'s family at ``size`` pixels (cached, extended on demand).

    ``noise`` > 0: the demos execute noisy actions and record the oracle's clean ones (``run_oracle_episode``).
    """
    spec = get_task(task)
    full = cache / (f"{spec.family}-{size}px-stride{stride}" + (f"-noise{noise:g}" if noise else ""))
    have = 0
    if full.exists():
        with EpisodeStore.open(full) as store:
            have = store.n_episodes
    if have < n:
        if not full.exists():
            env = make_env(task, "id", **camera_kwargs(size))
            try:
                dims = env_dims(env)
            finally:
                env.close()
            EpisodeStore.create(
                full, obs_dim=dims["obs_dim"], act_dim=dims["act_dim"], state_dim=dims["state_dim"],
                task=spec.name, family=spec.family, image_size=dims.get("image_size"),
            ).close()  # fmt: skip
        start = time.perf_counter()
        # Demo seeds continue after the ones already used (a failed oracle run skips a seed).
        first = DEMO_SEED_BASE + _next_offset(full)
        with EpisodeStore.open(full, mode="a") as store:
            for i, ep in enumerate(
                collect_oracle_demos(
                    task,
                    "id",
                    n - have,
                    campaign_id=f"demos{first}",
                    seed=first,
                    camera_size=size,
                    image_stride=stride,
                    action_noise=noise,
                ),  # fmt: skip
                1,
            ):
                store.commit(ep)
                print(f"\rdemos {have + i}/{n} ({time.perf_counter() - start:.0f} s)", end="", flush=True)
        print()
    if max(have, n) == n:  # the cache holds exactly n
        return full
    subset = cache / f"{full.name}-n{n}"
    if not subset.exists():
        tmp = subset.with_name(subset.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        with EpisodeStore.open(full) as src:
            dims = src.dims
            out = EpisodeStore.create(
                tmp, obs_dim=dims["obs_dim"], act_dim=dims["act_dim"], state_dim=dims["state_dim"],
                task=src.task, family=src.family, image_size=src.image_size,
            )  # fmt: skip
            with out:
                for i in range(n):
                    out.commit(src.episode(i))
        tmp.rename(subset)
    return subset


def _next_offset(store_path: Path) -> int:
    with EpisodeStore.open(store_path) as store:
        seeds = [int(r["seed"]) for r in store.metadata()]
    return (max(seeds) - DEMO_SEED_BASE + 1) if seeds else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--name", required=True, help="the row's name (and the checkpoint's, with --keep)")
    p.add_argument("--task", default="PickCube-Goal", help="a suite variant; demos and ID episodes use its family")
    p.add_argument("--size", type=int, default=64, help="camera pixels; 0: the state policy on the same demos")
    p.add_argument("--stride", type=int, default=1, help="render every STRIDE-th demo step")
    p.add_argument("--demos", type=int, default=150)
    p.add_argument("--demo-noise", type=float, default=0.0, help="sd of the noise on the demos' executed actions")
    p.add_argument("--encoder", choices=["patch", "keypoints"], default="keypoints")
    p.add_argument("--patch", type=int, default=16)
    p.add_argument("--keypoints", type=int, default=32)
    p.add_argument("--image-tokens", type=int, default=4)
    p.add_argument("--chunk", type=int, default=10)
    p.add_argument("--execute", type=int, default=5)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--shift", type=int, default=0, help="random-shift augmentation, pixels")
    p.add_argument("--ema", type=float, default=0.0, help="EMA decay of the weights (0: off)")
    p.add_argument("--aux-weight", type=float, default=0.0, help="keypoints regress the objects' positions (0: off)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval", type=int, default=100, help="held-out ID episodes")
    p.add_argument("--ood", type=int, default=0, help="OOD episodes of --task")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cache", default="runs/camera_recipe_cache")
    p.add_argument("--out", default="benchmarks/results/camera_recipe")
    p.add_argument("--keep", action="store_true", help="save the checkpoint under OUT/checkpoints/NAME")
    p.add_argument("--checkpoint", help="evaluate this checkpoint instead of training (diagnostics)")
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED_BASE, help="first evaluation seed (demo seeds: 1000000)")
    p.add_argument("--blank-frames", action="store_true", help="show the policy a grey frame (does it use the camera?)")
    p.add_argument(
        "--condition", choices=["id", "ood"], default="id", help="with --checkpoint: the episodes' condition"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out, cache = Path(args.out), Path(args.cache)
    out.mkdir(parents=True, exist_ok=True)
    cache.mkdir(parents=True, exist_ok=True)

    if args.checkpoint:
        return _diagnose(args)
    store_path = demo_store(cache, args.task, args.size, args.stride, args.demos, args.demo_noise)
    aux_columns = object_position_columns(args.task) if args.aux_weight > 0 else None
    with EpisodeStore.open(store_path) as store:
        dims = store.dims
        demo_steps = store.n_steps
        config = PolicyConfig(
            obs_dim=dims["obs_dim"], act_dim=dims["act_dim"], chunk=args.chunk, execute=args.execute,
            image_size=args.size, image_patch=args.patch, image_encoder=args.encoder,
            image_keypoints=args.keypoints, image_tokens=args.image_tokens,
            aux_dim=len(aux_columns) if aux_columns else 0,
        )  # fmt: skip
        train = TrainConfig(
            steps=args.steps, batch_size=args.batch_size, lr=args.lr, image_shift=args.shift, ema=args.ema,
            aux_weight=args.aux_weight, seed=args.seed,
        )  # fmt: skip

        def progress(pr: TrainProgress) -> None:
            print(
                f"\rtrain {pr.step}/{pr.total} loss {pr.loss:.4f} {pr.samples_per_s:.0f} samples/s", end="", flush=True
            )

        result = train_policy(
            store, config, train, ratio=(1, 0), on_progress=progress, progress_every=100, aux_columns=aux_columns
        )
        print()
    spec = get_task(args.task)
    runner = PolicyRunner(result.policy, result.normalizer, spec.instruction)
    start = time.perf_counter()
    counts: dict[str, tuple[int, int]] = {}
    for condition, n in (("id", args.eval), ("ood", args.ood)):
        if n == 0:
            continue
        done = [0, 0]

        def tick(r, done=done, n=n, condition=condition) -> None:  # noqa: ANN001
            done[0] += 1
            done[1] += int(r.success)
            print(f"\revaluate {condition} {done[0]}/{n}: {done[1]} successes", end="", flush=True)

        s = evaluate_success(
            runner, args.task, condition, n, execute=args.execute, seed=EVAL_SEED_BASE, on_episode=tick
        )
        print()
        counts[condition] = (s.episodes, s.successes)
    eval_s = time.perf_counter() - start
    id_n, id_k = counts.get("id", (0, 0))
    ood_n, ood_k = counts.get("ood", (0, 0))
    row = {
        "name": args.name, "task": args.task, "size": args.size, "stride": args.stride, "demos": args.demos,
        "demo_noise": args.demo_noise, "demo_steps": demo_steps, "encoder": args.encoder if args.size else "state",
        "patch": args.patch if args.encoder == "patch" else "",
        "keypoints": args.keypoints if args.encoder == "keypoints" and args.size else "",
        "image_tokens": config.n_image_tokens, "chunk": args.chunk, "execute": args.execute, "steps": args.steps,
        "batch_size": args.batch_size, "lr": args.lr, "shift": args.shift, "ema": args.ema,
        "aux_weight": args.aux_weight, "seed": args.seed,
        "train_s": round(result.seconds, 1), "samples_per_s": round(result.samples_per_s, 1),
        "final_loss": round(float(np.mean(result.losses[-100:])), 5),
        "id_episodes": id_n, "id_successes": id_k, "id_success": round(id_k / id_n, 4) if id_n else "",
        "ood_episodes": ood_n, "ood_successes": ood_k, "ood_success": round(ood_k / ood_n, 4) if ood_n else "",
        "eval_s": round(eval_s, 1),
    }  # fmt: skip
    table = out / "levers.csv"
    rows = []
    if table.exists():  # rewritten whole: a row of an older run lacks a column added since (left blank)
        with table.open(newline="") as f:
            rows = list(csv.DictReader(f))
    tmp = table.with_name(table.name + ".partial")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS, restval="")
        w.writeheader()
        w.writerows([*rows, row])
    os.replace(tmp, table)
    write_table(out)
    if args.keep:
        save_checkpoint(
            out / "checkpoints" / args.name, result.policy, config, result.normalizer, version=0,
            extra={"task": args.task, "train_steps": args.steps, "recipe": row, "command": " ".join(sys.argv)},
        )  # fmt: skip
    print(json.dumps(row))
    return 0


def write_table(out: Path) -> Path:
    """``levers.md``: every row of ``levers.csv`` as a table (what was set, training cost, ID success)."""
    with (out / "levers.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    lines = ["# Camera pi_0: one lever per row (benchmarks/camera_recipe.py)", "",
             "ID success on held-out evaluation seeds (never demo seeds); training time on one CPU thread. "
             "Every number is a column of `levers.csv`.", "",
             "| name | task | px | demos (noise) | encoder | chunk/exec | steps x batch | shift | EMA | aux | train | "
             "samples/s | final loss | ID success | OOD success |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        encoder = r["encoder"] + {"patch": f" {r['patch']}", "keypoints": f" K={r['keypoints']}"}.get(r["encoder"], "")
        noise = f" ({r['demo_noise']})" if r.get("demo_noise") not in ("", "0.0", None) else ""
        ood = f"{r['ood_successes']}/{r['ood_episodes']}" if r["ood_episodes"] not in ("", "0") else "-"
        cells = [
            r["name"], r["task"], r["size"], f"{r['demos']}{noise}", encoder, f"{r['chunk']}/{r['execute']}",
            f"{r['steps']} x {r['batch_size']}", r["shift"], r["ema"], r.get("aux_weight") or "0",
            f"{float(r['train_s']) / 60:.0f} min",
            f"{float(r['samples_per_s']):.0f}", r["final_loss"], f"{r['id_successes']}/{r['id_episodes']}", ood,
        ]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    path = out / "levers.md"
    path.write_text("\n".join(lines) + "\n")
    return path


class _GreyFrames:
    """A runner whose camera shows a uniform grey frame: what the policy does without the picture."""

    def __init__(self, runner: PolicyRunner) -> None:
        self.runner, self.config = runner, runner.config

    def act_chunk(self, obs, deterministic=True, rng_seed=None, *, image=None):  # noqa: ANN001, ANN201
        grey = None if image is None else np.full_like(np.asarray(image), 128)
        return self.runner.act_chunk(obs, deterministic, rng_seed, image=grey)


def _diagnose(args: argparse.Namespace) -> int:
    """ID success of a saved checkpoint on ``--eval`` episodes from ``--eval-seed``, optionally with grey frames."""
    from tdagger_dist.policy import load_runner

    spec = get_task(args.task)
    runner, meta = load_runner(args.checkpoint, spec.instruction)
    policy = _GreyFrames(runner) if args.blank_frames else runner
    s = evaluate_success(
        policy, args.task, args.condition, args.eval, execute=runner.config.execute, seed=args.eval_seed
    )
    print(json.dumps({"checkpoint": args.checkpoint, "task": args.task, "condition": args.condition,
                      "eval_seed": args.eval_seed, "blank_frames": args.blank_frames,
                      "episodes": s.episodes, "successes": s.successes, "seconds": round(s.seconds, 1)}))  # fmt: skip
    return 0


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    sys.exit(main())
