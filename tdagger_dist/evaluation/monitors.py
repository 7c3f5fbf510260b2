"""Failure-detection monitors scored on recorded per-query rollout data: one registry (docs/design.md §6).

A monitor sees an autonomous rollout as a :class:`QueryRecord` (one row per policy query) and fits on a
:class:`Reference` (the ID demonstration states and the policy's outputs there). Every monitor is a
:class:`Monitor`:

* ``fit(ref) -> self`` learns what the monitor needs from the reference (fitted attributes end in ``_``);
* ``score(rollout) -> (Q,)`` float64, one score per query, higher = more anomalous;
* ``calibrate(rollouts, alpha=0.05) -> threshold_``: the (1 - alpha) quantile (``method="higher"``) of the
  per-rollout maxima of ``score``, on successful ID rollouts only, exactly as :meth:`BridgePCA.calibrate`.

``Monitor.needs`` names the optional fields (``samples``, ``loss``, ``tokens``) a monitor reads; a missing one
raises ``ValueError`` naming it. Monitors are registered by name with :func:`register_monitor` and built with
:func:`make_monitor`. Built in (each class docstring states its exact rule and provenance):

* ``bridge_pca``, ``pca_input``, ``pca_action``: the Bridge-PCA residual at the three monitoring locations (the
  bridge feature, the observation, the flattened action chunk);
* ``crsail``: standardised distance to the k-th nearest reference expert state;
* ``diff_dagger``: the policy's flow-matching loss, above gamma for ``patience`` consecutive queries;
* ``stac``, ``stac_single``: cumulative temporal inconsistency of consecutive, overlapping chunks (squared MMD of
  the sample sets; squared L2 of the executed chunks);
* ``acc``: exponential moving average of the mean L2 disagreement of consecutive, overlapping chunks;
* ``fidel``: entropic optimal-transport cost of the query's trunk tokens to the nearest kept reference token set.

Pure numpy / scipy / scikit-learn / POT on recorded arrays: no policy, simulator, torch or ray.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Self, TypeVar

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from ot.batch import solve_batch
from scipy.spatial.distance import cdist, pdist
from sklearn.neighbors import NearestNeighbors

from tdagger_dist.core import DEFAULT_ALPHA, BridgePCA
from tdagger_dist.core._validate import FloatArray, finite_array, non_negative_int, open_unit, positive, positive_int

#: Rollout conditions a :class:`QueryRecord` may carry.
CONDITIONS = frozenset({"id", "ood"})
#: The optional per-query fields a monitor may need (``Monitor.needs``).
OPTIONAL_FIELDS = frozenset({"samples", "loss", "tokens"})
#: Floor of the per-dimension reference std in ``crsail`` (a project choice: constant state dims stay usable).
STD_FLOOR = 1e-6
#: At most this many evenly spaced reference chunks enter the ``stac`` median heuristic (a project choice).
BANDWIDTH_POINTS = 256
#: At most this many pairs of kept reference token sets enter the ``fidel`` cost scale (a project choice).
SCALE_PAIRS = 128
#: ``fidel`` solves at most about this many cost entries per batched Sinkhorn call (memory bound, a project choice).
OT_BATCH_ENTRIES = 1 << 22


# -- data ----------------------------------------------------------------------------------------------------
def _rows(owner: str, name: str, value: Any, ndim: int, rows: int | None = None) -> FloatArray:
    """``value`` checked all-finite with ``ndim`` dimensions and, when given, ``rows`` entries along axis 0."""
    arr = finite_array(f"{owner}.{name}", value, ndim=ndim)
    if rows is not None and arr.shape[0] != rows:
        raise ValueError(f"{owner}.{name} has {arr.shape[0]} rows (shape {arr.shape}), expected {rows}")
    return arr


@dataclass(frozen=True)
class QueryRecord:
    """One autonomous rollout as the monitors see it: per policy query (Q queries)."""

    key: str  # e.g. "StackCube-Red/s0/ood/17"
    condition: str  # "id" or "ood"
    success: bool
    length: int  # actions executed in the episode
    execute: int  # Δ: actions executed per query (consecutive chunks overlap by H - Δ)
    query_steps: np.ndarray  # (Q,) int env step of each query
    obs: np.ndarray  # (Q, obs_dim)
    bridge: np.ndarray  # (Q, d) the policy's bridge feature
    chunk: np.ndarray  # (Q, H, A) the executed (deterministic) chunk
    samples: np.ndarray | None = None  # (Q, M, H, A) extra stochastic chunk samples (STAC), M >= 2
    loss: np.ndarray | None = None  # (Q,) the policy's flow-matching loss on its own chunk (Diff-DAgger)
    tokens: np.ndarray | None = None  # (Q, T, w) the policy trunk's tokens (FIDeL)

    def __post_init__(self) -> None:
        """Validate only (values are never changed): scalars, then one Q across every per-query array."""
        if not isinstance(self.key, str) or not self.key:
            raise ValueError(f"QueryRecord.key={self.key!r} must be a non-empty string")
        owner = f"QueryRecord({self.key!r})"
        if self.condition not in CONDITIONS:
            raise ValueError(f"{owner}.condition={self.condition!r} must be one of {sorted(CONDITIONS)}")
        if not isinstance(self.success, bool | np.bool_):
            raise ValueError(f"{owner}.success={self.success!r} must be a bool")
        non_negative_int(f"{owner}.length", self.length)
        positive_int(f"{owner}.execute", self.execute)
        steps = np.asarray(self.query_steps)
        if steps.ndim != 1 or steps.shape[0] == 0 or not np.issubdtype(steps.dtype, np.integer):
            raise ValueError(
                f"{owner}.query_steps must be a non-empty 1-D integer array, got shape {steps.shape} "
                f"dtype {steps.dtype}"
            )
        q = steps.shape[0]
        _rows(owner, "obs", self.obs, 2, q)
        _rows(owner, "bridge", self.bridge, 2, q)
        chunk = _rows(owner, "chunk", self.chunk, 3, q)
        self._check_optional(owner, q, chunk.shape[1:])

    def _check_optional(self, owner: str, q: int, chunk_shape: tuple[int, ...]) -> None:
        if self.samples is not None:
            samples = _rows(owner, "samples", self.samples, 4, q)
            if samples.shape[1] < 2 or samples.shape[2:] != chunk_shape:
                raise ValueError(
                    f"{owner}.samples has shape {samples.shape}, expected (Q={q}, M>=2, *{chunk_shape}) "
                    f"(the chunk's (H, A))"
                )
        if self.loss is not None:
            _rows(owner, "loss", self.loss, 1, q)
        if self.tokens is not None:
            _rows(owner, "tokens", self.tokens, 3, q)


@dataclass(frozen=True)
class Reference:
    """What monitors fit on: ID demonstration states (N of them) and the policy's outputs there."""

    obs: np.ndarray  # (N, obs_dim) expert (oracle) states of D_ID
    bridge: np.ndarray  # (N, d) the policy's bridge feature at those states
    chunk: np.ndarray  # (N, H, A) the policy's chunk at those states
    tokens: np.ndarray | None = None  # (N, T, w)

    def __post_init__(self) -> None:
        """Validate only (values are never changed): one N across every array, all finite."""
        n = _rows("Reference", "obs", self.obs, 2).shape[0]
        if n == 0:
            raise ValueError("Reference.obs holds no states (N=0)")
        _rows("Reference", "bridge", self.bridge, 2, n)
        _rows("Reference", "chunk", self.chunk, 3, n)
        if self.tokens is not None:
            _rows("Reference", "tokens", self.tokens, 3, n)


