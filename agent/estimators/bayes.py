"""Hexagonal-grid Bayes filter, the paper's baseline (paper: Distributed Bayes Filter).

* State: probability of each 1 m hexagonal tile of the search area (float64, sums to 1).
* Prediction: diffusion ``p <- p + a L p`` with ``L`` the 6-neighbour graph Laplacian
  (zero-flux boundary, mass conserving). ``a`` is matched to the particle filter's
  random walk: one step of eq. (2) has per-axis variance ``r_max^2 / 6``; the hex
  diffusion moves mass ``a`` to each neighbour at distance ``d = sqrt(3) s``, per-axis
  variance ``3 a d^2``; equal when ``a = r_max^2 / (18 d^2) = r_max^2 / (54 s^2)``.
  The explicit scheme needs ``6 a <= 1``; larger ``a`` is split into equal substeps of
  at most ``1/8``.
* Measurement: the particle filter's bearing likelihood at the tile centres.
* Consensus: the sender's tile probabilities, sparsified (see :meth:`consensus_payload`);
  the receiver multiplies and normalises (``fusion="product"``, the paper's rule), or
  divides out the information it already shares with that sender
  (``fusion="channel"``, the channel filter of Grime & Durrant-Whyte 1994), or takes
  the normalised geometric mean ``p_i^(1/2) m_j^(1/2)`` (``fusion="chernoff"``,
  Chernoff fusion / covariance intersection with w = 1/2: consistent whatever the
  unknown common information, see docs/estimators.md "Why the channel filter cannot
  be exact here"). The messages of a step are fused in one sparse product over the
  listed tiles, own grid times their geometric mean (:meth:`apply_consensus_batch`,
  docs/performance.md); the channel and Chernoff rules are dense and apply messages
  one by one.
* Underflow guards: every probability is floored at ``floor`` (1e-300) after each
  update, products are formed in the log domain and normalised by their maximum, so an
  all-zero product cannot occur; a measurement whose linear product underflows is
  redone in the log domain.
* Estimate: probability-weighted mean of the tile centres (and covariance).
"""

from __future__ import annotations

import numpy as np

from ._validate import as_point, as_tile_payload
from .api import Area, Estimate, EstimatorInputError, apply_one_by_one, validate_each
from .dispersion import dispersion_from_moments, lambda_max, mixture_moments
from .hexgrid import HexGrid
from .likelihood import bearing_log_likelihood, normalise_log_weights
from .motion import step_variance
from .pf import check_sender, measurement_inputs

FUSIONS = ("product", "channel", "chernoff")
#: largest diffusion coefficient per explicit substep (stability needs <= 1/6)
MAX_SUBSTEP = 0.125


def diffusion_for_r_max(r_max: float, side: float) -> float:
    """The ``a`` whose per-axis variance equals eq. (2)'s ``r_max^2 / 6`` (see module doc)."""
    d2 = 3.0 * side * side
    return step_variance(r_max) / (3.0 * d2)


