"""Distributed budgeted collection: collectors run episodes, the store writer retains, until the budget is full.

At most ``max_in_flight`` episode requests per collector (DESIGN §4: 2), results handled in completion order with
``ray.wait``. Episodes that arrive after the round's budget is full are still handed to the writer, which counts
their expert actions as wasted (``budget_full``); their FTA feedback was applied by the server (they were real
interventions), so gamma may take a few more steps than the committed suffixes explain.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import ray


@dataclass
class CollectionStats:
    """What a distributed collection phase did."""

    episodes: int = 0
    takeovers: int = 0
    env_steps: int = 0
    commits: list[dict[str, Any]] = field(default_factory=list)


def collect_distributed(
    collectors: list[Any],
    writer: Any,
    *,
    round: int,
    max_in_flight: int = 2,
    max_episodes: int = 1000,
    on_result: Callable[[Any], None] | None = None,
) -> CollectionStats:
    """Run gated episodes on every collector until the writer reports the round's budget full."""
    if not 1 <= max_in_flight <= 2:
        raise ValueError(f"max_in_flight={max_in_flight} must be 1 or 2 (DESIGN §4)")
    next_seq = [0] * len(collectors)
    in_flight: dict[Any, int] = {}
    stats = CollectionStats()

    def submit(i: int) -> None:
        in_flight[collectors[i].run_episode.remote(round, next_seq[i])] = i
        next_seq[i] += 1

    for i in range(len(collectors)):
        for _ in range(max_in_flight):
            submit(i)
    full = False
    while in_flight:
        [ref], _ = ray.wait(list(in_flight), num_returns=1)
        i = in_flight.pop(ref)
        result = ray.get(ref)
        stats.episodes += 1
        stats.env_steps += result.env_steps
        if result.episode.takeover_step is not None:
            stats.takeovers += 1
            stats.commits += ray.get(writer.commit.remote([result.episode]))
            full = ray.get(writer.ledger.remote(round))["is_full"]
        if on_result is not None:
            on_result(result)
        if not full and sum(next_seq) < max_episodes:
            submit(i)
    if not full:
        raise RuntimeError(f"round {round}: budget not filled after {stats.episodes} episodes (max {max_episodes})")
    return stats