# -- interface and registry ----------------------------------------------------------------------------------
class Monitor(ABC):
    """A per-query failure score fitted on a :class:`Reference` and calibrated on successful ID rollouts.

    Subclasses implement ``_fit`` and ``_score``; this class checks what they need is present, that ``fit`` ran,
    and the shape of the scores. Fitted attributes end in ``_``: ``fitted_`` and, after :meth:`calibrate`,
    ``threshold_``. The threshold is an implementation choice for a conservative empirical threshold, not a
    formal coverage guarantee (as in :class:`BridgePCA`).
    """

    name: ClassVar[str] = ""  # set by @register_monitor
    needs: ClassVar[frozenset[str]] = frozenset()  # optional QueryRecord / Reference fields read

    def __init__(self) -> None:
        self.fitted_ = False
        self.threshold_: float | None = None

    @property
    def label(self) -> str:
        """The registered name, or the class name of an unregistered monitor."""
        return self.name or type(self).__name__

    def fit(self, ref: Reference) -> Self:
        """Fit on the reference; resets any threshold."""
        self._require(ref, "the reference")
        self._fit(ref)
        self.fitted_ = True
        self.threshold_ = None
        return self

    def score(self, rollout: QueryRecord) -> FloatArray:
        """(Q,) float64 score per query of ``rollout``, higher = more anomalous."""
        if not self.fitted_:
            raise RuntimeError(f"monitor {self.label!r} is not fitted: call fit(reference) first")
        self._require(rollout, f"rollout {rollout.key!r}")
        scores = np.asarray(self._score(rollout), dtype=np.float64)
        q = rollout.query_steps.shape[0]
        if scores.shape != (q,) or not np.all(np.isfinite(scores)):
            raise RuntimeError(
                f"monitor {self.label!r} returned scores of shape {scores.shape}, expected finite ({q},)"
            )
        return scores

    def calibrate(
        self,
        rollouts: Sequence[QueryRecord],
        *,
        alpha: float = DEFAULT_ALPHA,
        scores: Sequence[FloatArray] | None = None,
    ) -> float:
        """Set ``threshold_`` to the (1-alpha) quantile (method="higher") of per-rollout maximum scores.

        Only successful ID rollouts are allowed (the paper calibrates on them alone). ``scores``, one per rollout,
        are this monitor's :meth:`score` of ``rollouts`` when the caller has them already. Returns the threshold.
        """
        alpha = open_unit("alpha", alpha)
        if len(rollouts) == 0:
            raise ValueError("rollouts must hold at least one calibration rollout, got 0")
        bad = [f"{r.key} (condition={r.condition}, success={r.success})" for r in rollouts if not _is_id_success(r)]
        if bad:
            raise ValueError(f"calibration takes successful ID rollouts only, got {bad}")
        if scores is not None and len(scores) != len(rollouts):
            raise ValueError(f"got {len(scores)} score arrays for {len(rollouts)} calibration rollouts")
        per_rollout = scores if scores is not None else [self.score(r) for r in rollouts]
        maxima = np.array([np.max(s) for s in per_rollout])
        self.threshold_ = float(np.quantile(maxima, 1.0 - alpha, method="higher"))
        return self.threshold_

    def _require(self, data: QueryRecord | Reference, what: str) -> None:
        for field in sorted(self.needs):
            if hasattr(data, field) and getattr(data, field) is None:
                raise ValueError(f"monitor {self.label!r} needs {type(data).__name__}.{field}, but {what} has none")

    @abstractmethod
    def _fit(self, ref: Reference) -> None: ...

    @abstractmethod
    def _score(self, rollout: QueryRecord) -> FloatArray: ...


