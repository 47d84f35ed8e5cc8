"""Resampling: multinomial (the paper's "Bernoulli distribution" draw) and systematic.

Both return per-particle *copy counts* (so ``np.repeat`` builds the new set in O(M)
and keeps the particles' order, which keeps a range-sorted cloud nearly sorted for the
spreading step).

* multinomial: M i.i.d. draws from the weights. Implemented in O(M) memory with the
  sorted uniforms of normalised exponential spacings (``u_(m) = S_m / S_{M+1}``,
  ``S`` cumulative sums of Exp(1)) counted against the weights' CDF, O(M log M) worst.
* systematic: one uniform ``u``, points ``(u + m) / M``; the count of particle k is
  ``ceil(M C_k - u) - ceil(M C_{k-1} - u)`` with ``C`` the CDF: O(M), lower variance.
"""

from __future__ import annotations

import numpy as np

RESAMPLING_METHODS = ("multinomial", "systematic")


def resample_counts(
    weights: np.ndarray, m: int, rng: np.random.Generator, method: str = "multinomial"
) -> np.ndarray:
    """Copy counts (N,) int64 summing to ``m`` for normalised ``weights`` (N,)."""
    cdf = np.cumsum(weights, dtype=np.float64)
    cdf /= cdf[-1]
    if method == "systematic":
        n = np.ceil(cdf * m - rng.random())
    elif method == "multinomial":
        s = np.cumsum(rng.standard_exponential(m + 1))
        u = s[:-1] / s[-1]
        # number of sorted uniforms <= each CDF value. np.interp is a merge-like walk
        # (binary search with a guess from the previous query), faster than searchsorted
        # here: floor(interp) on the ramp 1..m is exactly that count.
        # (the cast below truncates; interp's counts are >= 0, so that is the floor)
        n = np.interp(cdf, u, np.arange(1.0, m + 1.0), left=0.0, right=float(m))
    else:
        raise ValueError(f"unknown resampling method {method!r}; one of {RESAMPLING_METHODS}")
    n = n.astype(np.int64)
    np.minimum(n, m, out=n)  # ufuncs, not np.clip / np.diff's wrappers: ~5 calls a step
    np.maximum(n, 0, out=n)
    n[-1] = m
    counts = np.empty_like(n)
    counts[0] = n[0]
    np.subtract(n[1:], n[:-1], out=counts[1:])
    return counts


def resample(
    points: np.ndarray, weights: np.ndarray, m: int, rng: np.random.Generator,
    method: str = "multinomial",
) -> np.ndarray:
    """Draw ``m`` points from ``points`` (N, 2) with ``weights`` (order-preserving)."""
    counts = resample_counts(weights, m, rng, method)
    return np.repeat(points, counts, axis=0)
