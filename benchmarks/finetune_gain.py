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

from tdagger_dist.core import BridgePCA, FeedbackGuidedThresholdAdaptation
from tdagger_dist.core.episode import EpisodeId
from tdagger_dist.evaluation import evaluate_success, run_rollout
from tdagger_dist.evaluation.gated import bridge_pca_rule, run_gated_episode, to_episode
from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.policy import PolicyRunner, load_checkpoint, save_checkpoint
from tdagger_dist.sim import get_task
from tdagger_dist.sim.factory import make_env
from tdagger_dist.storage import EpisodeStore

CAL_SEED, COLLECT_SEED, EVAL_SEED = 500_000, 600_000, 0


def fit_gate(runner: PolicyRunner, store: EpisodeStore, rank: int) -> BridgePCA:
    obs = np.concatenate([store.episode(int(i)).obs for i in store.episode_indices(source=["id_demo"])])
    return BridgePCA(rank).fit(runner.bridge(obs))


def calibrate(gate: BridgePCA, runner: PolicyRunner, task: str, n: int, alpha: float) -> tuple[float, int]:
    env = make_env(task, "id")
    feats = []
    for i in range(n):
        r = run_rollout(env, runner, CAL_SEED + i, execute=runner.config.execute)
        if r.success:
            feats.append(r.bridge)
    env.close()
    return gate.calibrate(feats, alpha=alpha), len(feats)


def collect(runner, gate, threshold, task, store, budget, fta_on, beta):
    spec = get_task(task)
    env = make_env(task, "ood")
    fta = FeedbackGuidedThresholdAdaptation(threshold, runner.config.execute, beta=beta)
    store.set_round_budget(1, budget, "truncate")
    gammas, takeovers, seq = [threshold], [], 0
    while not store.ledger(1).is_full and seq < 400:
        ep = run_gated_episode(
            env, runner, bridge_pca_rule(gate, fta.threshold), COLLECT_SEED + seq, execute=runner.config.execute
        )
        episode = to_episode(
            ep,
            episode_id=EpisodeId("ft", 1, 0, 0, seq),
            task=task,
            condition="ood",
            instruction=spec.instruction,
            policy_version=0,
            threshold=fta.threshold,
            threshold_version=len(gammas) - 1,
        )
        if ep.takeover_step is not None:
            takeovers.append(ep.takeover_step)
            store.commit(episode)
            if fta_on:
                gammas.append(fta.update(ep.timing_feedback(fta)))
        seq += 1
    env.close()
    return {
        "episodes": seq,
        "takeovers": len(takeovers),
        "mean_takeover_step": float(np.mean(takeovers)),
        "gamma_final": fta.threshold,
        "ledger": store.ledger(1).summary(),
    }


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
        threshold, n_cal = calibrate(gate, runner, args.task, args.cal_rollouts, args.alpha)
        row.update(threshold=threshold, calibration_rollouts=n_cal)
        row["collect"] = collect(runner, gate, threshold, args.task, store, args.budget, not args.no_fta, args.beta)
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
