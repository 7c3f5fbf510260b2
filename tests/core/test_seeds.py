import pytest

from tdagger_dist.core.seeds import MAX_CAMPAIGN_SEED, SEED_STRIDE, episode_seed, seed_block
from tdagger_dist.rollouts.gate import calibration_seeds


def test_seed_blocks_are_the_bases_for_seed_0_and_disjoint_between_seeds():
    assert seed_block(1_000_000, 0) == 1_000_000
    assert seed_block(1_000_000, 3) == 31_000_000
    assert calibration_seeds(1, 2) == [501_000, 501_001]
    assert calibration_seeds(1, 2, campaign_seed=2) == [20_501_000, 20_501_001]
    # every block of the largest seed stays a 31-bit seed
    assert seed_block(3_000_000, MAX_CAMPAIGN_SEED) + SEED_STRIDE - 3_000_000 <= 2**31
    with pytest.raises(ValueError, match=r"campaign_seed=200 must lie in \[0, 199\]"):
        seed_block(0, 200)
    with pytest.raises(ValueError, match="campaign_seed=True must be an integer"):
        seed_block(0, True)


def test_episode_seeds_depend_on_every_part():
    base = episode_seed(0, 0, 0, 0)
    assert len({base, episode_seed(1, 0, 0, 0), episode_seed(0, 1, 0, 0), episode_seed(0, 0, 1, 0),
                episode_seed(0, 0, 0, 1)}) == 5  # fmt: skip
    assert 0 <= base < 2**31
