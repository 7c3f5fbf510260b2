"""Central capacity: how many collectors one threshold server and one store writer sustain, with and without batching.

    .venv/bin/python benchmarks/bench_central.py [--task PickCube-Goal] [--batch 16] [--stubs 2] [--in-flight 8]
                                                 [--quickstart runs/quickstart] [--out DIR]

Synthetic collectors: ``--stubs`` Ray actors without a simulator, each keeping ``--in-flight`` calls outstanding (so
each stands for many collectors), replay recorded oracle episodes as corrections and random timing feedback as fast
as the central actors take them. Measured, one configuration after the other in this run:

* the threshold server: feedback updates/s, each one in its fsynced log, one ``report`` per call against
  ``report_many`` of ``--batch`` per call (one write and one sync for the group, the same order and readings);
* the store writer: episodes/s and MB/s committed (budget decisions included), one episode per ``commit`` call
  against ``--batch`` per call (``commit_many``: one append per array, one index write);
* both again in this process without Ray: what the fsync and the zarr appends cost alone;
* the driver: the campaign's own collection loop (``Scheduler`` + ``collect_round`` + the store-writer actor) with
  ``--driver-collectors`` stub collectors that return a recorded takeover episode at once, with and without
  ``collection.group_commit``: takeover episodes/s one driver handles.

Per-collector load comes from the quickstart run (``--quickstart``, its collect records): each episode asks the
server for gamma once, each takeover reports one feedback and commits one episode. Collectors sustained =
min(server calls/s / server calls per collector-second, writer episodes/s / commits per collector-second). The two
cores are shared by the stubs, the central actors and Ray itself, so these are lower bounds for a node whose
central actors have a core each. Writes only under ``--out`` (a temporary directory by default). Not run in CI.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import ray

from tdagger_dist.actors.collector import CollectedEpisode
from tdagger_dist.actors.store_writer import StoreWriter
from tdagger_dist.actors.threshold_server import ThresholdServer
from tdagger_dist.core.episode import Episode, EpisodeId
from tdagger_dist.core.fta import TimingFeedback
from tdagger_dist.sim.demos import collect_oracle_demos
from tdagger_dist.sim.factory import task_dims

TASK = "central"


def corrections(task: str, n: int) -> list[Episode]:
    """``n`` recorded oracle episodes turned into corrections taken over at a third of their length."""
    out = []
    for ep in collect_oracle_demos(task, "ood", n, campaign_id="central"):
        k = ep.length // 3
        expert = np.zeros(ep.length, dtype=bool)
        expert[k:] = True
        out.append(dataclasses.replace(ep, source="correction", takeover_step=k, expert=expert, threshold=1.0))
    return out


def episode_bytes(ep: Episode) -> int:
    """Bytes of an episode's arrays (what the store compresses and appends)."""
    return sum(getattr(ep, f).nbytes for f in ("obs", "action", "expert", "gate_score", "phase", "env_state"))


FEEDBACKS = (TimingFeedback(1, True, False), TimingFeedback(-1, False, True), TimingFeedback(0, False, False))


def _feedback(rng: np.random.Generator) -> TimingFeedback:
    return FEEDBACKS[int(rng.integers(3))]