def _is_id_success(rollout: QueryRecord) -> bool:
    return rollout.condition == "id" and bool(rollout.success)


MONITORS: dict[str, type[Monitor]] = {}
_M = TypeVar("_M", bound=type[Monitor])


def register_monitor(name: str) -> Callable[[_M], _M]:
    """Decorator: record a :class:`Monitor` subclass under ``name`` (also its ``name`` class attribute)."""

    def wrap(cls: _M) -> _M:
        if name in MONITORS:
            raise ValueError(f"monitor {name!r} is already registered (by {MONITORS[name].__qualname__})")
        cls.name = name
        MONITORS[name] = cls
        return cls

    return wrap


def monitor_names() -> list[str]:
    """All registered monitor names, in registration order."""
    return list(MONITORS)


def make_monitor(name: str, **params: Any) -> Monitor:
    """Build the registered monitor ``name`` with its parameters; unknown names raise with the list of choices."""
    try:
        cls = MONITORS[name]
    except KeyError:
        raise ValueError(f"unknown monitor {name!r}; choose one of {sorted(MONITORS)}") from None
    return cls(**params)


# -- shared helpers ------------------------------------------------------------------------------------------
def chunk_overlaps(chunks: Any, execute: int) -> tuple[FloatArray, FloatArray]:
    """The actions two consecutive chunks both planned for the same env steps.

    ``chunks`` (Q, ..., H, A): per query one chunk, or a set of samples (Q, M, H, A). Returns ``(prev, cur)``,
    each (Q-1, ..., H-Δ, A): ``prev[q-1] = chunks[q-1, ..., Δ:H, :]`` and ``cur[q-1] = chunks[q, ..., 0:H-Δ, :]``.
    """
    arr = finite_array("chunks", chunks, min_ndim=3)
    h = arr.shape[-2]
    execute = positive_int("execute", execute)
    if execute >= h:
        raise ValueError(f"execute={execute} must be < the chunk length H={h}: consecutive chunks do not overlap")
    return arr[:-1, ..., execute:, :], arr[1:, ..., : h - execute, :]


