"""``pf-fused``: a particle filter whose consensus exchanges bearings, each applied once.

The paper's consensus is a linear pool (resample own + received particles, in
expectation ``p = (p_i + p_j) / 2``): it never counts information twice, but a cloud at
the wrong range along the agent's own line of bearing keeps a likelihood near 1 and is
only diluted away, round by round. Multiplying densities (the Bayes grid) localises at
once but counts the shared information again at every exchange. ``pf-fused`` gossips
the *measurements* instead (DESIGN.md, "Fusion without double counting", candidate b):
every agent numbers the bearings it applies (``seq`` = 0, 1, ... per agent) and every
receiver applies each ``(sender, seq)`` exactly once, at the step it was taken, so with
nothing lost the filter is the centralised one (all agents' bearings in one filter).

Equations (step ``k``, ``dt`` s per step, bearings ``z = (a, theta, sigma)`` taken at
agent position ``a``):

* prediction (``motion = "cv"``, the default; not the paper's): each particle is a
  position and a velocity ``(x, v)``; ``a ~ N(0, accel_sigma^2 I)``,
  ``x <- x + v dt + a dt^2 / 2``, ``v <- exp(-dt / velocity_tau) v + a dt``, speeds
  above ``v_max`` scaled back to it (:func:`~agent.estimators.motion.constant_velocity`;
  docs/estimators.md, "pf-fused motion": eq. (2)'s random walk forgets within half a
  second, so the error jitters and seldom stays 1 s inside the paper's recovery band).
  ``motion = "random_walk"``: eqs. (1)-(2), ``p <- p + r [cos beta, sin beta]``,
  ``r ~ U[0, r_max]``, ``beta ~ U[-pi, pi]``;
* measurement: all bearings ``Z_k`` of step ``k`` (own and received) weight the cloud
  together, ``w_m ∝ prod_{z in Z_k} N(theta; atan2(x_m - a), sigma^2)``, then resample M;
* consensus, out-of-sequence measurements by reprocessing: a received bearing of step
  ``k_b < k`` (``k_b = k - 1 - round(age / dt)``, the message's one-step transit included)
  rewinds the cloud to its snapshot at the end of step ``k_b - 1`` and replays steps
  ``k_b .. k`` (prediction + the bearings of each step), so the result is the filter that
  had every bearing at its own step. Snapshots are kept for ``history_s``; an older
  bearing is refused (counted in ``stale_bearings``).

No double counting: the state is a function of the *set* of bearings applied, a
duplicate ``(sender, seq)`` is dropped before it touches the state, and nothing but
bearings crosses the link, so two agents exchanging with their sensors off exchange
nothing and their clouds only diffuse. After a dropout the sender's resends (below)
deliver the bearings missed during it, which are replayed in time order.

Gossip (:meth:`consensus_payload`, a :class:`~agent.estimators.api.BearingBatch`): at
most ``bearings_per_msg`` own bearings: first those not sent before (newest first),
then older ones of the last ``history_s`` seconds in a cycle from newest to oldest, so
a receiver that lost messages gets every bearing of the window again within
``history / (bearings_per_msg - new per message)`` messages, without acknowledgements.
Leaving dropout mode restarts the cycle at the newest bearing, so the first messages
after a dropout carry the most recent history, and starts a *catch-up*: a message every
``1 / catch_up_hz`` s (10 Hz: every step; :meth:`gossip_now`, which the agent core asks
between its scheduled messages) until the cycle has been through the whole window once,
so a neighbour that missed a 15 s dropout has all of it within ~0.7 s instead of ~4 s
at 2 Hz. Each message keeps the budget below; only the rate rises, for under a second.
Each bearing costs 24 bytes on the wire (protocol/README.md); the default 30 keeps
the message under ``pf``'s ParticleSubset of 100 particles.

Limits: bearings are not relayed (an agent fuses those of the agents it hears, its
mission's consensus neighbours: by default every agent, a full mesh as in the paper's
tests); a sender that restarts numbers from 0
again and its first ``history_s`` of bearings are taken for duplicates.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from ._validate import _as_float_array, as_point
from .api import Area, BearingBatch, Estimate, EstimatorInputError
from .dispersion import moments
from .likelihood import bearing_log_likelihood, normalise_log_weights
from .motion import constant_velocity, random_walk
from .pf import check_sender, measurement_inputs
from .resample import resample
from .tiled import tiled_mean

#: most bearings accepted in one received batch (a sanity bound against a faulty sender)
MAX_BATCH = 10_000
#: most bearings of one sender in one step (a DoA sensor gives ~1 per 10 Hz step; this
#: bounds what one batch can cost in reprocessing: <= 8 x history bearings)
MAX_PER_STEP = 8


def as_bearing_batch(payload, plausible: tuple[np.ndarray, np.ndarray],
                     dt: float = 0.1) -> BearingBatch:
    """Validate a received batch: (N,) sequence numbers (unique, >= 0), (N,) ages >= 0,
    at most ``MAX_PER_STEP`` of them in one step of ``dt``, (N, 4) finite ``east, north,
    bearing, sigma`` with ``sigma > 0`` and the position inside ``plausible`` (lo, hi).
    N = 0 is a valid (empty) batch."""
    if not isinstance(payload, BearingBatch):
        raise EstimatorInputError(
            f"pf-fused payload: expected a BearingBatch, got {type(payload).__name__}")
    seq = _as_float_array(payload.seq, "bearing seq")
    age = _as_float_array(payload.age, "bearing age")
    obs = _as_float_array(payload.obs, "bearings")
    n = seq.shape[0] if seq.ndim == 1 else -1
    if seq.ndim != 1 or age.shape != (n,) or obs.shape != (n, 4):
        raise EstimatorInputError(
            f"bearing batch: expected seq (N,), age (N,), bearings (N, 4); got "
            f"{seq.shape}, {age.shape}, {obs.shape}")
    if n > MAX_BATCH:
        raise EstimatorInputError(f"bearing batch: {n} bearings > {MAX_BATCH}")
    if not np.issubdtype(seq.dtype, np.integer) or (n and int(seq.min()) < 0):
        raise EstimatorInputError("bearing seq: expected integers >= 0")
    seq = seq.astype(np.int64)
    if len(set(seq.tolist())) != n:  # sets and .all(): ~30 bearings, numpy's calls cost
        raise EstimatorInputError("bearing seq: duplicates")
    age, obs = age.astype(np.float64), obs.astype(np.float64)
    if not (np.isfinite(age).all() and np.isfinite(obs).all()):
        raise EstimatorInputError("bearing batch: NaN/inf")
    if n and (age.min() < 0 or obs[:, 3].min() <= 0):
        raise EstimatorInputError("bearing batch: ages must be >= 0 and sigmas > 0")
    if n and Counter(np.rint(age / dt).tolist()).most_common(1)[0][1] > MAX_PER_STEP:
        raise EstimatorInputError(f"bearing batch: more than {MAX_PER_STEP} bearings in a step")
    lo, hi = plausible
    if n and not ((obs[:, :2] >= lo).all() and (obs[:, :2] <= hi).all()):
        raise EstimatorInputError("bearing batch: an agent position outside the plausible "
                                  "region (search area grown by its diagonal)")
    return BearingBatch(seq, age, obs)


class FusedParticleFilter:
    """``kind`` "pf-fused". Build through ``make_estimator``."""

    kind = "pf-fused"

    def __init__(
        self,
        area: Area,
        rng: np.random.Generator,
        *,
        M: int = 2000,
        sigma: float = np.radians(2.0),
        r_max: float = 0.8,
        dt: float = 0.1,
        resampling: str = "multinomial",
        tile_side: float = 1.0,
        history_s: float = 20.0,
        bearings_per_msg: int = 30,
        motion: str = "cv",
        accel_sigma: float = 2.0,
        v_max: float = 2.0,
        velocity_tau: float = 5.0,
        fuse_every_s: float = 0.4,
        catch_up_hz: float = 10.0,
    ) -> None:
        self.area, self.rng = area, rng
        self.M, self.sigma, self.r_max, self.dt = int(M), float(sigma), float(r_max), float(dt)
        self.resampling, self.tile_side = resampling, float(tile_side)
        self.history = max(2, int(round(history_s / dt)))  # steps of snapshots kept
        self.bearings_per_msg = int(bearings_per_msg)
        self.fuse_every = max(1, int(round(fuse_every_s / dt)))  # steps between replays
        self._origin = (area.xmin, area.ymin)
        margin = float(np.hypot(area.xmax - area.xmin, area.ymax - area.ymin))
        self._plausible = (np.array([area.xmin - margin, area.ymin - margin]),
                           np.array([area.xmax + margin, area.ymax + margin]))
        lo, hi = np.array([area.xmin, area.ymin]), np.array([area.xmax, area.ymax])
        self.motion, self.accel_sigma = motion, float(accel_sigma)
        self.v_max = float(v_max)
        self._damping = float(np.exp(-dt / velocity_tau)) if velocity_tau > 0 else 1.0
        pos = lo + (hi - lo) * rng.random((self.M, 2))
        if motion == "cv":  # velocities uniform over the disc |v| <= v_max
            rv = self.v_max * np.sqrt(rng.random(self.M))
            bv = rng.uniform(-np.pi, np.pi, self.M)
            pos = np.column_stack([pos, rv * np.cos(bv), rv * np.sin(bv)])
        self._p = pos.astype(np.float32)
        self._k = 0  # steps (predict calls) so far: the filter's only clock
        self._snaps = np.empty((self.history, *self._p.shape), dtype=np.float32)  # end of step k
        self._applied: dict[int, list[tuple[float, float, float, float]]] = {}  # k -> bearings
        self._own: list[tuple[int, int, float, float, float, float]] = []  # seq, k, x, y, th, s
        self._next_seq = 0
        self._last_sent = -1  # newest own seq already gossiped
        self._cursor: int | None = None  # resend cycle: continue below this seq
        self._seen: dict[str, dict[int, int]] = {}  # sender -> {seq: step}
        self._dropout = False
        # after a dropout: gossip every 1 / catch_up_hz s until the resend cycle has been
        # through the window once (0: off)
        self._catch_up_steps = (max(1, int(round(1.0 / (catch_up_hz * dt))))
                                if catch_up_hz > 0 else 0)
        self._catching_up = False
        self._last_payload_k = -(10**9)
        self._due: int | None = None  # oldest step of filed bearings not yet replayed
        self._due_now: list[tuple[float, float, float, float]] = []  # ... if it is this one
        self._fused_at = -(10**9)  # step of the last reprocessing
        self.underflow_recoveries = 0
        self.stale_bearings = 0  # received bearings older than the snapshot window
        self.replayed_steps = 0  # steps reprocessed for out-of-sequence bearings

    # -- helpers --------------------------------------------------------------------
    def _weigh(self, p: np.ndarray, obs) -> np.ndarray:
        """Joint likelihood of the bearings ``obs`` [(x, y, theta, sigma)], resample M."""
        ll = np.zeros(p.shape[0])
        for x, y, th, s in obs:  # a few bearings per step; each term vectorised
            ll += bearing_log_likelihood(p[:, :2], np.array([x, y]), th, s)
        w, underflow = normalise_log_weights(ll)
        self.underflow_recoveries += int(underflow)
        return resample(p, w, self.M, self.rng, self.resampling)

    def _move(self, p: np.ndarray) -> None:
        """One prediction step, in place."""
        if self.motion == "cv":
            constant_velocity(p, self.dt, self.accel_sigma, self.v_max, self.rng, self._damping)
        else:
            random_walk(p, self.r_max, self.rng)

    def _prune(self) -> None:
        old = self._k - self.history
        for k in [k for k in self._applied if k < old]:
            del self._applied[k]
        cut = 0
        while cut < len(self._own) and self._own[cut][1] < old:
            cut += 1
        del self._own[:cut]
        for seen in self._seen.values():
            for s in [s for s, k in seen.items() if k < old - 10]:
                del seen[s]

    def _replay_from(self, k0: int) -> None:
        """Reprocess steps ``k0 .. k`` from the snapshot at the end of step ``k0 - 1``."""
        h = self.history
        p = self._snaps[(k0 - 1) % h].copy()
        for k in range(k0, self._k + 1):  # a recursion over time steps, not particles
            self._move(p)
            obs = self._applied.get(k)
            if obs:
                p = self._weigh(p, obs)
            if k < self._k:
                self._snaps[k % h] = p
        self.replayed_steps += self._k - k0 + 1
        self._p = p

    # -- contract -------------------------------------------------------------------
    def predict(self, agent_pos: np.ndarray) -> None:
        """One motion step (no spreading); the state at the end of the step is kept."""
        as_point(agent_pos, "agent_pos")
        self._fuse_if_due(ahead=1)  # what waited comes in before the step it waited for
        self._snaps[self._k % self.history] = self._p
        self._k += 1
        self._move(self._p)
        if self._k % 10 == 0:
            self._prune()

    def update_bearing(
        self,
        agent_pos: np.ndarray,
        bearing: float,
        sigma: float | None = None,
        heading: float | None = None,
    ) -> None:
        """Weight by ``N(theta; theta_hat(p), sigma^2)``, resample M; number it for gossip."""
        a, theta, s = measurement_inputs(agent_pos, bearing, sigma, heading, self.sigma)
        z = (float(a[0]), float(a[1]), float(theta), float(s))
        self._p = self._weigh(self._p, [z])
        self._applied.setdefault(self._k, []).append(z)
        self._own.append((self._next_seq, self._k, *z))
        self._next_seq += 1

    def consensus_payload(self) -> BearingBatch:
        """Up to ``bearings_per_msg`` own bearings: unsent ones newest first, then the
        resend cycle through the window (see the module docstring)."""
        own, n_max = self._own, self.bearings_per_msg
        new = [b for b in reversed(own) if b[0] > self._last_sent][:n_max]
        older = [b for b in reversed(own) if b[0] <= self._last_sent]  # newest first
        room = n_max - len(new)
        pick = list(new)
        resent_all = not older  # this message reaches the window's oldest bearing
        if room > 0 and older:
            if room >= len(older):
                pick += older
                resent_all = True
            else:
                start = 0
                if self._cursor is not None:
                    start = next((i for i, b in enumerate(older) if b[0] < self._cursor), 0)
                pick += [older[(start + i) % len(older)] for i in range(room)]
                resent_all = start + room >= len(older)
        if resent_all:
            self._catching_up = False
        self._last_payload_k = self._k
        if pick:  # the cycle goes on below the last bearing sent
            self._cursor = pick[-1][0]
        if own:
            self._last_sent = max(self._last_sent, own[-1][0])
        if not pick:
            return BearingBatch(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4)))
        arr = np.array(pick, dtype=np.float64)
        return BearingBatch(arr[:, 0].astype(np.int64), (self._k - arr[:, 1]) * self.dt,
                            arr[:, 2:6].copy())

    def apply_consensus(self, sender: str, payload) -> None:
        """Apply every bearing of ``payload`` not applied before, each at its own step.

        ``payload``: a :class:`BearingBatch` (checked by :func:`as_bearing_batch`;
        :class:`EstimatorInputError`, state untouched, if malformed).
        """
        err = self.apply_consensus_batch([(sender, payload)])[0]
        if err is not None:
            raise err

    def apply_consensus_batch(self, messages) -> list[EstimatorInputError | None]:
        """One step's messages in one pass: every new bearing of every message is filed
        at its own step, then the cloud is reprocessed once, from the oldest step any of
        them touches (or, if all are of this step, weighted once by them), so the cost
        of a step's consensus does not grow with the number of senders (issue 15).

        Reprocessing runs at most once per ``fuse_every`` steps (``fuse_every_s``,
        0.4 s): what arrives sooner waits, filed, for the next one (at the latest the
        ``predict`` that ends the wait). At 2 Hz gossip one sender's messages are 5
        steps apart and nothing waits; from many senders a message lands at almost
        every step, and each would replay the ~6 steps back to its oldest new bearing,
        so waiting replays ~10 steps once per 4 instead of ~6 at every step.
        One entry per message: None, or the error that refused it (that message only)."""
        out: list[EstimatorInputError | None] = []
        now: list[tuple[float, float, float, float]] = []
        for sender, payload in messages:
            try:
                check_sender(sender)
                b = as_bearing_batch(payload, self._plausible, self.dt)
            except EstimatorInputError as e:
                out.append(e)
                continue
            out.append(None)
            k = self._file(sender, b, now)
            if k is not None:
                self._due = k if self._due is None else min(self._due, k)
        if self._due == self._k:
            self._due_now.extend(now)
        self._fuse_if_due()
        return out

    def _fuse_if_due(self, ahead: int = 0) -> None:
        """Bring the filed bearings into the cloud if ``fuse_every`` steps have passed
        since the last time: replay from the oldest step they touch, or (all of this
        step) weigh the cloud by them."""
        if self._due is None:
            return
        # a bearing near the end of the snapshot window is not kept waiting (its
        # snapshot would be overwritten)
        edge = self._due <= self._k - self.history + self.fuse_every + 1
        if self._k + ahead - self._fused_at < self.fuse_every and not edge:
            return
        if self._due < self._k:
            self._replay_from(self._due)
        else:
            self._p = self._weigh(self._p, self._due_now)
        self._due, self._due_now, self._fused_at = None, [], self._k + ahead

    def _file(self, sender: str, b: BearingBatch,
              now: list[tuple[float, float, float, float]]) -> int | None:
        """File ``b``'s new bearings at their steps (those of this step also in ``now``);
        the oldest step touched, or None if nothing new and fresh. Plain lists: a batch
        is ~30 bearings, where numpy's per-call cost dominated (~40 us a message)."""
        seen = self._seen.setdefault(sender, {})
        seqs = b.seq.tolist()
        new = [i for i, s in enumerate(seqs) if s not in seen]
        if not new:
            return None
        steps = [min(k, self._k) for k in
                 (self._k - 1 - np.rint(b.age / self.dt).astype(np.int64)).tolist()]
        oldest = max(1, self._k - self.history + 1)  # needs the snapshot of step k_b - 1
        fresh = [i for i in new if steps[i] >= oldest]
        self.stale_bearings += len(new) - len(fresh)
        for i in new:
            seen[seqs[i]] = steps[i]
        if not fresh:
            return None
        obs = b.obs.tolist()
        for i in sorted(fresh, key=lambda i: (steps[i], seqs[i])):
            self._applied.setdefault(steps[i], []).append(tuple(obs[i]))
        k0 = min(steps[i] for i in fresh)
        if k0 == self._k:
            now.extend(tuple(obs[i]) for i in fresh)
        return k0

    def set_dropout(self, active: bool) -> None:
        """Dropout mode (the core: commanded, or no consensus for ``starved_after_s``).

        Leaving it restarts the resend cycle at the newest bearing: the neighbours most
        likely missed our messages too, and the most recent bearings matter most to them.
        """
        if self._dropout and not active:
            self._cursor = None
            self._catching_up = self._catch_up_steps > 0
        self._dropout = bool(active)

    def gossip_now(self) -> bool:
        """Whether a message should go out now, before the gossip schedule's next one:
        catching up after a dropout (``catch_up_hz``)."""
        return self._catching_up and self._k - self._last_payload_k >= self._catch_up_steps

    def estimate(self) -> Estimate:
        p = self._p[:, :2].astype(np.float64)
        mean, cov = moments(p)
        return Estimate(mean=mean, cov=cov,
                        tiled_mean=tiled_mean(p, self._origin, self.tile_side),
                        lambda_max=None, spread_scale=0.0, dropout=self._dropout)

    # -- extras -----------------------------------------------------------------------
    @property
    def particles(self) -> np.ndarray:
        """A copy of the current particle positions (M, 2) float32."""
        return self._p[:, :2].copy()
