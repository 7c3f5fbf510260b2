import math

import numpy as np
import pytest
from scipy import stats as sps

from tdagger_dist.evaluation.stats import min_detectable_difference, paired_test, seed_mean_ci


def test_seed_mean_ci_brackets_the_mean_and_is_the_value_when_seeds_agree():
    s = seed_mean_ci([0.84, 0.05, 0.46])
    assert s.mean == pytest.approx(0.45)
    assert s.n == 3
    # a bootstrap over three values cannot leave their range
    assert 0.05 <= s.low < s.mean < s.high <= 0.84
    same = seed_mean_ci([0.3, 0.3, 0.3])
    assert (same.low, same.mean, same.high) == (0.3, 0.3, 0.3)


def test_seed_mean_ci_is_reproducible_and_refuses_bad_values():
    assert seed_mean_ci([0.1, 0.5, 0.7, 0.2]) == seed_mean_ci([0.1, 0.5, 0.7, 0.2])
    with pytest.raises(ValueError, match=r"values=\[0.1, nan\] must be finite"):
        seed_mean_ci([0.1, math.nan])
    with pytest.raises(ValueError, match="non-empty"):
        seed_mean_ci([])


def test_paired_test_matches_scipy_on_the_common_seeds_only():
    a = {0: 0.8, 1: 0.7, 2: 0.9, 3: 0.6, 9: 0.0}
    b = {0: 0.6, 1: 0.65, 2: 0.7, 3: 0.5, 7: 1.0}
    r = paired_test(a, b)
    x, y = [0.8, 0.7, 0.9, 0.6], [0.6, 0.65, 0.7, 0.5]
    assert r.n == 4
    assert r.diff == pytest.approx(0.1375)
    assert r.p_t == pytest.approx(sps.ttest_rel(x, y).pvalue)
    assert r.p_wilcoxon == pytest.approx(sps.wilcoxon(x, y).pvalue)
    assert r.win  # p_t = 0.03
    assert not paired_test(b, a).win  # the same p, the other direction


def test_paired_test_on_identical_rules_and_on_a_constant_gap():
    same = paired_test({0: 0.5, 1: 0.2}, {0: 0.5, 1: 0.2})
    assert same.diff == 0 and same.p_t == 1.0 and math.isnan(same.p_wilcoxon) and not same.win
    gap = paired_test({0: 0.6, 1: 0.3, 2: 0.9}, {0: 0.5, 1: 0.2, 2: 0.8})
    assert gap.p_t == 0.0 and gap.win and math.isnan(gap.mdd)
    with pytest.raises(ValueError, match="no common seed"):
        paired_test({0: 0.5}, {1: 0.5})


def test_the_minimum_detectable_difference_has_the_stated_power():
    sd, n = 0.1, 8
    mdd = min_detectable_difference(sd, n)
    rng = np.random.default_rng(0)
    draws = rng.normal(mdd, sd, size=(4000, n))
    power = np.mean(sps.ttest_1samp(draws, 0.0, axis=1).pvalue < 0.05)
    assert power == pytest.approx(0.8, abs=0.02)
    # more seeds detect less; no spread or one seed states nothing
    assert min_detectable_difference(sd, 16) < mdd < min_detectable_difference(sd, 4)
    assert math.isnan(min_detectable_difference(0.0, 8))
    assert math.isnan(min_detectable_difference(0.1, 1))


def test_two_seeds_detect_nothing_and_never_stop_the_report():
    # with one degree of freedom scipy's noncentral t is NaN at some noncentralities: the bench_v3 grid's
    # report once stopped on it, after its second seed's first cell
    assert math.isnan(min_detectable_difference(0.2, 2))
    result = paired_test({0: 0.46, 1: 0.64}, {0: 0.30, 1: 0.70})
    assert result.n == 2 and math.isnan(result.mdd) and math.isfinite(result.p_t)
    for sd in (0.01, 0.1, 0.3, 1.0):
        assert math.isfinite(min_detectable_difference(sd, 3))


def test_two_seeds_never_call_a_winner_however_small_p():
    # +15 and +16 points on two seeds: paired t p = 0.04 with one degree of freedom (the bench_v3 grid's first two
    # seeds called such a pair a win); a winner needs three seeds
    two = paired_test({0: 0.65, 1: 0.66}, {0: 0.50, 1: 0.50})
    assert two.p_t < 0.05 and not two.decides and not two.win and not two.loss
    three = paired_test({0: 0.65, 1: 0.66, 2: 0.64}, {0: 0.50, 1: 0.50, 2: 0.50})
    assert three.decides and three.win and not three.loss


def test_the_paired_interval_is_the_t_interval_of_the_differences_and_excludes_0_exactly_when_p_is_below_alpha():
    a = {0: 0.62, 1: 0.48, 2: 0.55, 3: 0.70, 4: 0.51}
    b = {0: 0.50, 1: 0.47, 2: 0.41, 3: 0.66, 4: 0.52}
    d = np.array([a[s] - b[s] for s in a])
    half = 2.7764451051977987 * d.std(ddof=1) / math.sqrt(5)  # t_{0.975, 4} from a table, by hand
    res = paired_test(a, b)
    assert (res.low, res.high) == pytest.approx((d.mean() - half, d.mean() + half), abs=1e-9)
    assert (res.low > 0) == (res.p_t < 0.05)
    tie = paired_test({0: 0.3, 1: 0.4}, {0: 0.2, 1: 0.3})  # a constant gap: certain, the interval is the gap
    assert (tie.low, tie.high) == pytest.approx((0.1, 0.1))
    one = paired_test({0: 0.3}, {0: 0.2})  # one seed: no interval
    assert math.isnan(one.low) and math.isnan(one.high)
