"""Reliable commands: re-send until acknowledged, re-send on restart (pure, no I/O, no clock).

:class:`Outbox` holds the commands in flight, one entry per (recipient, command id):
it returns what is due to be (re)published at time ``now`` and retires entries as
:class:`protocol.CommandAck` messages arrive. :class:`CommandTracker` is the base
station's command logic on top of it:

* every vehicle gets the mission (a :class:`protocol.Mission` with the fleet's document);
* the **mission clock** starts when every listed vehicle has acknowledged the mission,
  or ``start_timeout_s`` (default :data:`START_TIMEOUT_S`) after ``t0``, whichever comes
  first (:meth:`CommandTracker.clock_note` says which); from then on every vehicle gets
  its plan's commands in order (:mod:`basestation.plan`), the next one once the current
  one is acknowledged and complete, and the dropout schedule runs on that clock;
* an unacknowledged entry is re-sent every ``resend_s`` (a refused one, ``ok = false``,
  every ``retry_s``: the autopilot may not be ready yet);
* a vehicle whose liveliness token (re)appears (a process started late or restarted)
  has its current mission and command re-sent at once, acknowledged or not; a
  restarted one resumes its plan where the mission clock is (:func:`basestation.plan.
  resume`: the command nominally running now, cut to what is left of it), not from the
  start of the command it was on; so does a vehicle whose VehicleState reports one
  more autopilot reboot (``autopilot_reboots``: its node kept running, its autopilot came
  back disarmed in HOLD; docs/faults.md);
* link commands (dropout on schedule or on demand) go to every agent they concern, and
  a re-send carries the *remaining* duration, so a late receiver does not extend the
  window; they expire at the end of their window.

Times are seconds on the caller's clock.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from agent.geo import LocalFrame
from agent.mission import Mission, to_document
from basestation.plan import (
    Command,
    FollowWaypoints,
    StationKeep,
    command_start,
    expected_duration,
    is_complete,
    plan_commands,
    resume,
)
from protocol import CommandAck, Keys, LinkCommand, Message, VehicleCommand
from protocol import Mission as MissionMsg
from protocol.linkspec import LinkSpec

RESEND_S = 1.0
RETRY_S = 2.0
#: the mission clock starts at the latest this long after the base station (s)
START_TIMEOUT_S = 30.0


@dataclass
class Entry:
    """One command in flight to one recipient."""

    recipient: str
    command_id: str
    key: str
    build: Callable[[float], Message]  # the message to (re)send at time ``now``
    label: str  # short text for the live view
    expires: float | None = None  # stop sending after this time (caller's clock)
    sends: int = 0
    last_sent: float | None = None
    acked: bool = False
    ok: bool | None = None
    detail: str = ""
    acked_at: float | None = None
    aliases: tuple[str, ...] = ()  # other ack ids accepted (a Mission has no command id)
    expired: bool = False
    not_before: float | None = None  # first send not before this time


@dataclass
class Outbox:
    """Commands in flight; ``due(now)`` gives what to publish, ``ack`` retires entries."""

    resend_s: float = RESEND_S
    retry_s: float = RETRY_S
    entries: dict[tuple[str, str], Entry] = field(default_factory=dict)
    log: list[str] = field(default_factory=list)  # human-readable events (acks, refusals)

    def put(self, entry: Entry) -> None:
        """Queue ``entry`` (replaces one with the same recipient and id)."""
        self.entries[(entry.recipient, entry.command_id)] = entry

    def drop(self, recipient: str, command_id: str) -> None:
        """Forget an entry (superseded)."""
        self.entries.pop((recipient, command_id), None)

    def due(self, now: float) -> list[tuple[str, Message]]:
        """``(key, message)`` pairs to publish now; marks them sent."""
        out: list[tuple[str, Message]] = []
        for e in list(self.entries.values()):
            if e.expires is not None and now >= e.expires:
                e.expired = True  # kept (its ack state is still of interest), never re-sent
                continue
            if e.acked and e.ok:
                continue
            if e.not_before is not None and now < e.not_before:
                continue
            wait = self.retry_s if e.ok is False else self.resend_s
            if e.last_sent is None or now - e.last_sent >= wait:
                out.append((e.key, e.build(now)))
                e.sends += 1
                e.last_sent = now
        return out

    def ack(self, ack: CommandAck, now: float) -> Entry | None:
        """Apply an acknowledgement; returns the entry it matched (None: unknown)."""
        e = self.entries.get((ack.sender, ack.command_id))
        if e is None:
            e = next(
                (
                    x
                    for x in self.entries.values()
                    if x.recipient == ack.sender and ack.command_id in x.aliases
                ),
                None,
            )
        if e is None:
            return None
        if ack.ok and not e.acked:
            self.log.append(f"{ack.sender} acked {e.label}")
        elif not ack.ok and e.ok is not False:
            self.log.append(f"{ack.sender} refused {e.label}: {ack.detail}")
        e.acked, e.ok, e.detail = ack.ok, ack.ok, ack.detail
        e.acked_at = now if ack.ok else None
        return e

    def reset(self, recipient: str) -> int:
        """Mark every live entry of ``recipient`` unacknowledged (it restarted); count."""
        n = 0
        for e in self.entries.values():
            if e.recipient == recipient and not e.expired:
                e.acked, e.ok, e.last_sent, e.acked_at = False, None, None, None
                n += 1
        return n

    def pending(self, recipient: str) -> list[Entry]:
        """Entries of ``recipient`` not yet acknowledged with ok."""
        return [e for e in self.entries.values()
                if e.recipient == recipient and not e.ok and not e.expired]

    def pending_any(self) -> bool:
        """Whether any live entry still waits for a positive ack."""
        return any(not e.ok and not e.expired for e in self.entries.values())


def vehicle_command(cmd: Command, command_id: str, vehicle: str,
                    frame: LocalFrame) -> VehicleCommand:
    """A plan command as the wire's :class:`protocol.VehicleCommand`.

    Positions travel as latitude/longitude (the plan's local metres converted with the
    mission's datum, ``frame``): one frame on the wire, so a vehicle whose own datum
    differs still goes to the right place. Waypoint lists carry ``speed`` (the first
    leg's) plus ``speeds`` and ``accept_radius`` as extra params (one per point), for
    vehicle links that honour per-leg speeds.
    """
    if isinstance(cmd, FollowWaypoints):
        w = cmd.waypoints
        lat, lon = frame.to_latlon([p.east for p in w], [p.north for p in w])
        params: dict[str, Any] = {
            "points": [[float(a), float(b)] for a, b in zip(lat, lon, strict=True)],
            "frame": "global",
            "speed": w[0].speed,
            "speeds": [p.speed for p in w],
            "accept_radius": w[-1].accept_radius,
        }
        return VehicleCommand(command_id, vehicle, "waypoints", params)
    la, lo = frame.to_latlon(cmd.east, cmd.north)
    params = {"lat": float(la), "lon": float(lo), "radius": cmd.radius}
    if cmd.duration is not None:
        params["duration"] = cmd.duration
    return VehicleCommand(command_id, vehicle, "station_keep", params)


def _label(cmd: Command, index: int, total: int) -> str:
    if isinstance(cmd, StationKeep):
        what = f"hold r{cmd.radius:g}"
    else:
        what = f"wpts x{len(cmd.waypoints)}"
    return f"{index + 1}/{total} {what}"


def receivers(links: tuple[str, ...] | list[str], agents: list[str]) -> list[str]:
    """The agents whose receive-side emulator a link spec concerns."""
    if "*" in links:
        return list(agents)
    return [a for a in agents if any(x.split(">")[1] == a for x in links)]


def _overlaps(a: list[str] | tuple[str, ...], b: list[str] | tuple[str, ...]) -> bool:
    """Whether two ``links`` lists share a directed link ("*" shares every one)."""
    return "*" in a or "*" in b or bool(set(a) & set(b))


@dataclass
class VehicleProgress:
    """Where one vehicle is in its plan."""

    commands: list[Command]
    index: int = 0
    command_id: str = ""
    started: float | None = None  # when the current command was acked
    position: tuple[float, float] | None = None
    done: bool = False  # all commands sent; the last one holds forever
    current: Command | None = None  # what runs instead of commands[index] (a resumed rest)
    current_from: tuple[float, float] | None = None  # where ``current`` nominally starts
    operator: str = ""  # id of an operator's command that suspends the plan ("" = none)


class CommandTracker:
    """The base station's command logic (see module docstring)."""

    def __init__(
        self,
        mission: Mission,
        t0: float,
        *,
        run_tag: str = "r0",
        resend_s: float = RESEND_S,
        retry_s: float = RETRY_S,
        version: int | None = None,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> None:
        self.mission = mission
        self.start_timeout_s = float(start_timeout_s)
        self.started: float | None = None  # when the mission clock started
        self.start_reason = ""
        self.keys = Keys(mission.prefix)
        self.frame = mission.frame
        self.t0 = t0
        self.tag = run_tag
        self.outbox = Outbox(resend_s, retry_s)
        self.version = max(1, int(t0)) if version is None else version
        self.document = to_document(mission)
        self.progress = {v.id: VehicleProgress(plan_commands(v)) for v in mission.vehicles}
        self._nominal: dict[tuple[str, str], float | None] = {}  # (vehicle, command id)
        self.alive: dict[str, bool] = {}
        self._reboots: dict[str, int] = {}  # vehicle -> autopilot reboots last reported
        self.refusals: dict[str, str] = {}  # vehicle -> last refusal of its current command
        self._seq = itertools.count(1)
        self._scheduled = list(mission.dropouts)
        self._windows: list[tuple[float, float, dict[str, Any], str]] = []
        for v in mission.vehicles:
            self._send_mission(v.id)

    # ---------------------------------------------------------------- helpers
    def mission_time(self, now: float) -> float:
        """Seconds on the mission clock (0 until it starts)."""
        return 0.0 if self.started is None else now - self.started

    def _maybe_start(self, now: float) -> None:
        """Start the mission clock once every vehicle acked the mission, or on timeout."""
        if self.started is not None:
            return
        waiting = [v.id for v in self.mission.vehicles if not self.mission_acked(v.id)]
        if not waiting:
            reason = "every vehicle acknowledged the mission"
        elif now - self.t0 >= self.start_timeout_s:
            reason = (f"timeout after {self.start_timeout_s:g} s, no mission ack from "
                      f"{', '.join(waiting)}")
            now = self.t0 + self.start_timeout_s  # the clock starts at the timeout
        else:
            return
        self.started, self.start_reason = now, reason
        self.outbox.log.append(f"mission clock started: {reason}")
        for v in self.mission.vehicles:
            self._start_command(v.id, 0)

    def clock_note(self, now: float) -> str:
        """How the mission clock started, or what it waits for (the view shows it)."""
        if self.started is not None:
            return "" if self.start_reason.startswith("every") else f"clock: {self.start_reason}"
        waiting = [v.id for v in self.mission.vehicles if not self.mission_acked(v.id)]
        left = max(0.0, self.start_timeout_s - (now - self.t0))
        return f"clock waits for mission acks from {', '.join(waiting)} (at most {left:.0f} s)"

    def _cid(self, kind: str, who: str) -> str:
        return f"{self.tag}.{kind}.{who}.{next(self._seq)}"

    def _send_mission(self, vid: str) -> None:
        cid = self._mission_cid(vid)
        msg = MissionMsg(self.mission.name, self.version, self.document)
        # acks of a Mission name it by mission_id (optionally with the version)
        mid = self.mission.name
        aliases = (mid, f"{mid}.v{self.version}", f"{mid}-v{self.version}", f"{mid}.{self.version}")
        self.outbox.put(
            Entry(
                vid,
                cid,
                self.keys.mission(vid),
                lambda _now, m=msg: m,
                f"mission v{self.version}",
                aliases=aliases,
            )
        )

    def _mission_cid(self, vid: str) -> str:
        return f"{self.tag}.mission.{vid}.v{self.version}"

    def _start_command(self, vid: str, index: int, not_before: float | None = None,
                       cmd: Command | None = None, start: tuple[float, float] | None = None
                       ) -> None:
        p = self.progress[vid]
        if p.command_id:
            self.outbox.drop(vid, p.command_id)
        p.current, p.current_from = cmd, start
        cmd = cmd or p.commands[index]
        p.index, p.started = index, None
        p.command_id = self._cid("cmd", vid)
        vc = vehicle_command(cmd, p.command_id, vid, self.frame)
        self.outbox.put(
            Entry(
                vid,
                p.command_id,
                self.keys.vehicle_command(vid),
                lambda _now, m=vc: m,
                _label(cmd, index, len(p.commands)),
                not_before=not_before,
            )
        )

    # ---------------------------------------------------------------- inputs
    def on_ack(self, ack: CommandAck, now: float) -> None:
        """A CommandAck heard on the mesh."""
        e = self.outbox.ack(ack, now)
        if e is None:
            return
        p = self.progress.get(ack.sender)
        if not ack.ok:
            if p is not None and ack.command_id == p.command_id:
                # vehicle processes remember a command id's outcome: a refused command is
                # retried as a fresh command (new id) after retry_s
                self.refusals[ack.sender] = ack.detail
                self._start_command(ack.sender, p.index, not_before=now + self.outbox.retry_s,
                                    cmd=p.current, start=p.current_from)
            return
        if p is not None and ack.command_id == p.command_id and p.started is None:
            p.started = now
            self.refusals.pop(ack.sender, None)

    def on_state(self, vehicle: str, east: float, north: float) -> None:
        """A vehicle's position in the mission frame (its VehicleState's lat/lon converted
        with the mission datum: :meth:`on_state_latlon`)."""
        if vehicle in self.progress:
            self.progress[vehicle].position = (east, north)

    def on_state_latlon(self, vehicle: str, lat: float, lon: float) -> None:
        """A vehicle's WGS-84 position (its own east/north may be in another frame)."""
        e, n = self.frame.to_local(lat, lon)
        self.on_state(vehicle, float(e), float(n))

    def on_alive(self, vehicle: str, alive: bool, now: float) -> None:
        """A liveliness token appeared (``alive``) or vanished."""
        was = self.alive.get(vehicle)
        self.alive[vehicle] = alive
        if alive and was is False and vehicle in self.progress:
            self._reboots.pop(vehicle, None)  # a new process counts from 0 again
            self._restarted(vehicle, now)
        if alive and vehicle in self.progress:
            self._send_pending_now(vehicle)

    def on_autopilot_reboots(self, vehicle: str, reboots: int, now: float) -> None:
        """A vehicle's count of autopilot reboots (its VehicleState): when it grows, the
        autopilot came back disarmed in HOLD with its node still running, and is sent its
        mission and current command again, as after a restart of the node."""
        last = self._reboots.get(vehicle)
        self._reboots[vehicle] = reboots
        if last is not None and reboots > last and vehicle in self.progress:
            self.outbox.log.append(f"{vehicle}: autopilot rebooted: mission and current "
                                   "command sent again")
            self._restarted(vehicle, now)
            self._send_pending_now(vehicle)

    def _restarted(self, vehicle: str, now: float) -> None:
        """Mission + current command again, resumed where the mission clock is."""
        self.outbox.reset(vehicle)
        if self.started is not None:
            v = self.mission.vehicle(vehicle)
            p = self.progress[vehicle]
            i, cmd, start = resume(p.commands, v.start, self.mission_time(now))
            if (i, cmd) != (p.index, p.current or p.commands[p.index]):
                self._start_command(vehicle, i, cmd=cmd, start=start)

    def _send_pending_now(self, vehicle: str) -> None:
        for e in self.outbox.pending(vehicle):
            e.last_sent = None  # send now rather than at the next resend slot

    def inject(self, spec: dict[str, Any], now: float, source: str = "operator") -> list[str]:
        """Apply a link spec now (validated dict of conventions.md); the command ids sent."""
        spec = dict(spec)
        duration = spec.get("duration")
        end = now + duration if duration is not None else None
        agents = [v.id for v in self.mission.agents]
        ids = []
        base_cid = self._cid("link", source)
        for a in receivers(spec["links"], agents):
            cid = f"{base_cid}.{a}"

            def build(t: float, s=spec, end=end, cid=cid) -> LinkCommand:
                remaining = None if end is None else max(end - t, 0.001)
                return LinkCommand(cid, {**s, "start": 0.0, "duration": remaining})

            self.outbox.put(
                Entry(
                    a,
                    cid,
                    self.keys.link_command(a),
                    build,
                    f"link {spec['model']} {','.join(spec['links'])}",
                    expires=end,
                )
            )
            ids.append(cid)
        self._windows.append((now, end if end is not None else float("inf"), spec, source))
        return ids

    def clear(self, links: list[str], now: float, source: str = "operator") -> list[str]:
        """Remove every link rule on ``links`` now (a ``clear`` LinkCommand, acked).

        Pending applies to the same receivers stop being re-sent, and the windows they
        cover end now. Returns the command ids sent.
        """
        agents = [v.id for v in self.mission.agents]
        targets = receivers(links, agents)
        for e in self.outbox.entries.values():
            if e.key.endswith("/cmd/link") and e.recipient in targets and not e.expired:
                e.expired = True
        self._windows = [(a, min(b, now) if _overlaps(links, w["links"]) else b, w, src)
                         for a, b, w, src in self._windows]
        base_cid = self._cid("clear", source)
        spec = {"links": list(links), "model": "dropout"}
        ids = []
        for a in targets:
            cid = f"{base_cid}.{a}"
            msg = LinkCommand(cid, spec, "clear")
            self.outbox.put(Entry(a, cid, self.keys.link_command(a), lambda _t, m=msg: m,
                                  f"clear links {','.join(links)}", expires=now + 30.0))
            ids.append(cid)
        return ids

    def operator(self, vid: str, kind: str, params: dict[str, Any]) -> str:
        """Send an operator's vehicle command; it suspends ``vid``'s plan until :meth:`resume`.

        Raises KeyError for an unknown vehicle, MessageError for a bad command.
        """
        p = self.progress[vid]
        cid = self._cid("op", vid)
        vc = VehicleCommand(cid, vid, kind, params)
        if p.command_id:
            self.outbox.drop(vid, p.command_id)  # the plan's command must not win a re-send
        if p.operator:
            self.outbox.drop(vid, p.operator)
        p.operator = cid
        self.outbox.put(Entry(vid, cid, self.keys.vehicle_command(vid), lambda _t, m=vc: m,
                              f"operator {kind}"))
        return cid

    def resume(self, vid: str) -> str:
        """End an operator's suspension: the plan's current command again (new id)."""
        p = self.progress[vid]
        if p.operator:
            self.outbox.drop(vid, p.operator)
        p.operator = ""
        if self.started is not None:  # before the clock: its start sends the plan
            self._start_command(vid, p.index, cmd=p.current, start=p.current_from)
        return p.command_id

    def tick(self, now: float) -> list[tuple[str, Message]]:
        """Start the clock when due, advance plans and the schedule; what to publish now."""
        self._maybe_start(now)
        if self.started is None:
            return self.outbox.due(now)
        t = self.mission_time(now)
        while self._scheduled and self._scheduled[0].start <= t:
            spec: LinkSpec = self._scheduled.pop(0)
            late = t - spec.start
            if late < spec.duration:
                left = replace(spec, start=0.0, duration=spec.duration - late)
                self.inject(left.to_dict(), now, "schedule")
        for v in self.mission.vehicles:
            p = self.progress[v.id]
            if p.operator or p.started is None or p.index >= len(p.commands) - 1:
                continue
            cmd = p.current or p.commands[p.index]
            key = (v.id, p.command_id)  # constant per command: a long plan is walked once
            if key not in self._nominal:
                start = p.current_from or command_start(p.commands, p.index, v.start)
                self._nominal[key] = expected_duration(cmd, start)
            nominal = self._nominal[key]
            if is_complete(cmd, now - p.started, p.position, nominal):
                self._start_command(v.id, p.index + 1)
        return self.outbox.due(now)

    # ---------------------------------------------------------------- views
    def active_windows(self, now: float) -> list[tuple[float, float, dict[str, Any], str]]:
        """Link-loss windows in force at ``now``: (start, end, spec, source)."""
        return [w for w in self._windows if w[0] <= now < w[1]]

    def windows(self) -> list[tuple[float, float, dict[str, Any], str]]:
        """Every link-loss window started so far (caller's clock)."""
        return list(self._windows)

    def mission_acked(self, vid: str) -> bool:
        """Whether ``vid`` acknowledged the current mission version."""
        e = self.outbox.entries.get((vid, self._mission_cid(vid)))
        return e is not None and bool(e.ok)

    def status(self, vid: str) -> str:
        """One short text: the vehicle's command and whether it is acknowledged."""
        p = self.progress[vid]
        if self.started is None and not p.operator:
            return "mission ok, waiting for the clock" if self.mission_acked(vid) else \
                "waiting for the mission ack"
        label = _label(p.current or p.commands[p.index], p.index, len(p.commands))
        if p.operator:
            e = self.outbox.entries.get((vid, p.operator))
            label = e.label if e is not None else "operator"
            if e is not None and e.ok is False:
                return f"{label} REFUSED: {e.detail}"[:60]
            return f"{label} {'ok' if e is None or e.ok else f'sent x{e.sends}'} (plan paused)"
        e = self.outbox.entries.get((vid, p.command_id))
        if e is None or e.ok:
            return f"{label} ok"
        if vid in self.refusals:
            return f"{label} REFUSED, retrying: {self.refusals[vid]}"[:60]
        return f"{label} sent x{e.sends}"
