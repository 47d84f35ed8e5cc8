"""Input checks at the estimators' API boundary.

Every public entry point converts its inputs here *before* touching state, so a
rejected input (NaN/inf, wrong shape, empty, wrong type) raises
:class:`~agent.estimators.api.EstimatorInputError` and leaves the filter unchanged.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from .api import EstimatorInputError


def _as_float_array(x, name: str) -> np.ndarray:
    if isinstance(x, (str, bytes)) or x is None:
        raise EstimatorInputError(f"{name}: expected numbers, got {type(x).__name__}")
    try:
        a = np.asarray(x)
    except Exception as exc:  # ragged lists etc.
        raise EstimatorInputError(f"{name}: not an array ({exc})") from exc
    if a.dtype.kind not in "fiu":  # floating or (un)signed integer: not bool/object/complex
        raise EstimatorInputError(f"{name}: expected a numeric array, got dtype {a.dtype}")
    return a


def as_point(x, name: str = "position") -> np.ndarray:
    """A finite (2,) position in metres -> float64 array."""
    a = _as_float_array(x, name)
    if a.shape != (2,):
        raise EstimatorInputError(f"{name}: expected shape (2,), got {a.shape}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise EstimatorInputError(f"{name}: not finite: {a.tolist()}")
    return a


def as_scalar(x, name: str) -> float:
    """A finite real scalar (python or numpy number, or 0-d array)."""
    if isinstance(x, bool) or not isinstance(x, (numbers.Real, np.ndarray, np.generic)):
        raise EstimatorInputError(f"{name}: expected a real number, got {type(x).__name__}")
    a = _as_float_array(x, name)
    if a.ndim != 0 and a.shape != (1,):
        raise EstimatorInputError(f"{name}: expected a scalar, got shape {a.shape}")
    v = float(a.reshape(()))
    if not math.isfinite(v):
        raise EstimatorInputError(f"{name}: not finite: {v}")
    return v


def as_positive(x, name: str) -> float:
    v = as_scalar(x, name)
    if v <= 0.0:
        raise EstimatorInputError(f"{name}: must be > 0, got {v}")
    return v


def as_cloud(x, name: str = "particles", dtype=np.float32) -> np.ndarray:
    """A non-empty finite (N, 2) particle array -> contiguous array of ``dtype`` (a copy)."""
    a = _as_float_array(x, name)
    if a.ndim != 2 or a.shape[1] != 2:
        raise EstimatorInputError(f"{name}: expected shape (N, 2), got {a.shape}")
    if a.shape[0] == 0:
        raise EstimatorInputError(f"{name}: empty")
    with np.errstate(over="ignore", invalid="ignore"):  # overflow -> inf, rejected below
        out = np.array(a, dtype=dtype, order="C", copy=True)
    if not np.isfinite(out).all():
        raise EstimatorInputError(f"{name}: contains NaN/inf (or overflows {np.dtype(dtype)})")
    return out


def as_tile_payload(payload, n_tiles: int) -> tuple[np.ndarray, np.ndarray]:
    """A Bayes consensus payload ``(indices, probabilities)`` -> (int64, float64) arrays.

    ``indices``: 1-D integers, unique, in ``[0, n_tiles)``; ``probabilities``: 1-D, same
    length, finite, >= 0, with a positive sum no larger than 1 (+ rounding).
    """
    if not isinstance(payload, (tuple, list)) or len(payload) != 2:
        raise EstimatorInputError("tile payload: expected a pair (indices, probabilities)")
    idx = _as_float_array(payload[0], "tile indices")
    prob = _as_float_array(payload[1], "tile probabilities")
    if not np.issubdtype(idx.dtype, np.integer):
        raise EstimatorInputError(f"tile indices: expected integers, got dtype {idx.dtype}")
    if idx.ndim != 1 or prob.ndim != 1 or idx.shape != prob.shape:
        raise EstimatorInputError(
            f"tile payload: expected two 1-D arrays of equal length, got {idx.shape}, {prob.shape}"
        )
    if idx.size == 0:
        raise EstimatorInputError("tile payload: empty")
    idx = idx.astype(np.int64)
    if idx.min() < 0 or idx.max() >= n_tiles:
        raise EstimatorInputError(
            f"tile indices out of range [0, {n_tiles}): min {idx.min()}, max {idx.max()}"
        )
    srt = np.sort(idx)  # (np.unique hashes: ~10x slower for a few thousand indices)
    if (srt[1:] == srt[:-1]).any():
        raise EstimatorInputError("tile indices: duplicates")
    prob = prob.astype(np.float64)
    if not np.isfinite(prob).all() or prob.min() < 0.0:
        raise EstimatorInputError("tile probabilities: must be finite and >= 0")
    total = float(prob.sum())
    if not 0.0 < total <= 1.0 + 1e-3:
        raise EstimatorInputError(f"tile probabilities: sum must be in (0, 1], got {total}")
    return idx, prob