class Replayer:
    """A stand-in for many collectors: replays episodes and feedback to the central actors, ``in_flight`` at once."""

    def __init__(self, stub: int, episodes: list[Episode]) -> None:
        self.stub, self.episodes, self.rng = stub, episodes, np.random.default_rng(stub)
        self.seq = 0

    def _ids(self, n: int) -> list[EpisodeId]:
        ids = [EpisodeId("central", 0, self.stub, 0, self.seq + i) for i in range(n)]
        self.seq += n
        return ids

    def ready(self) -> bool:
        """Constructed (the episodes arrived)."""
        return True

    def feed_server(self, server: Any, calls: int, batch: int, in_flight: int) -> int:
        """``calls`` report calls (``batch`` feedbacks each) with ``in_flight`` outstanding; returns updates sent."""

        def submit() -> Any:
            ids = self._ids(batch)
            if batch == 1:
                return server.report.remote(TASK, round=0, actor_id=self.stub, episode_id=ids[0].key,
                                            feedback=_feedback(self.rng))  # fmt: skip
            reports = [{"round": 0, "actor_id": self.stub, "episode_id": i.key, "feedback": _feedback(self.rng)}
                       for i in ids]  # fmt: skip
            return server.report_many.remote(TASK, reports)

        return self._pump(submit, calls, in_flight) * batch

    def read_server(self, server: Any, calls: int, batch: int, in_flight: int) -> int:
        """``calls`` episode-start reads of gamma (one per episode; never batched: each needs the current value)."""
        return self._pump(lambda: server.start_episode.remote(TASK, 0), calls, in_flight)

    def feed_writer(self, writer: Any, calls: int, batch: int, in_flight: int) -> int:
        """``calls`` commit calls (``batch`` episodes each) with ``in_flight`` outstanding; returns episodes sent."""

        def submit() -> Any:
            picks = self.rng.integers(len(self.episodes), size=batch)
            ids = self._ids(batch)
            eps = [dataclasses.replace(self.episodes[k], episode_id=i) for k, i in zip(picks, ids, strict=True)]
            return writer.commit.remote(eps)

        return self._pump(submit, calls, in_flight) * batch

    @staticmethod
    def _pump(submit: Any, calls: int, in_flight: int) -> int:
        pending, sent = [], 0
        while sent < calls or pending:
            while sent < calls and len(pending) < in_flight:
                pending.append(submit())
                sent += 1
            done, pending = ray.wait(pending, num_returns=1)
            ray.get(done)
        return calls


class StubCollector:
    """A collector without a simulator: ``run_episode`` returns a recorded takeover episode at once."""

    def __init__(self, actor_id: int, episodes: list[Episode]) -> None:
        self.actor_id, self.episodes = actor_id, episodes

    def ready(self) -> bool:
        """Constructed."""
        return True

    def run_episode(self, round: int, seq: int) -> CollectedEpisode:
        """Episode ``seq`` of this stub: a recorded one under a fresh id."""
        ep = self.episodes[seq % len(self.episodes)]
        ep = dataclasses.replace(ep, episode_id=EpisodeId("central", round, self.actor_id, 0, seq))
        return CollectedEpisode(ep, None, ep.length)


def driver_rate(root: Path, episodes: list[Episode], dims: dict[str, int], n: int, group: bool, m: int) -> float:
    """Episodes/s through the campaign's own loop (``Scheduler`` + ``collect_round`` + the store-writer actor) with
    ``n`` stub collectors, 2 requests in flight each, until ``m`` episodes; ``group``: ``collection.group_commit``."""
    from tdagger_dist.actors.backend import Handle
    from tdagger_dist.actors.ray_backend import RayBackend
    from tdagger_dist.campaign.collect import collect_round
    from tdagger_dist.campaign.scheduler import Scheduler

    logging.getLogger("tdagger_dist.campaign.collect").setLevel(logging.ERROR)  # "ended after max_episodes": meant
    backend = RayBackend()  # the connection this script opened
    cls = ray.remote(num_cpus=0)(StubCollector)
    stubs = [Handle(backend, cls.remote(i, episodes), f"stub {i}") for i in range(n)]
    ray.get([s.target.ready.remote() for s in stubs])
    writer = backend.spawn(StoreWriter, str(root / f"store_driver_{n}_{int(group)}"), label="writer", dims=dims)
    writer.call("set_round_budget", 0, 10**9)
    t0 = time.perf_counter()
    stats = collect_round(Scheduler(backend, stubs, max_in_flight=2), writer, round=0, max_episodes=m,
                          group_commit=group)  # fmt: skip
    rate = stats.episodes / (time.perf_counter() - t0)
    writer.call("close")
    backend.stop([*stubs, writer])
    return rate