def _spaced_overlaps(rollout: QueryRecord, chunks: Any) -> tuple[FloatArray, FloatArray]:
    """:func:`chunk_overlaps` of a rollout, after checking its queries are Δ env steps apart (same env steps)."""
    gaps = np.diff(np.asarray(rollout.query_steps))
    off = np.flatnonzero(gaps != rollout.execute)
    if off.size:
        i = int(off[0])
        raise ValueError(
            f"rollout {rollout.key!r}: queries {i} and {i + 1} are {int(gaps[i])} env steps apart, not "
            f"execute={rollout.execute}, so their chunks' overlap does not cover the same env steps"
        )
    return chunk_overlaps(chunks, rollout.execute)


def _flat(x: FloatArray, lead: int) -> FloatArray:
    """Flatten all but the first ``lead`` axes: (a, b, L, A) with lead=2 -> (a, b, L*A)."""
    return x.reshape(*x.shape[:lead], -1)


def mmd2_rbf(x: Any, y: Any, bandwidth: float) -> float:
    """Biased (V-statistic) squared MMD of samples ``x`` (M, D) and ``y`` (M', D), k(a, b) = exp(-|a-b|²/(2σ²)).

    Equals ``mean K_xx + mean K_yy - 2 mean K_xy`` (>= 0 in exact arithmetic; a rounding negative is clipped to 0).
    """
    gamma = 1.0 / (2.0 * positive("bandwidth", bandwidth) ** 2)
    kxx = np.exp(-gamma * cdist(x, x, "sqeuclidean")).mean()
    kyy = np.exp(-gamma * cdist(y, y, "sqeuclidean")).mean()
    kxy = np.exp(-gamma * cdist(x, y, "sqeuclidean")).mean()
    return max(float(kxx + kyy - 2.0 * kxy), 0.0)


def _evenly_spaced(n: int, k: int) -> np.ndarray:
    """``min(k, n)`` distinct, evenly spaced indices into ``range(n)``, first and last included."""
    return np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(np.int64))


# -- subspace residuals: Bridge-PCA at the three monitoring locations ------------------------------------------
class _SubspaceResidual(Monitor):
    """Bridge-PCA's rule on one monitoring location; subclasses pick the (N, D) feature via ``_features``."""

    def __init__(self, rank: int = 16) -> None:
        super().__init__()
        self.rank = positive_int("rank", rank)
        self.pca_: BridgePCA | None = None

    @staticmethod
    @abstractmethod
    def _features(data: QueryRecord | Reference) -> np.ndarray: ...

    def _fit(self, ref: Reference) -> None:
        self.pca_ = BridgePCA(self.rank).fit(self._features(ref))

    def _score(self, rollout: QueryRecord) -> FloatArray:
        assert self.pca_ is not None  # set by fit, checked by score
        return self.pca_.score_batch(self._features(rollout))


@register_monitor("bridge_pca")
class BridgePCAMonitor(_SubspaceResidual):
    """TimelyDAgger's gate: ``score_q = ||(I - V V^T)(z_q - mu)||_2`` on the bridge feature z (``BridgePCA``).

    ``mu``, ``V`` (top-``rank``) are fitted on ``ref.bridge``. ``rank`` = 16 is the campaign gate's default
    (``GateConfig.rank``).
    """

    @staticmethod
    def _features(data: QueryRecord | Reference) -> np.ndarray:
        return data.bridge


@register_monitor("pca_input")
class InputPCAMonitor(_SubspaceResidual):
    """The same residual rule at the "input" monitoring location: the observation, fitted on ``ref.obs``.

    ``rank`` must be < min(N, obs_dim) (``BridgePCA`` raises otherwise); default 16 as ``bridge_pca``.
    """

    @staticmethod
    def _features(data: QueryRecord | Reference) -> np.ndarray:
        return data.obs


