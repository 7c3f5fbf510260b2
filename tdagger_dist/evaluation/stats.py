"""Seed-level statistics for the acquisition benchmark: the seed is the unit of replication (docs/design.md §6).

A bench seed draws its own base policy, calibration, collection and evaluation states, so the OOD success of one
(variant, rule, budget, seed) cell is one observation; the cells of one seed share its evaluation states, so two rules
pair by seed. This module turns per-seed values into what a reviewer asks for:

- :func:`seed_mean_ci`: the mean over seeds with a percentile bootstrap-over-seeds 95 % interval
  (``scipy.stats.bootstrap``; with all seeds equal the interval is that value);
- :func:`paired_test`: a paired t-test over seeds (``scipy.stats.ttest_rel``), the primary test, with the
  Wilcoxon signed-rank p-value (``scipy.stats.wilcoxon``, exact for small n) beside it as the check that does not
  assume normal differences, and the minimum detectable difference of the design (:func:`min_detectable_difference`).

Why the paired t as the primary test: a seed's success is a mean over 50-100 evaluation episodes, so its sampling
part is close to normal, and the minimum detectable difference follows from the same model (the noncentral t). The
Wilcoxon test cannot reach p < 0.05 below 6 seeds (two-sided, exact: its smallest p with n = 5 is 0.0625), so with
few seeds it can never decide; with 8 seeds its smallest p is 0.0078.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy import optimize, stats

#: Significance level of a "win" and the power at which the minimum detectable difference is stated.
ALPHA = 0.05
POWER = 0.8


class SeedSummary(NamedTuple):
    """Mean over seeds and its bootstrap-over-seeds interval; ``n`` seeds."""

    mean: float
    low: float
    high: float
    n: int


#: A spread of paired differences below this is none: successes are k / n floats, so one gap on every seed can
#: differ in its last bits (0.4 - 0.3 != 0.3 - 0.2), and the t-test on such noise is meaningless.
_NO_SPREAD = 1e-12

#: Seeds a paired comparison needs before it may call a winner (two give the t-test one degree of freedom).
MIN_SEEDS = 3


class PairedResult(NamedTuple):
    """Paired comparison of rule a against rule b over the seeds both have.

    ``diff`` = mean(a - b); ``p_t`` the paired t-test's two-sided p, ``p_wilcoxon`` the signed-rank test's (NaN when
    every difference is 0); ``mdd`` the smallest true mean difference the design detects with power 0.8 at
    alpha = 0.05 given the observed spread of the differences (NaN below 3 seeds or with no spread); ``low`` and
    ``high`` the paired t's 95 % interval of the mean difference (it excludes 0 exactly when ``p_t`` < 0.05).
    """

    diff: float
    p_t: float
    p_wilcoxon: float
    mdd: float
    n: int
    low: float = math.nan
    high: float = math.nan

    @property
    def decides(self) -> bool:
        """Enough seeds to decide anything: at least :data:`MIN_SEEDS` (with two, one degree of freedom)."""
        return self.n >= MIN_SEEDS

    @property
    def win(self) -> bool:
        """Rule a beats rule b: enough seeds, a higher mean and the primary (paired t) p below 0.05."""
        return self.decides and self.diff > 0 and math.isfinite(self.p_t) and self.p_t < ALPHA

    @property
    def loss(self) -> bool:
        """Rule b beats rule a (as :attr:`win`, the other way)."""
        return self.decides and self.diff < 0 and math.isfinite(self.p_t) and self.p_t < ALPHA


def _values(values: Sequence[float], name: str) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}={x.tolist()} must be finite")
    return x


def seed_mean_ci(values: Sequence[float], *, confidence: float = 0.95, seed: int = 0) -> SeedSummary:
    """Mean of per-seed ``values`` with a percentile bootstrap interval over seeds (10,000 resamples, seeded)."""
    x = _values(values, "values")
    if x.size == 1 or np.all(x == x[0]):
        return SeedSummary(float(x.mean()), float(x.mean()), float(x.mean()), int(x.size))
    res = stats.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=10_000, method="percentile", rng=seed)
    return SeedSummary(float(x.mean()), float(res.confidence_interval.low), float(res.confidence_interval.high), x.size)


def min_detectable_difference(sd_diff: float, n: int, *, alpha: float = ALPHA, power: float = POWER) -> float:
    """Smallest true mean paired difference a two-sided paired t-test at ``alpha`` detects with ``power``.

    Solves power(delta) = P(|T| > t_crit) for T noncentral t with n - 1 degrees of freedom and noncentrality
    delta * sqrt(n) / sd_diff. NaN below 3 seeds (with one degree of freedom the critical t is 12.7 and scipy's
    noncentral t is NaN at some noncentralities: measured at ncp = 20), with ``sd_diff`` = 0 (no spread measured),
    or where the power cannot be evaluated.
    """
    if n < 3 or not math.isfinite(sd_diff) or sd_diff <= 0:
        return math.nan
    df = n - 1
    t_crit = stats.t.ppf(1 - alpha / 2, df)

    def shortfall(delta: float) -> float:
        ncp = delta * math.sqrt(n) / sd_diff
        return float(stats.nct.sf(t_crit, df, ncp) + stats.nct.cdf(-t_crit, df, ncp)) - power

    hi = sd_diff
    while (gap := shortfall(hi)) < 0:
        hi *= 2
    if not math.isfinite(gap):
        return math.nan
    try:
        return float(optimize.brentq(shortfall, 0.0, hi, xtol=1e-9))
    except ValueError:  # the power was NaN somewhere inside the bracket
        return math.nan


def paired_test(a: dict[int, float], b: dict[int, float]) -> PairedResult:
    """Compare per-seed values ``a`` and ``b`` (seed -> value) over the seeds both have."""
    common = sorted(set(a) & set(b))
    if not common:
        raise ValueError(f"no common seed: a has {sorted(a)}, b has {sorted(b)}")
    x = np.array([a[s] for s in common], dtype=float)
    y = np.array([b[s] for s in common], dtype=float)
    d = x - y
    n = int(d.size)
    if n < 2:
        return PairedResult(float(d.mean()), math.nan, math.nan, math.nan, n)
    sd = float(np.std(d, ddof=1))
    # a constant nonzero gap is certain (p = 0); no gap at all is p = 1
    if sd <= _NO_SPREAD:  # ttest_rel gives NaN (or noise) on zero spread: the gap is certain
        sd, gap = 0.0, float(d.mean())
        p_t, low, high = (1.0 if abs(gap) <= _NO_SPREAD else 0.0), gap, gap
    else:
        res = stats.ttest_rel(x, y)
        ci = res.confidence_interval(1 - ALPHA)
        p_t, low, high = float(res.pvalue), float(ci.low), float(ci.high)
    p_w = math.nan if np.all(d == 0) else float(stats.wilcoxon(x, y, zero_method="wilcox").pvalue)
    return PairedResult(float(d.mean()), p_t, p_w, min_detectable_difference(sd, n), n, low, high)
