"""TASR: the share of retained expert actions that land where the variant's shift matters (docs/design.md §6).

For every retained suffix (the oracle's actions from the takeover to the end, as stored), find its nearest
*reference* — a successful OOD oracle demonstration held out from everything else — by a monotone alignment, and
count the suffix steps whose matched reference step lies in the *target interval* (the reference's steps in the
oracle phases the shift affects, ``VariantSpec.affected_phases``) and whose state is within a tolerance of the
matched reference state. TASR = those steps / all retained expert actions of the cell.

The paper leaves these choices open; this project's:

* **States**: the flattened simulator state stored with every step (``Episode.env_state``), standardised per
  dimension by the mean and standard deviation of all reference states (std floor ``STD_FLOOR``), so that
  positions, angles and velocities weigh alike. Distances are Euclidean in that space.
* **Alignment** (:func:`align`): every suffix step maps to exactly one reference step, in execution order and
  non-decreasing (a step may map to the same reference step as its predecessor: the oracle may dwell; or skip
  ahead: it may be faster). The suffix may start and end anywhere in the reference (a takeover begins mid-task).
  The path minimises the summed distance, by dynamic programming in O(n T).
* **Nearest reference**: the reference with the smallest *mean* aligned distance.
* **Tolerance** (:func:`calibrate_tolerance`): the ``quantile`` (0.95) of per-step aligned distances between
  references (each reference aligned whole to every other one): how far two successful OOD demonstrations are
  from each other at matched steps.
* **Denominator**: all retained expert actions of the cell, i.e. the sum of the suffixes' retained lengths (a
  suffix cut at the budget edge counts its retained steps only, as the store holds them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

STD_FLOOR = 1e-6
DEFAULT_QUANTILE = 0.95


@dataclass(frozen=True)
class TasrReference:
    """One successful OOD oracle demonstration: its states (T, s) and which steps are in the target interval."""

    states: np.ndarray  # (T, state_dim)
    in_target: np.ndarray  # (T,) bool: the oracle was in an affected phase at that step

    def __post_init__(self) -> None:
        if self.states.ndim != 2 or self.in_target.shape != (self.states.shape[0],) or self.states.shape[0] == 0:
            raise ValueError(f"states {self.states.shape} and in_target {self.in_target.shape} must be (T, s) and (T,)")
        if not np.all(np.isfinite(self.states)):
            raise ValueError("reference states must be finite")


def align(suffix: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The monotone alignment of ``suffix`` (n, s) into ``reference`` (T, s): (matched index (n,), distance (n,)).

    ``m[j] <= m[j + 1]``, any start and end in the reference, minimum summed Euclidean distance.
    """
    x, r = np.asarray(suffix, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if x.ndim != 2 or r.ndim != 2 or x.shape[1] != r.shape[1] or x.shape[0] == 0 or r.shape[0] == 0:
        raise ValueError(f"suffix {x.shape} and reference {r.shape} must be non-empty (n, s) and (T, s)")
    cost = np.linalg.norm(x[:, None, :] - r[None, :, :], axis=2)  # (n, T)
    n, t = cost.shape
    total = np.empty((n, t))
    back = np.zeros((n, t), dtype=np.int64)  # argmin over t' <= t of the previous row
    total[0] = cost[0]
    steps = np.arange(t)
    for j in range(1, n):
        best = np.minimum.accumulate(total[j - 1])  # best[t] = min of the previous row up to t
        back[j] = np.maximum.accumulate(np.where(total[j - 1] <= best, steps, 0))  # where that minimum is
        total[j] = cost[j] + best
    m = np.empty(n, dtype=np.int64)
    m[-1] = int(np.argmin(total[-1]))
    for j in range(n - 1, 0, -1):
        m[j - 1] = back[j, m[j]]
    return m, cost[np.arange(n), m]


def standardiser(references: Sequence[TasrReference]) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) per state dimension over every reference step (std floored at ``STD_FLOOR``)."""
    if len(references) == 0:
        raise ValueError("need at least one reference demonstration")
    states = np.concatenate([ref.states for ref in references])
    return states.mean(axis=0), np.maximum(states.std(axis=0), STD_FLOOR)


def calibrate_tolerance(references: Sequence[TasrReference], *, quantile: float = DEFAULT_QUANTILE) -> float:
    """The ``quantile`` of per-step aligned distances (standardised states) between every ordered reference pair."""
    if len(references) < 2:
        raise ValueError(f"{len(references)} reference(s): the tolerance needs at least 2 to compare")
    if not 0 < quantile <= 1:
        raise ValueError(f"quantile={quantile} must be in (0, 1]")
    mean, std = standardiser(references)
    z = [(ref.states - mean) / std for ref in references]
    dists = [align(a, b)[1] for i, a in enumerate(z) for j, b in enumerate(z) if i != j]
    return float(np.quantile(np.concatenate(dists), quantile))


@dataclass(frozen=True)
class SuffixMatch:
    """One suffix against its nearest reference."""

    reference: int  # index of the nearest reference
    steps: int  # retained expert actions of the suffix
    in_target: int  # of them: matched into the target interval and within the tolerance


def match_suffix(
    suffix: np.ndarray, references: Sequence[TasrReference], tolerance: float, scale: tuple[np.ndarray, np.ndarray]
) -> SuffixMatch:
    """Align ``suffix`` (n, s) to every reference, keep the nearest (mean distance), count its in-target steps."""
    if not np.isfinite(tolerance) or tolerance < 0:
        raise ValueError(f"tolerance={tolerance!r} must be finite and >= 0")
    mean, std = scale
    x = (np.asarray(suffix, dtype=np.float64) - mean) / std
    best: tuple[float, int, np.ndarray, np.ndarray] | None = None
    for i, ref in enumerate(references):
        m, d = align(x, (ref.states - mean) / std)
        if best is None or d.mean() < best[0]:
            best = (float(d.mean()), i, m, d)
    if best is None:
        raise ValueError("need at least one reference demonstration")
    _, i, m, d = best
    hits = references[i].in_target[m] & (d <= tolerance)
    return SuffixMatch(reference=i, steps=int(x.shape[0]), in_target=int(hits.sum()))


def tasr(matches: Sequence[SuffixMatch]) -> float:
    """Matched in-target steps over all retained expert actions (NaN with no retained action)."""
    total = sum(m.steps for m in matches)
    return sum(m.in_target for m in matches) / total if total else float("nan")


def reference(
    states: np.ndarray, phase_ids: np.ndarray, phases: Sequence[str], affected: Sequence[str]
) -> TasrReference:
    """A reference from an oracle demonstration's states (T, s) and per-step phase ids (T,) into ``phases``."""
    unknown = sorted(set(affected) - set(phases))
    if unknown:
        raise ValueError(f"affected phases {unknown} are not oracle phases {list(phases)}")
    ids = [phases.index(p) for p in affected]
    return TasrReference(np.asarray(states, dtype=np.float64), np.isin(np.asarray(phase_ids), ids))


def cell_tasr(
    suffixes: Sequence[np.ndarray], references: Sequence[TasrReference], *, quantile: float = DEFAULT_QUANTILE
) -> tuple[float, float, list[SuffixMatch]]:
    """(TASR, tolerance, per-suffix matches) of one cell's retained suffixes (each (n_i, s) states)."""
    tolerance = calibrate_tolerance(references, quantile=quantile)
    scale = standardiser(references)
    matches = [match_suffix(s, references, tolerance, scale) for s in suffixes]
    return tasr(matches), tolerance, matches