@register_monitor("pca_action")
class ActionPCAMonitor(_SubspaceResidual):
    """The same residual rule at the "action output" location: the chunk flattened to (H*A,), fitted on ``ref.chunk``.

    ``rank`` must be < min(N, H*A); default 16 as ``bridge_pca``.
    """

    @staticmethod
    def _features(data: QueryRecord | Reference) -> np.ndarray:
        chunk = np.asarray(data.chunk)
        return chunk.reshape(chunk.shape[0], -1)


# -- state novelty -------------------------------------------------------------------------------------------
@register_monitor("crsail")
class CRSAILMonitor(Monitor):
    """CRSAIL's state novelty: distance to the k-th nearest reference expert state.

    ``score_q = || s(x_q) - s(r_(k)) ||_2`` with ``s(x) = (x - m) / max(sd, 1e-6)`` per dimension, ``m``, ``sd``
    the mean and population std of ``ref.obs``, and ``r_(k)`` the k-th nearest reference state to ``x_q`` under
    ``s`` (scikit-learn ``NearestNeighbors``, Euclidean). CRSAIL (Firouzkouhi, Mirzaeedodangeh, Lindemann,
    "Sample-Efficient Expert Query Control in Active Imitation Learning via Conformal Prediction", 2025) scores a
    state by its distance to the K-th nearest expert state; the standardisation, the std floor and ``k`` = 5 are
    this project's choices, not the paper's.
    """

    def __init__(self, k: int = 5) -> None:
        super().__init__()
        self.k = positive_int("k", k)
        self.mean_: FloatArray | None = None
        self.std_: FloatArray | None = None
        self.neighbors_: NearestNeighbors | None = None

    def _fit(self, ref: Reference) -> None:
        obs = finite_array("Reference.obs", ref.obs, ndim=2)
        if self.k > obs.shape[0]:
            raise ValueError(f"k={self.k} must be <= the number of reference states N={obs.shape[0]}")
        self.mean_ = obs.mean(axis=0)
        self.std_ = np.maximum(obs.std(axis=0), STD_FLOOR)
        self.neighbors_ = NearestNeighbors(n_neighbors=self.k).fit((obs - self.mean_) / self.std_)

    def _score(self, rollout: QueryRecord) -> FloatArray:
        assert self.mean_ is not None and self.std_ is not None and self.neighbors_ is not None  # set by fit
        obs = finite_array(f"rollout {rollout.key!r} obs", rollout.obs, ndim=2, width=self.mean_.shape[0])
        dist, _ = self.neighbors_.kneighbors((obs - self.mean_) / self.std_)  # (Q, k), ascending
        return np.asarray(dist[:, self.k - 1], dtype=np.float64)


# -- policy uncertainty --------------------------------------------------------------------------------------
@register_monitor("diff_dagger")
class DiffDAggerMonitor(Monitor):
    """Diff-DAgger's rule: the flow-matching loss must stay above gamma for ``patience`` consecutive queries.

    ``score_q = min(loss[q - patience + 1 : q + 1])``, so ``score_q > gamma`` iff the loss exceeded gamma at each
    of the last ``patience`` queries; the first ``patience - 1`` queries score 0 (the loss is a mean square, so 0
    never crosses gamma), like ``rollouts.acquisition``'s ``diff_dagger`` rule, which cannot fire before
    ``patience`` queries. Diff-DAgger (Lee et al., "Diff-DAgger: Uncertainty Estimation with Diffusion Policy for
    Robotic Manipulation", 2024) uses the diffusion loss with q = 0.95, expressed here through ``calibrate``'s
    alpha = 0.05 (over per-rollout maxima of this score, not Diff-DAgger's per-query losses). Nothing is fitted.
    """

    needs: ClassVar[frozenset[str]] = frozenset({"loss"})

    def __init__(self, patience: int = 2) -> None:
        super().__init__()
        self.patience = positive_int("patience", patience)

    def _fit(self, ref: Reference) -> None:
        return None

    def _score(self, rollout: QueryRecord) -> FloatArray:
        assert rollout.loss is not None  # checked by score (needs)
        loss = finite_array(f"rollout {rollout.key!r} loss", rollout.loss, ndim=1)  # (Q,)
        padded = np.concatenate([np.full(self.patience - 1, np.inf), loss])  # (Q + patience - 1,)
        score = np.asarray(sliding_window_view(padded, self.patience).min(axis=1), dtype=np.float64)
        score[: self.patience - 1] = 0.0  # not yet `patience` queries: the rule cannot fire
        return score


