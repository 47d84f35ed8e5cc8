"""The agent's pure, deterministic core: the same object drives live runs and replay.

No I/O, no clocks, no threads: time is always an argument (float seconds on one
clock: Unix time live, the recorded times in replay). Randomness comes only from
generators seeded by the config's ``seed`` (or the ``seed`` argument). Same seed +
same sequence of calls with the same arguments = the same outputs, bit for bit.

Driving it
----------
::

    core = AgentCore(cfg)                        # cfg: agent.config.AgentConfig
    v = core.on_mission(t, mission_id, version, document)   # -> MissionVerdict
    core.on_own_state(t, pos, heading)           # own vehicle (local frame, compass rad)
    core.on_peer_state(t, vehicle, pos)          # other vehicles (for the range model)
    core.on_target_truth(t, pos)                 # target's published state (simulated DoA)
    core.on_bearing(t, bearing, sigma, relative, pos, heading) # a real DoA reading
    v = core.on_consensus(t, sender, filter_key, payload)   # -> ConsensusVerdict
    core.on_link_spec(t, spec) / core.clear_links(t, links) # lossy-link emulation
    core.set_dropout(active)                     # the paper's dropout command (forced)
    out = core.step(t)                           # -> StepOutput

Until a mission is applied the core has no filters and every step is not ready. A
mission (:meth:`AgentCore.on_mission`, the document of a :class:`protocol.Mission`) is
validated at once (:func:`agent.applied.accept`; a refusal names the key at fault)
and applied at the next step boundary: the filters and the simulated sensor are
rebuilt from it (same seeds), their consensus and gossip clocks restart at that step,
link-emulation rules in force stay. The same mission (id and version) again changes
nothing; a new id or version of the same document (a restarted base station) is
adopted as a label only: the filters keep running. A target's core applies it at once
(it has no steps).

Inputs only buffer; every estimator update happens in :meth:`AgentCore.step`, so the
*order of calls* (which the shell records with their times) fully determines the
result. ``payload`` is what :meth:`Estimator.consensus_payload` returns: a (M_j, 2)
array for particle filters, ``(tile indices, probabilities)`` for Bayes.
``filter_key`` is the filter's gossip key (its mission name): the name on the wire, so
the same key on two agents means the same filter.

One step ``step(t)``
--------------------
0. A mission accepted since the last step is applied (``StepOutput.mission`` says so).
1. Not ready (no mission or no own state yet): returns ``StepOutput(ready=False)``.
   A filter's consensus clock starts at its first ready step (``t0``, or the step
   that applied its mission).
2. Delayed consensus messages due at ``t`` are released by the link emulator.
3. The simulated DoA sensor (``[sensor] kind = "simulated"``) samples if due.
4. Per filter, in mission order:
   a. dropout mode = forced (``set_dropout``) or ``dropout`` link specs active on the
      links from every peer that offered consensus within ``starved_after_s`` (any
      dropout spec into this agent when none did; reason ``"command"``), or no consensus
      applied for ``starved_after_s`` (reason ``"starved"``); passed to ``set_dropout``.
      So a link cut in one direction only (``a1>a2``) puts a2 in dropout, not a1, and
      a cut from one peer is no dropout while another still gets through;
   b. ``predict(own_pos)`` (motion model + spreading); a step that comes at least 1.5
      periods after the previous one (the loop overran and skipped steps) first
      predicts once for each missed step, at most ``MAX_CATCH_UP`` (``catch_up_steps``
      counts them): each filter's step count follows the clock, so eq. (2)'s
      per-period diffusion and ``pf-fused``'s bearing ages in steps stay right;
   c. ``update_bearing`` with every bearing buffered since the last step, in order
      (positions: the one given with the bearing, else own position when it arrived);
   d. every delivered message for this filter fused in one pass
      (:func:`~agent.estimators.api.fuse_consensus`: one resample of the union / one
      sparse grid product, docs/performance.md), arrival order kept; an
      :class:`EstimatorInputError` rejects that message only (recorded in
      ``StepOutput.rejected``);
   e. ``estimate()``;
   f. if gossip is due (every ``1 / gossip_rate_hz`` from ``t0``),
      ``consensus_payload()`` goes into ``FilterOutput.gossip`` to publish.

Consensus on arrival (:meth:`AgentCore.on_consensus`): messages from ourselves, from
an agent that is not one of this one's consensus neighbours when the mission sets
``agents.neighbours`` (``"not_neighbour"``, :func:`agent.mission.consensus_neighbours`;
the shell then subscribes to the neighbours only, so live this is a second line) or
for an unknown filter are refused; the rest pass the :class:`~agent.linkemu.LinkEmulator`
(receiver side, seeded), which delivers (queued for the next step), delays (released
by a later step) or drops (with the reason: the model's name). The verdict is
returned so the shell counts and records it.

A ``target`` role config has no filters and no sensor; its core only holds the
applied mission (the shell reads its datum and rates).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import zlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.applied import Applied, FilterConfig, MissionRefused, accept, effective_params
from agent.config import AgentConfig
from agent.estimators.api import Estimate, Estimator, EstimatorInputError, fuse_consensus
from agent.geo import relative_to_global_bearing
from agent.linkemu import LinkEmulator, LinkSpec, parse_link_spec
from agent.sensor import SimulatedDoa

#: Scheduling slack so that a rate equal to the step rate never skips to float error.
_SLACK = 1e-6
#: Senders remembered for the dropout decision at most (bounded against junk ids).
_MAX_SENDERS = 1024
#: most missed steps predicted before a late step (an overrun longer than this loses time)
MAX_CATCH_UP = 5

EstimatorFactory = Callable[[str, dict, Any, np.random.Generator], Estimator]


def _crc(name: str) -> int:
    return zlib.crc32(name.encode())


@dataclass(frozen=True)
class ConsensusVerdict:
    """Fate of one received consensus message."""

    accepted: bool  # queued for the next step, or delayed by the emulator
    reason: str | None = None  # "self", "not_neighbour", "unknown_filter" or a link model
    delayed_until: float | None = None  # when the emulator delays it


@dataclass(frozen=True)
class MissionVerdict:
    """Fate of one offered mission (the shell acknowledges with it)."""

    ok: bool
    detail: str  # the ack's text: what runs now, or the refusal naming the key
    new: bool = False  # accepted and not the one already running / pending


@dataclass(frozen=True)
class AppliedBearing:
    """A bearing the filters used this step (what the shell publishes as Bearing)."""

    t: float
    bearing: float  # global, rad CCW from east
    sigma: float
    pos: np.ndarray  # (2,) own position it was taken at
    relative: float | None = None  # hull-relative angle if measured so
    heading: float | None = None  # compass heading used for the conversion
    simulated: bool = False


@dataclass(frozen=True)
class Rejection:
    """A consensus payload an estimator refused (EstimatorInputError)."""

    filter: str
    sender: str
    reason: str


@dataclass(frozen=True)
class FilterOutput:
    """One filter after a step."""

    name: str
    kind: str
    key: str
    estimate: Estimate
    dropout: bool
    dropout_reason: str | None  # "forced", "command", "starved" or None
    consensus_applied: tuple[str, ...]  # senders of the payloads fused this step
    gossip: Any | None  # consensus payload to publish now (None: not due)
    last_consensus_t: float  # last time a consensus was applied (t0 if never)


@dataclass(frozen=True)
class StepOutput:
    """What one step produced."""

    t: float
    index: int  # 0 for the first ready step, -1 when not ready
    ready: bool
    own_pos: np.ndarray | None = None
    bearings: tuple[AppliedBearing, ...] = ()
    filters: tuple[FilterOutput, ...] = ()
    released: int = 0  # delayed consensus messages released this step
    rejected: tuple[Rejection, ...] = ()
    mission: tuple[str, int] | None = None  # (mission_id, version) applied at this step


@dataclass
class _FilterSlot:
    cfg: FilterConfig
    est: Estimator
    pending: list[tuple[str, Any]] = field(default_factory=list)
    start_t: float | None = None  # first ready step under this mission
    last_consensus_t: float | None = None
    next_gossip_t: float | None = None
    dropout: bool | None = None
    applied_total: int = 0
    rejected_total: int = 0


def _default_factory() -> EstimatorFactory:
    from agent.estimators import make_estimator  # lazy: lets config-only users skip numpy work

    return make_estimator


def _never() -> bool:
    """``gossip_now`` of the filters that gossip on their schedule only."""
    return False


class AgentCore:
    """One agent's filters, simulated sensor and receiver-side link emulator."""

    def __init__(
        self,
        cfg: AgentConfig,
        mission: Applied | None = None,
        seed: int | None = None,
        estimator_factory: EstimatorFactory | None = None,
    ) -> None:
        self.cfg = cfg
        self.id = cfg.vehicle.id
        self.seed = cfg.seed if seed is None else int(seed)
        self._factory = estimator_factory or _default_factory()
        self.applied: Applied | None = None
        self._pending: Applied | None = None
        self._slots: dict[str, _FilterSlot] = {}
        self._by_key: dict[str, _FilterSlot] = {}
        self._effective: dict[str, dict[str, Any]] = {}
        self._sim: SimulatedDoa | None = None
        self.links = LinkEmulator(self.id, seed=self.seed)
        self._pos: np.ndarray | None = None
        self._heading: float = 0.0
        self._truth: np.ndarray | None = None
        self._truth_t: float | None = None
        self._bearings: list[AppliedBearing] = []
        self._forced = False
        self._offered: dict[str, float] = {}  # sender -> last consensus offer (any fate)
        self._pose_stale = False
        #: bearings discarded because the own pose was stale (``set_pose_stale``)
        self.bearings_unused = 0
        self._t0: float | None = None
        self._index = 0
        self._last_step_t: float | None = None
        #: predictions made for steps the loop skipped (step b above)
        self.catch_up_steps = 0
        if mission is not None:
            self._switch(mission)

    def _switch(self, ap: Applied) -> None:
        """Run ``ap`` from now on: filters and simulated sensor rebuilt (same seeds)."""
        self.applied, self._pending = ap, None
        self._slots, self._by_key = {}, {}
        self._last_step_t = None
        for fc in ap.filters:
            rng = np.random.default_rng([self.seed, 1, _crc(fc.name)])
            est = self._factory(fc.kind, dict(fc.params), ap.area, rng)
            self._slots[fc.name] = self._by_key[fc.key] = _FilterSlot(fc, est)
        self._effective = {fc.name: effective_params(fc) for fc in ap.filters}
        s = self.cfg.sensor
        self._sim = None
        if s.kind == "simulated" and self.cfg.is_agent:
            sensor_seed = s.seed if s.seed is not None else self.seed
            self._sim = SimulatedDoa(
                math.radians(ap.sigma_deg), ap.bearing_hz,
                np.random.default_rng([sensor_seed, 2]), bias=s.bias, relative=s.relative,
                max_truth_age=s.max_truth_age_s,
            )

    @property
    def accepted(self) -> Applied | None:
        """The last accepted mission: pending (applied at the next step) or running."""
        return self._pending or self.applied

    def on_mission(self, t: float, mission_id: str, version: int,
                   document: Mapping[str, Any]) -> MissionVerdict:
        """A mission offered at ``t``: validated now, applied at the next step boundary."""
        ident = (mission_id, int(version))
        for ap in (self._pending, self.applied):
            if ap is not None and (ap.mission_id, ap.version) == ident:
                return MissionVerdict(True, f"mission {mission_id} v{version} running")
        try:
            ap = accept(self.cfg, mission_id, version, document)
        except MissionRefused as e:
            return MissionVerdict(False, f"mission {mission_id} v{version} refused: {e}")
        cur = self.accepted
        if cur is not None and ap.mission == cur.mission:  # e.g. a restarted base station
            relabel = dataclasses.replace(cur, mission_id=mission_id, version=int(version))
            if self._pending is not None:
                self._pending = relabel
            else:
                self.applied = relabel
            return MissionVerdict(True, f"mission {mission_id} v{version} running (the same "
                                        f"as v{cur.version}: filters kept)", True)
        if self.cfg.is_agent:
            self._pending = ap
            when = "at the next step"
        else:
            self._switch(ap)
            when = "now"
        return MissionVerdict(True, f"mission {mission_id} v{version} applied {when}", True)

    # ------------------------------------------------------------------ inputs
    @property
    def filter_names(self) -> tuple[str, ...]:
        return tuple(self._slots)

    def estimator(self, name: str) -> Estimator:
        """The estimator behind filter ``name`` (read-only use: e.g. Bayes grid layout)."""
        return self._slots[name].est

    def on_own_state(self, t: float, pos: np.ndarray, heading: float) -> None:
        """Own vehicle position (local frame, m) and compass heading (rad)."""
        p = np.asarray(pos, dtype=float).reshape(2)
        if not (np.isfinite(p).all() and math.isfinite(heading)):
            return
        self._pos = p
        self._heading = float(heading)
        self.links.set_position(self.id, p)

    def on_peer_state(self, t: float, vehicle: str, pos: np.ndarray) -> None:
        """Another vehicle's position (used by the ``range`` link model)."""
        p = np.asarray(pos, dtype=float).reshape(2)
        if vehicle != self.id and np.isfinite(p).all():
            self.links.set_position(vehicle, p)

    def on_target_truth(self, t: float, pos: np.ndarray) -> None:
        """The target's published position: the simulated sensor's ground truth."""
        p = np.asarray(pos, dtype=float).reshape(2)
        if np.isfinite(p).all():
            self._truth, self._truth_t = p, float(t)

    def on_bearing(
        self, t: float, bearing: float, sigma: float, relative: bool = False,
        pos: np.ndarray | None = None, heading: float | None = None,
    ) -> bool:
        """Buffer a DoA reading taken at ``t`` for the next step; False if unusable (no
        pose, bad values).

        ``pos`` / ``heading``: the own position and compass heading at the reading's
        time (the shell aligns them, :mod:`agent.alignment`); by default the latest own
        state. A ``relative`` bearing (rad CW from the bow) is made global with that
        heading.
        """
        if self._pos is None or not (math.isfinite(bearing) and math.isfinite(sigma) and sigma > 0):
            return False
        p = None if pos is None else np.asarray(pos, dtype=float).reshape(2)
        if (p is not None and not np.isfinite(p).all()) or (
                heading is not None and not math.isfinite(heading)):
            return False
        self._bearings.append(self._applied(t, bearing, sigma, relative, pos=p, heading=heading))
        return True

    def _applied(
        self, t: float, bearing: float, sigma: float, relative: bool, simulated: bool = False,
        pos: np.ndarray | None = None, heading: float | None = None,
    ) -> AppliedBearing:
        """A reading at the given (default: the current) own pose; a relative one made
        global with the heading."""
        assert self._pos is not None
        p = self._pos.copy() if pos is None else pos
        if relative:
            h = self._heading if heading is None else float(heading)
            g = relative_to_global_bearing(bearing, h)
            return AppliedBearing(t, g, float(sigma), p, float(bearing), h, simulated)
        return AppliedBearing(t, float(bearing), float(sigma), p, simulated=simulated)

    def on_consensus(
        self, t: float, sender: str, filter_key: str, payload: Any
    ) -> ConsensusVerdict:
        """A neighbour's consensus payload for gossip key ``filter_key`` arrived at ``t``."""
        if sender == self.id:
            return ConsensusVerdict(False, "self")
        nb = None if self.applied is None else self.applied.neighbours
        if nb is not None and sender not in nb:
            return ConsensusVerdict(False, "not_neighbour")
        slot = self._by_key.get(filter_key)
        if slot is None:
            return ConsensusVerdict(False, "unknown_filter")
        if sender in self._offered or len(self._offered) < _MAX_SENDERS:
            self._offered[sender] = t
        v = self.links.offer(t, sender, (filter_key, payload))
        if v.delivered:
            slot.pending.append((sender, payload))
            return ConsensusVerdict(True)
        if v.delayed_until is not None:
            return ConsensusVerdict(True, None, v.delayed_until)
        return ConsensusVerdict(False, v.reason)

    def on_link_spec(self, t: float, spec: LinkSpec | Mapping[str, Any]) -> None:
        """Activate a link spec (``start`` counts from ``t``)."""
        if not isinstance(spec, LinkSpec):
            spec = parse_link_spec(spec)
        self.links.add(spec, t)

    def clear_links(self, t: float, links: Iterable[str] | None = None) -> int:
        """Remove link specs naming any of ``links`` (all of them for None or ``"*"``)."""
        links = None if links is None else list(links)
        return self.links.clear(None if links is None or "*" in links else links)

    def set_pose_stale(self, stale: bool) -> None:
        """The autopilot link went stale (True) or is fresh again: while stale, bearings
        are not used (they would be made global with a stale pose); filters predict."""
        self._pose_stale = bool(stale)

    def set_dropout(self, active: bool) -> None:
        """Force dropout mode on every filter (spreading scale 1) until called with False."""
        self._forced = bool(active)

    # ------------------------------------------------------------------ step
    def _last_consensus(self, slot: _FilterSlot) -> float | None:
        """When ``slot`` last applied a consensus (``t0`` if never; None before ``t0``)."""
        return slot.last_consensus_t if slot.last_consensus_t is not None else slot.start_t

    def _dropout(self, slot: _FilterSlot, t: float) -> str | None:
        if self._forced:
            return "forced"
        assert self.applied is not None
        starved_after = self.applied.starved_after_s
        recent = [s for s, last in self._offered.items() if t - last <= starved_after]
        if self.links.dropout_active(t, recent):
            return "command"
        last = self._last_consensus(slot)
        if last is not None and t - last > starved_after:
            return "starved"
        return None

    def _missed_steps(self, t: float) -> int:
        """Steps skipped since the last ready step (0 on time; at most MAX_CATCH_UP)."""
        assert self.applied is not None
        last, self._last_step_t = self._last_step_t, t
        if last is None:
            return 0
        periods = (t - last) * self.applied.step_rate_hz
        return min(MAX_CATCH_UP, max(0, int(round(periods)) - 1))

    def step(self, t: float) -> StepOutput:
        """One filter step at ``t`` (see module docstring for the order)."""
        switched = None
        if self._pending is not None:
            self._switch(self._pending)
            assert self.applied is not None
            switched = (self.applied.mission_id, self.applied.version)
        if self._pos is None or self.applied is None:
            return StepOutput(t, -1, False, mission=switched)
        if self._t0 is None:
            self._t0 = t
        for slot in self._slots.values():
            if slot.start_t is None:
                slot.start_t = slot.next_gossip_t = t
        released = self.links.release(t)
        for _due, sender, (key, payload) in released:
            if key in self._by_key:  # a filter of an earlier mission is gone
                self._by_key[key].pending.append((sender, payload))
        if self._sim is not None:
            r = self._sim.sample(t, self._pos, self._heading, self._truth, self._truth_t)
            if r is not None:
                self._bearings.append(self._applied(t, r.bearing, r.sigma, r.relative, True))
        bearings, self._bearings = tuple(self._bearings), []
        missed = self._missed_steps(t)
        self.catch_up_steps += missed * len(self._slots)
        if self._pose_stale and bearings:
            self.bearings_unused += len(bearings)
            bearings = ()
        outputs, rejected = [], []
        for name, slot in self._slots.items():
            reason = self._dropout(slot, t)
            if (reason is not None) != slot.dropout:
                slot.dropout = reason is not None
                slot.est.set_dropout(slot.dropout)
            for _ in range(missed + 1):
                slot.est.predict(self._pos)
            for b in bearings:
                # validated upstream; an estimator refusal leaves the filter untouched
                with contextlib.suppress(EstimatorInputError):
                    slot.est.update_bearing(b.pos, b.bearing, b.sigma)
            senders = []
            pending, slot.pending = slot.pending, []
            for (sender, _), err in zip(pending, fuse_consensus(slot.est, pending), strict=True):
                if err is not None:
                    slot.rejected_total += 1
                    rejected.append(Rejection(name, sender, str(err)[:200]))
                    continue
                senders.append(sender)
                slot.last_consensus_t = t
                slot.applied_total += 1
            gossip = None
            assert slot.next_gossip_t is not None
            if t >= slot.next_gossip_t - _SLACK:
                gossip = slot.est.consensus_payload()
                period = 1.0 / slot.cfg.gossip_rate_hz
                slot.next_gossip_t += period
                if slot.next_gossip_t < t:
                    slot.next_gossip_t = t + period
            elif getattr(slot.est, "gossip_now", _never)():  # pf-fused's catch-up
                gossip = slot.est.consensus_payload()
            outputs.append(FilterOutput(
                name, slot.cfg.kind, slot.cfg.key, slot.est.estimate(), reason is not None,
                reason, tuple(senders), gossip, float(self._last_consensus(slot)),
            ))
        out = StepOutput(t, self._index, True, self._pos.copy(), bearings, tuple(outputs),
                         len(released), tuple(rejected), switched)
        self._index += 1
        return out

    # ------------------------------------------------------------------ health
    def filter_health(self, t: float) -> dict[str, dict[str, Any]]:
        """Plain-dict state and effective parameters of every filter (for Health)."""
        out = {}
        for name, slot in self._slots.items():
            last = self._last_consensus(slot)
            out[name] = {
                **self._effective[name],
                "dropout": bool(slot.dropout),
                "consensus_age": None if last is None else round(t - last, 3),
                "applied": slot.applied_total,
                "rejected": slot.rejected_total,
            }
        return out
