"""Benchmark campaign policies on this CPU: per-query latency, training throughput, gate cost vs. a query.

Prints, per batch-1 query of the numpy runner (what a collector calls before each block of Δ actions): median and
p99 latency of a deterministic and a sampled chunk; learner throughput (forward + backward + Adam step of the flow
loss at batch 256, samples/s); and the Bridge-PCA score (rank 16, fitted on 2000 random 128-d features) as a
fraction of a deterministic query. Single-threaded by default (collectors share cores). Writes nothing.
``--policy`` (repeatable) names registered policies: ``vla_flow`` (default), and with the lerobot route
``lerobot_act`` and ``lerobot_diffusion``, measured one after the other in this run. ``--image-size`` (repeatable;
0 = state) measures ``vla_flow`` with camera frames of that size too (``--image-patch``, default 16), each query
and training sample carrying one random frame, and ends with the camera/state ratios measured in this run.

    python benchmarks/bench_policy.py [--policy vla_flow --policy lerobot_act] [--d-model 128] [--obs-dim 48]
                                      [--queries 200] [--train-steps 20] [--threads 1]
                                      [--image-size 0 --image-size 64] [--train-batch 256]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from tdagger_dist.core import BridgePCA
from tdagger_dist.policy import Normalizer, PolicyConfig, PolicyRunner, make_policy

ENV_STEPS_PER_S_PER_CORE = 450.0  # docs/design.md §5


def timed(fn, n: int, warmup: int = 20) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def describe(name: str, seconds: np.ndarray) -> float:
    med = float(np.median(seconds))
    print(f"  {name:<28s} median {med * 1e3:7.3f} ms   p99 {np.quantile(seconds, 0.99) * 1e3:7.3f} ms")
    return med


def bench_queries(runner: PolicyRunner, obs: np.ndarray, n: int, frame: np.ndarray | None = None) -> float:
    print(f"policy query, batch 1 ({n} queries):")
    seen = {} if frame is None else {"image": frame}
    det = describe("deterministic act_chunk", timed(lambda: runner.act_chunk(obs, **seen), n))
    seeds = iter(range(10**9))
    describe("sampled act_chunk (seeded)", timed(lambda: runner.act_chunk(obs, False, next(seeds), **seen), n))
    describe("bridge only", timed(lambda: runner.bridge(obs, **seen), n))
    return det


def bench_training(name: str, config: PolicyConfig, steps: int, batch: int = 256) -> float:
    policy = make_policy(name, config).train()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(batch, config.obs_dim, generator=g)
    instr = torch.randn(1, config.instruction_dim, generator=g)
    chunk = torch.randn(batch, config.chunk, config.act_dim, generator=g)
    mask = torch.ones(batch, config.chunk, dtype=torch.bool)
    size = config.image_size
    seen = {"image": torch.randint(0, 256, (batch, size, size, 3), dtype=torch.uint8, generator=g)} if size else {}

    def step() -> None:
        loss = policy.flow_loss(obs, instr, chunk, mask, generator=g, **seen).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    seconds = timed(step, steps, warmup=3)
    med = float(np.median(seconds))
    print(f"training, batch {batch} ({steps} steps): median step {med * 1e3:.1f} ms = {batch / med:,.0f} samples/s")
    return batch / med


def bench_gate(det_query_s: float, n: int, d: int = 128) -> None:
    rng = np.random.default_rng(0)
    gate = BridgePCA(rank=16).fit(rng.standard_normal((2000, d)))
    z = rng.standard_normal(d).astype(np.float32)
    med = float(np.median(timed(lambda: gate.score(z), n)))
    print(
        f"Bridge-PCA score (rank 16, d={d}): median {med * 1e6:.1f} us = {med / det_query_s:.1%} of a deterministic "
        "query"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obs-dim", type=int, default=48)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--train-steps", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--policy", action="append", help="a registered policy name; repeat for more")
    parser.add_argument("--d-model", type=int, default=128)
    parser.add_argument("--image-size", type=int, action="append", help="camera frame size (0: state); repeat")
    parser.add_argument("--image-patch", type=int, default=16)
    parser.add_argument("--train-batch", type=int, default=256)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = {}
    for name in args.policy or ["vla_flow"]:
        for size in args.image_size or [0]:
            if size and name != "vla_flow":
                print(f"\n{name}: camera frames are vla_flow's only; skipped at image size {size}")
                continue
            results[(name, size)] = bench_policy(name, args, size)
    base = {name: results.get((name, 0)) for name, _ in results}
    for (name, size), (query_s, samples_s) in results.items():
        if size and base.get(name):
            q0, s0 = base[name]
            print(f"{name} {size}x{size} vs state, this run: query {query_s / q0:.2f}x the time, "
                  f"training {samples_s / s0:.2f}x the samples/s ({samples_s:,.0f} against {s0:,.0f})")  # fmt: skip


def bench_policy(name: str, args: argparse.Namespace, image_size: int = 0) -> tuple[float, float]:
    """Every measurement of one policy: returns (deterministic query seconds, training samples/s)."""
    torch.manual_seed(0)
    camera = {"image_size": image_size, "image_patch": args.image_patch} if image_size else {}
    config = PolicyConfig(obs_dim=args.obs_dim, d_model=args.d_model, **camera)
    policy = make_policy(name, config)
    n_params = sum(p.numel() for p in policy.parameters())
    print(
        f"\n{name}: {type(policy).__name__} {config.model_dump()}  ({n_params:,} parameters, torch "
        f"{torch.__version__}, {torch.get_num_threads()} thread(s))"
    )
    rng = np.random.default_rng(0)
    normalizer = Normalizer().fit(rng.standard_normal((1000, config.obs_dim)), rng.uniform(-1, 1, (1000, 7)))
    runner = PolicyRunner(policy, normalizer, "pick up the red cube and stack it on the green cube")
    obs = rng.standard_normal(config.obs_dim).astype(np.float32)
    frame = rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8) if image_size else None
    det = bench_queries(runner, obs, args.queries, frame)
    per_step_ms = det / config.execute * 1e3
    env_ms = 1e3 / ENV_STEPS_PER_S_PER_CORE
    print(
        f"  -> {per_step_ms:.2f} ms of policy time per executed action (Δ={config.execute}) "
        f"vs {env_ms:.2f} ms per env step"
    )
    samples_s = bench_training(name, config, args.train_steps, args.train_batch)
    bench_gate(det, args.queries, d=config.bridge_dim)
    return det, samples_s


if __name__ == "__main__":
    main()
