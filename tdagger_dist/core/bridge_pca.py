"""Bridge-PCA: principal-subspace residual of the policy's bridge feature, and its threshold calibration.

Equations (TimelyDAgger, Method, "Offline Gate Construction"):

    mu = mean_i z_i,                 V = top-``rank`` right singular vectors of (Z - mu)
    score(z) = || (I - V V^T)(z - mu) ||_2
    threshold = Quantile_{1-alpha}({ max_t score(z_t) : tau in successful held-out ID rollouts })

The principal directions come from an SVD of the centred reference matrix, which equals the eigenvectors of
the covariance without forming a d x d matrix. The quantile (:func:`upper_quantile`) is the reference's by
default: ``np.quantile(maxima, 1 - alpha, method="higher")`` (an observed maximum is always the threshold; with 30
rollouts and alpha = 0.05 the second largest). ``quantile="conformal"`` takes the ceil((n + 1)(1 - alpha))-th
smallest of the n maxima instead (split conformal: for a new ID rollout exchangeable with the calibration ones, the
probability that its maximum exceeds the threshold is at most alpha; with 30 rollouts the largest). Neither is a
guarantee on OOD rollouts, which are not exchangeable with the calibration ones.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tdagger_dist.core._validate import FloatArray, finite_array, open_unit, positive_int

#: Default upper-tail calibration level. Not the paper's tuned value (the paper does not state one); it is the
#: public reference implementation's default.
DEFAULT_ALPHA = 0.05
#: How the (1 - alpha) upper quantile of calibration maxima is taken (:func:`upper_quantile`).
QUANTILE_METHODS = ("reference", "conformal")


def upper_quantile(values: ArrayLike, alpha: float, method: str = "reference") -> float:
    """The (1 - alpha) upper quantile of ``values`` (n,) by ``method`` (one of :data:`QUANTILE_METHODS`).

    ``reference``: ``np.quantile(values, 1 - alpha, method="higher")``. ``conformal``: the k-th smallest value,
    k = ceil((n + 1)(1 - alpha)); raises when k > n (too few values for that alpha: n >= 1/alpha - 1 is needed).
    """
    alpha = open_unit("alpha", alpha)
    v = finite_array("values", values, ndim=1)
    if v.size == 0:
        raise ValueError("values must hold at least one value, got 0")
    if method == "reference":
        return float(np.quantile(v, 1.0 - alpha, method="higher"))
    if method == "conformal":
        k = int(np.ceil((v.size + 1) * (1.0 - alpha) - 1e-12))
        if k > v.size:
            raise ValueError(
                f"conformal quantile at alpha={alpha} needs n >= {int(np.ceil(1 / alpha - 1))} values, got n={v.size}"
            )
        return float(np.sort(v)[k - 1])
    raise ValueError(f"method={method!r} must be one of {list(QUANTILE_METHODS)}")


class BridgePCA:
    """Residual of a bridge feature from the affine ID principal subspace ``mu + span(V)``.

    Fitted attributes end in ``_``: ``mean_`` (d,), ``components_`` (d, rank), orthonormal columns, and, after
    :meth:`calibrate`, ``threshold_`` (float). ``requests_help`` is a strict ``score > threshold``.
    """

    def __init__(self, rank: int) -> None:
        self.rank = positive_int("rank", rank)
        self.mean_: FloatArray | None = None
        self.components_: FloatArray | None = None
        self.threshold_: float | None = None

    # -- fitting ---------------------------------------------------------------------------------------
    def fit(self, features: ArrayLike) -> BridgePCA:
        """Fit mean and top-``rank`` directions to reference features ``Z`` of shape (N, d)."""
        z = finite_array("features", features, ndim=2)
        n, d = z.shape
        if not self.rank < min(n, d):
            raise ValueError(f"rank={self.rank} must be < min(N={n}, d={d})")
        mean = z.mean(axis=0)
        # (N, d) -> vh (min(N,d), d); rows are principal directions ordered by singular value.
        _, _, vh = np.linalg.svd(z - mean, full_matrices=False)
        self.mean_ = mean
        self.components_ = np.ascontiguousarray(vh[: self.rank].T)  # (d, rank)
        self.threshold_ = None
        return self

    @property
    def dim(self) -> int:
        """Feature dimension d of the fitted subspace."""
        return int(self._fitted()[0].shape[0])

    def _fitted(self) -> tuple[FloatArray, FloatArray]:
        if self.mean_ is None or self.components_ is None:
            raise RuntimeError("BridgePCA is not fitted: call fit(features) first")
        return self.mean_, self.components_

    # -- scoring ---------------------------------------------------------------------------------------
    def score_batch(self, features: ArrayLike) -> FloatArray:
        """Residual norms of features (M, d) -> (M,)."""
        mean, v = self._fitted()
        z = finite_array("features", features, ndim=2, width=mean.shape[0])
        centred = z - mean  # (M, d)
        residual = centred - (centred @ v) @ v.T  # (M, d)
        return np.asarray(np.linalg.norm(residual, axis=1), dtype=np.float64)

    def score(self, feature: ArrayLike) -> float:
        """Residual norm of one feature (d,)."""
        mean, _ = self._fitted()
        z = finite_array("feature", feature, ndim=1, width=mean.shape[0])
        return float(self.score_batch(z[None, :])[0])

    # -- calibration -----------------------------------------------------------------------------------
    def calibrate(
        self, rollouts: Sequence[ArrayLike], *, alpha: float = DEFAULT_ALPHA, quantile: str = "reference"
    ) -> float:
        """Set ``threshold_`` to the (1-alpha) upper quantile (:func:`upper_quantile`) of per-rollout maximum scores.

        ``rollouts`` are the bridge features (T_i, d) of successful, held-out ID rollouts. Returns the threshold.
        """
        if len(rollouts) == 0:
            raise ValueError("rollouts must hold at least one calibration rollout, got 0")
        maxima = []
        for i, rollout in enumerate(rollouts):
            feats = finite_array(f"rollouts[{i}]", rollout, ndim=2, width=self.dim)
            if feats.shape[0] == 0:
                raise ValueError(f"rollouts[{i}] has no features (shape {feats.shape})")
            maxima.append(self.score_batch(feats).max())
        self.threshold_ = upper_quantile(np.asarray(maxima), alpha, quantile)
        return self.threshold_

    def requests_help(self, feature: ArrayLike, threshold: float | None = None) -> bool:
        """Whether ``score(feature) > threshold`` (strict); ``threshold`` defaults to the calibrated one."""
        if threshold is None:
            if self.threshold_ is None:
                raise RuntimeError("no threshold: call calibrate(...) or pass threshold=")
            threshold = self.threshold_
        t = float(threshold)
        if not np.isfinite(t):
            raise ValueError(f"threshold={threshold!r} must be finite")
        return self.score(feature) > t

    # -- persistence (plain arrays, so a fitted gate travels to actors without pickles) -------------
    def state_dict(self) -> dict[str, Any]:
        """Plain-array state: ``rank``, ``mean``, ``components`` and ``threshold`` (NaN when uncalibrated)."""
        mean, v = self._fitted()
        return {
            "rank": self.rank,
            "mean": mean.copy(),
            "components": v.copy(),
            "threshold": np.nan if self.threshold_ is None else self.threshold_,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> BridgePCA:
        """Rebuild a fitted gate from :meth:`state_dict` output, validating shapes and orthonormality."""
        missing = {"rank", "mean", "components", "threshold"} - set(state)
        if missing:
            raise ValueError(f"state_dict is missing keys {sorted(missing)}")
        gate = cls(int(state["rank"]))
        mean = finite_array("state['mean']", state["mean"], ndim=1)
        v = finite_array("state['components']", state["components"], ndim=2)
        if v.shape != (mean.shape[0], gate.rank):
            raise ValueError(f"state['components'] has shape {v.shape}, expected ({mean.shape[0]}, {gate.rank})")
        if not np.allclose(v.T @ v, np.eye(gate.rank), atol=1e-6):
            raise ValueError("state['components'] columns are not orthonormal")
        gate.mean_, gate.components_ = mean, v
        threshold = float(state["threshold"])
        gate.threshold_ = None if np.isnan(threshold) else threshold
        if gate.threshold_ is not None and not np.isfinite(gate.threshold_):
            raise ValueError(f"state['threshold']={threshold!r} must be finite or NaN")
        return gate
