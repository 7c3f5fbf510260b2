"""Benchmark the episode store: commit throughput and latency, reopen time, sampler throughput.

Compares against 450 env steps/s, one simulated CPU core's throughput (docs/design.md §5): the store writer must never
be the bottleneck of a collection round. Writes only under --out (default: a fresh temp dir).

    python benchmarks/bench_store.py [--out DIR] [--episodes 400] [--length 50]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from tdagger_dist.core.episode import Episode, EpisodeId
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.sampler import MixedChunkSampler
from tdagger_dist.storage.store import DEFAULT_TIME_CHUNK

ENV_STEPS_PER_S_PER_CORE = 450.0


def make(seq: int, *, length: int, dims: tuple[int, int, int], source: str, rng: np.random.Generator) -> Episode:
    obs_dim, act_dim, state_dim = dims
    return Episode(
        episode_id=EpisodeId("bench", 0, seq % 16, 0, seq),
        source=source,
        task="StackCube-Green",
        condition="ood" if source == "correction" else "id",
        seed=seq,
        obs=rng.standard_normal((length, obs_dim), dtype=np.float32),
        action=rng.standard_normal((length, act_dim), dtype=np.float32),
        expert=np.ones(length, bool),  # a 50-step expert suffix (takeover at its first step)
        gate_score=rng.random(length, dtype=np.float32),
        phase=np.zeros(length, np.int8),
        env_state=rng.standard_normal((length, state_dim), dtype=np.float32),
        takeover_step=0,
        policy_version=0,
        success=True,
        threshold=1.0,
        threshold_version=0,
    )


def bench_commit(root: Path, episodes: list[Episode], batch: int, time_chunk: int) -> dict[str, float]:
    store = EpisodeStore.create(
        root,
        obs_dim=episodes[0].obs.shape[1],
        act_dim=episodes[0].action.shape[1],
        state_dim=episodes[0].env_state.shape[1],
        time_chunk=time_chunk,
    )
    store.set_round_budget(0, 10**9)
    lat = []
    t0 = time.perf_counter()
    for i in range(0, len(episodes), batch):
        t = time.perf_counter()
        store.commit_many(episodes[i : i + batch])
        lat.append(time.perf_counter() - t)
    total = time.perf_counter() - t0
    steps = store.n_steps
    store.close()
    t = time.perf_counter()
    EpisodeStore.open(root).close()
    reopen = time.perf_counter() - t
    lat_ms = np.asarray(lat) * 1e3
    return {
        "episodes_per_s": len(episodes) / total,
        "steps_per_s": steps / total,
        "p50_ms": float(np.percentile(lat_ms, 50)),
        "p99_ms": float(np.percentile(lat_ms, 99)),
        "reopen_s": reopen,
    }


def bench_sampler(root: Path, demos: list[Episode], batch_size: int, n_batches: int) -> dict[str, float]:
    store = EpisodeStore.open(root, mode="a")
    store.commit_many(demos)
    t = time.perf_counter()
    sampler = MixedChunkSampler(store, batch_size, chunk=10, seed=0)
    build = time.perf_counter() - t
    sampler.sample()
    t = time.perf_counter()
    for _ in range(n_batches):
        sampler.sample()
    dt = time.perf_counter() - t
    store.close()
    return {"samples_per_s": n_batches * batch_size / dt, "build_s": build}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="directory for the stores (default: temp dir)")
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--length", type=int, default=50)
    parser.add_argument("--dims", type=int, nargs=3, default=(50, 7, 60), metavar=("OBS", "ACT", "STATE"))
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--time-chunks", type=int, nargs="+", default=[DEFAULT_TIME_CHUNK])
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_store_"))
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    dims = tuple(args.dims)
    corr = [make(i, length=args.length, dims=dims, source="correction", rng=rng) for i in range(args.episodes)]
    demos = [make(10**6 + i, length=args.length, dims=dims, source="id_demo", rng=rng) for i in range(args.episodes)]
    print(f"store benchmark: {args.episodes} episodes x {args.length} steps, dims (obs, act, state) = {dims}")
    print(f"output under {out}")
    for time_chunk, batch in [(c, b) for c in args.time_chunks for b in (1, 8)]:
        r = bench_commit(out / f"commit_c{time_chunk}_b{batch}", corr, batch, time_chunk)
        ratio = r["steps_per_s"] / ENV_STEPS_PER_S_PER_CORE
        print(
            f"commit chunk={time_chunk:<4d} batch={batch:<2d} {r['episodes_per_s']:7.1f} episodes/s"
            f" {r['steps_per_s']:7.0f} steps/s"
            f"  latency/call p50 {r['p50_ms']:6.2f} ms p99 {r['p99_ms']:6.2f} ms"
            f"  reopen {r['reopen_s'] * 1e3:.0f} ms  = {ratio:.1f}x one env core"
        )
    s = bench_sampler(out / f"commit_c{time_chunk}_b8", demos, args.batch_size, 200)
    ratio = s["samples_per_s"] / ENV_STEPS_PER_S_PER_CORE
    print(
        f"sampler batch={args.batch_size} chunk=10: {s['samples_per_s']:,.0f} samples/s "
        f"(build {s['build_s'] * 1e3:.0f} ms) = {ratio:,.0f}x one env core"
        f" ({ENV_STEPS_PER_S_PER_CORE:.0f} steps/s)"
    )


if __name__ == "__main__":
    main()
