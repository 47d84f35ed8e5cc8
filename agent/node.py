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
  truth); every ``1 / health_rate_hz``: a Health message.

A ``target`` process runs the same loop with a core that never steps (it holds the
mission): state, commands, health. Rates and the datum are the applied mission's;
until there is one the agent steps (not ready) at 10 Hz, publishes state (east/north
0, lat/lon true) and health, refuses vehicle commands and waits.
Times are Unix nanoseconds from one ``time.time_ns()`` read per event; the core gets
``t = ns / 1e9`` and the record gets ``ns``, so replay recomputes the same float.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from agent.applied import describe
from agent.bounds import Bounds, bounds_for, violation
from agent.commands import CommandRunner
from agent.config import AgentConfig, core_document
from agent.core import AgentCore, StepOutput
from agent.doa_shell import RealSensor
from agent.feed import (
    LOCAL_BEARING,
    LOCAL_DROP,
    LOCAL_OWN_STATE,
    LOCAL_REJECT,
    LOCAL_STEP,
    LOCAL_STEP_OUT,
    feed,
    local_topic,
)
from agent.geo import LocalFrame
from agent.mission import to_document
from agent.mission_intake import MissionIntake
from agent.publish import step_messages
from agent.security import LOCAL_REFUSED, agent_security, command_id
from protocol.codec import encode
from protocol.inbox import Inbox, LivelinessEvent, Received, TransportChange
from protocol.keys import Keys
from protocol.log import LogWriter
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
from protocol.topics import LOCAL_CONFIG, LOCAL_LIVELINESS

log = logging.getLogger("pfleet.agent")

#: Most inbox items handled per loop turn (so a flood cannot starve the step).
_DRAIN_BATCH = 2000
#: Rejected payloads: at most one log line per (kind) per this many seconds ...
_REJECT_LOG_S = 5.0
#: ... and at most this many ``local/{id}/reject`` records per second.
_REJECT_RECORDS_PER_S = 5
#: distinct senders counted per link (``link.<sender>.ok|lost``); bounds the Health map
_LINK_SENDERS_MAX = 64


class RateLimiter:
    """At most one event per key per ``interval`` seconds; counts the suppressed ones."""

    def __init__(self, interval: float) -> None:
        self.interval = interval
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def allow(self, key: str, now: float) -> bool:
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self.suppressed[key] = self.suppressed.get(key, 0) + 1
            return False
        self._last[key] = now
        return True


class Counters:
    """Plain named counters (main thread only)."""

    def __init__(self) -> None:
        self._c: dict[str, int] = {}

    def inc(self, name: str, n: int = 1) -> None:
        self._c[name] = self._c.get(name, 0) + n

    def get(self, name: str) -> int:
        return self._c.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        return dict(self._c)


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


