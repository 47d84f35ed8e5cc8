"""Consensus particle filter, with or without spreading (paper: Distributed Particle Filter,
Particle Spreading Heuristic).

One step of agent i: :meth:`predict` (random walk, eqs. (1)-(2), then for ``pf-spread``
the spreading move scaled by 1 in dropout, else ``f(lambda_max(E))``, eq. (3)),
:meth:`update_bearing` (bearing likelihood on the wrapped angle difference, then
resample M), and when gossiping :meth:`consensus_payload` (a uniform random subset of
``M_j`` particles) / :meth:`apply_consensus` (own particles weight 1, received ones
``M / M_j``, resample M from the union: in expectation a 50/50 mixture).

Particles are float32 (M, 2) east/north metres: ample precision at lake scales
(6e-5 m at 1 km) and twice as fast through numpy's SIMD transcendental functions.
"""

from __future__ import annotations

import numpy as np

from .. import geo
from ._validate import as_cloud, as_point, as_positive, as_scalar
from .api import Area, Estimate, EstimatorInputError, validate_each
from .dispersion import dispersion_mixture, lambda_max, moments
from .likelihood import bearing_log_likelihood, normalise_log_weights
from .motion import random_walk
from .resample import resample
from .spreading import spread, spread_scale
from .tiled import tiled_mean

#: largest received subset accepted (a sanity bound against a malformed sender)
MAX_RECEIVED = 1_000_000


def check_sender(sender) -> str:
    if not isinstance(sender, str) or not sender:
        raise EstimatorInputError(f"sender: expected a non-empty str, got {sender!r}")
    return sender


def bearing_input(bearing, heading) -> float:
    """A global bearing, or a hull-relative one (rad, CW from the bow) with ``heading``."""
    b = as_scalar(bearing, "bearing")
    if heading is None:
        return b
    return geo.relative_to_global_bearing(b, as_scalar(heading, "heading"))


def measurement_inputs(agent_pos, bearing, sigma, heading,
                       default_sigma: float) -> tuple[np.ndarray, float, float]:
    """The validated ``(agent_pos, global bearing, sigma)`` of one ``update_bearing`` call
    (Eq. (3)'s inputs; ``sigma`` None: the filter's own)."""
    a = as_point(agent_pos, "agent_pos")
    s = default_sigma if sigma is None else as_positive(sigma, "sigma")
    return a, bearing_input(bearing, heading), s


