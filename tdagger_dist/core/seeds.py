"""Episode seeds derived only from ``(campaign_seed, round, actor_id, episode_seq)`` (docs/design.md §4).

Never from restart-sensitive counters: a restarted collector (new incarnation) that is asked for the same
``episode_seq`` gets the same seed. The fixed blocks of seeds (evaluation 0+, calibration 500,000+, ID demos
1,000,000+, detection rollouts 2,000,000+) belong to a campaign seed: :func:`seed_block` shifts each by
``SEED_STRIDE`` per campaign seed, so two campaign seeds share no ID demo, calibration, evaluation or detection state
(the unit of replication of a bench is the seed; campaign seed 0 keeps the blocks' own values).
"""

from __future__ import annotations

import numpy as np

#: The shift of every fixed seed block per campaign seed (the blocks themselves stay below 10,000,000).
SEED_STRIDE = 10_000_000
#: The largest campaign seed whose shifted blocks stay below 2**31.
MAX_CAMPAIGN_SEED = 199


def seed_block(base: int, campaign_seed: int) -> int:
    """The first seed of the block that starts at ``base`` for campaign seed ``campaign_seed``."""
    if isinstance(campaign_seed, bool) or not isinstance(campaign_seed, int | np.integer):
        raise ValueError(f"campaign_seed={campaign_seed!r} must be an integer")
    if not 0 <= campaign_seed <= MAX_CAMPAIGN_SEED:
        raise ValueError(f"campaign_seed={campaign_seed} must lie in [0, {MAX_CAMPAIGN_SEED}]")
    return int(base) + SEED_STRIDE * int(campaign_seed)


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
