"""The agent's vehicle link: read state from and command one autopilot over MAVLink 2.

Works with ArduPilot Rover (boat) behind a serial line or mavlink-router, and with
``pfleet vehicle-sim``. Implementation in :mod:`agent.mavlink` (``link``, ``mission``,
``types``, ``common``); this module is the public entry point.

API (all methods thread-safe; commands are serialised, state reads never block on them)
---------------------------------------------------------------------------------------
``VehicleLink(endpoint, frame, sysid=None, *, compid=1, source_system=None,
source_component=191, baud=57600, signing_key_file=None, stream_hz=5.0,
stream_refresh_s=10.0, stale_after_s=2.0, command_timeout_s=1.0, command_retries=3,
auto_arm=True)``
    ``endpoint``: any pymavlink connection string (``udpin:127.0.0.1:14550``,
    ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``/dev/ttyUSB0`` with ``baud`` or
    ``/dev/ttyUSB0,921600``). ``frame``: the mission's :class:`agent.geo.LocalFrame`.
    ``sysid``: the autopilot's system id (None: lock onto the first autopilot heartbeat).
    ``source_system`` defaults to the vehicle's sysid (MAVLink's companion-computer
    convention; with ``sysid=None`` the autopilot's, taken at lock-on); we are component
    191 (MAV_COMP_ID_ONBOARD_COMPUTER) and send HEARTBEAT at 1 Hz as
    MAV_TYPE_ONBOARD_CONTROLLER.
``.start(timeout_s=10.0, wait=True) -> VehicleLink``
    Opens the endpoint, starts the I/O thread, waits for the autopilot's heartbeat;
    :class:`VehicleLinkTimeout` (a ``TimeoutError``) names the endpoint. ``wait=False``
    returns at once (then ``state()`` stays None until the vehicle is heard).
``.close()``; ``with VehicleLink(...) as link:`` starts and closes.
``.state() -> VehicleState | None``
    Latest snapshot (local east/north, lat/lon, compass heading rad, ground velocity,
    GPS fix type and satellites, armed, mode, mission seq, timestamps) or None before the
    first position; ``reboots`` counts autopilot reboots (its ``time_boot_ms`` went back
    by more than 1 s). ``stale`` is True when no heartbeat or no position arrived for
    ``stale_after_s``; it clears by itself when the vehicle comes back (stream rates are
    then re-requested at once; they are also re-sent every ``stream_refresh_s`` because
    other ground stations on the link overwrite them).
``.wait_state(timeout_s=5.0) -> VehicleState | None``: first non-stale state.
``.goto(point, speed=None) -> CommandOutcome``
    GUIDED (+ arm if ``auto_arm``) + DO_CHANGE_SPEED (if ``speed``) + DO_REPOSITION
    (COMMAND_INT); falls back to SET_POSITION_TARGET_GLOBAL_INT if DO_REPOSITION is
    unsupported. ``point`` is (east, north) metres.
``.station_keep(point, radius=None) -> CommandOutcome``
    Uploads [home, NAV_LOITER_UNLIM(point, radius)] and starts it (AUTO). Real
    ArduPilot Rover loiters within its LOIT_RADIUS parameter, the simulator honours
    ``radius``.
``.follow_waypoints(waypoints, speed=None, loop=False) -> CommandOutcome``
    ``waypoints``: :class:`Waypoint` (east, north, hold_s, accept_radius) or (east, north)
    tuples; uploaded as a mission (with DO_CHANGE_SPEED first if ``speed``, and a DO_JUMP
    back to the first waypoint, forever, if ``loop``) and started.
``.stop() -> CommandOutcome``: HOLD (thrust off). ``.set_mode(name)``, ``.arm(bool)``.
``.counters_snapshot() -> dict[str, int]``
    ``messages``, ``bad_data``, ``bad_crc``, ``bad_signature``, ``other_sysid``,
    ``other_component``, ``command_refused``, ``command_timeout``, ``link_lost``,
    ``link_recovered``, ``recv_error``, ...; each bad input also gives a log line on
    logger ``pfleet.vehicle_link``, at most one per kind every 5 s.

:class:`CommandOutcome` is truthy on success; ``result`` is ``"accepted"`` or the
failing step's result (``"timeout"``, ``"denied"``, ``"failed"``, ``"unsupported"``,
``"temporarily_rejected"``, a mission result such as ``"mav_mission_unsupported"``,
``"no_vehicle"``, ``"invalid"``), ``detail`` says what happened, ``steps`` lists every
exchange with its attempts. Every command sends COMMAND_LONG/INT, waits
``command_timeout_s`` for the COMMAND_ACK, and retries ``command_retries`` times; a
command can never block longer than its retries allow.

Signing: ``signing_key_file`` holds 32 raw bytes, 64 hex digits or a passphrase (SHA-256,
as MAVProxy). Outgoing messages are then signed and unsigned or wrongly signed incoming
ones rejected (counted as ``bad_signature``).
"""

from agent.mavlink.link import VehicleLink
from agent.mavlink.types import (
    CommandOutcome,
    Step,
    VehicleLinkError,
    VehicleLinkTimeout,
    VehicleState,
    Waypoint,
)

__all__ = [
    "CommandOutcome",
    "Step",
    "VehicleLink",
    "VehicleLinkError",
    "VehicleLinkTimeout",
    "VehicleState",
    "Waypoint",
]
