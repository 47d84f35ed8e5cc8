"""Mission upload, ground side: COUNT -> REQUEST(_INT) -> ITEM_INT ... -> ACK, with
retransmission on silence and an overall deadline (never hangs).

ArduPilot convention: item 0 is home (the autopilot overwrites it); the mission is 1..N.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from agent.geo import LocalFrame
from agent.mavlink.common import mavlink
from agent.mavlink.types import Step, Waypoint


@dataclass(frozen=True)
class ItemSpec:
    """One MISSION_ITEM_INT to send."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    lat: float
    lon: float


def waypoint_items(frame: LocalFrame, home: tuple[float, float],
                   waypoints: Sequence[Waypoint], speed: float | None = None,
                   loiter: tuple[float, float, float | None] | None = None,
                   loop: bool = False) -> list[ItemSpec]:
    """Items [home, (change speed), waypoints..., (loiter-unlimited east, north, radius)];
    ``loop`` ends them with DO_JUMP to the first waypoint, repeated forever (-1)."""
    rel = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [ItemSpec(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL,
                      (0.0, 0.0, 0.0, 0.0), home[0], home[1])]
    if speed is not None:
        items.append(ItemSpec(mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_FRAME_MISSION,
                              (1.0, float(speed), -1.0, 0.0), 0.0, 0.0))
    first_waypoint = len(items)
    for w in waypoints:
        lat, lon = frame.to_latlon(w.east, w.north)
        items.append(ItemSpec(mavlink.MAV_CMD_NAV_WAYPOINT, rel,
                              (float(w.hold_s), float(w.accept_radius or 0.0), 0.0, 0.0),
                              float(lat), float(lon)))
    if loiter is not None:
        lat, lon = frame.to_latlon(loiter[0], loiter[1])
        items.append(ItemSpec(mavlink.MAV_CMD_NAV_LOITER_UNLIM, rel,
                              (0.0, 0.0, float(loiter[2] or 0.0), 0.0), float(lat), float(lon)))
    if loop:
        items.append(ItemSpec(mavlink.MAV_CMD_DO_JUMP, mavlink.MAV_FRAME_MISSION,
                              (float(first_waypoint), -1.0, 0.0, 0.0), 0.0, 0.0))
    return items


def upload(items: Sequence[ItemSpec], send: Callable[[str, int], None],
           inbox: queue.Queue, timeout_s: float = 1.0, retries: int = 3,
           deadline_s: float = 30.0) -> Step:
    """Upload ``items``; ``send("count", n)`` / ``send("item", seq)`` transmit, ``inbox``
    receives the vehicle's MISSION_REQUEST(_INT) and MISSION_ACK messages."""
    start = time.monotonic()
    send("count", len(items))
    attempts, last_sent, silent = 1, ("count", len(items)), 0
    while time.monotonic() - start < deadline_s:
        try:
            msg = inbox.get(timeout=timeout_s)
        except queue.Empty:
            silent += 1
            if silent > retries:
                return Step("mission_upload", "timeout", attempts,
                            f"no answer after {last_sent[0]} {last_sent[1]}")
            send(*last_sent)
            attempts += 1
            continue
        silent = 0
        mtype = msg.get_type()
        if mtype == "MISSION_ACK":
            if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
                continue
            name = _mission_result(int(msg.type))
            ok = msg.type == mavlink.MAV_MISSION_ACCEPTED
            return Step("mission_upload", "accepted" if ok else name, attempts,
                        f"{len(items) - 1} items" if ok else f"vehicle answered {name}")
        if mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(items):
                continue
            last_sent = ("item", int(msg.seq))
            send(*last_sent)
            attempts += 1
    return Step("mission_upload", "timeout", attempts, f"not done within {deadline_s} s")


def _mission_result(value: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(value)
    return (entry.name if entry else str(value)).lower()