# -- temporal consistency of overlapping chunks ----------------------------------------------------------------
class _OverlapMonitor(Monitor):
    """Scores consecutive chunks on their overlap; ``fit`` records the reference chunk shape (H, A) to check."""

    def __init__(self) -> None:
        super().__init__()
        self.chunk_shape_: tuple[int, ...] | None = None

    def _fit(self, ref: Reference) -> None:
        self.chunk_shape_ = tuple(np.asarray(ref.chunk).shape[1:])

    def _overlaps(self, rollout: QueryRecord, chunks: Any) -> tuple[FloatArray, FloatArray]:
        shape = tuple(np.asarray(rollout.chunk).shape[1:])
        if shape != self.chunk_shape_:
            raise ValueError(f"rollout {rollout.key!r} has chunks (H, A)={shape}, the reference {self.chunk_shape_}")
        return _spaced_overlaps(rollout, chunks)


def _median_bandwidths(chunks: Any) -> dict[int, float]:
    """Median heuristic per Δ: the median pairwise L2 distance of the reference chunks' segments [0:H-Δ].

    ``chunks`` (N, H, A), N >= 2; at most :data:`BANDWIDTH_POINTS` evenly spaced chunks. Returns {Δ: σ} for
    Δ = 1, ..., H-1 (a σ of 0 is kept and refused when used).
    """
    arr = finite_array("Reference.chunk", chunks, ndim=3)
    n, h, _ = arr.shape
    if n < 2:
        raise ValueError(f"the stac median heuristic needs >= 2 reference chunks, got N={n}; pass bandwidth=")
    arr = arr[_evenly_spaced(n, BANDWIDTH_POINTS)]
    return {delta: float(np.median(pdist(_flat(arr[:, : h - delta], 1)))) for delta in range(1, h)}


@register_monitor("stac")
class STACMonitor(_OverlapMonitor):
    """STAC: cumulative squared MMD between the action distributions of consecutive queries on their overlap.

    With Δ = ``execute`` and H the chunk length, the M samples of query q-1 restricted to actions [Δ:H] and those
    of query q restricted to [0:H-Δ] cover the same env steps; each is flattened to ((H-Δ)*A,) and compared by
    the biased (V-statistic) squared MMD with the RBF kernel ``exp(-|a-b|²/(2σ²))`` (:func:`mmd2_rbf`).
    ``score_0 = 0``, ``score_q = sum_{j<=q} MMD²_j``. STAC is the temporal-consistency detector of Agia et al.,
    "Unpacking Failure Modes of Generative Policies: Runtime Monitoring of Consistency and Progress" (CoRL 2024).
    ``bandwidth`` σ: a float, or None for the median heuristic (this project's choice): the median pairwise
    distance of the reference chunks' [0:H-Δ] segments, fitted for every Δ.
    """

    needs: ClassVar[frozenset[str]] = frozenset({"samples"})

    def __init__(self, bandwidth: float | None = None) -> None:
        super().__init__()
        self.bandwidth = None if bandwidth is None else positive("bandwidth", bandwidth)
        self.bandwidths_: dict[int, float] | None = None

    def _fit(self, ref: Reference) -> None:
        super()._fit(ref)
        self.bandwidths_ = None if self.bandwidth is not None else _median_bandwidths(ref.chunk)

    def _sigma(self, execute: int) -> float:
        if self.bandwidth is not None:
            return self.bandwidth
        assert self.bandwidths_ is not None  # set by fit
        sigma = self.bandwidths_.get(execute, 0.0)
        if not sigma > 0:
            raise ValueError(f"the median-heuristic bandwidth for execute={execute} is {sigma}; pass bandwidth=")
        return sigma

    def _score(self, rollout: QueryRecord) -> FloatArray:
        prev, cur = self._overlaps(rollout, rollout.samples)  # (Q-1, M, H-Δ, A) each
        sigma = self._sigma(rollout.execute)
        steps = [mmd2_rbf(p, c, sigma) for p, c in zip(_flat(prev, 2), _flat(cur, 2), strict=True)]
        return np.concatenate([[0.0], np.cumsum(steps)])


