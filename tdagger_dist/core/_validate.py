"""Input checks shared by the numpy-only core: every one raises ``ValueError`` naming the value and the rule."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def finite_array(
    name: str, value: ArrayLike, *, ndim: int | None = None, min_ndim: int | None = None, width: int | None = None
) -> FloatArray:
    """Return ``value`` as an all-finite float64 array, checking ``ndim``, ``min_ndim`` and ``width`` when given."""
    arr = np.asarray(value, dtype=np.float64)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if min_ndim is not None and arr.ndim < min_ndim:
        raise ValueError(f"{name} must have at least {min_ndim} dimension(s), got shape {arr.shape}")
    if width is not None and arr.shape[-1] != width:
        raise ValueError(f"{name} must have last dimension {width}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ValueError(f"{name} must be finite, found {arr[tuple(bad)]} at index {bad}")
    return arr


def positive(name: str, value: float) -> float:
    """Return ``value`` as a float if it is finite and > 0."""
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name}={value!r} must be finite and > 0")
    return v


def non_negative(name: str, value: float) -> float:
    """Return ``value`` as a float if it is finite and >= 0."""
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name}={value!r} must be finite and >= 0")
    return v


def open_unit(name: str, value: float) -> float:
    """Return ``value`` as a float if it lies in the open interval (0, 1)."""
    v = float(value)
    if not (0.0 < v < 1.0):
        raise ValueError(f"{name}={value!r} must lie in the open interval (0, 1)")
    return v


def non_negative_int(name: str, value: int) -> int:
    """Return ``value`` if it is an int (not bool) >= 0."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name}={value!r} must be an integer >= 0")
    return int(value)


def positive_int(name: str, value: int) -> int:
    """Return ``value`` if it is an int (not bool) >= 1."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name}={value!r} must be an integer >= 1")
    return int(value)
