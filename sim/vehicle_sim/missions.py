"""Mission protocol, vehicle side: upload (COUNT/REQUEST_INT/ITEM_INT/ACK) and download.

ArduPilot convention: item 0 is home and is not flown; items 1..N are the mission.
Accepted commands: NAV_WAYPOINT (param1 hold s, param2 acceptance radius m),
NAV_LOITER_UNLIM (param3 radius m), DO_CHANGE_SPEED (param2 speed m/s), DO_JUMP (param1
the item's seq to continue at, 1..N; param2 the times to jump, -1 = forever).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from agent.geo import LocalFrame
from agent.mavlink.common import mavlink
from sim.usv import ItemKind, MissionItem

GLOBAL_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
#: retransmission of MISSION_REQUEST_INT while an upload stalls
REQUEST_RETRY_S = 0.5
REQUEST_RETRIES = 10


@dataclass(frozen=True)
class RawItem:
    """A mission item as MAVLink carries it (lat/lon in degE7)."""

    frame: int
    command: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass
class Upload:
    """An upload in progress."""

    count: int
    peer: tuple[int, int]
    items: list[RawItem] = field(default_factory=list)
    last_request: float = 0.0
    retries: int = 0


def validate(item: RawItem, count: int) -> int:
    """MAV_MISSION_RESULT for one item of an upload of ``count`` items (home included):
    MAV_MISSION_ACCEPTED if usable."""
    if item.command not in (int(k) for k in ItemKind):
        return mavlink.MAV_MISSION_UNSUPPORTED
    if item.command == ItemKind.CHANGE_SPEED:
        return mavlink.MAV_MISSION_ACCEPTED
    if item.command == ItemKind.JUMP:
        target, times = item.params[0], item.params[1]
        if not (float(target).is_integer() and 1 <= target < count):
            return mavlink.MAV_MISSION_INVALID_PARAM1
        if not (float(times).is_integer() and times >= -1):
            return mavlink.MAV_MISSION_INVALID_PARAM2
        return mavlink.MAV_MISSION_ACCEPTED
    if item.frame not in GLOBAL_FRAMES:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    lat, lon = item.x * 1e-7, item.y * 1e-7
    if not (-90 < lat < 90 and -180 <= lon <= 180) or (item.x == 0 and item.y == 0):
        return mavlink.MAV_MISSION_INVALID_PARAM5_X
    if not all(math.isfinite(p) for p in item.params):
        return mavlink.MAV_MISSION_INVALID
    return mavlink.MAV_MISSION_ACCEPTED


def to_mission(items: list[RawItem], frame: LocalFrame) -> list[MissionItem]:
    """Autopilot mission items from uploaded items 1..N (item 0 is home)."""
    out: list[MissionItem] = []
    for it in items[1:]:
        p1, p2, p3, _p4 = it.params
        if it.command == ItemKind.CHANGE_SPEED:
            out.append(MissionItem(ItemKind.CHANGE_SPEED, speed=p2 if p2 > 0 else None))
            continue
        if it.command == ItemKind.JUMP:  # seq 1 is the mission's item 0
            out.append(MissionItem(ItemKind.JUMP, jump_to=int(p1) - 1, repeat=int(p2)))
            continue
        e, n = frame.to_local(it.x * 1e-7, it.y * 1e-7)
        if it.command == ItemKind.WAYPOINT:
            out.append(MissionItem(ItemKind.WAYPOINT, float(e), float(n), hold_s=max(p1, 0.0),
                                   accept_radius=p2 if p2 > 0 else None))
        else:
            out.append(MissionItem(ItemKind.LOITER_UNLIM, float(e), float(n),
                                   loiter_radius=abs(p3) if p3 else None))
    return out


def from_message(msg) -> RawItem:
    """RawItem from MISSION_ITEM_INT or the older float MISSION_ITEM."""
    if msg.get_type() == "MISSION_ITEM":
        x, y = int(round(msg.x * 1e7)), int(round(msg.y * 1e7))
    else:
        x, y = int(msg.x), int(msg.y)
    return RawItem(int(msg.frame), int(msg.command),
                   (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)),
                   x, y, float(msg.z))


def home_item(lat: float, lon: float) -> RawItem:
    """Item 0 of every mission."""
    return RawItem(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0, 0.0),
                   int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0)


def now() -> float:
    """Monotonic wall clock (the shell's only clock)."""
    return time.monotonic()