@register_monitor("stac_single")
class STACSingleMonitor(_OverlapMonitor):
    """STAC's cumulative rule with one sample per query: the executed (deterministic) ``chunk``.

    ``score_0 = 0``, ``score_q = sum_{j<=q} |flat(chunk_{j-1}[Δ:H]) - flat(chunk_j[0:H-Δ])|²``. The M = 1
    degenerate form: with one sample per side the RBF MMD² is ``2 - 2 exp(-d²/(2σ²))``, monotone in the squared
    L2 distance d²; this monitor uses d² itself (bandwidth-free, the large-σ limit of σ²·MMD²), a project choice.
    """

    def _score(self, rollout: QueryRecord) -> FloatArray:
        prev, cur = self._overlaps(rollout, rollout.chunk)  # (Q-1, H-Δ, A) each
        steps = np.sum((_flat(prev, 1) - _flat(cur, 1)) ** 2, axis=1)  # (Q-1,)
        return np.concatenate([[0.0], np.cumsum(steps)])


@register_monitor("acc")
class ACCMonitor(_OverlapMonitor):
    """Action-chunk consistency: an EMA of the disagreement of consecutive executed chunks on their overlap.

    ``d_q = mean_{j < H-Δ} |chunk_{q-1}[Δ + j] - chunk_q[j]|_2`` (per-step L2 over the A action dims);
    ``e_0 = 0``, ``e_q = ema * e_{q-1} + (1 - ema) * d_q``; ``score_q = e_q``. ``ema`` = 0.9 is this project's
    default.
    """

    def __init__(self, ema: float = 0.9) -> None:
        super().__init__()
        if not 0.0 <= float(ema) < 1.0:
            raise ValueError(f"ema={ema!r} must lie in [0, 1)")
        self.ema = float(ema)

    def _score(self, rollout: QueryRecord) -> FloatArray:
        prev, cur = self._overlaps(rollout, rollout.chunk)  # (Q-1, H-Δ, A) each
        dist = np.linalg.norm(prev - cur, axis=-1).mean(axis=-1)  # (Q-1,)
        scores = np.zeros(dist.shape[0] + 1)
        for q, d in enumerate(dist, start=1):
            scores[q] = self.ema * scores[q - 1] + (1.0 - self.ema) * d
        return scores


# -- patch optimal transport ---------------------------------------------------------------------------------
def squared_costs(x: FloatArray, r: FloatArray) -> FloatArray:
    """``ot.dist`` (squared Euclidean) for every pair of sets: x (Q, T, w), r (K, T', w) -> (Q, K, T, T').

    ``|a|² + |b|² - 2 a·b`` as ``ot.dist`` computes it, clipped at 0 against rounding, without copying the sets.
    """
    x2 = np.sum(x**2, axis=-1)[:, None, :, None]  # (Q, 1, T, 1)
    r2 = np.sum(r**2, axis=-1)[None, :, None, :]  # (1, K, 1, T')
    return np.asarray(np.maximum(x2 + r2 - 2.0 * np.einsum("qtw,ksw->qkts", x, r), 0.0), dtype=np.float64)


