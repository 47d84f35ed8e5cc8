"""The imperative shell of ``pfleet agent``: Zenoh, MAVLink, the clock and the log.

One main thread owns the :class:`~agent.core.AgentCore`; Zenoh callbacks only decode
and enqueue (:class:`protocol.inbox.Inbox`), the vehicle link has its own I/O thread,
vehicle commands run on a worker (:mod:`agent.commands`). The loop:

* drains the inbox: peer states / ground truth / gossip / link commands are fed to the
  core (:func:`agent.feed.feed`) and recorded with the time passed to the core; vehicle
  commands go to the worker; missions go through :class:`agent.mission_intake.
  MissionIntake` (recorded, handed to the core, acknowledged with its verdict, cached;
  the cached one is handed over at start); bad payloads are counted,
  logged (rate-limited) and recorded (rate-limited) under ``local/{id}/reject``;
* every ``1 / step_rate_hz``: own state from the autopilot -> core, ``core.step(t)``,
  then publishes and records bearings, estimates and due gossip; a step that starts
  more than one period late counts as an overrun (the schedule re-anchors);
* every ``1 / state_rate_hz``: publishes the vehicle's state (the target's is the ground
  truth); every ``1 / health_rate_hz``: a Health message; every second: the lost-link
  watch (:mod:`agent.lostlink`: base station and peers silent -> the mission's action;
  a stale autopilot link -> ``core.set_pose_stale``, recorded as ``local/{id}/pose``).

A ``target`` process runs the same loop with a core that never steps (it holds the
mission): state, commands, health. Rates and the datum are the applied mission's (the
timers are re-timed when one applies); until there is one the agent steps (not ready)
at 10 Hz, publishes state (east/north 0, lat/lon true, marked stale) at 5 Hz and health at 1 Hz,
refuses vehicle commands and waits.
The loop, the publisher cache, counters, rate limiters, the log and shutdown are the
process shell's (:class:`protocol.shell.Process`); this module is the agent's mail
handling and periodic work. Times are nanoseconds of the process timeline
(:meth:`protocol.clock.Clock.now_ns`, one read per event: wall time at start advanced
by the monotonic clock, so a system-clock step changes nothing); the core gets
``t = ns / 1e9`` and the record gets ``ns``, so replay recomputes the same float.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from agent.applied import describe
from agent.bounds import Bounds, bounds_for, violation
from agent.commands import CommandRunner
from agent.config import DRIVER_SENSOR_KINDS, AgentConfig, core_document
from agent.core import AgentCore, StepOutput
from agent.doa_shell import RealSensor
from agent.feed import (
    LOCAL_BEARING,
    LOCAL_DROP,
    LOCAL_OWN_STATE,
    LOCAL_POSE,
    LOCAL_REJECT,
    LOCAL_STEP,
    LOCAL_STEP_OUT,
    feed,
    local_topic,
)
from agent.geo import LocalFrame
from agent.lostlink import LostLinkWatch, policy_from, roster_from
from agent.mission import to_document
from agent.mission_intake import MissionIntake
from agent.publish import step_messages
from agent.security import LOCAL_REFUSED, agent_security, command_id
from protocol.inbox import Inbox, LivelinessEvent, Received, TransportChange
from protocol.keys import Keys
from protocol.messages import (
    Bearing,
    CommandAck,
    Health,
    LinkCommand,
    Message,
    Mission,
    ParticleSubset,
    TileMessage,
    VehicleCommand,
    VehicleState,
)
from protocol.peers import PeerWatch
from protocol.shell import Process, RateLimiter, Timer
from protocol.topics import LOCAL_AUTOPILOT_REBOOT, LOCAL_CONFIG, LOCAL_LIVELINESS

log = logging.getLogger("pfleet.agent")

#: Rejected payloads: at most one log line per kind per 5 s (the shell's limiter) and
#: at most this many ``local/{id}/reject`` records per second.
_REJECT_RECORDS_PER_S = 5
#: distinct senders counted per link (``link.<sender>.ok|lost``); bounds the Health map
_LINK_SENDERS_MAX = 64
#: another process publishing under our id: logged at most this often, and in Health's
#: status until this long after the last such sample
DUPLICATE_REPORT_NS = 10_000_000_000
#: command id prefix of the vehicle's own lost-link action (agent/lostlink.py)
_LOST_LINK_ID = "lostlink."


def _claims(msg: Message) -> str | None:
    """The vehicle a message says it comes from, for the kinds a vehicle publishes about
    itself (its state and its gossip); None for the rest."""
    if isinstance(msg, VehicleState):
        return msg.vehicle
    if isinstance(msg, ParticleSubset | TileMessage):
        return msg.sender
    return None


def _kind_of(msg: Message) -> str:
    return {
        ParticleSubset: "particles", TileMessage: "tiles", Bearing: "bearing",
        VehicleState: "state", CommandAck: "ack", Health: "health",
    }.get(type(msg), msg.TYPE)


def zenoh_spec(cfg: AgentConfig) -> dict[str, Any]:
    """The ``protocol.mesh.make_config`` dict of an agent config."""
    z = cfg.zenoh
    if z.config_file is not None:
        spec: dict[str, Any] = {"config_file": str(z.config_file)}
        if z.listen:  # this host's own address (the shared file listens nowhere)
            spec["listen"] = list(z.listen)
        return spec
    return {"mode": z.mode, "listen": list(z.listen), "connect": list(z.connect),
            "multicast_scouting": z.multicast_scouting}


def vehicle_link(cfg: AgentConfig, frame: LocalFrame | None) -> Any:
    """The (not yet started) :class:`agent.vehicle_link.VehicleLink` of ``cfg.mavlink``."""
    from agent.vehicle_link import VehicleLink

    m = cfg.mavlink
    kwargs: dict[str, Any] = {"stale_after_s": m.stale_after_s}
    if m.signing_key_file is not None:
        kwargs["signing_key_file"] = str(m.signing_key_file)
    return VehicleLink(m.endpoint, frame, m.sysid, **kwargs)


class AgentNode(Process):
    """One vehicle process (agent or target). ``run()`` returns when ``stop`` is set."""

    def __init__(self, cfg: AgentConfig, stop: threading.Event,
                 log_policy: dict[str, Any] | None = None) -> None:
        super().__init__(cfg.vehicle.id, cfg.vehicle.role, stop,
                         inbox=Inbox(maxlen=10_000, keep_rejected=True), logger=log)
        self.cfg = cfg
        self.id = cfg.vehicle.id
        self.keys = Keys(cfg.prefix)
        self.frame: LocalFrame | None = None  # the applied mission's datum
        self.core = AgentCore(cfg)
        self.security = agent_security(cfg)
        self.bounds: Bounds | None = None  # the applied mission's (agent.bounds)
        self.missions = MissionIntake(self.core, self._record, self._ack, self.counters.inc)
        self.log_policy = dict(log_policy or {})
        self._reject_records = RateLimiter(1.0, burst=_REJECT_RECORDS_PER_S)
        self._link_cmds: dict[str, tuple[bool, str]] = {}
        self._link_senders: set[str] = set()
        self._vehicle: Any = None
        self._runner: CommandRunner | None = None
        self._sensor: RealSensor | None = None
        self._last_state: Any = None
        self._reboots = 0  # autopilot reboots seen (VehicleLink)
        self.peers = PeerWatch(self.id, self.keys, lambda name, data, t_ns: self._record(
            local_topic(self.id, name), data, t_ns))
        self._step_timer: Timer | None = None
        #: step, state and health timers (re-timed when a mission applies, :meth:`_retime`)
        self._rate_timers: tuple[Timer | None, ...] = (None, None, None)
        self._lost = LostLinkWatch(self.peers.tracker, self.clock.time())
        self._lost_tick = self.clock.time()
        #: vehicle ids of the mission (None until a mission arrives: everyone)
        self._roster: frozenset[str] | None = None
        self._peer_subs: list[Any] = []  # the subscriptions of _peer_keys
        self._peer_subscribed: tuple[str, ...] | None = None
        self._pose_stale = False
        self._duplicate_seen_ns: int | None = None  # last state/gossip heard under our id
        self._duplicate_logged_ns: int | None = None  # ... and when that was last logged

    @property
    def overruns(self) -> int:
        """Filter steps that started more than one period late."""
        return self._step_timer.overruns if self._step_timer is not None else 0

    # ------------------------------------------------------------------ plumbing
    def _record(self, topic: str, payload: Message | bytes | dict, t_ns: int,
                arrived_ns: int | None = None) -> None:
        """Log one record at ``t_ns`` (what the core got); a received message also keeps
        its arrival time (Zenoh callback) as the record's publish time."""
        self.record(topic, payload, t_ns, publish_ns=arrived_ns)

    def _publish(self, key: str, msg: Message, t_ns: int, command: bool = False) -> None:
        self.publish(key, msg, t_ns, command=command, kind=_kind_of(msg))

    def _ack(self, command_id: str, ok: bool, detail: str, t_ns: int, reason: str = "") -> None:
        ack = CommandAck(command_id, self.id, ok, detail[:4000], reason=reason)
        self._publish(self.keys.ack(self.id), self.security.sign_ack(ack, t_ns / 1e9), t_ns,
                      command=True)

    def _refused(self, item: Received, msg: Message, t_ns: int) -> bool:
        """Refuse (ack, count, record) a command that fails authentication; True if so."""
        reason = self.security.check_command(item.payload, msg, t_ns / 1e9)
        if reason is None:
            return False
        self.counters.inc(f"auth.refused.{reason}")
        self._record(local_topic(self.id, LOCAL_REFUSED), {
            "key": item.key, "type": msg.TYPE, "reason": reason,
            "issuer": getattr(msg, "issuer", "")}, t_ns)
        self.limiter.log(log, f"refused.{reason}", logging.WARNING, "refused %s on %s: %s",
                         msg.TYPE, item.key, reason)
        self._ack(command_id(msg), False, f"refused: {reason}", t_ns, reason)
        return True

    # ------------------------------------------------------------------ inbox
    def _reject(self, item: Received, t_ns: int) -> None:
        info = self.keys.parse(item.key)
        kind = info.kind if info is not None else "unknown"
        self.limiter.log(log, f"reject.{kind}", logging.WARNING, "rejected %s on %.120s: %.200s",
                         kind, item.key, item.error)
        if self._reject_records.allow("reject"):
            self._record(local_topic(self.id, LOCAL_REJECT), {
                "key": item.key[:256], "kind": kind, "error": (item.error or "")[:300],
                "size": len(item.payload)}, t_ns)

    def on_mail(self, item: Received | LivelinessEvent | TransportChange) -> None:
        self._handle(item)

    def _handle(self, item: Received | LivelinessEvent | TransportChange) -> None:
        t_ns = self.clock.now_ns()
        t = t_ns / 1e9
        self.peers.on_item(item, t_ns)  # real outages: silence, liveliness, transports
        if isinstance(item, TransportChange):
            return
        if isinstance(item, LivelinessEvent):
            self._record(local_topic(self.id, LOCAL_LIVELINESS),
                         {"key": item.key, "alive": item.alive}, t_ns)
            return
        msg = item.message
        if msg is None:
            self._reject(item, t_ns)
            return
        if isinstance(msg, (VehicleCommand, Mission, LinkCommand)):
            if isinstance(msg, VehicleCommand) and msg.target not in (self.id, "all"):
                return
            if self._refused(item, msg, t_ns):
                return
        if isinstance(msg, Health):
            return  # the base station's health: liveness only (agent/lostlink.py)
        if _claims(msg) == self.id:
            self._duplicate_identity(item.key, t_ns)
            return
        if isinstance(msg, VehicleCommand):
            self._record(item.key, item.payload, t_ns, item.recv_time_ns)
            self._vehicle_command(msg, t_ns)
            return
        if isinstance(msg, Mission):
            self._record(item.key, item.payload, t_ns, item.recv_time_ns)
            self.counters.inc("commands.mission")
            if self.missions.offer(msg, t_ns).new and not self.cfg.is_agent:
                self._use_frame()
            return
        if isinstance(msg, LinkCommand):
            self._link_command(item, msg, t_ns)
            return
        if not self.cfg.is_agent:
            return  # a target consumes nothing else
        if self._roster is not None:
            info = self.keys.parse(item.key)
            if info is None or info.owner not in self._roster:
                self.counters.inc("refused.not_in_roster")  # before it can grow a table
                return
        self._record(item.key, item.payload, t_ns, item.recv_time_ns)
        fed = feed(self.core, self.keys, item.key, msg, t)
        if fed.verdict is not None:
            kind = _kind_of(msg)
            self._count_link(fed.sender, fed.verdict.accepted)
            if fed.verdict.accepted:
                self.counters.inc(f"consensus_in.{kind}")
            else:
                self.counters.inc(f"dropped.{kind}.{fed.verdict.reason}")
                self._record(local_topic(self.id, LOCAL_DROP), {
                    "sender": fed.sender, "filter": fed.filter, "reason": fed.verdict.reason,
                    "kind": kind}, t_ns)

    def _use_frame(self) -> None:
        """The applied mission takes over: its datum becomes the frame of the vehicle link
        and commands, its bounds, lost-link policy and roster (ids outside it refused)
        hold, and the timers take its rates."""
        ap = self.core.applied
        if ap is not None and self._vehicle is not None and self._runner is not None:
            self.frame = self._vehicle.frame = self._runner.frame = ap.frame
            doc = to_document(ap.mission)
            self.bounds = bounds_for(ap.area, doc)
            self._lost.policy = policy_from(doc)
            self._roster = roster_from(doc)
            self._retime()
            self._subscribe_peers()
            log.info("running mission %s v%d", ap.mission_id, ap.version)

    def _count_link(self, sender: str | None, accepted: bool) -> None:
        """Per directed link ``sender>self`` counters (the base station's link matrix)."""
        if sender is None or sender == self.id:
            return
        if sender not in self._link_senders:
            if len(self._link_senders) >= _LINK_SENDERS_MAX:
                return
            self._link_senders.add(sender)
        self.counters.inc(f"link.{sender}.{'ok' if accepted else 'lost'}")

    def _vehicle_command(self, cmd: VehicleCommand, t_ns: int) -> None:
        if cmd.target not in (self.id, "all"):
            return
        self.counters.inc("commands.vehicle")
        if self.frame is None or self.bounds is None:
            self._ack(cmd.command_id, False, "no mission yet (no datum to place it)", t_ns)
            return
        why = violation(cmd.kind, cmd.params, self.bounds, self.frame.to_local)
        if why is not None:
            self.counters.inc("bounds.refused")
            self._record(local_topic(self.id, LOCAL_REFUSED), {
                "type": cmd.TYPE, "reason": "out_of_bounds", "detail": why}, t_ns)
            self._ack(cmd.command_id, False, f"refused: {why}", t_ns, "out_of_bounds")
            return
        assert self._runner is not None
        earlier = self._runner.submit(cmd)
        if earlier is not None:
            self.counters.inc("commands.refused_backlog" if earlier[1].startswith("backlog")
                              else "commands.duplicate")
            self._ack(cmd.command_id, earlier[0], earlier[1], t_ns)

    def _link_command(self, item: Received, msg: LinkCommand, t_ns: int) -> None:
        self.counters.inc("commands.link")
        done = self._link_cmds.get(msg.command_id)
        if done is not None:  # a re-send: acknowledge again, do not stack the spec twice
            self.counters.inc("commands.duplicate")
            self._ack(msg.command_id, *done, t_ns)
            return
        if not self.cfg.is_agent:
            result = (True, "target: no link emulator (ignored)")
        else:
            self._record(item.key, item.payload, t_ns, item.recv_time_ns)
            feed(self.core, self.keys, item.key, msg, t_ns / 1e9)
            spec = msg.spec
            result = (True, f"{msg.action} {spec['model']} on {','.join(spec['links'])}")
        self._link_cmds[msg.command_id] = result
        if len(self._link_cmds) > 1024:
            self._link_cmds.pop(next(iter(self._link_cmds)))
        self._ack(msg.command_id, *result, t_ns)

    def _command_results(self) -> None:
        assert self._runner is not None
        while True:
            try:
                cmd, ok, detail = self._runner.results.get_nowait()
            except Exception:
                return
            self.counters.inc("commands.ok" if ok else "commands.failed")
            if cmd.command_id.startswith(_LOST_LINK_ID):
                continue  # our own lost-link action: nobody to acknowledge to
            self._ack(cmd.command_id, ok, detail, self.clock.now_ns())

    def on_poll(self) -> None:
        self._command_results()

    # ------------------------------------------------------------------ periodic work
    def _own_state_msg(self, t_ns: int) -> VehicleState | None:
        st = self._vehicle.state()
        if st is None:
            return None
        self._last_state = st
        if st.reboots > self._reboots:
            self._autopilot_rebooted(st.reboots, t_ns)
        return VehicleState(
            self.id, self.role, t_ns / 1e9, st.east, st.north, st.lat, st.lon, st.heading,
            st.vel_east, st.vel_north, int(st.fix_type), bool(st.stale),
            mode=str(st.mode)[:32], armed=bool(st.armed),
            autopilot_reboots=int(st.reboots),
        )

    def _lost_link(self, t_ns: int) -> None:
        """Once per silence of the base station and every peer: the mission's action."""
        now = t_ns / 1e9  # who was heard when: self.peers (protocol/peers.py)
        if now - self._lost_tick > 2.5:  # this process itself was stopped: not a silence
            self._lost.resumed(now)
        self._lost_tick = now
        action = self._lost.check(now)
        if action is None:
            return
        self.counters.inc("lost_link.events")
        self._record(local_topic(self.id, "lost_link"), {
            "action": action, "after_s": self._lost.policy.after_s}, t_ns)
        log.warning("%s %s: nobody heard for %.0f s: %s", self.role, self.id,
                    self._lost.policy.after_s, action)
        if action == "station_keep" and self._runner is not None:
            self._runner.forget_done()  # the base station's re-send resumes the plan
            self._runner.submit(VehicleCommand(f"{_LOST_LINK_ID}{self._lost.events}", self.id,
                                               "station_keep", {}))

    def _autopilot_rebooted(self, reboots: int, t_ns: int) -> None:
        """The autopilot restarted under us (its clock went back): it is disarmed in HOLD.
        Finished commands are forgotten, so the base station's re-send of the current one
        (it sees ``autopilot_reboots`` grow in our state) runs it again; nothing here
        re-arms the vehicle on its own (docs/faults.md)."""
        self.counters.inc("autopilot.reboots", reboots - self._reboots)
        self._reboots = reboots
        self._record(local_topic(self.id, LOCAL_AUTOPILOT_REBOOT), {"reboots": reboots}, t_ns)
        log.warning("%s %s: the autopilot rebooted (%d since start): waiting for the base "
                    "station to send the current command again", self.role, self.id, reboots)
        if self._runner is not None:
            self._runner.forget_done()

    def _set_pose_stale(self, stale: bool, t_ns: int) -> None:
        """The autopilot link went stale or fresh: recorded (a core input) and applied."""
        if stale == self._pose_stale or not self.cfg.is_agent:
            return
        self._pose_stale = stale
        self.counters.inc("autopilot.stale_events" if stale else "autopilot.fresh_events")
        self._record(local_topic(self.id, LOCAL_POSE), {"stale": stale}, t_ns)
        self.core.set_pose_stale(stale)
        if stale:
            log.warning("%s %s: autopilot link stale: bearings not used, filters predict",
                        self.role, self.id)

    def _step(self, t_ns: int) -> None:
        t = t_ns / 1e9
        own = self._own_state_msg(t_ns)
        self._set_pose_stale(own is not None and own.stale, t_ns)
        if own is not None and not own.stale:
            self._record(local_topic(self.id, LOCAL_OWN_STATE), own, t_ns)
            self.core.on_own_state(t, np.array([own.east, own.north]), own.heading)
            if self._sensor is not None:
                self._sensor.on_own_state(t, own.east, own.north, own.heading)
        if self._sensor is not None:
            self._poll_sensor(t_ns, link_ok=own is not None and not own.stale)
        self._record(local_topic(self.id, LOCAL_STEP), {"t_ns": t_ns}, t_ns)
        out = self.core.step(t)
        if self.missions.applied(out, t_ns):
            self._use_frame()
        if not out.ready:
            self.counters.inc("steps.not_ready")
            return
        self.counters.inc("steps")
        for key, msg in step_messages(self.core, self.keys, out):
            self._publish(key, msg, t_ns)
        self._record_step(out, t_ns)

    def _poll_sensor(self, t_ns: int, link_ok: bool) -> None:
        """A real sensor's readings, aligned to their own time, recorded and fed."""
        assert self._sensor is not None
        for a in self._sensor.poll(t_ns / 1e9, link_ok):
            b = Bearing(self.id, a.t, a.bearing, a.sigma, float(a.pos[0]), float(a.pos[1]),
                        a.relative, a.heading)
            self._record(local_topic(self.id, LOCAL_BEARING), b, t_ns)
            if a.relative is not None:
                self.core.on_bearing(a.t, a.relative, a.sigma, True, a.pos, a.heading)
            else:
                self.core.on_bearing(a.t, a.bearing, a.sigma, pos=a.pos)

    def _record_step(self, out: StepOutput, t_ns: int) -> None:
        for r in out.rejected:
            self.counters.inc("consensus.rejected")
            self.limiter.log(log, f"estimator.{r.filter}", logging.WARNING,
                             "filter %s refused consensus from %s: %s", r.filter, r.sender,
                             r.reason)
        applied = {f.name: list(f.consensus_applied) for f in out.filters if f.consensus_applied}
        for senders in applied.values():
            self.counters.inc("consensus.applied", len(senders))
        self._record(local_topic(self.id, LOCAL_STEP_OUT), {
            "index": out.index,
            "released": out.released,
            "applied": applied,
            "dropout": {f.name: f.dropout_reason for f in out.filters if f.dropout},
            "rejected": [[r.filter, r.sender, r.reason] for r in out.rejected],
        }, t_ns)

    def _state(self, t_ns: int) -> None:
        own = self._own_state_msg(t_ns)
        if own is not None:
            if self.frame is None and not own.stale:
                # no mission, no datum: east/north are placeholders (0, 0), lat/lon true.
                # Marked stale, so that nobody takes them for a position: a target's
                # (0, 0) taken as truth by the simulated receivers gave a bearing 40
                # degrees off, which stranded both agents' pf-fused ~19 m away
                own = dataclasses.replace(own, stale=True)
            self._publish(self.keys.state(self.id), own, t_ns)

    def _health(self, t_ns: int) -> None:
        c = self.health_counters()
        for k, v in self._vehicle.counters_snapshot().items():
            if isinstance(v, int) and v >= 0:
                c[f"mavlink.{k}"] = v
        if self.cfg.is_agent:
            c["linkemu.queued"] = self.core.links.queued
            c["bearings.unused_stale_pose"] = self.core.bearings_unused
            c["steps.caught_up"] = self.core.catch_up_steps  # predictions for skipped steps
        st = self._vehicle.state()
        age = None if st is None else max(0.0, self.clock.monotonic() - st.position_time)
        filters = self.core.filter_health(t_ns / 1e9)
        sensor = {}
        if self._sensor is not None:
            c.update(self._sensor.counters())
            sensor = self._sensor.status(t_ns / 1e9)
        peer_counters, peers = self.peers.health(t_ns)
        c.update(peer_counters)
        msg = Health(self.id, self.role, t_ns / 1e9, c, self.overruns, age, filters,
                     sensor=sensor, peers=peers, insecure=self.security.insecure,
                     mission=describe(self.core.applied), status=self.health_status())
        self._publish(self.keys.health(self.id), msg, t_ns)

    def _duplicate_identity(self, key: str, t_ns: int) -> None:
        """Our subscriptions take remote samples only: a state or gossip under our own id
        comes from another process using it (two vehicles with one config or one set of
        keys). Counted, logged, and in Health's status for the base station's view."""
        self.counters.inc("identity.duplicate")
        if self._duplicate_logged_ns is None or \
                t_ns - self._duplicate_logged_ns > DUPLICATE_REPORT_NS:
            self._duplicate_logged_ns = t_ns
            log.error("another process on the mesh publishes as %s (%s): each vehicle needs "
                      "its own id and identity (vehicle config, keys)", self.id, key[:128])
        self._duplicate_seen_ns = t_ns

    # ------------------------------------------------------------------ main
    def health_status(self) -> dict[str, str]:
        out = super().health_status()
        seen = self._duplicate_seen_ns
        if seen is not None and self.clock.now_ns() - seen < DUPLICATE_REPORT_NS:
            out["identity"] = (f"another process publishes as {self.id}: two vehicles with "
                               "the same id or keys")
        lost = self._lost.status(self.clock.time())
        if lost:
            out["links"] = lost
        if self._pose_stale:
            out["autopilot"] = "autopilot link stale: bearings not used, filters only predict"
        open_error = getattr(self._vehicle, "open_error", None)
        if open_error:  # the endpoint itself: never heard, so not "stale" either
            out["autopilot"] = f"{open_error} (trying again)"
        return out

    def _subscribe(self) -> None:
        k = self.keys
        for key in k.commands_for(self.id):
            self.mesh.subscribe(key, self.inbox)
        # the base station's liveness (it publishes no state); the peers' is their 5 Hz
        # state, so their Health (1 Hz, ~1 kB, ~190 us to decode and check) is not
        # taken: at K = 16 that was 15 messages a second per agent for nothing
        self.mesh.subscribe(k.health("base"), self.inbox)
        self._subscribe_peers()

    def _peer_keys(self) -> tuple[str, ...]:
        """What an agent hears of other vehicles: every state (5 Hz: who it really hears,
        protocol/peers.py, and the target's truth) and all gossip; under a mission that
        sets ``agents.neighbours``, the gossip of its consensus neighbours only
        (agent.mission.consensus_neighbours), so what it receives and fuses does not
        grow with the fleet beyond them."""
        k, ap = self.keys, self.core.applied
        if not self.cfg.is_agent:
            return ()
        if ap is None or ap.neighbours is None:
            return (k.state(), k.particles(), k.tiles())
        out = [k.state()]
        for n in ap.neighbours:
            out += [k.particles(n), k.tiles(n)]
        return tuple(out)

    def _subscribe_peers(self) -> None:
        """(Re)subscribe to :meth:`_peer_keys` if they changed (a mission was applied)."""
        if self.mesh is None:
            return
        keys = self._peer_keys()
        if keys == self._peer_subscribed:
            return
        for sub in self._peer_subs:  # before the new ones: no sample is taken twice
            self.mesh.undeclare(sub)
        self._peer_subs = [self.mesh.subscribe(key, self.inbox) for key in keys]
        self._peer_subscribed = keys
        nb = None if self.core.applied is None else self.core.applied.neighbours
        if nb is not None and self.cfg.is_agent:
            log.info("gossip from: %s", ", ".join(nb) or "nobody")

    def on_open(self, stack: ExitStack) -> None:
        cfg = self.cfg
        meta = {"vehicle": self.id, "role": self.role, "seed": str(cfg.seed),
                "prefix": cfg.prefix, "config": repr(cfg)[:4000]}
        self.open_log(stack, Path(cfg.run_dir) / f"{self.id}.mcap", meta, **self.log_policy)
        self._record(local_topic(self.id, LOCAL_CONFIG), core_document(cfg),
                     self.clock.now_ns())
        self.open_mesh(stack, self.security.zenoh_config(zenoh_spec(cfg)), self.keys)
        self._vehicle = vehicle_link(cfg, self.frame)
        self._vehicle.start(wait=False)
        stack.callback(self._vehicle.close)
        self._runner = CommandRunner(self._vehicle, self.frame)
        stack.callback(self._runner.close)
        self.missions.start(self.clock.now_ns())
        self._use_frame()  # a target's cached mission applies at once
        if cfg.is_agent and cfg.sensor.kind in DRIVER_SENSOR_KINDS:
            # the pose history is sized for the default 10 Hz step (a mission may differ)
            self._sensor = RealSensor(cfg.sensor)
            stack.callback(self._sensor.close)
        self._subscribe()
        self.mesh.watch_liveliness(self.keys.liveliness(), self.inbox)
        self.mesh.watch_transports(self.inbox)
        self.mesh.declare_token(self.keys.liveliness(self.id, self.role))
        step_s, state_s, health_s = self._rates_s()
        if cfg.is_agent:
            self._step_timer = self.every(step_s, self._step, "step")
        self._rate_timers = (self._step_timer, self.every(state_s, self._state, "state"),
                             self.every(health_s, self._health, "health", first_s=health_s))
        self.every(1.0, self._lost_link, "lost_link", first_s=1.0)

    def on_started(self) -> None:
        log.info("%s %s up: prefix %s, log %s", self.role, self.id, self.cfg.prefix,
                 self.log.path if self.log else "NONE (" + str(self.log_status) + ")")

    def _rates_s(self) -> tuple[float, float, float]:
        """Step, state and health periods of the applied mission (10, 5, 1 Hz before)."""
        ap = self.core.applied
        hz = (10.0, 5.0, 1.0) if ap is None else (
            ap.step_rate_hz, ap.state_rate_hz, ap.health_rate_hz)
        return (1.0 / hz[0], 1.0 / hz[1], 1.0 / hz[2])

    def _retime(self) -> None:
        """The timers take the applied mission's rates (from their next firing on)."""
        for timer, period_s in zip(self._rate_timers, self._rates_s(), strict=True):
            if timer is not None:
                timer.period_ns = max(1, int(round(period_s * 1e9)))

    def on_stopping(self) -> None:
        log.info("%s %s stopping", self.role, self.id)
