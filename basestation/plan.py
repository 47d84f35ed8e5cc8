"""Plans -> vehicle commands (pure).

A vehicle's plan (:class:`agent.mission.PlanStep` list) compiles into a short list
of commands the vehicle process executes through its autopilot:

* :class:`FollowWaypoints`: consecutive movement steps (``goto``, ``waypoints``,
  ``back_and_forth``, ``loop``, ``orbit``) unrolled and merged into one waypoint list,
  each waypoint with its own speed and acceptance radius. Loops and back-and-forth legs
  are unrolled ``repeat`` times here, so the autopilot flies the whole list on its own
  and the fleet keeps going when the base station is gone.
* :class:`StationKeep`: hold a point within a radius, for ``duration`` seconds or
  (``None``) until the mission ends.

A plan without any step compiles to station keeping at the start position; a plan
that ends moving gets a final station keep at its last point (so a vehicle never
drifts off when its list runs out). The base station sends command ``k + 1`` when the
vehicle reports command ``k`` complete or, failing a report, when :func:`is_complete`
says so from the vehicle's position and the time since the command was acknowledged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from agent.mission import PlanStep, Point, Vehicle

#: radius of the station keep a plan ends with when its last step moves (m)
FINAL_HOLD_RADIUS = 3.0


@dataclass(frozen=True)
class Waypoint:
    """One point of a waypoint list (local metres), the speed to reach it at (m/s)."""

    east: float
    north: float
    speed: float
    accept_radius: float = 2.0


@dataclass(frozen=True)
class FollowWaypoints:
    """Drive through ``waypoints`` in order."""

    waypoints: tuple[Waypoint, ...]

    @property
    def end(self) -> Point:
        """Where the list ends."""
        w = self.waypoints[-1]
        return (w.east, w.north)


@dataclass(frozen=True)
class StationKeep:
    """Hold ``(east, north)`` within ``radius`` m for ``duration`` s (None: forever)."""

    east: float
    north: float
    radius: float
    duration: float | None = None


Command = FollowWaypoints | StationKeep


def orbit_points(step: PlanStep) -> list[Point]:
    """The waypoints of one lap of an orbit step, starting after ``start_deg``.

    ``segments`` points on the circle; the first is one segment past ``start_deg`` in
    the direction of travel, the last is at ``start_deg`` (a closed lap).
    """
    assert step.centre is not None
    sign = -1.0 if step.clockwise else 1.0
    a0 = math.radians(step.start_deg)
    cx, cy = step.centre
    out = []
    for k in range(1, step.segments + 1):
        a = a0 + sign * 2.0 * math.pi * k / step.segments
        out.append((cx + step.radius * math.cos(a), cy + step.radius * math.sin(a)))
    return out


def orbit_entry(step: PlanStep) -> Point:
    """The point on the circle at ``start_deg`` (where an orbit lap starts and ends)."""
    assert step.centre is not None
    a0 = math.radians(step.start_deg)
    return (
        step.centre[0] + step.radius * math.cos(a0),
        step.centre[1] + step.radius * math.sin(a0),
    )


def step_waypoints(step: PlanStep) -> list[Waypoint]:
    """Unroll one movement step into waypoints (``repeat`` included)."""
    acc = step.accept_radius
    if step.kind in ("goto", "waypoints"):
        return [Waypoint(p[0], p[1], s, acc) for p, s in zip(step.points, step.speeds, strict=True)]
    if step.kind == "back_and_forth":
        (a, b), (sa, sb) = step.points, step.speeds
        out = [Waypoint(a[0], a[1], sa, acc)]
        for _ in range(step.repeat):
            out += [Waypoint(b[0], b[1], sb, acc), Waypoint(a[0], a[1], sa, acc)]
        return out
    if step.kind == "loop":
        pts = list(zip(step.points, step.speeds, strict=True))
        out = [Waypoint(pts[0][0][0], pts[0][0][1], pts[0][1], acc)]
        for _ in range(step.repeat):
            for p, s in pts[1:] + pts[:1]:
                out.append(Waypoint(p[0], p[1], s, acc))
        return out
    if step.kind == "orbit":
        speed = step.speeds[0]
        e = orbit_entry(step)
        out = [Waypoint(e[0], e[1], speed, acc)]
        lap = orbit_points(step)
        for _ in range(step.repeat):
            out += [Waypoint(p[0], p[1], speed, acc) for p in lap]
        return out
    raise ValueError(f"not a movement step: {step.kind}")


def plan_commands(vehicle: Vehicle) -> list[Command]:
    """Compile a vehicle's plan into the commands its vehicle process executes."""
    cmds: list[Command] = []
    pending: list[Waypoint] = []
    here: Point = vehicle.start

    def flush() -> None:
        if pending:
            cmds.append(FollowWaypoints(tuple(pending)))
            pending.clear()

    for step in vehicle.plan:
        if step.kind == "station_keep":
            flush()
            at = step.points[0] if step.points else here
            cmds.append(StationKeep(at[0], at[1], step.radius, step.duration))
            here = at
            continue
        wps = step_waypoints(step)
        pending.extend(wps)
        here = (wps[-1].east, wps[-1].north)
    flush()
    if not cmds:
        return [StationKeep(vehicle.start[0], vehicle.start[1], FINAL_HOLD_RADIUS, None)]
    last = cmds[-1]
    if isinstance(last, FollowWaypoints):
        cmds.append(StationKeep(last.end[0], last.end[1], FINAL_HOLD_RADIUS, None))
    return cmds


