"""Particle spreading heuristic (paper: Particle Spreading Heuristic, Scaling & Convergence).

Ranges ``s_k = |p_k - a|`` from the agent at ``a`` are sorted; the 1-D Voronoi edges
bisect neighbours, ``e_k = (s_k + s_{k+1}) / 2``; the cell centres bisect the edges,
``c_k = (e_{k-1} + e_k) / 2``; each particle moves ``scale * (c_k - s_k)`` along the unit
vector ``(p_k - a) / s_k``, so its bearing from the agent is unchanged. For interior
particles ``c_k - s_k = (s_{k-1} - 2 s_k + s_{k+1}) / 4``: one Lloyd iteration, a discrete
diffusion of the sorted ranges that evens their spacing out.

Choices the paper leaves open (docs/estimators.md):

* outer edges ``e_{-1}``, ``e_{M-1}`` (``ends``):
  ``"pad"`` (default) puts them ``pad`` metres beyond the nearest / farthest particle,
  clipped to range 0 and to the farthest corner of the search area, so the cloud can
  grow along the line of bearing (about ``scale * pad / 2`` per step at each end) --
  the point of spreading during dropout; ``"mirror"`` reflects the inner edge about the
  end particle (``e_{-1} = s_0 - (e_0 - s_0)``), which keeps the extent fixed and only
  evens the interior.
* the scale ``f(lambda_max)`` (``f``): ``"exp"`` (default) ``1 - exp(-lambda / lambda0)``;
  ``"linear"`` ``min(1, lambda / lambda0)``; ``"const"`` always 1. ``f`` is not 0 for
  two identical clouds: ``E(P, P) = 2 Cov(P)`` (eq. (3) with ``m_p = m_q``), so
  ``lambda_max`` is twice the cloud's largest variance; ``f`` is small when both clouds
  are tight and agree (lambda << lambda0) and tends to 1 as they spread or disagree.
"""

from __future__ import annotations

import numpy as np

SPREAD_ENDS = ("pad", "mirror")
SPREAD_FUNCTIONS = ("exp", "linear", "const")


def spread_scale(lambda_max: float | None, lambda0: float, f: str = "exp") -> float:
    """``f(lambda_max)`` in [0, 1]; 1 if no consensus has ever been received (``None``)."""
    if lambda_max is None or f == "const":
        return 1.0
    x = max(float(lambda_max), 0.0) / lambda0
    if f == "exp":
        return float(-np.expm1(-x))
    if f == "linear":
        return float(min(1.0, x))
    raise ValueError(f"unknown spreading function {f!r}; one of {SPREAD_FUNCTIONS}")


def spread(
    particles: np.ndarray,
    agent: np.ndarray,
    scale: float,
    ends: str = "pad",
    pad: float = 1.0,
    max_range: float = np.inf,
) -> None:
    """Move ``particles`` (M, 2) in place towards their range-Voronoi cell centres."""
    if scale <= 0.0:
        return
    dt = particles.dtype.type
    dx = particles[:, 0] - dt(agent[0])
    dy = particles[:, 1] - dt(agent[1])
    r = np.sqrt(dx * dx + dy * dy)
    order = np.argsort(r)
    s = r[order]
    if not np.isfinite(s[-1]):  # (NaN/inf sort last) float32 squares overflowed, |p - a| >
        dt = np.float64  # ~1.8e19 m (a finite but absurd received particle): redo in float64
        dx = particles[:, 0] - np.float64(agent[0])
        dy = particles[:, 1] - np.float64(agent[1])
        r = np.sqrt(dx * dx + dy * dy)
        order = np.argsort(r)
        s = r[order]
    m = s.size
    e = np.empty(m + 1, dtype=s.dtype)
    np.add(s[:-1], s[1:], out=e[1:-1])
    e[1:-1] *= dt(0.5)
    if ends == "pad":
        e[0] = max(float(s[0]) - pad, 0.0)
        e[-1] = max(min(float(s[-1]) + pad, max_range), float(s[-1]))
    elif ends == "mirror":
        if m == 1:
            e[0], e[-1] = s[0], s[0]
        else:
            e[0] = max(2.0 * float(s[0]) - float(e[1]), 0.0)
            e[-1] = 2.0 * float(s[-1]) - float(e[-2])
    else:
        raise ValueError(f"unknown spreading ends {ends!r}; one of {SPREAD_ENDS}")
    # displacement along the ray, sorted order: scale * (c_k - s_k), c_k = (e_k + e_{k+1})/2
    move = e[:-1] + e[1:]
    move *= dt(0.5)
    move -= s
    move *= dt(scale)
    # per particle factor move / r (0 for a particle exactly on the agent)
    with np.errstate(divide="ignore", invalid="ignore"):
        move /= s
    move[s == 0] = 0
    factor = np.empty_like(move)
    factor[order] = move
    particles[:, 0] += dx * factor
    particles[:, 1] += dy * factor