class AgentNode:
    """One vehicle process (agent or target). ``run()`` returns when ``stop`` is set."""

    def __init__(self, cfg: AgentConfig, stop: threading.Event) -> None:
        self.cfg = cfg
        self.id = cfg.vehicle.id
        self.role = cfg.vehicle.role
        self.stop = stop
        self.keys = Keys(cfg.prefix)
        self.frame: LocalFrame | None = None  # the applied mission's datum
        self.core = AgentCore(cfg)
        self.security = agent_security(cfg)
        self.bounds: Bounds | None = None  # the applied mission's (agent.bounds)
        self.counters = Counters()
        self.missions = MissionIntake(self.core, self._record, self._ack, self.counters.inc)
        self.inbox = Inbox(maxlen=10_000, keep_rejected=True)
        self.overruns = 0
        self._reject_log = RateLimiter(_REJECT_LOG_S)
        self._reject_records: list[float] = []
        self._pubs: dict[str, Any] = {}
        self._link_cmds: dict[str, tuple[bool, str]] = {}
        self._link_senders: set[str] = set()
        self._log: LogWriter | None = None
        self._mesh: Any = None
        self._vehicle: Any = None
        self._runner: CommandRunner | None = None
        self._sensor: RealSensor | None = None
        self._last_state: Any = None
        self.peers = PeerWatch(self.id, self.keys, lambda name, data, t_ns: self._record(
            local_topic(self.id, name), data, t_ns))

    # ------------------------------------------------------------------ plumbing
    def _record(self, topic: str, payload: Message | bytes | dict, t_ns: int,
                arrived_ns: int | None = None) -> None:
        """Log one record at ``t_ns`` (what the core got); a received message also keeps
        its arrival time (Zenoh callback) as the record's publish time."""
        if self._log is not None:
            self._log.write(topic, payload, log_time_ns=t_ns, publish_time_ns=arrived_ns)

    def _publish(self, key: str, msg: Message, t_ns: int, command: bool = False) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._mesh.publisher(key, command=command)
        data = encode(msg)
        try:
            pub.put(data)
            self.counters.inc(f"sent.{_kind_of(msg)}")
        except Exception as e:  # a publish failure is counted, never fatal
            self.counters.inc(f"send_failed.{_kind_of(msg)}")
            if self._reject_log.allow("publish", t_ns / 1e9):
                log.warning("publish on %s failed: %s", key, e)
        self._record(key, data, t_ns)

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
        if self._reject_log.allow(f"refused.{reason}", t_ns / 1e9):
            log.warning("refused %s on %s: %s", msg.TYPE, item.key, reason)
        self._ack(command_id(msg), False, f"refused: {reason}", t_ns, reason)
        return True

    # ------------------------------------------------------------------ inbox
    def _reject(self, item: Received, t_ns: int) -> None:
        info = self.keys.parse(item.key)
        kind = info.kind if info is not None else "unknown"
        now = t_ns / 1e9
        if self._reject_log.allow(kind, now):
            n = self._reject_log.suppressed.pop(kind, 0)
            more = f" (+{n} more since last report)" if n else ""
            log.warning("rejected %s on %.120s: %.200s%s", kind, item.key, item.error, more)
        self._reject_records = [x for x in self._reject_records if now - x < 1.0]
        if len(self._reject_records) < _REJECT_RECORDS_PER_S:
            self._reject_records.append(now)
            self._record(local_topic(self.id, LOCAL_REJECT), {
                "key": item.key[:256], "kind": kind, "error": (item.error or "")[:300],
                "size": len(item.payload)}, t_ns)

    def _handle(self, item: Received | LivelinessEvent | TransportChange) -> None:
        t_ns = time.time_ns()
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
        """The applied mission's datum becomes the frame of the vehicle link and commands."""
        ap = self.core.applied
        if ap is not None and self._vehicle is not None and self._runner is not None:
            self.frame = self._vehicle.frame = self._runner.frame = ap.frame
            self.bounds = bounds_for(ap.area, to_document(ap.mission))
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
            self.counters.inc("commands.duplicate")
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
            self._ack(cmd.command_id, ok, detail, time.time_ns())

    # ------------------------------------------------------------------ periodic work
    def _own_state_msg(self, t_ns: int) -> VehicleState | None:
        st = self._vehicle.state()
        if st is None:
            return None
        self._last_state = st
        return VehicleState(
            self.id, self.role, t_ns / 1e9, st.east, st.north, st.lat, st.lon, st.heading,
            st.vel_east, st.vel_north, int(st.fix_type), bool(st.stale),
            mode=str(st.mode)[:32], armed=bool(st.armed),
        )

    def _step(self, t_ns: int) -> None:
        t = t_ns / 1e9
        own = self._own_state_msg(t_ns)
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
        assert self._sensor is not None and self.core is not None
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
            if self._reject_log.allow(f"estimator.{r.filter}", t_ns / 1e9):
                log.warning("filter %s refused consensus from %s: %s", r.filter, r.sender,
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

    def _health(self, t_ns: int) -> None:
        c = self.counters.snapshot()
        for k, v in self.inbox.counters().items():
            c[f"inbox.{k}"] = v
        for k, v in self._vehicle.counters_snapshot().items():
            if isinstance(v, int) and v >= 0:
                c[f"mavlink.{k}"] = v
        if self._log is not None:
            c["log.records"] = self._log.count
        if self.cfg.is_agent:
            c["linkemu.queued"] = self.core.links.queued
        st = self._vehicle.state()
        age = None if st is None else max(0.0, time.monotonic() - st.position_time)
        filters = self.core.filter_health(t_ns / 1e9)
        sensor = {}
        if self._sensor is not None:
            c.update(self._sensor.counters())
            sensor = self._sensor.status(t_ns / 1e9)
        peer_counters, peers = self.peers.health(t_ns)
        c.update(peer_counters)
        msg = Health(self.id, self.role, t_ns / 1e9, c, self.overruns, age, filters,
                     sensor=sensor, peers=peers, insecure=self.security.insecure,
                     mission=describe(self.core.applied))
        self._publish(self.keys.health(self.id), msg, t_ns)

    # ------------------------------------------------------------------ main
    def _subscribe(self) -> None:
        k = self.keys
        for key in k.commands_for(self.id):
            self._mesh.subscribe(key, self.inbox)
        if self.cfg.is_agent:
            self._mesh.subscribe(k.state(), self.inbox)
            self._mesh.subscribe(k.particles(), self.inbox)
            self._mesh.subscribe(k.tiles(), self.inbox)

    def _open(self, stack: ExitStack) -> None:
        from protocol.mesh import Mesh

        cfg = self.cfg
        run_dir = Path(cfg.run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        meta = {"vehicle": self.id, "role": self.role, "seed": str(cfg.seed),
                "prefix": cfg.prefix, "config": repr(cfg)[:4000]}
        self._log = stack.enter_context(LogWriter(run_dir / f"{self.id}.mcap", metadata=meta))
        self._record(local_topic(self.id, LOCAL_CONFIG), core_document(cfg), time.time_ns())
        self._mesh = stack.enter_context(Mesh(self.security.zenoh_config(zenoh_spec(cfg)),
                                              self.keys))
        self._vehicle = vehicle_link(cfg, self.frame)
        self._vehicle.start(wait=False)
        stack.callback(self._vehicle.close)
        self._runner = CommandRunner(self._vehicle, self.frame)
        stack.callback(self._runner.close)
        self.missions.start(time.time_ns())
        self._use_frame()  # a target's cached mission applies at once
        if cfg.is_agent and cfg.sensor.kind in ("driver", "krakensdr", "net"):
            # the pose history is sized for the default 10 Hz step (a mission may differ)
            self._sensor = RealSensor(cfg.sensor)
            stack.callback(self._sensor.close)
        self._subscribe()
        self._mesh.watch_liveliness(self.keys.liveliness(), self.inbox)
        self._mesh.watch_transports(self.inbox)
        self._mesh.declare_token(self.keys.liveliness(self.id, self.role))

    def run(self) -> int:
        """Open everything, loop until ``stop`` is set, close everything (in reverse)."""
        with ExitStack() as stack:
            self._open(stack)
            log.info("%s %s up: prefix %s, log %s", self.role, self.id, self.cfg.prefix,
                     self._log.path if self._log else None)
            self._loop()
            log.info("%s %s stopping", self.role, self.id)
        return 0

    def _guarded(self, what: str, fn: Any, arg: Any) -> None:
        """Run one unit of work; an unexpected error is counted and logged, never fatal."""
        try:
            fn(arg)
        except Exception:
            self.counters.inc(f"errors.{what}")
            if self._reject_log.allow(f"error.{what}", time.monotonic()):
                log.exception("unexpected error in %s (counted as errors.%s)", what, what)

    def _rates_ns(self) -> tuple[int, int, int]:
        """Step, state and health periods of the applied mission (10, 5, 1 Hz before)."""
        ap = self.core.applied
        hz = (10.0, 5.0, 1.0) if ap is None else (
            ap.step_rate_hz, ap.state_rate_hz, ap.health_rate_hz)
        return tuple(int(round(1e9 / x)) for x in hz)  # type: ignore[return-value]

    def _loop(self) -> None:
        step_ns, state_ns, health_ns = self._rates_ns()
        now = time.time_ns()
        next_step, next_state, next_health = now, now, now + health_ns
        while not self.stop.is_set():
            step_ns, state_ns, health_ns = self._rates_ns()
            for item in self.inbox.drain(_DRAIN_BATCH):
                self._guarded("handle", self._handle, item)
            self._command_results()
            now = time.time_ns()
            if self.cfg.is_agent and now >= next_step:
                if now - next_step > step_ns:
                    self.overruns += 1
                    next_step = now
                self._guarded("step", self._step, now)
                next_step += step_ns
            now = time.time_ns()
            if now >= next_state:
                own = self._own_state_msg(now)
                if own is not None:
                    self._publish(self.keys.state(self.id), own, now)
                next_state = max(next_state + state_ns, now)
            if now >= next_health:
                self._health(now)
                next_health = max(next_health + health_ns, now)
            deadline = min(next_state, next_health)
            if self.cfg.is_agent:
                deadline = min(deadline, next_step)
            wait = (deadline - time.time_ns()) / 1e9
            if wait > 0:
                self.inbox.wait(min(wait, 0.1))
