"""Pure kinematic model and autopilot of a small USV (no sockets, no clock).

This is the functional core of ``pfleet vehicle-sim``; ``pfleet generate`` can call it
directly to fly missions in simulated time. Everything is deterministic given the
parameters (including ``seed``) and the sequence of calls.

Frames follow :mod:`agent.geo`: positions are east/north metres in a
:class:`~agent.geo.LocalFrame`; ``heading`` is compass (rad, clockwise from north).

Model
-----
* The hull moves at ``speed`` (through the water, >= 0) along ``heading``; the water
  moves at ``(current_east, current_north)`` m/s, so ground velocity is the sum.
* Commanded speed is reached with at most ``max_accel`` (speeding up) and
  ``max_decel`` (slowing down) m/s^2; with the thrust off the hull slows at
  ``max_decel`` and then drifts with the current.
* Turn rate is ``heading_gain * heading_error`` clipped to ``max_turn_rate_deg``;
  the commanded speed is scaled by ``max(0, cos(heading_error))`` (the boat pivots
  towards a target behind it, like a twin-hull USV with differential thrust) and
  limited by ``sqrt(2 * max_decel * distance)`` so that it arrives without overshoot.
* GPS error (reported position only) is a first-order Gauss-Markov process with
  standard deviation ``gps_noise_m`` per axis and correlation time ``gps_noise_tau_s``
  (0 = white noise per step).

Autopilot (ArduPilot Rover in boat mode, the subset pfleet needs)
-----------------------------------------------------------------
* Modes MANUAL (no RC: thrust off), HOLD (thrust off, drifts), LOITER (station
  keeping at the position where it was entered), AUTO (mission), GUIDED (go to a
  target; loiters at the target on arrival and on entry, as ArduPilot boats do).
* Nothing moves under thrust while disarmed; missions and guided targets do not
  progress either.
* Station keeping: the boat drifts freely while inside ``loiter_return_frac * radius``
  and drives back towards the centre (at ``loiter_speed``) until it is within
  ``loiter_settle_frac * radius``: so the radius itself is a hard bound in still
  water and under currents well below ``loiter_speed``.
* Mission items: waypoints (acceptance radius, hold time), loiter-unlimited (station
  keeping at the item, forever), change-speed. At the end of the mission the mode
  becomes ``mission_done_mode`` (HOLD by default, like ArduPilot's MIS_DONE_BEHAVE=0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from agent.geo import LocalFrame, wrap_angle

__all__ = [
    "Event",
    "ItemKind",
    "MissionItem",
    "Mode",
    "Observation",
    "UsvParams",
    "UsvState",
    "Autopilot",
]


class Mode(IntEnum):
    """ArduPilot Rover custom modes (HEARTBEAT.custom_mode)."""

    MANUAL = 0
    HOLD = 4
    LOITER = 5
    AUTO = 10
    GUIDED = 15


class ItemKind(IntEnum):
    """Mission item kinds, numbered as their MAV_CMD."""

    WAYPOINT = 16  # MAV_CMD_NAV_WAYPOINT
    LOITER_UNLIM = 17  # MAV_CMD_NAV_LOITER_UNLIM
    CHANGE_SPEED = 178  # MAV_CMD_DO_CHANGE_SPEED
    JUMP = 177  # MAV_CMD_DO_JUMP


#: jumps taken in one step without reaching a navigation item (ArduPilot's
#: AP_Mission::get_next_cmd gives up after 64): a mission of jumps only stalls, not hangs
MAX_JUMPS_PER_STEP = 64


@dataclass(frozen=True)
class UsvParams:
    """Kinematic and autopilot parameters of one simulated USV (SI units)."""

    max_speed: float = 2.0
    """Hull speed limit through the water, m/s."""
    cruise_speed: float = 1.5
    """Default speed in GUIDED and AUTO (ArduPilot WP_SPEED), m/s."""
    max_accel: float = 0.5
    """Acceleration limit, m/s^2."""
    max_decel: float = 1.0
    """Deceleration limit (also the coasting deceleration with thrust off), m/s^2."""
    max_turn_rate_deg: float = 45.0
    """Turn-rate limit, deg/s."""
    heading_gain: float = 1.5
    """Proportional heading controller gain, (rad/s) per rad of heading error."""
    wp_radius: float = 2.0
    """Default waypoint acceptance radius (ArduPilot WP_RADIUS), m."""
    loiter_radius: float = 5.0
    """Default station-keeping radius (ArduPilot LOIT_RADIUS), m."""
    loiter_speed: float = 1.0
    """Speed used to drive back into the station-keeping circle, m/s."""
    loiter_return_frac: float = 0.8
    """Drive back once outside this fraction of the radius."""
    loiter_settle_frac: float = 0.25
    """Stop driving back once inside this fraction of the radius."""
    current_east: float = 0.0
    """Water current, east component, m/s."""
    current_north: float = 0.0
    """Water current, north component, m/s."""
    gps_noise_m: float = 0.0
    """Standard deviation of the reported position error per axis, m."""
    gps_noise_tau_s: float = 5.0
    """Correlation time of the GPS error, s (0 = white)."""
    gps_satellites: int = 12
    """Satellites reported in GPS_RAW_INT."""
    mission_done_mode: Mode = Mode.HOLD
    """Mode entered when the last mission item completes."""
    max_step_s: float = 0.05
    """Largest integration sub-step, s."""
    seed: int = 0
    """Seed of the GPS-noise generator."""

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_accel", "max_decel", "max_turn_rate_deg",
                     "heading_gain", "wp_radius", "loiter_radius", "loiter_speed",
                     "max_step_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("cruise_speed", "gps_noise_m", "gps_noise_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0 and finite, got {value!r}")
        if not (0 < self.loiter_settle_frac < self.loiter_return_frac <= 1.0):
            raise ValueError("need 0 < loiter_settle_frac < loiter_return_frac <= 1")
        if not (math.isfinite(self.current_east) and math.isfinite(self.current_north)):
            raise ValueError("current must be finite")


@dataclass
class UsvState:
    """True kinematic state (local frame)."""

    east: float
    north: float
    heading: float
    """Compass heading, rad, in [0, 2 pi)."""
    speed: float = 0.0
    """Speed through the water along the heading, m/s."""
    turn_rate: float = 0.0
    """rad/s, positive clockwise (compass sense)."""
    time_s: float = 0.0
    """Simulated time since start, s."""


@dataclass(frozen=True)
class MissionItem:
    """One mission item in the local frame (``pfleet generate`` builds these directly)."""

    kind: ItemKind
    east: float = 0.0
    north: float = 0.0
    hold_s: float = 0.0
    """WAYPOINT: time to stay at the waypoint after reaching it, s."""
    accept_radius: float | None = None
    """WAYPOINT/LOITER_UNLIM: reached when closer than this (None: ``wp_radius``)."""
    loiter_radius: float | None = None
    """LOITER_UNLIM: station-keeping radius (None: ``loiter_radius``)."""
    speed: float | None = None
    """CHANGE_SPEED: new cruise speed, m/s."""
    jump_to: int = 0
    """JUMP: index of the item to continue at (0 = the first item of the mission)."""
    repeat: int = -1
    """JUMP: times the jump is taken before the mission goes on past it; -1 = forever."""


@dataclass(frozen=True)
class Event:
    """Something the autopilot did on its own during :meth:`Autopilot.step`.

    kind: ``"current"`` (mission item ``index`` became current), ``"reached"`` (mission
    item ``index`` reached), ``"mission_done"``, ``"guided_reached"``, ``"mode"`` (mode
    changed to ``Mode(index)``).
    """

    kind: str
    index: int = 0
    time_s: float = 0.0


@dataclass(frozen=True)
class Observation:
    """What the autopilot reports (GPS error applied to the position)."""

    time_s: float
    lat: float
    lon: float
    east: float
    north: float
    heading: float
    """Compass, rad."""
    vel_east: float
    vel_north: float
    turn_rate: float
    fix_type: int
    satellites: int
    true_east: float
    true_north: float

    @property
    def ground_speed(self) -> float:
        """m/s over ground."""
        return math.hypot(self.vel_east, self.vel_north)

    @property
    def course(self) -> float:
        """Course over ground, compass rad in [0, 2 pi)."""
        return math.atan2(self.vel_east, self.vel_north) % (2 * math.pi)


@dataclass
class _Loiter:
    east: float
    north: float
    radius: float
    returning: bool = False


@dataclass
class _Mission:
    items: list[MissionItem] = field(default_factory=list)
    index: int = 0
    reached_at: float | None = None
    done: bool = False
    jumps: dict[int, int] = field(default_factory=dict)  # JUMP item index -> times taken


class Autopilot:
    """USV kinematics plus a Rover-like autopilot. Pure: advance it with :meth:`step`."""

    def __init__(self, params: UsvParams, frame: LocalFrame, east: float = 0.0,
                 north: float = 0.0, heading: float = 0.0) -> None:
        self.params = params
        self.frame = frame
        self.state = UsvState(float(east), float(north), float(heading) % (2 * math.pi))
        self.mode = Mode.HOLD
        self.armed = False
        self.cruise_speed = params.cruise_speed
        self.guided_target: tuple[float, float] | None = None
        self.mission = _Mission()
        self._loiter: _Loiter | None = None
        self._rng = np.random.default_rng(params.seed)
        self._gps_err = np.zeros(2)
        self._observed: tuple[tuple[float, ...], Observation] | None = None
        if params.gps_noise_m > 0:
            self._gps_err = self._rng.normal(0.0, params.gps_noise_m, 2)

    # ------------------------------------------------------------------ commands
    def arm(self, armed: bool = True) -> bool:
        """Arm or disarm; always succeeds (the simulator has no pre-arm failures)."""
        self.armed = bool(armed)
        return True

    def set_mode(self, mode: Mode | int) -> bool:
        """Switch mode; AUTO needs a loaded mission. Returns False if refused."""
        try:
            mode = Mode(int(mode))
        except ValueError:
            return False
        if mode == Mode.AUTO and not self.mission.items:
            return False
        if mode == self.mode:
            return True
        self.mode = mode
        self.guided_target = None
        self._loiter = None
        s = self.state
        if mode in (Mode.LOITER, Mode.GUIDED):
            self._loiter = _Loiter(s.east, s.north, self.params.loiter_radius)
        if mode == Mode.AUTO:
            m = self.mission
            if m.done or m.index >= len(m.items):
                m.index = 0
                m.jumps.clear()
            m.done = False
            m.reached_at = None
        return True

    def set_speed(self, speed: float) -> bool:
        """Set the cruise speed (GUIDED and AUTO), clipped to ``max_speed``."""
        if not (math.isfinite(speed) and speed > 0):
            return False
        self.cruise_speed = min(float(speed), self.params.max_speed)
        return True

    def goto(self, east: float, north: float) -> bool:
        """Drive to a local point; only in GUIDED (False otherwise, like ArduPilot)."""
        if self.mode != Mode.GUIDED or not (math.isfinite(east) and math.isfinite(north)):
            return False
        self.guided_target = (float(east), float(north))
        self._loiter = None
        return True

    def goto_latlon(self, lat: float, lon: float) -> bool:
        """:meth:`goto` with a WGS-84 position (deg)."""
        if not (math.isfinite(lat) and math.isfinite(lon)):
            return False
        e, n = self.frame.to_local(lat, lon)
        return self.goto(float(e), float(n))

    def loiter_at(self, east: float, north: float, radius: float | None = None) -> bool:
        """Enter LOITER with an explicit centre and radius (for callers without MAVLink)."""
        self.set_mode(Mode.LOITER)
        self._loiter = _Loiter(float(east), float(north), radius or self.params.loiter_radius)
        return True

    def load_mission(self, items: list[MissionItem]) -> None:
        """Replace the mission; the current item goes back to the first."""
        self.mission = _Mission(items=list(items))
        if self.mode == Mode.AUTO and not items:
            self.set_mode(Mode.HOLD)

    def start_mission(self, first: int = 0) -> bool:
        """Switch to AUTO and fly the mission from item ``first``."""
        if not self.mission.items or not 0 <= first < len(self.mission.items):
            return False
        self.set_mode(Mode.AUTO)
        self.mission.index, self.mission.done, self.mission.reached_at = first, False, None
        self.mission.jumps.clear()
        self._loiter = None
        return True

    def set_current(self, index: int) -> bool:
        """Make mission item ``index`` current."""
        if not 0 <= index < len(self.mission.items):
            return False
        self.mission.index, self.mission.done, self.mission.reached_at = index, False, None
        if self.mode == Mode.AUTO:
            self._loiter = None
        return True

    # ------------------------------------------------------------------ queries
    @property
    def current_center(self) -> tuple[float, float, float] | None:
        """(east, north, radius) of active station keeping, if any."""
        lo = self._loiter
        return None if lo is None else (lo.east, lo.north, lo.radius)

    def observe(self) -> Observation:
        """Reported state (does not change the model). Remembered for the state it was
        made from: a simulator sends several messages per tick from one observation, and
        the exact lat/lon inverse (``LocalFrame.to_latlon``) was most of its CPU."""
        s, p = self.state, self.params
        e, n = s.east + self._gps_err[0], s.north + self._gps_err[1]
        key = (s.time_s, e, n, s.heading, s.speed, s.turn_rate, id(self.frame))
        if self._observed is not None and self._observed[0] == key:
            return self._observed[1]
        lat, lon = self.frame.to_latlon(e, n)
        ve = s.speed * math.sin(s.heading) + p.current_east
        vn = s.speed * math.cos(s.heading) + p.current_north
        obs = Observation(
            time_s=s.time_s, lat=float(lat), lon=float(lon), east=float(e), north=float(n),
            heading=s.heading, vel_east=ve, vel_north=vn, turn_rate=s.turn_rate,
            fix_type=3, satellites=p.gps_satellites, true_east=s.east, true_north=s.north,
        )
        self._observed = (key, obs)
        return obs

    # ------------------------------------------------------------------ dynamics
    def step(self, dt: float) -> list[Event]:
        """Advance by ``dt`` seconds of simulated time; returns what happened."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        events: list[Event] = []
        n = max(1, math.ceil(dt / self.params.max_step_s))
        for _ in range(n):
            self._substep(dt / n, events)
        return events

    def _substep(self, dt: float, events: list[Event]) -> None:
        target, speed_limit = self._navigate(events)
        self._integrate(dt, target, speed_limit)
        self._update_gps(dt)

    def _navigate(self, events: list[Event]) -> tuple[tuple[float, float] | None, float]:
        """Decide the point to drive to and the speed to do it at (None: thrust off)."""
        if not self.armed or self.mode in (Mode.MANUAL, Mode.HOLD):
            return None, 0.0
        s, t = self.state, self.state.time_s
        if self.mode == Mode.GUIDED and self.guided_target is not None:
            te, tn = self.guided_target
            if math.hypot(te - s.east, tn - s.north) <= self.params.wp_radius:
                self.guided_target = None
                self._loiter = _Loiter(te, tn, self.params.loiter_radius)
                events.append(Event("guided_reached", 0, t))
            else:
                return (te, tn), self.cruise_speed
        if self.mode == Mode.AUTO:
            return self._navigate_mission(events)
        return self._station_keep()

    def _station_keep(self) -> tuple[tuple[float, float] | None, float]:
        lo = self._loiter
        if lo is None:
            return None, 0.0
        d = math.hypot(lo.east - self.state.east, lo.north - self.state.north)
        if d > self.params.loiter_return_frac * lo.radius:
            lo.returning = True
        elif d < self.params.loiter_settle_frac * lo.radius:
            lo.returning = False
        if lo.returning:
            return (lo.east, lo.north), min(self.params.loiter_speed, self.params.max_speed)
        return None, 0.0

    def _navigate_mission(self, events: list[Event]) -> tuple[tuple[float, float] | None, float]:
        m, p, s, t = self.mission, self.params, self.state, self.state.time_s
        jumps = 0
        while not m.done:
            if m.index >= len(m.items):
                m.done = True
                events.append(Event("mission_done", len(m.items) - 1, t))
                done_mode = p.mission_done_mode
                self.set_mode(done_mode)
                events.append(Event("mode", int(done_mode), t))
                return self._navigate(events) if done_mode != Mode.AUTO else (None, 0.0)
            item = m.items[m.index]
            if item.kind == ItemKind.CHANGE_SPEED:
                if item.speed is not None:
                    self.set_speed(item.speed)
                self._advance(events)
                continue
            if item.kind == ItemKind.JUMP:
                taken = m.jumps.get(m.index, 0)
                if item.repeat >= 0 and taken >= item.repeat:
                    self._advance(events)
                    continue
                jumps += 1
                if jumps > MAX_JUMPS_PER_STEP:
                    return None, 0.0  # jumps only, no item to drive to: stop where it is
                m.jumps[m.index] = taken + 1
                m.index, m.reached_at, self._loiter = item.jump_to, None, None
                events.append(Event("current", m.index, t))
                continue
            if m.reached_at is None:
                radius = item.accept_radius or p.wp_radius
                if math.hypot(item.east - s.east, item.north - s.north) > radius:
                    return (item.east, item.north), self.cruise_speed
                m.reached_at = t
                events.append(Event("reached", m.index, t))
                loiter_r = p.loiter_radius
                if item.kind == ItemKind.LOITER_UNLIM and item.loiter_radius:
                    loiter_r = item.loiter_radius
                elif item.kind == ItemKind.WAYPOINT:
                    loiter_r = max(radius, p.wp_radius)
                self._loiter = _Loiter(item.east, item.north, loiter_r)
            if item.kind == ItemKind.LOITER_UNLIM or t - m.reached_at < item.hold_s:
                return self._station_keep()
            self._advance(events)
        return None, 0.0

    def _advance(self, events: list[Event]) -> None:
        m = self.mission
        m.index += 1
        m.reached_at = None
        self._loiter = None
        if m.index < len(m.items):
            events.append(Event("current", m.index, self.state.time_s))

    def _integrate(self, dt: float, target: tuple[float, float] | None, speed: float) -> None:
        s, p = self.state, self.params
        max_rate = math.radians(p.max_turn_rate_deg)
        if target is None:
            cmd_speed, rate = 0.0, 0.0
        else:
            de, dn = target[0] - s.east, target[1] - s.north
            dist = math.hypot(de, dn)
            err = float(wrap_angle(math.atan2(de, dn) - s.heading))
            rate = max(-max_rate, min(max_rate, p.heading_gain * err))
            cmd_speed = min(speed, p.max_speed, math.sqrt(2.0 * p.max_decel * dist))
            cmd_speed *= max(0.0, math.cos(err))
        if cmd_speed > s.speed:
            s.speed = min(cmd_speed, s.speed + p.max_accel * dt)
        else:
            s.speed = max(cmd_speed, s.speed - p.max_decel * dt)
        s.turn_rate = rate
        s.heading = (s.heading + rate * dt) % (2 * math.pi)
        s.east += (s.speed * math.sin(s.heading) + p.current_east) * dt
        s.north += (s.speed * math.cos(s.heading) + p.current_north) * dt
        s.time_s += dt

    def _update_gps(self, dt: float) -> None:
        sigma = self.params.gps_noise_m
        if sigma <= 0:
            return
        tau = self.params.gps_noise_tau_s
        a = math.exp(-dt / tau) if tau > 0 else 0.0
        self._gps_err = a * self._gps_err + math.sqrt(1 - a * a) * self._rng.normal(0, sigma, 2)
