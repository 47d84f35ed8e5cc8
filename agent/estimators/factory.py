"""``make_estimator(kind, params, area, rng)``: the one way to build a filter.

Parameters (``params`` keys; anything else is rejected with an error naming the key):

=================  =================  ==========================================================
key                default            meaning
=================  =================  ==========================================================
all kinds
``sigma_deg``      2.0                bearing noise std (degrees), the measurement model
``v_max``          2.0                target top speed (m/s)
``dt``             0.1                filter step (s), 10 Hz
``r_max_factor``   4.0                ``r_max = r_max_factor * v_max * dt`` if ``r_max`` is None
``r_max``          None (-> 0.8 m)    per-step maximum random-walk displacement, eq. (2)
``tile_side``      1.0                hexagon side (m) of the Bayes grid / tiled estimate
"pf", "pf-spread", "pf-fused"
``M``              2000               particles (live default)
``M_j``            100                particles sent per consensus message (pf-fused: its
                                      message fits in the bytes of that many particles)
``resampling``     "multinomial"      "multinomial" (paper) or "systematic"
"pf-spread" only
``spread_f``       "exp"              f(lambda): "exp" 1-exp(-l/l0), "linear" min(1,l/l0), "const" 1
``spread_lambda0`` 50.0               lambda_0 (m^2) of f
``spread_ends``    "pad"              outer Voronoi edges: "pad" or "mirror"
``spread_pad``     None (-> r_max)    "pad" distance (m) beyond the end particles
"pf-fused" only
``history_s``      20.0               s of bearings resent and of snapshots kept for replay
``bearings_per_msg`` None             bearings per message; None -> (8 M_j - 72) // 24
                                      (30 for M_j = 100: no more bytes than pf's message)
``motion``         "cv"               "cv" nearly-constant velocity (damped) or "random_walk"
                                      (eq. (2), r_max); docs/estimators.md, "pf-fused motion"
``accel_sigma``    2.0                white-noise acceleration std (m/s^2) of "cv"
``velocity_tau``   5.0                velocity damping time (s) of "cv"; 0 = undamped
``fuse_every_s``   0.4                least time between two reprocessings for received
                                      bearings (what comes sooner waits; docs/performance.md)
``catch_up_hz``    10.0               after a dropout, gossip at this rate (capped at the
                                      step rate) until the window is resent; 0 = off
                                      (docs/estimators.md, "pf-fused catch-up")
"bayes" only
``fusion``         "product"          "product" (paper) or "channel" (divides out common info)
``diffusion``      None               per-step diffusion coefficient a; None -> r_max^2/(54 s^2)
``sparsify_rel``   1e-6               tiles sent: p >= sparsify_rel * max p (0 sends all)
``floor``          1e-300             probability floor (underflow guard)
``peer_window_s``  1.0                "product": peers heard within this long set the
                                      geometric mean's n (one product per gossip period)
=================  =================  ==========================================================
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .api import FILTER_KINDS, Area, Estimator
from .bayes import FUSIONS, HexBayesFilter
from .fused import FusedParticleFilter
from .motion import R_MAX_FACTOR, default_r_max
from .pf import ParticleFilter
from .resample import RESAMPLING_METHODS
from .spreading import SPREAD_ENDS, SPREAD_FUNCTIONS

COMMON_DEFAULTS: dict[str, Any] = {
    "sigma_deg": 2.0, "v_max": 2.0, "dt": 0.1, "r_max_factor": R_MAX_FACTOR, "r_max": None,
    "tile_side": 1.0,
}
PF_DEFAULTS: dict[str, Any] = {"M": 2000, "M_j": 100, "resampling": "multinomial"}
SPREAD_DEFAULTS: dict[str, Any] = {
    "spread_f": "exp", "spread_lambda0": 50.0, "spread_ends": "pad", "spread_pad": None,
}
FUSED_DEFAULTS: dict[str, Any] = {"history_s": 20.0, "bearings_per_msg": None,
                                  "motion": "cv", "accel_sigma": 2.0, "velocity_tau": 5.0,
                                  "fuse_every_s": 0.4, "catch_up_hz": 10.0}
BAYES_DEFAULTS: dict[str, Any] = {
    "fusion": "product", "diffusion": None, "sparsify_rel": 1e-6, "floor": 1e-300,
    "peer_window_s": 1.0,
}

_CHOICES = {
    "resampling": RESAMPLING_METHODS, "spread_f": SPREAD_FUNCTIONS, "spread_ends": SPREAD_ENDS,
    "fusion": FUSIONS, "motion": ("random_walk", "cv"),
}
_INTS = {"M", "M_j", "bearings_per_msg"}
_POSITIVE = {"sigma_deg", "v_max", "dt", "r_max_factor", "r_max", "tile_side", "M", "M_j",
             "spread_lambda0", "floor", "history_s", "bearings_per_msg", "accel_sigma",
             "fuse_every_s", "peer_window_s"}
_NONNEGATIVE = {"spread_pad", "diffusion", "sparsify_rel", "velocity_tau", "catch_up_hz"}


class EstimatorConfigError(ValueError):
    """A bad ``kind`` or ``params`` given to :func:`make_estimator`."""


def defaults(kind: str) -> dict[str, Any]:
    """The full default parameter set of a filter kind."""
    if kind not in FILTER_KINDS:
        raise EstimatorConfigError(f"unknown estimator kind {kind!r}; one of {FILTER_KINDS}")
    d = dict(COMMON_DEFAULTS)
    if kind in ("pf", "pf-spread", "pf-fused"):
        d |= PF_DEFAULTS
    if kind == "pf-spread":
        d |= SPREAD_DEFAULTS
    if kind == "pf-fused":
        d |= FUSED_DEFAULTS
    if kind == "bayes":
        d |= BAYES_DEFAULTS
    return d


def resolve_params(kind: str, params: dict | None) -> dict[str, Any]:
    """Defaults overlaid with ``params``, validated; ``r_max`` filled in."""
    p = defaults(kind)
    params = dict(params or {})
    unknown = sorted(set(params) - set(p))
    if unknown:
        raise EstimatorConfigError(
            f"unknown parameter(s) {', '.join(map(repr, unknown))} for estimator {kind!r}; "
            f"valid: {', '.join(sorted(p))}"
        )
    for key, value in params.items():
        if value is None and p[key] is None:
            continue
        if key in _CHOICES:
            if value not in _CHOICES[key]:
                raise EstimatorConfigError(f"{key}: {value!r} not one of {_CHOICES[key]}")
        elif key in _INTS:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise EstimatorConfigError(f"{key}: expected an integer, got {value!r}")
        elif isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
            raise EstimatorConfigError(f"{key}: expected a number, got {value!r}")
        elif not np.isfinite(value):
            raise EstimatorConfigError(f"{key}: must be finite, got {value!r}")
        if key in _POSITIVE and value <= 0:
            raise EstimatorConfigError(f"{key}: must be > 0, got {value!r}")
        if key in _NONNEGATIVE and value < 0:
            raise EstimatorConfigError(f"{key}: must be >= 0, got {value!r}")
        p[key] = value
    if p["r_max"] is None:
        p["r_max"] = default_r_max(p["v_max"], p["dt"], p["r_max_factor"])
    if kind == "pf-fused" and p["bearings_per_msg"] is None:
        p["bearings_per_msg"] = fused_bearings_per_msg(int(p["M_j"]))
    return p


def fused_bearings_per_msg(m_j: int) -> int:
    """Bearings of a pf-fused message that fit in the bytes of a ParticleSubset of
    ``m_j`` particles: 8 B per particle against 24 B per bearing, less the 72 B of the
    two extra array headers (protocol/README.md); at least 1."""
    return max(1, (8 * m_j - 72) // 24)


def make_estimator(
    kind: str, params: dict | None, area: Area, rng: np.random.Generator
) -> Estimator:
    """Build a filter of ``kind`` ("pf", "pf-spread", "bayes", "pf-fused") over ``area``.

    ``params`` overrides the defaults in this module's table; ``rng`` is the filter's
    only source of randomness (seed it for replayable runs).
    """
    p = resolve_params(kind, params)
    if not isinstance(area, Area):
        raise EstimatorConfigError(f"area: expected an Area, got {type(area).__name__}")
    if not (np.isfinite([area.xmin, area.ymin, area.xmax, area.ymax]).all()
            and area.xmax > area.xmin and area.ymax > area.ymin):
        raise EstimatorConfigError(f"area: needs finite xmin < xmax, ymin < ymax, got {area}")
    if not isinstance(rng, np.random.Generator):
        raise EstimatorConfigError("rng: expected a numpy.random.Generator")
    sigma = float(np.radians(p["sigma_deg"]))
    if kind == "bayes":
        return HexBayesFilter(
            area, rng, sigma=sigma, r_max=p["r_max"], tile_side=p["tile_side"],
            diffusion=p["diffusion"], fusion=p["fusion"], sparsify_rel=p["sparsify_rel"],
            floor=p["floor"], peer_window_steps=max(1, round(p["peer_window_s"] / p["dt"])),
        )
    if kind == "pf-fused":
        return FusedParticleFilter(
            area, rng, M=int(p["M"]), sigma=sigma, r_max=p["r_max"], dt=p["dt"],
            resampling=p["resampling"], tile_side=p["tile_side"], history_s=p["history_s"],
            bearings_per_msg=int(p["bearings_per_msg"]), motion=p["motion"],
            accel_sigma=p["accel_sigma"], v_max=p["v_max"],
            velocity_tau=p["velocity_tau"], fuse_every_s=p["fuse_every_s"],
            catch_up_hz=p["catch_up_hz"],
        )
    extra = {k: p[k] for k in SPREAD_DEFAULTS} if kind == "pf-spread" else {}
    return ParticleFilter(
        area, rng, kind=kind, M=int(p["M"]), M_j=int(p["M_j"]), sigma=sigma, r_max=p["r_max"],
        resampling=p["resampling"], tile_side=p["tile_side"], **extra,
    )
