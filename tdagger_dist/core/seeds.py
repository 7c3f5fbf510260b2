"""Episode seeds derived only from ``(campaign_seed, round, actor_id, episode_seq)`` (DESIGN §4).

Never from restart-sensitive counters: a restarted collector (new incarnation) that is asked for the same
``episode_seq`` gets the same seed.
"""

from __future__ import annotations

import numpy as np


def episode_seed(campaign_seed: int, round: int, actor_id: int, episode_seq: int) -> int:
    """A 31-bit seed mixed from the four integers by numpy's ``SeedSequence`` (stable across processes)."""
    for name, value in (
        ("campaign_seed", campaign_seed),
        ("round", round),
        ("actor_id", actor_id),
        ("episode_seq", episode_seq),
    ):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
            raise ValueError(f"{name}={value!r} must be an integer >= 0")
    state = np.random.SeedSequence([campaign_seed, round, actor_id, episode_seq]).generate_state(1, dtype=np.uint32)
    return int(state[0] >> 1)
