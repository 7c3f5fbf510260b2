"""Collection throughput: raw ManiSkill stepping vs Ray collection with 1 and 2 collectors, in one run.

    .venv/bin/python benchmarks/bench_collection.py [--task PickCube-Goal] [--budget 400] [--out DIR]

Prints env steps/s of (a) raw stepping with random actions in this process, (b) the same collection on the local
backend (Collector, ThresholdServer, StoreWriter in this process: what the policy, gate, oracle and store cost on top
of the simulator), (c) one Ray collector, (d) two Ray collectors (untrained policy, gate at the median score so
takeovers vary), the 2-vs-1 ratio (target >= 1.7), collection vs raw (target >= 0.7), and Ray overhead per episode (the
collectors' wall time not spent inside ``run_episode``). Measure on a
quiet machine: another busy process on this 2-core box halves everything. Not run in CI.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import ray
import torch

from tdagger_dist.actors.backend import LocalBackend
from tdagger_dist.actors.collector import Collector, CollectorSpec
from tdagger_dist.actors.ray_backend import RayBackend
from tdagger_dist.actors.store_writer import StoreWriter
from tdagger_dist.actors.threshold_server import ThresholdServer
from tdagger_dist.campaign.collect import collect_round
from tdagger_dist.campaign.scheduler import Scheduler
from tdagger_dist.core import BridgePCA
from tdagger_dist.policy import Normalizer, PolicyConfig, PolicyRunner, make_policy, policy_message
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


def collection_rate(backend, n, task, budget, policy_msg, gate_state, gamma, dims, root: Path):
    """Collection of one round through the campaign's scheduler on ``backend`` with ``n`` collectors.

    Returns (env steps/s, overhead per episode, episodes). The overhead is the collectors' wall time not spent inside
    ``run_episode`` (scheduling, serialisation, driver and writer calls); in-process it is the driver's commits.
    """
    tag = f"{backend.name}{n}"
    server = backend.spawn(ThresholdServer, str(root / f"run_{tag}"), label="threshold_server", beta=0.05)
    writer = backend.spawn(StoreWriter, str(root / f"store_{tag}"), label="store_writer", dims=dims)
    server.call("reset", task, gamma, round=0)
    writer.call("set_round_budget", 0, budget, "truncate")
    spec, client = CollectorSpec(task, "ood", "bench", 0), backend.threshold_client(server)
    options = dataclasses.replace(Collector.actor_options, max_restarts=0)
    collectors = [
        backend.spawn(Collector, spec, label=f"collector {i}", options=options, actor_id=i, incarnation=0,
                      threshold_client=client)
        for i in range(n)
    ]  # fmt: skip
    for c in collectors:
        c.call("set_state", {"policy": policy_msg, "gate": gate_state})
    t0 = time.perf_counter()
    stats = collect_round(Scheduler(backend, collectors), writer, round=0)
    wall = time.perf_counter() - t0
    writer.call("close")
    backend.stop([*collectors, writer, server])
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
    msg = policy_message(policy, "vla_flow", config, normalizer, 0)
    raw = raw_steps_per_s(args.task, args.raw_steps)
    setting = (args.task, args.budget, msg, gate.state_dict(), gamma, dims, root)
    local, _, n0 = collection_rate(LocalBackend(), 1, *setting)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    one, over_1, n1 = collection_rate(RayBackend(), 1, *setting)
    two, over_2, n2 = collection_rate(RayBackend(), 2, *setting)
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