@register_monitor("fidel")
class FIDeLMonitor(Monitor):
    """FIDeL-style patch OT: entropic OT cost of a query's trunk tokens to the nearest kept reference token set.

    A query's ``tokens`` (T, w) are a set of patches with uniform weights. ``fit`` keeps ``min(n_ref, N)`` evenly
    spaced reference token sets R_k (deterministic) and a cost scale s: the median of the squared-Euclidean
    ``ot.dist`` entries between pairs of kept sets (at most :data:`SCALE_PAIRS` pairs, drawn with ``seed`` when
    there are more). ``score_q = min_k <P_k, C_qk>`` with ``C_qk = ot.dist(X_q, R_k) / s`` and ``P_k`` the
    entropic (``reg``) plan between uniform weights: the value ``ot.sinkhorn2`` returns, computed for a block of
    queries x every k in one call of POT's batched log-domain Sinkhorn (``ot.batch.solve_batch``, its default
    ``tol`` = 1e-5 / ``max_iter`` = 1000), orders of magnitude faster than one ``sinkhorn2`` per pair and finite
    for far-away queries. A simplification of FIDeL (Rolland, Mayran de Chamisso, Mouret, "Failure
    Identification in Imitation Learning via Statistical and Semantic Filtering", 2026), which aligns patch
    features to a Gaussian memory of the demonstrations; ``n_ref`` = 64, ``reg`` = 0.05 and the scale are this
    project's choices. ``first_token`` drops the tokens before it: a camera policy's detection passes the first
    image-patch token (``PolicyConfig.image_token_slice``), so the sets are the frame's patches, as in FIDeL.
    """

    needs: ClassVar[frozenset[str]] = frozenset({"tokens"})

    def __init__(self, n_ref: int = 64, reg: float = 0.05, seed: int = 0, first_token: int = 0) -> None:
        super().__init__()
        if isinstance(first_token, bool) or not isinstance(first_token, int) or first_token < 0:
            raise ValueError(f"first_token={first_token!r} must be an integer >= 0")
        self.first_token = first_token
        self.n_ref = positive_int("n_ref", n_ref)
        if self.n_ref < 2:
            raise ValueError(f"n_ref={n_ref!r} must be >= 2 (the cost scale compares kept reference sets)")
        self.reg = positive("reg", reg)
        self.seed = int(seed)
        self.ref_tokens_: FloatArray | None = None
        self.scale_: float | None = None

    def _fit(self, ref: Reference) -> None:
        assert ref.tokens is not None  # checked by fit (needs)
        tokens = self._patches(finite_array("Reference.tokens", ref.tokens, ndim=3))  # (N, T, w)
        if tokens.shape[0] < 2:
            raise ValueError(f"fidel needs >= 2 reference token sets, got N={tokens.shape[0]}")
        kept = tokens[_evenly_spaced(tokens.shape[0], self.n_ref)]  # (K, T, w)
        self.ref_tokens_ = kept
        self.scale_ = self._cost_scale(kept)

    def _patches(self, tokens: FloatArray) -> FloatArray:
        """The token sets from ``first_token`` on (B, T - first_token, w)."""
        if self.first_token >= tokens.shape[1]:
            raise ValueError(f"first_token={self.first_token} leaves no token of the {tokens.shape[1]} per set")
        return tokens[:, self.first_token :]

    def _cost_scale(self, kept: FloatArray) -> float:
        i, j = np.triu_indices(kept.shape[0], k=1)  # all pairs of distinct kept sets
        if i.shape[0] > SCALE_PAIRS:
            pick = np.random.default_rng(self.seed).choice(i.shape[0], SCALE_PAIRS, replace=False)
            i, j = i[pick], j[pick]
        scale = float(np.median(squared_costs(kept, kept)[i, j]))  # entries of ot.dist(R_i, R_j)
        if not scale > 0:
            raise ValueError(f"the fidel cost scale (median ot.dist among reference sets) is {scale}, must be > 0")
        return scale

    def _nearest_costs(self, x: FloatArray) -> FloatArray:
        """(B,) ``min_k`` entropic OT cost between each of B queries' tokens ``x`` (B, T, w) and every kept set."""
        assert self.ref_tokens_ is not None and self.scale_ is not None  # set by fit
        cost = squared_costs(x, self.ref_tokens_) / self.scale_  # (B, K, T, T')
        b, k, t, t_ref = cost.shape
        result = solve_batch(cost.reshape(b * k, t, t_ref), reg=self.reg, method="log_sinkhorn")
        values = np.asarray(result.value_linear, dtype=np.float64).reshape(b, k)  # (B, K)
        return np.asarray(values.min(axis=1), dtype=np.float64)

    def _score(self, rollout: QueryRecord) -> FloatArray:
        assert self.ref_tokens_ is not None and rollout.tokens is not None  # set by fit, checked by score
        kept = self.ref_tokens_
        tokens = finite_array(f"rollout {rollout.key!r} tokens", rollout.tokens, ndim=3, width=kept.shape[2])
        tokens = self._patches(tokens)
        per_query = kept.shape[0] * tokens.shape[1] * kept.shape[1]  # cost entries of one query (K * T * T')
        block = max(1, OT_BATCH_ENTRIES // per_query)  # queries per solve_batch call, bounding its memory
        return np.concatenate([self._nearest_costs(tokens[i : i + block]) for i in range(0, len(tokens), block)])