def expected_duration(cmd: Command, start: Point) -> float | None:
    """Nominal time (s) to execute ``cmd`` from ``start``: path length / speed, or the hold.

    ``None`` for a station keep without end.
    """
    if isinstance(cmd, StationKeep):
        return cmd.duration
    t, here = 0.0, start
    for w in cmd.waypoints:
        t += math.dist(here, (w.east, w.north)) / w.speed
        here = (w.east, w.north)
    return t


def command_start(cmds: list[Command], index: int, vehicle_start: Point) -> Point:
    """Where the vehicle nominally is when command ``index`` begins."""
    here = vehicle_start
    for c in cmds[:index]:
        here = c.end if isinstance(c, FollowWaypoints) else (c.east, c.north)
    return here


def is_complete(
    cmd: Command,
    elapsed: float,
    position: Point | None,
    nominal: float | None,
    *,
    slack: float = 2.0,
) -> bool:
    """Whether the base station may move a vehicle on to its next command.

    A station keep with a duration is complete after it. A waypoint list is complete
    once the vehicle is within the final waypoint's acceptance radius (times 1.5) after
    at least 80 % of its nominal time (lists that end where they start, like loops, would
    otherwise look done at once), or in any case after ``slack`` x its nominal time.
    A station keep without duration never completes.
    """
    if isinstance(cmd, StationKeep):
        return cmd.duration is not None and elapsed >= cmd.duration
    nominal = nominal or 0.0
    if elapsed >= slack * nominal + 10.0:
        return True
    if position is None or elapsed < 0.8 * nominal:
        return False
    w = cmd.waypoints[-1]
    return math.dist(position, (w.east, w.north)) <= 1.5 * w.accept_radius


def position_at(cmds: list[Command], vehicle_start: Point, t: float) -> Point:
    """Nominal position at time ``t`` s after the first command (constant speed legs).

    Used to draw a mission and to check mission geometry in tests and docs; the real
    vehicles accelerate and turn, so they lag behind this a little.
    """
    here = vehicle_start
    for c in cmds:
        if isinstance(c, StationKeep):
            here = (c.east, c.north)
            if c.duration is None or t < c.duration:
                return here
            t -= c.duration
            continue
        for w in c.waypoints:
            target = (w.east, w.north)
            leg = math.dist(here, target) / w.speed
            if t < leg:
                f = t / leg
                return (here[0] + f * (target[0] - here[0]), here[1] + f * (target[1] - here[1]))
            t -= leg
            here = target
    return here


def resume(cmds: list[Command], vehicle_start: Point, t: float) -> tuple[int, Command, Point]:
    """What a vehicle should run ``t`` s into its plan (a restarted vehicle resumes there).

    ``(index, command, start)``: the command nominally running at ``t`` (constant speed
    legs, as :func:`position_at`), cut to what is left of it (a waypoint list from the
    leg being flown, a station keep with its remaining duration), and the nominal
    position it starts from.
    """
    here = vehicle_start
    for i, c in enumerate(cmds):
        if isinstance(c, StationKeep):
            if c.duration is None or t < c.duration:
                left = None if c.duration is None else c.duration - max(t, 0.0)
                return i, replace(c, duration=left), (c.east, c.north)
            t -= c.duration
            here = (c.east, c.north)
            continue
        for j, w in enumerate(c.waypoints):
            target = (w.east, w.north)
            leg = math.dist(here, target) / w.speed
            if t < leg:
                f = max(t, 0.0) / leg if leg > 0 else 0.0
                at = (here[0] + f * (target[0] - here[0]), here[1] + f * (target[1] - here[1]))
                return i, FollowWaypoints(c.waypoints[j:]), at
            t -= leg
            here = target
    return len(cmds) - 1, cmds[-1], here
