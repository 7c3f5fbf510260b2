"""One TimelyDAgger round in-process: gate construction -> gated OOD collection with FTA -> 1:1 fine-tune -> success.

    .venv/bin/python benchmarks/finetune_gain.py --store S --ckpt C --task StackCube-Green --out DIR

``--store`` holds the ID demos the base checkpoint ``--ckpt`` was trained on (``tdagger demos`` / ``tdagger train``).
Writes the correction store and the fine-tuned checkpoint under --out, prints JSON. Not run in CI.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from tdagger_dist.campaign.sequential import calibrate_threshold, collect_corrections, fit_gate
from tdagger_dist.core import FeedbackGuidedThresholdAdaptation
from tdagger_dist.evaluation import evaluate_success
from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.policy import PolicyRunner, load_checkpoint, save_checkpoint
from tdagger_dist.sim import get_task
from tdagger_dist.storage import EpisodeStore

EVAL_SEED = 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", required=True)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--budget", type=int, default=1500, help="retained expert actions")
    p.add_argument("--rank", type=int, default=16)
    p.add_argument("--alpha", type=float, default=0.05)
    p.add_argument("--beta", type=float, default=0.05)
    p.add_argument("--no-fta", action="store_true")
    p.add_argument("--cal-rollouts", type=int, default=30)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--episodes", type=int, default=50)
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = get_task(args.task)
    policy, pc, normalizer, meta = load_checkpoint(args.ckpt)
    runner = PolicyRunner(policy, normalizer, spec.instruction)
    t0 = time.perf_counter()
    store_dir = out / "store"
    if store_dir.exists():
        shutil.rmtree(store_dir)
    shutil.copytree(args.store, store_dir, ignore=shutil.ignore_patterns("writer.lock"))
    row = {"task": args.task, "budget": args.budget, "fta": not args.no_fta}
    with EpisodeStore.open(store_dir, mode="a") as store:
        gate = fit_gate(runner, store, args.rank)
        threshold, n_cal = calibrate_threshold(gate, runner, args.task, args.cal_rollouts, alpha=args.alpha)
        row.update(threshold=threshold, calibration_rollouts=n_cal)
        store.set_round_budget(1, args.budget, "truncate")
        fta = FeedbackGuidedThresholdAdaptation(threshold, pc.execute, beta=args.beta)
        log = collect_corrections(
            runner, gate, fta, store, task=args.task, round=1, campaign_id="ft", use_fta=not args.no_fta
        )
        row["collect"] = {
            "episodes": log.episodes,
            "takeovers": len(log.takeover_steps),
            "mean_takeover_step": float(np.mean(log.takeover_steps)),
            "gamma_final": fta.threshold,
            "ledger": store.ledger(1).summary(),
        }
        result = train_policy(
            store,
            pc,
            TrainConfig(steps=args.steps),
            ratio=(1, 1),
            init_weights=policy.state_dict(),
            normalizer=normalizer,
        )
    save_checkpoint(out / "ckpt", result.policy, pc, normalizer, version=1, extra={"task": args.task})
    tuned = PolicyRunner(result.policy, normalizer, spec.instruction)
    for name, r in (("base", runner), ("finetuned", tuned)):
        for condition in ("id", "ood"):
            s = evaluate_success(r, args.task, condition, args.episodes, execute=pc.execute, seed=EVAL_SEED)
            row[f"{name}_{condition}_success"] = s.success_rate
    row["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(row), flush=True)
    (out / "result.json").write_text(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()
