"""Vehicle commands from the mesh, executed on the autopilot in one worker thread.

The base station re-sends a command until it is acknowledged, so commands are
de-duplicated by ``command_id``: a command runs once; a repeat while it runs is
ignored (the ack follows when it finishes); a repeat after it finished gets the same
acknowledgement again. Vehicle-link calls may take seconds (MAVLink retries), so they
never run on the main loop: :meth:`CommandRunner.submit` queues, the worker executes
and puts ``(command, ok, detail)`` on ``results`` for the main loop to acknowledge.
The backlog is bounded (``MAX_BACKLOG``: one more is refused at once) and a command
that waited longer than ``EXPIRE_S`` is refused as expired instead of run late.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import OrderedDict
from typing import Any

from agent.geo import LocalFrame
from protocol.messages import VehicleCommand

#: finished command ids remembered for re-acknowledgement
_REMEMBER = 512
#: commands waiting at most; one more is refused at once ("backlog full")
MAX_BACKLOG = 32
#: a command that waited longer than this is not executed ("expired"): the vehicle
#: must not run a stale goto minutes late
EXPIRE_S = 30.0


def _point(frame: LocalFrame, p: dict[str, Any]) -> tuple[float, float] | None:
    if "east" in p and "north" in p:
        return float(p["east"]), float(p["north"])
    if "lat" in p and "lon" in p:
        e, n = frame.to_local(float(p["lat"]), float(p["lon"]))
        return float(e), float(n)
    return None


def execute(link: Any, frame: LocalFrame, cmd: VehicleCommand) -> tuple[bool, str]:
    """Run one command on a :class:`agent.vehicle_link.VehicleLink`; (ok, detail)."""
    from agent.vehicle_link import Waypoint

    p = cmd.params
    speed = float(p["speed"]) if "speed" in p else None
    if cmd.kind == "goto":
        out = link.goto(_point(frame, p), speed=speed)
    elif cmd.kind == "station_keep":
        point = _point(frame, p)
        if point is None:
            st = link.state()
            if st is None:
                return False, "station_keep without a point and no vehicle position yet"
            point = (st.east, st.north)
        radius = float(p["radius"]) if "radius" in p else None
        out = link.station_keep(point, radius=radius)
    elif cmd.kind == "waypoints":
        radius = float(p["accept_radius"]) if "accept_radius" in p else None
        pts = []
        for q in p["points"]:
            if p.get("frame", "local") == "global":
                e, n = frame.to_local(float(q[0]), float(q[1]))
                pts.append(Waypoint(float(e), float(n), accept_radius=radius))
            else:
                pts.append(Waypoint(float(q[0]), float(q[1]), accept_radius=radius))
        out = link.follow_waypoints(pts, speed=speed, loop=bool(p.get("loop", False)))
    elif cmd.kind == "stop":
        out = link.stop()
    elif cmd.kind == "mode":
        out = link.set_mode(str(p["mode"]))
    elif cmd.kind == "arm":
        out = link.arm(bool(p["arm"]))
    else:  # the protocol admits only COMMAND_KINDS
        return False, f"unsupported command kind {cmd.kind!r}"
    return bool(out), f"{out.result}: {out.detail}"[:500]


class CommandRunner:
    """One worker thread executing vehicle commands in arrival order."""

    def __init__(self, link: Any, frame: LocalFrame) -> None:
        self._link = link
        self.frame = frame  # the applied mission's datum (the node sets it on a switch)
        self.results: queue.SimpleQueue[tuple[VehicleCommand, bool, str]] = queue.SimpleQueue()
        self._todo: queue.SimpleQueue[tuple[VehicleCommand, float] | None] = queue.SimpleQueue()
        self.expire_s = EXPIRE_S
        self._running: set[str] = set()
        self._done: OrderedDict[str, tuple[bool, str]] = OrderedDict()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._work, name="vehicle-commands", daemon=True)
        self._thread.start()

    def submit(self, cmd: VehicleCommand) -> tuple[bool, str] | None:
        """Queue ``cmd``; returns the earlier result for a finished duplicate (or the
        refusal when the backlog is full), else None."""
        with self._lock:
            if cmd.command_id in self._done:
                return self._done[cmd.command_id]
            if cmd.command_id in self._running:
                return None
            if len(self._running) >= MAX_BACKLOG:
                return False, f"backlog full ({MAX_BACKLOG} commands waiting): refused"
            self._running.add(cmd.command_id)
        self._todo.put((cmd, time.monotonic()))
        return None

    def forget_done(self) -> None:
        """Forget finished commands, so a re-send of one runs it again (after the
        lost-link action replaced it on the autopilot, agent/lostlink.py)."""
        with self._lock:
            self._done.clear()

    def _work(self) -> None:
        while True:
            item = self._todo.get()
            if item is None:
                return
            cmd, queued = item
            waited = time.monotonic() - queued
            if waited > self.expire_s:
                ok, detail = False, f"expired: waited {waited:.0f} s in the backlog"
            else:
                try:
                    ok, detail = execute(self._link, self.frame, cmd)
                except Exception as e:  # a failing command must not kill the worker
                    ok, detail = False, f"{type(e).__name__}: {e}"[:500]
            with self._lock:
                self._running.discard(cmd.command_id)
                self._done[cmd.command_id] = (ok, detail)
                while len(self._done) > _REMEMBER:
                    self._done.popitem(last=False)
            self.results.put((cmd, ok, detail))

    def close(self) -> None:
        """Stop after the command in progress (daemon thread: never blocks exit)."""
        self._todo.put(None)