class HexBayesFilter:
    """``kind`` "bayes". Build through ``make_estimator``."""

    kind = "bayes"

    def __init__(
        self,
        area: Area,
        rng: np.random.Generator,
        *,
        sigma: float = np.radians(2.0),
        r_max: float = 0.8,
        tile_side: float = 1.0,
        diffusion: float | None = None,
        fusion: str = "product",
        sparsify_rel: float = 1e-6,
        floor: float = 1e-300,
        peer_window_steps: int = 10,
    ) -> None:
        if fusion not in FUSIONS:
            raise ValueError(f"unknown fusion {fusion!r}; one of {FUSIONS}")
        self.area, self.rng = area, rng
        self.grid = HexGrid(area, tile_side)
        self.sigma, self.r_max, self.fusion = float(sigma), float(r_max), fusion
        a = diffusion_for_r_max(r_max, tile_side) if diffusion is None else float(diffusion)
        self.substeps = max(1, int(np.ceil(a / MAX_SUBSTEP)))
        self.diffusion = a
        self._a_sub = a / self.substeps
        self.sparsify_rel, self.floor = float(sparsify_rel), float(floor)
        self._log_floor = float(np.log(floor))
        self._p = np.full(self.grid.shape, 1.0 / self.grid.n)
        # moment basis (1, x, y, xx, xy, yy) of the tile centres about their mean, one
        # row per tile: moments of any distribution are one (n,) @ (n, 6) product, a
        # sparse message's only touch its listed rows (plus the precomputed column sums)
        self._c0 = self.grid.centres.mean(axis=0)
        x, y = (self.grid.centres - self._c0).T
        self._basis = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)
        self._basis_sum = self._basis.sum(axis=0)
        self._channels: dict[str, np.ndarray] = {}  # sender -> shared distribution (nr, nc)
        self._last_sent: np.ndarray | None = None
        self._lambda_max: float | None = None
        self._dropout = False
        self.underflow_recoveries = 0
        self._k = 0  # predict calls: the filter's clock
        self.peer_window_steps = max(1, int(peer_window_steps))
        self._heard: dict[str, int] = {}  # sender -> step of its last tile message

    # -- helpers --------------------------------------------------------------------
    def _diffuse(self, p: np.ndarray) -> None:
        for _ in range(self.substeps):
            p += self._a_sub * self.grid.laplacian(p)

    def _from_sums(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance from the weighted basis sums ``v`` (6,)."""
        v = v / v[0]
        m = v[1:3]
        cov = np.array([[v[3], v[4]], [v[4], v[5]]]) - np.outer(m, m)
        return m + self._c0, cov

    def _moments(self, p_flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of a tile distribution (one pass over the grid)."""
        return self._from_sums(p_flat @ self._basis)

    def _set_from_log(self, logp: np.ndarray) -> None:
        w, _ = normalise_log_weights(logp.ravel())
        np.maximum(w, self.floor, out=w)
        self._p = w.reshape(self.grid.shape)

    def densify(self, idx: np.ndarray, probs: np.ndarray) -> np.ndarray:
        """A (sparsified) tile message -> full (nr, nc) distribution.

        Tiles not sent share the mass the message does not account for
        (``1 - sum(probs)``) evenly, floored at ``floor``; the result is normalised.
        """
        m = np.full(self.grid.n, self._fill(idx, probs))
        m[idx] = np.maximum(probs, self.floor)
        m /= m.sum()
        return m.reshape(self.grid.shape)

    # -- contract -------------------------------------------------------------------
    def predict(self, agent_pos: np.ndarray) -> None:
        """Diffusion (the motion model); channel estimates diffuse alongside."""
        as_point(agent_pos, "agent_pos")
        self._k += 1
        self._diffuse(self._p)
        for c in self._channels.values():
            self._diffuse(c)
        if self._last_sent is not None:
            self._diffuse(self._last_sent)

    def update_bearing(
        self,
        agent_pos: np.ndarray,
        bearing: float,
        sigma: float | None = None,
        heading: float | None = None,
    ) -> None:
        """``p *= N(theta; theta_hat(tile centre), sigma^2)``, normalise (guarded)."""
        a, theta, s = measurement_inputs(agent_pos, bearing, sigma, heading, self.sigma)
        ll = bearing_log_likelihood(self.grid.centres, a, theta, s)
        ll -= ll.max()
        post = self._p.ravel() * np.exp(ll)
        total = float(post.sum())
        if total > 1e-200:
            post /= total
            np.maximum(post, self.floor, out=post)
            self._p = post.reshape(self.grid.shape)
        else:  # the prior's mass sits where the likelihood underflows: redo in logs
            self.underflow_recoveries += 1
            self._set_from_log(np.log(self._p.ravel()) + ll)

    def _sparse(self) -> tuple[np.ndarray, np.ndarray]:
        p = self._p.ravel()
        idx = np.flatnonzero(p >= self.sparsify_rel * p.max()).astype(np.uint32)
        return idx, p[idx].astype(np.float32)

    def consensus_payload(self) -> tuple[np.ndarray, np.ndarray]:
        """``(indices uint32 (K,), probabilities float32 (K,))``: the tiles whose
        probability is at least ``sparsify_rel`` x the maximum (flat row-major indices
        of :class:`HexGrid`); 8 bytes per tile sent. The receiver spreads the missing
        mass over the tiles not sent (:meth:`densify`)."""
        idx, probs = self._sparse()
        if self.fusion == "channel":
            sent = self.densify(idx.astype(np.int64), probs.astype(np.float64))
            self._last_sent = sent
            for k in self._channels:  # after delivery the receiver holds what we sent
                self._channels[k] = sent.copy()
        return idx, probs

    def apply_consensus(self, sender: str, payload) -> None:
        """Fuse a neighbour's tile message: product (default), channel filter or Chernoff."""
        if self.fusion == "product":
            err = self.apply_consensus_batch([(sender, payload)])[0]
            if err is not None:
                raise err
            return
        idx, probs = self._received(sender, payload)
        m = self.densify(idx, probs)
        own = self._p.ravel()
        mo, co = self._moments(own)
        mr, cr = self._moments(m.ravel())
        lam = lambda_max(dispersion_from_moments(mo, co, mr, cr))
        logp = np.log(own) + np.log(m.ravel())
        if self.fusion == "channel":
            common = self._channels.get(sender, self._last_sent)
            if common is not None:
                logp -= np.log(np.maximum(common.ravel(), self.floor))
            self._channels[sender] = m.copy()
        elif self.fusion == "chernoff":  # p_i^w m_j^(1-w), w = 1/2: never double counts
            logp *= 0.5
        self._set_from_log(logp)
        self._lambda_max = lam

    def _received(self, sender, payload) -> tuple[np.ndarray, np.ndarray]:
        """A neighbour's tile message, validated: (indices int64, probabilities float64)."""
        check_sender(sender)
        return as_tile_payload(payload, self.grid.n)

    def _fill(self, idx: np.ndarray, probs: np.ndarray) -> float:
        """The value :meth:`densify` gives the tiles a message does not list."""
        n, k = self.grid.n, idx.size
        return max((1.0 - float(probs.sum())) / (n - k), self.floor) if k < n else self.floor

    def _message_moments(self, idx: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray,
                                                                           np.ndarray]:
        """Mean and covariance of the densified message in O(K) (no dense grid)."""
        fill = self._fill(idx, probs)
        v = (np.maximum(probs, self.floor) - fill) @ self._basis[idx] + fill * self._basis_sum
        return self._from_sums(v)

    def apply_consensus_batch(self, messages) -> list[EstimatorInputError | None]:
        """One product per step with the step's tile messages (``fusion="product"``).

        ``p_new ∝ p · (prod_j m_j)^(1/n)``, n = the larger of the step's message count
        and the number of peers heard within the last ``peer_window_steps`` steps (1 s
        at 10 Hz): the own grid times the geometric mean of the messages, one product's
        worth per gossip period however the peers' messages fall into steps (for one
        peer the paper's product ``p · m``). Multiplying all n in would count the
        information the neighbours share (they fuse each other) n times per period, which
        makes the grid overconfident as K grows (docs/performance.md); so would an
        exponent of 1 / (messages of this step) live, where the peers' 2 Hz messages
        land in different steps (in replay they share one): the K = 16 loopback's grid
        then collapsed onto one tile (12-28 m; 4.8 m with this rule).
        Message j lists tiles ``I_j`` with probabilities ``pi_j``; densified, every other
        tile holds ``f_j`` (:meth:`densify`), so up to normalisation ``m_j = g_j`` with
        ``g_j = max(pi_jx, floor) / f_j`` on ``I_j`` and 1 elsewhere, and only the union
        ``U`` of the listed tiles changes relative to the rest: the mean log-ratio per
        tile of ``U`` (``bincount``), the new values there in the log domain, and the
        grid renormalised by one scalar (the unlisted tiles' total is known without
        visiting them). ``lambda_max(E)``: own posterior vs the equal mixture of the
        messages, moments in O(K). The channel filter applies messages one by one.
        """
        if self.fusion != "product":
            return apply_one_by_one(self, messages)
        errors, parsed = validate_each(messages, self._received)
        if not parsed:
            return errors
        for (sender, _), err in zip(messages, errors, strict=True):
            if err is None:
                self._heard[sender] = self._k
        n = max(len(parsed), self._peers_heard())
        p = self._p.ravel()  # a view: updated in place
        mo, co = self._moments(p)
        mom = [self._message_moments(i, q) for i, q in parsed]
        mr, cr = mixture_moments([x[0] for x in mom], [x[1] for x in mom])
        lam = lambda_max(dispersion_from_moments(mo, co, mr, cr))
        idx = np.concatenate([i for i, _ in parsed])
        logr = np.concatenate([np.log(np.maximum(q, self.floor)) - np.log(self._fill(i, q))
                               for i, q in parsed])
        if len(parsed) == 1:
            tiles, log_g = idx, logr  # a message's indices are unique (validated)
            if n > 1:
                log_g = log_g / n
        else:  # mean log-ratio per tile; O(n) only as zeroed scratch, no arithmetic
            hit = np.zeros(self.grid.n, dtype=bool)
            hit[idx] = True
            tiles = np.flatnonzero(hit)
            log_g = np.bincount(idx, weights=logr, minlength=self.grid.n)[tiles]
            log_g /= n
        pu = p[tiles]
        rest = max(float(p.sum()) - float(pu.sum()), 0.0)  # mass of the unlisted tiles
        logu = np.log(pu) + log_g
        c = float(logu.max())
        if rest > 0.0:
            c = max(c, float(np.log(rest)))
        newu = np.exp(logu - c)
        z = float(newu.sum()) + rest * float(np.exp(-c))
        p *= float(np.exp(-c)) / z  # the unlisted tiles: one scalar scale
        p[tiles] = newu / z
        np.maximum(p, self.floor, out=p)
        self._lambda_max = lam
        return errors

    def _peers_heard(self) -> int:
        """Senders of a tile message within the last ``peer_window_steps`` steps."""
        old = self._k - self.peer_window_steps
        for s in [s for s, k in self._heard.items() if k <= old]:
            del self._heard[s]
        return len(self._heard)

    def set_dropout(self, active: bool) -> None:
        self._dropout = bool(active)

    def estimate(self) -> Estimate:
        mean, cov = self._moments(self._p.ravel())
        return Estimate(
            mean=mean, cov=cov, tiled_mean=mean.copy(), lambda_max=self._lambda_max,
            spread_scale=0.0, dropout=self._dropout,
        )

    # -- extras -----------------------------------------------------------------------
    @property
    def probabilities(self) -> np.ndarray:
        """A copy of the tile probabilities, flat (n,) in :class:`HexGrid` order."""
        return self._p.ravel().copy()

    def message_bytes(self) -> int:
        """Bytes of the arrays of the current tile message (4 B index + 4 B prob per tile)."""
        idx, probs = self._sparse()
        return int(idx.nbytes + probs.nbytes)