def _rate(stubs: list[Any], method: str, target: Any, calls: int, batch: int, in_flight: int) -> float:
    """Items per second the central actor took from every stub at once."""
    t0 = time.perf_counter()
    items = sum(ray.get([getattr(s, method).remote(target, calls, batch, in_flight) for s in stubs]))
    return items / (time.perf_counter() - t0)


def in_process(root: Path, episodes: list[Episode], dims: dict[str, int], batch: int, n: int) -> dict[str, float]:
    """Server updates/s and writer episodes/s without Ray, one item per call and ``batch`` per call."""
    rng, out = np.random.default_rng(0), {}
    for b in (1, batch):
        server = ThresholdServer(root / f"server_local_{b}")
        server.reset(TASK, 1.0, round=0)
        t0 = time.perf_counter()
        for call in range(n // b):
            ids = [f"central/r0/a0/i0/e{call * b + i}" for i in range(b)]
            if b == 1:
                server.report(TASK, round=0, actor_id=0, episode_id=ids[0], feedback=_feedback(rng))
            else:
                server.report_many(TASK, [{"round": 0, "actor_id": 0, "episode_id": i, "feedback": _feedback(rng)}
                                          for i in ids])  # fmt: skip
        out[f"server_{b}"] = (n // b) * b / (time.perf_counter() - t0)
        writer = StoreWriter(str(root / f"store_local_{b}"), dims=dims)
        writer.set_round_budget(0, 10**9)
        m = max(b, n // 10)
        eps = [dataclasses.replace(episodes[k % len(episodes)], episode_id=EpisodeId("central", 0, 0, 0, k))
               for k in range(m)]  # fmt: skip
        t0 = time.perf_counter()
        for k in range(0, m, b):
            writer.commit(eps[k : k + b])
        out[f"writer_{b}"] = m / (time.perf_counter() - t0)
        writer.close()
    return out


def per_collector_load(quickstart: Path) -> dict[str, float]:
    """Episodes and takeovers per collector-second in the quickstart run's collect phases."""
    phases = [json.loads(x) for x in (quickstart / "phases.jsonl").read_text().splitlines() if x.strip()]
    collects = [e for e in phases if e["phase"] == "collect"]
    if not collects:
        raise SystemExit(f"{quickstart} has no collect phase: run `make demo` first, or pass --quickstart")
    import yaml

    n = int(yaml.safe_load((quickstart / "config.yaml").read_text())["resources"]["collectors"])
    seconds = sum(c["seconds"] for c in collects) * n
    return {
        "episodes_per_s": sum(c["episodes"] for c in collects) / seconds,
        "takeovers_per_s": sum(c["takeovers"] for c in collects) / seconds,
        "collectors": n,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PickCube-Goal", help="whose recorded episodes the writer stores")
    p.add_argument("--batch", type=int, default=16, help="items per call when batching")
    p.add_argument("--stubs", type=int, default=2, help="synthetic collector actors")
    p.add_argument("--in-flight", type=int, default=8, help="outstanding calls per stub")
    p.add_argument("--calls", type=int, default=1500, help="server calls per stub and configuration")
    p.add_argument("--quickstart", default="runs/quickstart", help="run dir whose collection sets the load")
    p.add_argument("--driver-collectors", default="2,8,32", help="stub collectors through the driver's loop")
    p.add_argument("--driver-episodes", type=int, default=600, help="episodes per driver configuration")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="bench_central_"))
    root.mkdir(parents=True, exist_ok=True)
    load = per_collector_load(Path(args.quickstart))
    dims = task_dims(args.task)
    episodes = corrections(args.task, 8)
    mb = float(np.mean([episode_bytes(e) for e in episodes])) / 1e6
    local = in_process(root, episodes, dims, args.batch, 2000)

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    stub_cls = ray.remote(num_cpus=0)(Replayer)
    stubs = [stub_cls.remote(i, episodes) for i in range(args.stubs)]
    ray.get([s.ready.remote() for s in stubs])
    rates: dict[str, float] = {}
    from tdagger_dist.actors.ray_backend import RayBackend

    backend = RayBackend()  # the connection opened above
    for b in (1, args.batch):
        server = backend.spawn(ThresholdServer, str(root / f"server_ray_{b}"), label="server", beta=0.05).target
        ray.get(server.reset.remote(TASK, 1.0, round=0))
        if b == 1:
            rates["reads"] = _rate(stubs, "read_server", server, args.calls, 1, args.in_flight)
        rates[f"server_{b}"] = _rate(stubs, "feed_server", server, max(1, args.calls // b), b, args.in_flight)
        writer = backend.spawn(StoreWriter, str(root / f"store_ray_{b}"), label="writer", dims=dims).target
        ray.get(writer.set_round_budget.remote(0, 10**9))
        calls = max(1, args.calls // (10 * b))
        rates[f"writer_{b}"] = _rate(stubs, "feed_writer", writer, calls, b, args.in_flight)
        ray.get(writer.close.remote())
        ray.kill(server)
        ray.kill(writer)
    driver: dict[str, float] = {}
    for n in (int(x) for x in args.driver_collectors.split(",")):
        for group in (False, True):
            driver[f"{n}_{int(group)}"] = driver_rate(root, episodes, dims, n, group, args.driver_episodes)
    ray.shutdown()

    b = args.batch
    print(f"per collector (quickstart, {load['collectors']} collectors): {load['episodes_per_s']:.2f} episodes/s, "  # noqa: T201
          f"{load['takeovers_per_s']:.2f} takeovers/s; an episode is {mb:.3f} MB of arrays")  # fmt: skip
    ray_col = f"Ray, {args.stubs} stubs x {args.in_flight} in flight"
    print(f"| central actor | items per call | in-process (no Ray) | {ray_col} |")  # noqa: T201
    print("|---|---|---|---|")  # noqa: T201
    print(f"| threshold server, gamma reads/s (episode starts) | 1 | | {rates['reads']:,.0f} |")  # noqa: T201
    for k in (1, b):
        row = f"{local[f'server_{k}']:,.0f} | {rates[f'server_{k}']:,.0f}"
        print(f"| threshold server, feedback updates/s | {k} | {row} |")  # noqa: T201
    for k in (1, b):
        lw, rw = local[f"writer_{k}"], rates[f"writer_{k}"]
        print(f"| store writer, episodes/s (MB/s) | {k} | {lw:,.0f} ({lw * mb:.1f}) | {rw:,.0f} ({rw * mb:.1f}) |")  # noqa: T201
    sustained = {}
    for k in (1, b):
        # one collector-second costs the server an episode start (a read) per episode and an update per takeover
        busy = load["episodes_per_s"] / rates["reads"] + load["takeovers_per_s"] / rates[f"server_{k}"]
        server_n, writer_n = 1 / busy, rates[f"writer_{k}"] / load["takeovers_per_s"]
        sustained[k] = {"server": server_n, "writer": writer_n, "pair": min(server_n, writer_n)}
        print(f"{k} per call: the server sustains {server_n:,.0f} collectors, the writer {writer_n:,.0f}: "  # noqa: T201
              f"one pair serves {min(server_n, writer_n):,.0f}")  # fmt: skip
    print("| the driver's loop (scheduler, collect_round, writer actor): stub collectors | episodes/s, one commit per "  # noqa: T201
          "episode | with group_commit | collectors sustained (grouped) |")  # fmt: skip
    print("|---|---|---|---|")  # noqa: T201
    for key in [k for k in driver if k.endswith("_0")]:
        n = key.split("_")[0]
        one, grouped = driver[f"{n}_0"], driver[f"{n}_1"]
        print(f"| {n} | {one:,.0f} | {grouped:,.0f} | {grouped / load['takeovers_per_s']:,.0f} |")  # noqa: T201
    (root / "bench_central.json").write_text(json.dumps({"load": load, "mb_per_episode": mb, "local": local,
                                                          "ray": rates, "sustained": sustained, "driver": driver,
                                                          "args": vars(args)}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
