import numpy as np
import pytest

from tdagger_dist.core.bridge_pca import upper_quantile
from tdagger_dist.core.time_threshold import TimeIndexedThreshold


def test_upper_quantile_reference_and_conformal_by_hand():
    v = np.arange(1.0, 31.0)  # 30 maxima 1..30
    assert upper_quantile(v, 0.05) == 29.0  # the reference: the second largest of 30
    assert upper_quantile(v, 0.05, "conformal") == 30.0  # ceil(31 * 0.95) = 30: the largest
    assert upper_quantile(np.arange(1.0, 61.0), 0.05, "conformal") == 58.0  # ceil(61 * 0.95) = 58
    with pytest.raises(ValueError, match=r"needs n >= 19 values, got n=12"):
        upper_quantile(np.arange(12.0), 0.05, "conformal")
    with pytest.raises(ValueError, match=r"method='median' must be one of \['reference', 'conformal'\]"):
        upper_quantile(v, 0.05, "median")


def test_the_profile_is_the_median_per_index_floored_and_carried_past_short_indices():
    ref = [np.array([1.0, 2.0, 4.0, 9.0]), np.array([3.0, 2.0, 6.0]), np.array([2.0, 8.0])]
    t = TimeIndexedThreshold(min_episodes=2, floor=0.25).fit(ref)
    # index 0: median(1, 3, 2) = 2; 1: median(2, 2, 8) = 2; 2: median(4, 6) = 5; 3 has one episode: stop
    np.testing.assert_array_equal(t.profile_, [2.0, 2.0, 5.0])
    assert t.at(2) == 5.0 and t.at(40) == 5.0
    floored = TimeIndexedThreshold(min_episodes=1, floor=1.0).fit([np.array([1.0, 4.0, 9.0])])
    np.testing.assert_array_equal(floored.profile_, [4.0, 4.0, 9.0])  # floor = 1.0 * median(1, 4, 9)
    with pytest.raises(ValueError, match="query index k=-1"):
        t.at(-1)


def test_gamma_b_is_the_quantile_of_normalised_maxima_and_the_comparison_is_strict():
    t = TimeIndexedThreshold(min_episodes=1).fit([np.array([1.0, 2.0, 4.0])])
    rollouts = [np.array([1.5, 2.0, 4.0]), np.array([1.0, 3.0]), np.array([0.5, 1.0, 2.0, 6.0])]
    # normalised maxima: max(1.5, 1, 1) = 1.5; max(1, 1.5) = 1.5; max(0.5, 0.5, 0.5, 1.5) = 1.5
    assert t.calibrate(rollouts, alpha=0.4) == 1.5
    assert not t.exceeds(3.0, 1, 1.5)  # 3.0 == 1.5 * 2: not above
    assert t.exceeds(3.0001, 1, 1.5)
    assert t.exceeds(1.6, 0, 1.5) and not t.exceeds(5.9, 3, 1.5)  # index 3 uses profile[2] = 4


def test_state_round_trip_and_refusals():
    t = TimeIndexedThreshold(min_episodes=1).fit([np.array([1.0, 2.0])])
    back = TimeIndexedThreshold.from_state_dict(t.state_dict())
    np.testing.assert_array_equal(back.profile_, t.profile_)
    with pytest.raises(ValueError, match="must be non-empty and > 0"):
        TimeIndexedThreshold.from_state_dict({"profile": np.array([1.0, 0.0]), "min_episodes": 1, "floor": 0.25})
    with pytest.raises(RuntimeError, match="not fitted"):
        TimeIndexedThreshold().at(0)
    with pytest.raises(ValueError, match="floor=0"):
        TimeIndexedThreshold(floor=0)


def test_a_time_indexed_threshold_catches_an_early_shift_sooner_at_the_same_false_alarm_rate():
    """ID scores rise along the episode (low early, high late); a shift adds a constant from its onset."""
    rng = np.random.default_rng(0)
    level = np.linspace(1.0, 4.0, 12)

    def episodes(n):
        return [level * rng.lognormal(0.0, 0.1, size=12) for _ in range(n)]

    demos, calib, test_id = episodes(40), episodes(200), episodes(2000)
    t = TimeIndexedThreshold().fit(demos)
    kappa = t.calibrate(calib, alpha=0.05)
    gamma = upper_quantile(np.array([e.max() for e in calib]), 0.05)
    fa_t = np.mean([any(t.exceeds(s, k, kappa) for k, s in enumerate(e)) for e in test_id])
    fa_g = np.mean([e.max() > gamma for e in test_id])
    assert abs(fa_t - 0.05) < 0.03 and abs(fa_g - 0.05) < 0.03  # both hold alpha out of sample

    def first_alarm(e, fires):
        return next((k for k, s in enumerate(e) if fires(s, k)), None)

    shifted = [e + np.where(np.arange(12) >= 2, 1.5, 0.0) for e in episodes(500)]
    delay_t = [first_alarm(e, lambda s, k: t.exceeds(s, k, kappa)) for e in shifted]
    delay_g = [first_alarm(e, lambda s, k: s > gamma) for e in shifted]
    # the per-index threshold fires soon after the onset; the global one waits until the ID level nears gamma
    assert np.mean([d is not None and d <= 3 for d in delay_t]) > 0.9
    assert np.mean([d is not None and d <= 3 for d in delay_g]) < 0.1
