"""Distributed budgeted collection: collectors run episodes, the store writer retains, until the budget is full.

At most ``max_in_flight`` episode requests per collector (DESIGN §4: 2), results handled in completion order with
``ray.wait``. When the budget fills, the round is closed (``on_full``): requests still queued return without running.
Episodes already running finish and are handed to the writer, which counts their expert actions as wasted
(``budget_full``); their FTA feedback was applied by the server (they were real interventions), so gamma may take a
few more steps than the committed suffixes explain.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import ray

logger = logging.getLogger(__name__)


@dataclass
class CollectionStats:
    """What a distributed collection phase did."""

    episodes: int = 0
    takeovers: int = 0
    env_steps: int = 0
    commits: list[dict[str, Any]] = field(default_factory=list)
    lost: int = 0  # episodes lost with a crashed collector
    skipped: int = 0  # requests that found the round closed and ran nothing
    collector_seconds: float = 0.0  # the collectors' own time on the finished episodes
    next_seq: list[int] = field(default_factory=list)


def collect_distributed(
    collectors: list[Any],
    writer: Any,
    *,
    round: int,
    max_in_flight: int = 2,
    max_episodes: int = 1000,
    start_seq: list[int] | None = None,
    on_result: Callable[[Any, dict[str, Any]], None] | None = None,
    on_restart: Callable[[int], None] | None = None,
    on_full: Callable[[], None] | None = None,
) -> CollectionStats:
    """Run gated episodes on every collector until the writer reports the round's budget full.

    ``start_seq[i]`` is collector ``i``'s first episode sequence number (a resumed round continues after the last one
    used, so no seed is run twice). ``on_result(result, ledger)`` sees every finished episode with the ledger after
    its commit. When a collector dies mid-episode, that episode is lost (nothing of it was committed),
    ``on_restart(i)`` reinstalls its state, and collection goes on; a collector Ray cannot restart is dropped.
    ``on_full()`` is called once when the budget fills (the driver closes the round on the threshold server, so
    requests still queued return without running an episode).
    """
    if not 1 <= max_in_flight <= 2:
        raise ValueError(f"max_in_flight={max_in_flight} must be 1 or 2 (DESIGN §4)")
    if not collectors:
        raise ValueError("collect_distributed needs at least one collector")
    next_seq = list(start_seq) if start_seq is not None else [0] * len(collectors)
    if len(next_seq) != len(collectors):
        raise ValueError(f"start_seq has {len(next_seq)} entries for {len(collectors)} collectors")
    stats = CollectionStats()
    ledger = ray.get(writer.ledger.remote(round))
    if ledger["is_full"]:
        return stats
    in_flight: dict[Any, tuple[int, int]] = {}  # ref -> (collector, its incarnation count when submitted)
    alive = set(range(len(collectors)))
    restarts = [0] * len(collectors)
    submitted = 0

    def submit(i: int) -> None:
        nonlocal submitted
        in_flight[collectors[i].run_episode.remote(round, next_seq[i])] = (i, restarts[i])
        next_seq[i] += 1
        submitted += 1

    for i in range(len(collectors)):
        for _ in range(max_in_flight):
            submit(i)
    full = False
    while in_flight:
        [ref], _ = ray.wait(list(in_flight), num_returns=1)
        i, epoch = in_flight.pop(ref)
        try:
            result = ray.get(ref)
        except ray.exceptions.RayActorError as err:
            stats.lost += 1
            if i in alive and epoch == restarts[i]:  # the first failure of this incarnation: bring it back once
                restarts[i] += 1
                if not restart_collector(collectors[i], i, on_restart, err):
                    alive.discard(i)
            if not alive:
                raise RuntimeError(f"round {round}: every collector died; last error: {err}") from err
            if i in alive and not full and submitted < max_episodes:
                submit(i)
            continue
        if result.episode is None:  # queued when the round closed: never ran
            stats.skipped += 1
            continue
        stats.episodes += 1
        stats.env_steps += result.env_steps
        stats.collector_seconds += result.seconds
        if result.episode.takeover_step is not None:
            stats.takeovers += 1
            stats.commits += ray.get(writer.commit.remote([result.episode]))
            ledger = ray.get(writer.ledger.remote(round))
            full = ledger["is_full"]
            if full and on_full is not None:
                on_full()
        if on_result is not None:
            on_result(result, ledger)
        if not full and submitted < max_episodes:
            submit(i)
    if not full:
        raise RuntimeError(f"round {round}: budget not filled after {stats.episodes} episodes (max {max_episodes})")
    stats.next_seq = next_seq
    return stats


def restart_collector(
    collector: Any, i: int, on_restart: Callable[[int], None] | None, err: Exception, *, timeout_s: float = 300.0
) -> bool:
    """Bring a crashed collector back (Ray restarts it; we reinstall its state); False if it is gone for good."""
    logger.warning("collector %d died mid-episode (%s); waiting for its restart", i, type(err).__name__)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            ray.get(collector.ready.remote())
            break
        except ray.exceptions.ActorUnavailableError:  # still restarting
            if time.monotonic() > deadline:
                logger.warning("collector %d did not come back within %.0f s: dropped", i, timeout_s)
                return False
            time.sleep(0.5)
        except ray.exceptions.RayActorError:  # out of restarts
            logger.warning("collector %d cannot be restarted: dropped", i)
            return False
    if on_restart is not None:
        on_restart(i)
    return True
