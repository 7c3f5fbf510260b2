"""Collection throughput: raw ManiSkill stepping vs Ray collection with 1 and 2 collectors, in one run.

    .venv/bin/python benchmarks/bench_collection.py [--task PickCube-Goal] [--budget 400] [--out DIR]

Prints env steps/s of (a) raw stepping with random actions in this process, (b) the same collection loop without
Ray (Collector, ThresholdServer, StoreWriter in this process: what the policy, gate, oracle and store cost on top of
the simulator), (c) one collector, (d) two collectors (untrained policy, gate at the median score so takeovers
vary), the 2-vs-1 ratio (target >= 1.7), collection vs raw (target >= 0.7), and Ray overhead per episode (the
collectors' wall time not spent inside ``run_episode``). Measure on a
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

from tdagger_dist.actors.collector import Collector
from tdagger_dist.actors.factory import collector_actor, server_name, store_writer_actor, threshold_server_actor
from tdagger_dist.actors.store_writer import StoreWriter
from tdagger_dist.actors.threshold_server import ThresholdServer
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


def in_process_rate(task, budget, policy_msg, gate_state, gamma, dims, root: Path) -> tuple[float, int]:
    """The same Collector, ThresholdServer and StoreWriter called in a plain loop: collection without Ray."""
    server = ThresholdServer(root / "local_run", beta=0.05)
    server.reset(task, gamma, round=0)
    writer = StoreWriter(root / "local_store", dims=dims)
    writer.set_round_budget(0, budget, "truncate")
    kw = {"task": task, "condition": "ood", "incarnation": 0, "campaign_id": "bench", "campaign_seed": 0}
    collector = Collector(actor_id=0, threshold_client=server, **kw)
    collector.set_policy(*policy_msg)
    collector.set_gate(gate_state)
    t0, steps, seq = time.perf_counter(), 0, 0
    while not writer.ledger(0)["is_full"]:
        result = collector.run_episode(0, seq)
        steps, seq = steps + result.env_steps, seq + 1
        if result.episode.takeover_step is not None:
            writer.commit([result.episode])
    rate = steps / (time.perf_counter() - t0)
    writer.close()
    return rate, seq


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
    local, n0 = in_process_rate(args.task, args.budget, msg, gate.state_dict(), gamma, dims, root)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    one, over_1, n1 = collection_rate(args.task, 1, args.budget, msg, gate.state_dict(), gamma, dims, root)
    two, over_2, n2 = collection_rate(args.task, 2, args.budget, msg, gate.state_dict(), gamma, dims, root)
    ray.shutdown()
    print(f"raw ManiSkill stepping, random actions (1 process): {raw:7.0f} env steps/s")
    print(
        f"collection in-process, no Ray (policy + gate + oracle + store): {local:7.0f} env steps/s = "
        f"{local / raw:.2f} of raw; {n0} episodes"
    )
    print(
        f"collection, 1 collector:  {one:7.0f} env steps/s = {one / raw:.2f} of raw, {one / local:.2f} of "
        f"in-process; {n1} episodes, Ray overhead {1000 * over_1:.1f} ms/episode"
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
