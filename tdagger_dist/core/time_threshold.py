"""A threshold per query index whose episode-wise false-alarm rate is alpha (docs/design.md §6, beyond the paper).

One global gamma is compared with a score whose ID level changes along the episode: where ID scores are low (early
queries, say) a shift must push the score far past its usual level before it crosses gamma, so it is caught late.
Here the threshold of query k is ``gamma * profile[k]``:

    profile[k] = median over the reference episodes long enough to reach query k of their score at query k
                 (indices reached by fewer than ``min_episodes`` episodes repeat the last reliable value;
                 values are floored at ``floor`` times the profile's median so no index has a near-zero threshold)
    m_j        = max_k s_jk / profile[k]                  for each successful held-out ID calibration rollout j
    gamma_B    = upper (1 - alpha) quantile of {m_j}       (the same quantile as Bridge-PCA's global gamma_B)

so a new ID rollout exchangeable with the calibration ones raises an alarm anywhere in its episode with the same
probability as under the global gamma (a max-statistic over the episode, not one alpha per index). FTA scales gamma
as it scales the global one, i.e. every ``gamma * profile[k]`` by the same factor. The profile comes from the ID
demos' scores (the episodes Bridge-PCA was fitted on): their level is lower than a rollout's, but only the profile's
shape matters, gamma_B carries the scale, and the calibration rollouts stay held out. An implementation choice of
this project, not the paper's method.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tdagger_dist.core._validate import FloatArray, finite_array, positive_int
from tdagger_dist.core.bridge_pca import DEFAULT_ALPHA, upper_quantile

#: Reference episodes an index needs before its own median is used.
DEFAULT_MIN_EPISODES = 10
#: Lowest profile value, as a share of the profile's median.
DEFAULT_FLOOR = 0.25


def _sequences(name: str, seqs: Sequence[ArrayLike]) -> list[FloatArray]:
    if len(seqs) == 0:
        raise ValueError(f"{name} must hold at least one episode's scores, got 0")
    out = []
    for i, s in enumerate(seqs):
        a = finite_array(f"{name}[{i}]", s, ndim=1)
        if a.size == 0:
            raise ValueError(f"{name}[{i}] has no scores")
        out.append(a)
    return out


class TimeIndexedThreshold:
    """``profile_`` (K,) per query index; a query k >= K uses ``profile_[K - 1]``. Strict ``score > gamma * p``."""

    def __init__(self, *, min_episodes: int = DEFAULT_MIN_EPISODES, floor: float = DEFAULT_FLOOR) -> None:
        self.min_episodes = positive_int("min_episodes", min_episodes)
        if not 0.0 < float(floor) <= 1.0:
            raise ValueError(f"floor={floor!r} must lie in (0, 1]")
        self.floor = float(floor)
        self.profile_: FloatArray | None = None

    @classmethod
    def of(cls, profile: ArrayLike) -> TimeIndexedThreshold:
        """A fitted threshold with the given ``profile`` (K,) (finite, > 0), e.g. as a gate file holds it."""
        return cls.from_state_dict({"profile": profile, "min_episodes": DEFAULT_MIN_EPISODES, "floor": DEFAULT_FLOOR})

    def fit(self, reference: Sequence[ArrayLike]) -> TimeIndexedThreshold:
        """Fit the profile to per-query score sequences (T_i,) of the reference episodes (the ID demos)."""
        seqs = _sequences("reference", reference)
        longest = max(s.size for s in seqs)
        values: list[float] = []
        for k in range(longest):
            at_k = [s[k] for s in seqs if s.size > k]
            if len(at_k) < min(self.min_episodes, len(seqs)):
                break
            values.append(float(np.median(at_k)))
        profile = np.asarray(values, dtype=np.float64)
        low = self.floor * float(np.median(profile))
        if not low > 0:
            raise ValueError(f"the reference scores' median profile is {np.median(profile)!r}: it must be > 0")
        self.profile_ = np.maximum(profile, low)
        return self

    def _profile(self) -> FloatArray:
        if self.profile_ is None:
            raise RuntimeError("TimeIndexedThreshold is not fitted: call fit(reference) first")
        return self.profile_

    def at(self, k: int) -> float:
        """profile[k] (the last value beyond the profile's end); k >= 0 is the query index."""
        profile = self._profile()
        if isinstance(k, bool) or int(k) != k or k < 0:
            raise ValueError(f"query index k={k!r} must be an integer >= 0")
        return float(profile[min(int(k), profile.size - 1)])

    def normalise(self, scores: ArrayLike) -> FloatArray:
        """scores[k] / profile[k] of one episode's per-query scores (T,) -> (T,)."""
        s = finite_array("scores", scores, ndim=1)
        profile = self._profile()
        return np.asarray(s / profile[np.minimum(np.arange(s.size), profile.size - 1)], dtype=np.float64)

    def normalised_max(self, scores: ArrayLike) -> float:
        """max_k scores[k] / profile[k] of one episode's per-query scores (T,)."""
        s = self.normalise(scores)
        if s.size == 0:
            raise ValueError("scores has no queries")
        return float(np.max(s))

    def calibrate(
        self, rollouts: Sequence[ArrayLike], *, alpha: float = DEFAULT_ALPHA, quantile: str = "reference"
    ) -> float:
        """gamma_B: the upper (1 - alpha) quantile of the calibration rollouts' normalised maxima."""
        seqs = _sequences("rollouts", rollouts)
        return upper_quantile(np.array([self.normalised_max(s) for s in seqs]), alpha, quantile)

    def exceeds(self, score: float, k: int, gamma: float) -> bool:
        """Whether ``score > gamma * profile[k]`` (strict)."""
        return float(score) > float(gamma) * self.at(k)

    def state_dict(self) -> dict[str, Any]:
        """Plain arrays: ``profile`` (K,), ``min_episodes``, ``floor``."""
        return {"profile": self._profile().copy(), "min_episodes": self.min_episodes, "floor": self.floor}

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> TimeIndexedThreshold:
        """Rebuild from :meth:`state_dict`; the profile must be finite and > 0."""
        missing = {"profile", "min_episodes", "floor"} - set(state)
        if missing:
            raise ValueError(f"state_dict is missing keys {sorted(missing)}")
        out = cls(min_episodes=int(state["min_episodes"]), floor=float(state["floor"]))
        profile = finite_array("state['profile']", state["profile"], ndim=1)
        if profile.size == 0 or not np.all(profile > 0):
            raise ValueError(f"state['profile'] must be non-empty and > 0, got {profile.tolist()[:5]}...")
        out.profile_ = profile
        return out
