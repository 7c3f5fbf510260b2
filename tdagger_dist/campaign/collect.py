"""Budgeted collection of one round: collectors run gated episodes, the store writer retains, until B is full.

Through the :class:`~tdagger_dist.campaign.scheduler.Scheduler` (≤ 2 requests in flight per collector, completion
order, restarts). Each collector runs episodes ``start_seq[i], start_seq[i] + 1, ...`` of its own seed stream.
When the budget fills, the round is closed (``on_full``): requests still queued return without running. Episodes
already running finish and are handed to the writer, which counts their expert actions as wasted (``budget_full``);
their FTA feedback was applied by the server (they were real interventions), so gamma may take a few more steps than
the committed suffixes explain. An episode lost with a crashed collector is counted in ``lost``; nothing of it was
committed.

A round also ends when ``stop()`` says so (checked after every finished episode: an expert pool's time budget is
spent); it is closed as at a full budget, and ends *short* unless B happens to be full.

A round also ends after ``max_episodes`` episodes (counted over the whole round, a resumed one included: the
episode sequence numbers handed out), full or not: a policy that no longer needs help may not ask for B expert
actions in any reasonable number of episodes (FTA postpones raise gamma while the policy agrees with the expert).
Such a round ends *short*: ``CollectionStats.filled`` is False and the ledger says how much was retained.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tdagger_dist.actors.backend import ActorLost, Handle
from tdagger_dist.actors.collector import CollectedEpisode
from tdagger_dist.campaign.scheduler import Request, Scheduler

logger = logging.getLogger(__name__)


@dataclass
class CollectionStats:
    """What a collection phase did."""

    episodes: int = 0
    takeovers: int = 0
    env_steps: int = 0
    commits: list[dict[str, Any]] = field(default_factory=list)
    lost: int = 0  # episodes lost with a crashed collector
    skipped: int = 0  # requests that found the round closed and ran nothing
    collector_seconds: float = 0.0  # the collectors' own time on the finished episodes
    nonfinite: dict[str, int] = field(default_factory=dict)  # episodes with a non-finite value, by what it was
    sim_errors: int = 0  # simulator exceptions (each one cost an attempt; the seed ran again)
    skipped_seeds: list[dict[str, Any]] = field(default_factory=list)  # seeds given up, with the reason
    filled: bool = False  # False: the round ended at max_episodes (or at stop()), short of its budget
    stopped: bool = False  # the round ended because stop() said so
    successes: int = 0  # episodes that ended in success (autonomous or with the expert)
    gave_up: int = 0  # episodes whose gate fired but no pool expert came (experts.wait)
    wait_s: float = 0.0  # summed seconds robots held still waiting for a pool expert


def collect_round(
    scheduler: Scheduler,
    writer: Handle,
    *,
    round: int,
    max_episodes: int = 1000,
    start_seq: list[int] | None = None,
    on_result: Callable[[CollectedEpisode, dict[str, Any]], None] | None = None,
    on_full: Callable[[], None] | None = None,
    group_commit: bool = False,
    stop: Callable[[], bool] | None = None,
) -> CollectionStats:
    """Run gated episodes on every collector until the writer reports the round's budget full.

    ``on_result(result, ledger)`` sees every finished episode with the ledger after its commit; ``on_full()`` is
    called once when the budget fills (or when ``stop()`` first returns True: it is asked after every finished
    episode). After ``max_episodes`` episodes of the round the round ends unfilled.

    ``group_commit``: the takeover episodes that have finished by the time one is waited for are committed in one
    writer call (completion order, each budget decision as if alone), before any new episode is requested. With
    many collectors that is what lets one writer keep up (``benchmarks/bench_central.py``); with one collector the
    groups are single episodes on Ray, and on the local backend (where every call in flight has finished) up to
    ``max_in_flight`` episodes.
    """
    if isinstance(max_episodes, bool) or not isinstance(max_episodes, int) or max_episodes < 1:
        raise ValueError(f"max_episodes={max_episodes!r} must be an integer >= 1")
    n = len(scheduler.collectors)
    next_seq = list(start_seq) if start_seq is not None else [0] * n
    if len(next_seq) != n:
        raise ValueError(f"start_seq has {len(next_seq)} entries for {n} collectors")
    stats = CollectionStats()
    ledger = writer.call("ledger", round)
    state = {"full": bool(ledger["is_full"]), "submitted": sum(next_seq), "ledger": ledger}
    if state["full"]:
        stats.filled = True
        return stats

    pending: list[CollectedEpisode] = []  # finished takeover episodes not committed yet (group commit)

    def next_request(i: int) -> Request | None:
        if state["full"] or stats.stopped or state["submitted"] >= max_episodes:
            return None
        state["submitted"] += 1
        next_seq[i] += 1
        return Request("run_episode", (round, next_seq[i] - 1))

    def handle(i: int, request: Request, result: CollectedEpisode) -> None:
        record(i, result)
        if stop is not None and not stats.stopped and not state["full"] and stop():
            stats.stopped = True
            if on_full is not None:
                on_full()

    def record(i: int, result: CollectedEpisode) -> None:
        stats.sim_errors += len(result.errors)
        if result.skipped_seed is not None:  # the simulator raised on every attempt
            stats.skipped_seeds.append({"seed": result.skipped_seed, "actor": i, "reason": result.errors[-1]})
            return
        if result.episode is None and result.gave_up:  # given up before its first step: nothing to store
            stats.episodes += 1
            stats.gave_up += 1
            stats.wait_s += result.wait_s
            stats.collector_seconds += result.seconds
            return
        if result.episode is None:  # queued when the round closed: never ran
            stats.skipped += 1
            return
        stats.episodes += 1
        stats.env_steps += result.env_steps
        stats.successes += bool(result.episode.success)
        stats.gave_up += bool(result.gave_up)
        stats.wait_s += result.wait_s
        if result.nonfinite is not None:
            stats.nonfinite[result.nonfinite] = stats.nonfinite.get(result.nonfinite, 0) + 1
        stats.collector_seconds += result.seconds
        if result.episode.takeover_step is not None:
            stats.takeovers += 1
            pending.append(result)
            if not group_commit:
                commit()
            return  # reported with the ledger after its commit
        if on_result is not None:
            on_result(result, state["ledger"])

    def commit() -> None:
        """Commit the pending takeover episodes in one writer call, then report each with the ledger after it."""
        if not pending:
            return
        group = list(pending)
        pending.clear()
        stats.commits += writer.call("commit", [r.episode for r in group])
        state["ledger"] = writer.call("ledger", round)
        if state["ledger"]["is_full"] and not state["full"]:
            state["full"] = True
            if on_full is not None:
                on_full()
        if on_result is not None:
            for r in group:
                on_result(r, state["ledger"])

    def lost(i: int, request: Request, err: ActorLost) -> None:
        stats.lost += 1

    scheduler.run(next_request, handle, lost, on_batch=commit if group_commit else None)
    commit()  # nothing is left pending (a group is committed before new requests go out)
    stats.filled = bool(state["full"])
    if stats.stopped:
        logger.info(
            "round %d stopped (expert time spent) with %d of %d expert actions retained",
            round,
            state["ledger"]["retained"],
            state["ledger"].get("budget", -1),
        )
    elif not stats.filled:
        logger.warning(
            "round %d ended after max_episodes=%d episodes with %d of %d expert actions retained",
            round,
            max_episodes,
            state["ledger"]["retained"],
            state["ledger"].get("budget", -1),
        )
    return stats