class ParticleFilter:
    """``kind`` "pf" (no spreading) or "pf-spread". Build through ``make_estimator``."""

    def __init__(
        self,
        area: Area,
        rng: np.random.Generator,
        *,
        kind: str = "pf",
        M: int = 2000,
        M_j: int = 100,
        sigma: float = np.radians(2.0),
        r_max: float = 0.8,
        resampling: str = "multinomial",
        tile_side: float = 1.0,
        spread_f: str = "exp",
        spread_lambda0: float = 50.0,
        spread_ends: str = "pad",
        spread_pad: float | None = None,
        init_particles: np.ndarray | None = None,
    ) -> None:
        self.kind = kind
        self.area, self.rng = area, rng
        self.M, self.M_j, self.sigma, self.r_max = int(M), int(M_j), float(sigma), float(r_max)
        self.resampling, self.tile_side = resampling, float(tile_side)
        self.spreading = kind == "pf-spread"
        self.spread_f, self.spread_lambda0, self.spread_ends = spread_f, spread_lambda0, spread_ends
        self.spread_pad = self.r_max if spread_pad is None else float(spread_pad)
        self._origin = (area.xmin, area.ymin)
        margin = float(np.hypot(area.xmax - area.xmin, area.ymax - area.ymin))
        self._plausible = (
            np.array([area.xmin - margin, area.ymin - margin], dtype=np.float32),
            np.array([area.xmax + margin, area.ymax + margin], dtype=np.float32),
        )
        self._corners = np.array(
            [[area.xmin, area.ymin], [area.xmin, area.ymax], [area.xmax, area.ymin],
             [area.xmax, area.ymax]], dtype=np.float64,
        )
        if init_particles is None:
            lo = np.array([area.xmin, area.ymin])
            hi = np.array([area.xmax, area.ymax])
            self._p = (lo + (hi - lo) * rng.random((self.M, 2))).astype(np.float32)
        else:
            self._p = as_cloud(init_particles, "init_particles")
            self.M = self._p.shape[0]
        self._lambda_max: float | None = None
        self._spread_scale = 0.0
        self._dropout = False
        #: measurement updates in which every linear weight underflowed (see likelihood)
        self.underflow_recoveries = 0

    # -- contract -------------------------------------------------------------------
    def predict(self, agent_pos: np.ndarray) -> None:
        """Eqs. (1)-(2); for ``pf-spread`` then the spreading move along each ray."""
        a = as_point(agent_pos, "agent_pos")
        random_walk(self._p, self.r_max, self.rng)
        if not self.spreading:
            self._spread_scale = 0.0
            return
        scale = 1.0 if self._dropout else spread_scale(
            self._lambda_max, self.spread_lambda0, self.spread_f
        )
        far = float(np.sqrt(np.max(np.sum((self._corners - a) ** 2, axis=1))))
        spread(self._p, a, scale, self.spread_ends, self.spread_pad, far)
        self._spread_scale = scale

    def update_bearing(
        self,
        agent_pos: np.ndarray,
        bearing: float,
        sigma: float | None = None,
        heading: float | None = None,
    ) -> None:
        """Weight by ``N(theta; theta_hat(p), sigma^2)`` and resample M.

        ``bearing``: global math angle (rad), or, if ``heading`` (compass, rad) is given,
        relative to the hull (rad, CW from the bow), see :mod:`agent.geo`.
        """
        a, theta, s = measurement_inputs(agent_pos, bearing, sigma, heading, self.sigma)
        w, underflow = normalise_log_weights(bearing_log_likelihood(self._p, a, theta, s))
        self.underflow_recoveries += int(underflow)
        self._p = resample(self._p, w, self.M, self.rng, self.resampling)

    def consensus_payload(self) -> np.ndarray:
        """A uniform random subset (without replacement) of ``M_j`` particles, (M_j, 2) float32."""
        k = min(self.M_j, self.M)
        idx = np.sort(self.rng.choice(self.M, size=k, replace=False))
        return self._p[idx].copy()

    def _received(self, sender, payload) -> np.ndarray:
        """A neighbour's subset, validated (see :meth:`apply_consensus`)."""
        check_sender(sender)
        q = as_cloud(payload, "received particles")
        if q.shape[0] > MAX_RECEIVED:
            raise EstimatorInputError(f"received particles: {q.shape[0]} > {MAX_RECEIVED}")
        lo, hi = self._plausible
        if not ((q >= lo).all() and (q <= hi).all()):
            raise EstimatorInputError(
                f"received particles: outside the plausible region {lo.tolist()}..{hi.tolist()}"
                " (search area grown by its diagonal)"
            )
        return q

    def apply_consensus(self, sender: str, payload) -> None:
        """Resample M from own (weight 1 each) + received (weight M / M_j each).

        ``payload``: (M_j, 2) finite float array of positions, ``M_j >= 1``, every one
        within the search area grown by its diagonal on each side (a cloud can drift out
        of the area, but not that far: a particle beyond it is a faulty sender's, and one
        such particle would drag a spread cloud along its line of bearing for minutes).
        Also records ``lambda_max(E)`` of eq. (3) between the own set and the received one.
        """
        err = self.apply_consensus_batch([(sender, payload)])[0]
        if err is not None:
            raise err

    def apply_consensus_batch(self, messages) -> list[EstimatorInputError | None]:
        """Fuse the ``n`` subsets of one step in one resample (docs/performance.md).

        The union of the own M particles (weight 1 each) and every received subset j
        (weight ``M / M_j`` each) is resampled to M once: normalised weights
        ``1 / ((n + 1) M)`` and ``1 / ((n + 1) M_j)``, in expectation the equal mixture
        ``(p_i + sum_j p_j) / (n + 1)``; for ``n = 1`` exactly :meth:`apply_consensus` of
        the paper (the same draws for the same seed). ``lambda_max(E)`` is taken between
        the own set and the equal mixture of the received sets. A malformed message is
        refused (its entry is the error) and the rest are fused.
        """
        errors, clouds = validate_each(messages, self._received)
        if not clouds:
            return errors
        lam = lambda_max(dispersion_mixture(self._p, clouds))
        m, share = self.M, 1.0 / (len(clouds) + 1)
        sizes = [q.shape[0] for q in clouds]
        w = np.empty(m + sum(sizes))
        w[:m] = share / m  # weight 1 each, normalised by the union's total (n + 1) M
        o = m
        for mj in sizes:
            w[o : o + mj] = share / mj  # weight M / M_j each
            o += mj
        self._p = resample(np.concatenate((self._p, *clouds)), w, m, self.rng, self.resampling)
        self._lambda_max = lam
        return errors

    def set_dropout(self, active: bool) -> None:
        self._dropout = bool(active)

    def estimate(self) -> Estimate:
        p = self._p.astype(np.float64)
        mean, cov = moments(p)
        return Estimate(
            mean=mean,
            cov=cov,
            tiled_mean=tiled_mean(p, self._origin, self.tile_side),
            lambda_max=self._lambda_max,
            spread_scale=self._spread_scale,
            dropout=self._dropout,
        )

    # -- extras -----------------------------------------------------------------------
    @property
    def particles(self) -> np.ndarray:
        """A copy of the current particle set (M, 2) float32."""
        return self._p.copy()
