"""Collection throughput: raw ManiSkill stepping vs Ray collection with 1 and 2 collectors, in one run.

    .venv/bin/python benchmarks/bench_collection.py [--task PickCube-Goal] [--budget 400] [--out DIR]

Prints env steps/s of (a) raw stepping with random actions in this process, (b) one collector, (c) two collectors
(untrained policy, gate at the median score so takeovers vary), the 2-vs-1 ratio (target >= 1.7) and collection vs
raw (target >= 0.7), and Ray overhead per episode (wall time minus the collectors' own episode time). Measure on a
quiet machine: another busy process on this 2-core box halves everything. Not run in CI.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import ray
import torch

from tdagger_dist.actors.factory import collector_actor, server_name, store_writer_actor, threshold_server_actor
from tdagger_dist.campaign.collect import collect_distributed
from tdagger_dist.core import BridgePCA
from tdagger_dist.policy import Normalizer, PolicyConfig, PolicyRunner, make_policy, weights_to_numpy
from tdagger_dist.sim import get_task
from tdagger_dist.sim.demos import collect_oracle_demos
from tdagger_dist.sim.factory import make_env, task_dims


def raw_steps_per_s(task: str, steps: int) -> float:
    env = make_env(task, "ood")
    env.reset(0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, 7)).astype(np.float32)
    t0 = time.perf_counter()
    for i, a in enumerate(actions):
        if env.steps >= env.horizon:
            env.reset(i)
        env.step(a)
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def collection_rate(task, n, budget, policy_msg, gate_state, gamma, dims, root: Path) -> tuple[float, float]:
    server = threshold_server_actor(str(root / f"run{n}"), beta=0.05)
    writer = store_writer_actor(str(root / f"store{n}"), dims=dims)
    ray.get([server.reset.remote(task, gamma, round=0), writer.set_round_budget.remote(0, budget, "truncate")])
    kw = {"task": task, "condition": "ood", "incarnation": 0, "campaign_id": "bench", "campaign_seed": 0}
    collectors = [collector_actor(server_name(str(root / f"run{n}")), actor_id=i, **kw) for i in range(n)]
    ray.get(
        [c.set_policy.remote(*policy_msg) for c in collectors] + [c.set_gate.remote(gate_state) for c in collectors]
    )
    ray.get([c.ready.remote() for c in collectors])
    t0 = time.perf_counter()
    stats = collect_distributed(collectors, writer, round=0)
    wall = time.perf_counter() - t0
    for c in collectors:
        ray.kill(c)
    # Ray overhead: collector time not spent inside run_episode (scheduling, serialisation, driver and writer calls)
    overhead = (n * wall - stats.collector_seconds) / stats.episodes
    return stats.env_steps / wall, overhead, stats.episodes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PickCube-Goal")
    p.add_argument("--budget", type=int, default=400)
    p.add_argument("--raw-steps", type=int, default=2000)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="bench_collection_"))
    torch.manual_seed(0)
    dims = task_dims(args.task)
    demos = list(collect_oracle_demos(args.task, "id", 4))
    obs = np.concatenate([d.obs for d in demos])
    config = PolicyConfig(obs_dim=dims["obs_dim"])
    policy = make_policy("vla_flow", config).eval()
    normalizer = Normalizer().fit(obs, np.concatenate([d.action for d in demos]))
    runner = PolicyRunner(policy, normalizer, get_task(args.task).instruction)
    gate = BridgePCA(rank=4).fit(runner.bridge(obs))
    gamma = float(np.median(gate.score_batch(runner.bridge(obs))))
    msg = (0, weights_to_numpy(policy), config.model_dump(mode="json"), normalizer.state_dict())
    raw = raw_steps_per_s(args.task, args.raw_steps)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    one, over_1, n1 = collection_rate(args.task, 1, args.budget, msg, gate.state_dict(), gamma, dims, root)
    two, over_2, n2 = collection_rate(args.task, 2, args.budget, msg, gate.state_dict(), gamma, dims, root)
    ray.shutdown()
    print(f"raw ManiSkill stepping, random actions (1 process): {raw:7.0f} env steps/s")
    print(
        f"collection, 1 collector:  {one:7.0f} env steps/s = {one / raw:.2f} of raw; {n1} episodes, "
        f"Ray overhead {1000 * over_1:.1f} ms/episode"
    )
    print(
        f"collection, 2 collectors: {two:7.0f} env steps/s = {two / (2 * raw):.2f} of 2x raw; {n2} episodes, "
        f"Ray overhead {1000 * over_2:.1f} ms/episode"
    )
    print(
        f"2 vs 1 collectors: {two / one:.2f}x (target >= 1.7); collection vs raw: 1 collector {one / raw:.2f}, "
        f"2 collectors {two / (2 * raw):.2f} of two raw processes (target >= 0.7)"
    )


if __name__ == "__main__":
    main()
