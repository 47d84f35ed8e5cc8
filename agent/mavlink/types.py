"""Value types of the vehicle link: :class:`VehicleState`, :class:`Waypoint`,
:class:`CommandOutcome` (and its :class:`Step`), and the link's exceptions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = [
    "CommandOutcome",
    "Step",
    "VehicleLinkError",
    "VehicleLinkTimeout",
    "VehicleState",
    "Waypoint",
]


class VehicleLinkError(RuntimeError):
    """The link cannot be used (cannot open the endpoint, closed, bad key file)."""


class VehicleLinkTimeout(VehicleLinkError, TimeoutError):
    """No autopilot heartbeat arrived in time; the message names the endpoint."""


@dataclass(frozen=True)
class VehicleState:
    """Latest known state of the vehicle (a snapshot: immutable).

    Positions are in the mission's local frame (:class:`agent.geo.LocalFrame`: east,
    north metres) and WGS-84; ``heading`` is compass (rad, clockwise from north, in
    [0, 2 pi)); velocities are over ground in m/s. ``*_time`` fields are
    ``time.monotonic()`` of reception on this machine, ``wall_time`` is ``time.time()``
    of the last position, ``time_boot_ms`` is the autopilot's own clock; ``reboots``
    counts the times that clock went back (autopilot reboots) since the link started.
    """

    sysid: int
    east: float
    north: float
    lat: float
    lon: float
    heading: float
    vel_east: float
    vel_north: float
    fix_type: int
    satellites: int
    armed: bool
    mode: str
    custom_mode: int
    mission_seq: int
    last_reached_seq: int
    time_boot_ms: int
    position_time: float
    heartbeat_time: float
    wall_time: float
    stale: bool
    #: autopilot reboots this link has seen (its ``time_boot_ms`` went back)
    reboots: int = 0

    @property
    def ground_speed(self) -> float:
        """Speed over ground, m/s."""
        return math.hypot(self.vel_east, self.vel_north)

    @property
    def has_fix(self) -> bool:
        """True with at least a 2-D GPS fix."""
        return self.fix_type >= 2

    @property
    def position(self) -> tuple[float, float]:
        """(east, north) metres."""
        return (self.east, self.north)


@dataclass(frozen=True)
class Waypoint:
    """A waypoint of :meth:`VehicleLink.follow_waypoints` in the local frame."""

    east: float
    north: float
    hold_s: float = 0.0
    accept_radius: float | None = None
    """None: the autopilot's WP_RADIUS."""


@dataclass(frozen=True)
class Step:
    """One MAVLink exchange inside a command (e.g. DO_SET_MODE -> COMMAND_ACK).

    ``result``: ``"accepted"``, ``"temporarily_rejected"``, ``"denied"``,
    ``"unsupported"``, ``"failed"``, ``"in_progress"``, ``"cancelled"``, ``"timeout"``
    (no answer after all retries), ``"sent"`` (a message that has no ACK), or a
    MAV_MISSION_RESULT name in lower case for mission uploads.
    """

    name: str
    result: str
    attempts: int = 1
    detail: str = ""

    @property
    def ok(self) -> bool:
        """Did this step succeed?"""
        return self.result in ("accepted", "sent")


@dataclass(frozen=True)
class CommandOutcome:
    """What happened to a vehicle command. Truthy when it succeeded.

    ``result`` is ``"accepted"`` when every step was, otherwise the failing step's result
    (``"timeout"``, ``"denied"``, ``"unsupported"``, ...) or ``"no_vehicle"`` /
    ``"invalid"`` when nothing was sent. ``detail`` is a human-readable sentence.
    """

    action: str
    ok: bool
    result: str
    detail: str
    elapsed_s: float
    steps: tuple[Step, ...] = field(default_factory=tuple)

    def __bool__(self) -> bool:
        return self.ok

    @property
    def attempts(self) -> int:
        """Total transmissions over all steps."""
        return sum(s.attempts for s in self.steps)
