"""The vehicle link: one thread doing MAVLink I/O, a thread-safe API for the agent.

See :mod:`agent.vehicle_link` for the documented public API.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import replace

from agent.geo import LocalFrame
from agent.mavlink.common import (
    Counters,
    RateLimitedLog,
    SigningKeyError,
    classify_bad_data,
    load_signing_key,
    mavlink,
    mavutil,
    open_connection,
)
from agent.mavlink.mission import ItemSpec, upload, waypoint_items
from agent.mavlink.types import (
    CommandOutcome,
    Step,
    VehicleLinkError,
    VehicleLinkTimeout,
    VehicleState,
    Waypoint,
)

log = logging.getLogger("pfleet.vehicle_link")
#: the autopilot's ``time_boot_ms`` going back by more than this is a reboot (a restarted
#: autopilot comes up disarmed in HOLD: docs/faults.md); less is taken for reordering
REBOOT_BACKSTEP_MS = 1000
#: an endpoint that cannot be opened at start (``start(wait=False)``) is tried again so
#: often (a USB autopilot still booting, a serial port the service may not open yet)
OPEN_RETRY_S = 2.0

_MODE_NAMES: dict[int, str] = dict(mavutil.mode_mapping_rover)
ROVER_MODES: dict[str, int] = {v: k for k, v in _MODE_NAMES.items()}
_NOT_VEHICLES = {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                 mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA}


def _result_name(value: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(value)
    return (entry.name.removeprefix("MAV_RESULT_") if entry else str(value)).lower()


class VehicleLink:
    """MAVLink connection to one autopilot. Thread-safe; see :mod:`agent.vehicle_link`."""

    def __init__(self, endpoint: str, frame: LocalFrame | None, sysid: int | None = None, *,
                 compid: int = 1, source_system: int | None = None,
                 source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                 baud: int = 57600, signing_key_file: str | None = None,
                 stream_hz: float = 5.0, stream_refresh_s: float = 10.0,
                 stale_after_s: float = 2.0, command_timeout_s: float = 1.0,
                 command_retries: int = 3, auto_arm: bool = True) -> None:
        self.endpoint = endpoint
        self.frame = frame
        self.sysid = sysid
        self.compid = compid
        self.source_system = source_system or sysid or 1
        # only a link told neither takes the autopilot's sysid as its own at lock-on
        self._source_from_vehicle = source_system is None and sysid is None
        self.source_component = source_component
        self.baud = baud
        self.stream_hz = stream_hz
        self.stream_refresh_s = stream_refresh_s
        self.stale_after_s = stale_after_s
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self.auto_arm = auto_arm
        self._key: bytes | None = None
        if signing_key_file is not None:
            try:
                self._key = load_signing_key(signing_key_file)
            except SigningKeyError as exc:
                raise VehicleLinkError(str(exc)) from exc
        self.counters = Counters()
        self._rlog = RateLimitedLog(log, 5.0)
        self._conn: mavutil.mavfile | None = None
        self.open_error: str | None = None  # why the endpoint cannot be opened, or None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._heard = threading.Event()
        self._lock = threading.Lock()  # state fields
        self._send_lock = threading.Lock()  # pymavlink packing/sequence/signing
        self._cmd_lock = threading.Lock()  # one vehicle command at a time
        self._acks: dict[int, queue.Queue] = {}
        self._mission_inbox: queue.Queue | None = None
        self._fields: dict[str, float | int | str | bool] = {}
        self._state: VehicleState | None = None
        self._state_frame: LocalFrame | None = None  # the frame _state was placed in
        self._hb_time = 0.0
        self._boot_ms: int | None = None  # the autopilot's clock at the latest position
        self._reboots = 0  # autopilot reboots seen (time_boot_ms went back)
        self._was_stale = True
        self._next_hb_out = 0.0
        self._next_streams = 0.0

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 10.0, wait: bool = True) -> VehicleLink:
        """Open the endpoint, start the I/O thread and (if ``wait``) wait for the
        autopilot's heartbeat; raises :class:`VehicleLinkTimeout` naming the endpoint.

        An endpoint that cannot be opened raises :class:`VehicleLinkError` if ``wait``;
        without ``wait`` (a node's long-lived link) the I/O thread tries it again every
        ``OPEN_RETRY_S`` and ``open_error`` says why meanwhile."""
        if self._thread is not None:
            return self
        error = self._open()
        if error is not None:
            if wait:
                raise VehicleLinkError(error)
            self._open_failed_log()
        self._stop.clear()
        self._thread = threading.Thread(target=self._io_loop, name="vehicle-link", daemon=True)
        self._thread.start()
        if wait and not self._heard.wait(timeout_s):
            self.close()
            who = f"sysid {self.sysid}" if self.sysid else "any autopilot"
            signed = " (signing enabled: is the key right?)" if self._key else ""
            raise VehicleLinkTimeout(f"no heartbeat from {who} on {self.endpoint} "
                                     f"within {timeout_s:g} s{signed}")
        return self

    def _open(self) -> str | None:
        """Open the endpoint; None, or why it cannot be opened (also in ``open_error``,
        counted in ``open_failed``)."""
        try:
            self._conn = open_connection(self.endpoint, self.source_system,
                                         self.source_component, self.baud, self._key)
        except Exception as exc:  # noqa: BLE001 - pymavlink raises many kinds
            hint = ""
            # pyserial's SerialException is an OSError carrying the open's errno
            if getattr(exc, "errno", None) == errno.EACCES and self.endpoint.startswith("/dev/"):
                hint = " (is this user in the device's group, e.g. dialout?)"
            self.open_error = f"cannot open MAVLink endpoint {self.endpoint}: {exc}{hint}"
            self.counters.inc("open_failed")
            return self.open_error
        self.open_error = None
        return None

    def _open_failed_log(self) -> None:
        self._rlog.log("open", logging.ERROR, "%s; trying again every %g s",
                       self.open_error, OPEN_RETRY_S)

    def close(self) -> None:
        """Stop the I/O thread and close the connection (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None

    def __enter__(self) -> VehicleLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ state
    def state(self) -> VehicleState | None:
        """Latest vehicle state (None before the first position), ``stale`` evaluated now."""
        with self._lock:
            s = self._state
            hb = self._hb_time
            built = self._state_frame
        if s is None:
            return None
        frame = self.frame
        if frame is not built:  # placed before the mission's datum arrived: place it now
            # (its (0, 0) placeholder had gone out as the target's position, and the
            # simulated receivers gave a bearing 40 degrees off from it)
            e, n = frame.to_local(s.lat, s.lon) if frame is not None else (0.0, 0.0)
            s = replace(s, east=float(e), north=float(n))
        now = time.monotonic()
        stale = (now - hb > self.stale_after_s) or (now - s.position_time > self.stale_after_s)
        return replace(s, stale=stale, heartbeat_time=hb)

    def wait_state(self, timeout_s: float = 5.0) -> VehicleState | None:
        """Block until a fresh (non-stale) state is available or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = self.state()
            if s is not None and not s.stale:
                return s
            time.sleep(0.05)
        return self.state()

    def counters_snapshot(self) -> dict[str, int]:
        """Counters: messages, bad_data, bad_crc, bad_signature, other_sysid,
        command_refused, command_timeout, link_lost, link_recovered, open_failed, ..."""
        return self.counters.snapshot()

    @property
    def target_sysid(self) -> int | None:
        """The autopilot's system id (None until its first heartbeat if not configured)."""
        return self.sysid

    # ------------------------------------------------------------------ commands
    def goto(self, point: tuple[float, float], speed: float | None = None) -> CommandOutcome:
        """Drive to ``point`` (east, north m) in GUIDED, optionally at ``speed`` m/s."""
        e, n = float(point[0]), float(point[1])
        if not (math.isfinite(e) and math.isfinite(n)) or (speed is not None and speed <= 0):
            return self._invalid("goto", f"bad point {point!r} or speed {speed!r}")
        lat, lon = self.frame.to_latlon(e, n)

        def run(steps: list[Step]) -> None:
            if not self._mode_step(steps, "GUIDED") or not self._arm_step(steps):
                return
            if speed is not None and not self._speed_step(steps, speed):
                return
            rep = self._command(mavlink.MAV_CMD_DO_REPOSITION,
                                (speed or -1.0, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
                                 0.0, math.nan), use_int=True, lat=lat, lon=lon)
            if rep.result == "unsupported":  # older firmware: the GUIDED position target
                self._send_position_target(float(lat), float(lon))
                rep = Step("set_position_target_global_int", "sent", 1, "no ACK in MAVLink")
            steps.append(rep)

        return self._run("goto", run, f"to ({e:.1f}, {n:.1f})")

    def station_keep(self, point: tuple[float, float], radius: float | None = None
                     ) -> CommandOutcome:
        """Hold station at ``point`` within ``radius`` m: a one-item NAV_LOITER_UNLIM
        mission flown in AUTO (radius None: the autopilot's LOIT_RADIUS)."""
        e, n = float(point[0]), float(point[1])
        if not (math.isfinite(e) and math.isfinite(n)) or (radius is not None and radius <= 0):
            return self._invalid("station_keep", f"bad point {point!r} or radius {radius!r}")
        return self._fly_mission("station_keep", [], None, (e, n, radius),
                                 f"at ({e:.1f}, {n:.1f}) r={radius}")

    def follow_waypoints(self, waypoints: Sequence[Waypoint | tuple[float, float]],
                         speed: float | None = None, loop: bool = False) -> CommandOutcome:
        """Upload ``waypoints`` (local frame) as a mission and fly it in AUTO; ``loop``
        flies them over and over (a DO_JUMP back to the first, forever)."""
        wps = [w if isinstance(w, Waypoint) else Waypoint(float(w[0]), float(w[1]))
               for w in waypoints]
        if not wps or not all(math.isfinite(w.east) and math.isfinite(w.north) for w in wps):
            return self._invalid("follow_waypoints", "need at least one finite waypoint")
        if speed is not None and speed <= 0:
            return self._invalid("follow_waypoints", f"bad speed {speed!r}")
        what = f"{len(wps)} waypoints" + (", looped" if loop else "")
        return self._fly_mission("follow_waypoints", wps, speed, None, what, loop)

    def stop(self) -> CommandOutcome:
        """Stop driving: switch to HOLD (thrust off; a boat then drifts)."""
        return self._run("stop", lambda steps: self._mode_step(steps, "HOLD"), "HOLD")

    def set_mode(self, mode: str) -> CommandOutcome:
        """Switch to a Rover mode by name (MANUAL, HOLD, LOITER, AUTO, GUIDED, ...)."""
        if mode.upper() not in ROVER_MODES:
            return self._invalid("set_mode", f"unknown Rover mode {mode!r}")
        return self._run("set_mode", lambda steps: self._mode_step(steps, mode.upper()), mode)

    def arm(self, armed: bool = True) -> CommandOutcome:
        """Arm (or disarm) the vehicle."""
        def run(steps: list[Step]) -> None:
            steps.append(self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                       (1.0 if armed else 0.0,)))
        return self._run("arm" if armed else "disarm", run, "")

    # ------------------------------------------------------------------ command plumbing
    def _invalid(self, action: str, detail: str) -> CommandOutcome:
        return CommandOutcome(action, False, "invalid", detail, 0.0)

    def _run(self, action: str, body, what: str) -> CommandOutcome:
        start = time.monotonic()
        if self._conn is None or self._thread is None:
            return CommandOutcome(action, False, "no_vehicle", "link not started", 0.0)
        if self.sysid is None:
            return CommandOutcome(action, False, "no_vehicle",
                                  f"no autopilot heard on {self.endpoint}", 0.0)
        steps: list[Step] = []
        with self._cmd_lock:
            body(steps)
        elapsed = time.monotonic() - start
        failed = next((s for s in steps if not s.ok), None)
        if failed is None:
            return CommandOutcome(action, True, "accepted", f"{action} {what}: accepted",
                                  elapsed, tuple(steps))
        counter = "command_timeout" if failed.result == "timeout" else "command_refused"
        self.counters.inc(counter)
        detail = (f"{action} {what}: {failed.name} {failed.result} after "
                  f"{failed.attempts} attempt(s) {failed.detail}").strip()
        self._rlog.log(f"{action}:{failed.result}", logging.WARNING, "vehicle %s: %s",
                       self.sysid, detail)
        return CommandOutcome(action, False, failed.result, detail, elapsed, tuple(steps))

    def _mode_step(self, steps: list[Step], mode: str) -> bool:
        s = self.state()
        if s is not None and not s.stale and s.mode == mode:
            return True
        steps.append(self._command(mavlink.MAV_CMD_DO_SET_MODE,
                                   (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                    float(ROVER_MODES[mode])), name=f"mode {mode}"))
        return steps[-1].ok

    def _arm_step(self, steps: list[Step]) -> bool:
        s = self.state()
        if not self.auto_arm or (s is not None and not s.stale and s.armed):
            return True
        steps.append(self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)))
        return steps[-1].ok

    def _speed_step(self, steps: list[Step], speed: float) -> bool:
        steps.append(self._command(mavlink.MAV_CMD_DO_CHANGE_SPEED, (1.0, float(speed), -1.0)))
        return steps[-1].ok

    def _fly_mission(self, action: str, wps: list[Waypoint], speed: float | None,
                     loiter: tuple[float, float, float | None] | None,
                     what: str, loop: bool = False) -> CommandOutcome:
        home = self.frame.to_latlon(0.0, 0.0)
        s = self.state()
        if s is not None:
            home = (s.lat, s.lon)
        items = waypoint_items(self.frame, (float(home[0]), float(home[1])), wps, speed, loiter,
                               loop)

        def run(steps: list[Step]) -> None:
            steps.append(self._upload(items))
            if not steps[-1].ok or not self._arm_step(steps):
                return
            steps.append(self._command(mavlink.MAV_CMD_MISSION_START, (1.0, 0.0)))

        return self._run(action, run, what)

    def _command(self, cmd: int, params: tuple[float, ...], use_int: bool = False,
                 lat: float = 0.0, lon: float = 0.0, name: str | None = None) -> Step:
        """Send COMMAND_LONG/INT and wait for its COMMAND_ACK, with retries."""
        p = (tuple(params) + (0.0,) * 7)[:7]
        entry = mavlink.enums["MAV_CMD"].get(cmd)
        name = name or (entry.name.removeprefix("MAV_CMD_").lower() if entry else str(cmd))
        inbox: queue.Queue = queue.Queue()
        self._acks[cmd] = inbox
        try:
            for attempt in range(1, self.command_retries + 2):
                with self._send_lock:
                    mav = self._conn.mav
                    if use_int:
                        mav.command_int_send(self.sysid, self.compid,
                                             mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 0,
                                             p[0], p[1], p[2], p[3], int(round(lat * 1e7)),
                                             int(round(lon * 1e7)), 0.0)
                    else:
                        mav.command_long_send(self.sysid, self.compid, cmd, attempt - 1, *p)
                deadline = time.monotonic() + self.command_timeout_s
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    try:
                        ack = inbox.get(timeout=left)
                    except queue.Empty:
                        break
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + self.command_timeout_s
                        continue
                    return Step(name, _result_name(ack.result), attempt)
            return Step(name, "timeout", self.command_retries + 1,
                        f"(no COMMAND_ACK within {self.command_timeout_s:g} s each)")
        finally:
            self._acks.pop(cmd, None)

    def _upload(self, items: list[ItemSpec]) -> Step:
        inbox: queue.Queue = queue.Queue()
        self._mission_inbox = inbox

        def send(kind: str, n: int) -> None:
            with self._send_lock:
                mav = self._conn.mav
                if kind == "count":
                    mav.mission_count_send(self.sysid, self.compid, n,
                                           mavlink.MAV_MISSION_TYPE_MISSION)
                    return
                it = items[n]
                mav.mission_item_int_send(self.sysid, self.compid, n, it.frame, it.command,
                                          0, 1, *it.params, int(round(it.lat * 1e7)),
                                          int(round(it.lon * 1e7)), 0.0,
                                          mavlink.MAV_MISSION_TYPE_MISSION)

        try:
            return upload(items, send, inbox, self.command_timeout_s, self.command_retries,
                          deadline_s=5.0 + 2.0 * self.command_timeout_s * len(items))
        finally:
            self._mission_inbox = None

    def _send_position_target(self, lat: float, lon: float) -> None:
        mask = 0xFF8  # position only
        with self._send_lock:
            self._conn.mav.set_position_target_global_int_send(
                0, self.sysid, self.compid, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
                int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, 0, 0, 0, 0, 0, 0, 0, 0)

    # ------------------------------------------------------------------ I/O thread
    def _io_loop(self) -> None:
        while not self._stop.is_set():
            if self._conn is None:  # not there at start (a USB autopilot still booting)
                if self._stop.wait(OPEN_RETRY_S):
                    continue
                if self._open() is not None:
                    self._open_failed_log()
                    continue
                if self._stop.is_set():  # closed while opening: close() saw no connection
                    with contextlib.suppress(Exception):
                        self._conn.close()
                    break
                log.info("MAVLink endpoint %s open", self.endpoint)
            conn = self._conn
            try:
                msg = conn.recv_msg()
            except Exception as exc:  # noqa: BLE001 - never let bad input kill the link
                self.counters.inc("recv_error")
                self._rlog.log("recv_error", logging.WARNING, "%s: receive error: %s",
                               self.endpoint, exc)
                self._stop.wait(0.1)
                msg = None
            if msg is not None:
                try:
                    self._handle(msg)
                except Exception as exc:  # noqa: BLE001
                    self.counters.inc("handler_error")
                    self._rlog.log("handler_error", logging.WARNING,
                                   "%s: could not handle %s: %s", self.endpoint,
                                   msg.get_type(), exc)
            try:
                self._periodic(time.monotonic())
                if msg is None:
                    conn.select(0.05)
            except Exception as exc:  # noqa: BLE001
                self.counters.inc("send_error")
                self._rlog.log("send_error", logging.WARNING, "%s: I/O error: %s",
                               self.endpoint, exc)
                self._stop.wait(0.1)

    def _periodic(self, now: float) -> None:
        if now >= self._next_hb_out:
            self._next_hb_out = now + 1.0
            with self._send_lock:
                self._conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                              mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                              mavlink.MAV_STATE_ACTIVE)
        if self.sysid is None:
            return
        if now >= self._next_streams:
            self._next_streams = now + self.stream_refresh_s
            self._request_streams()
        stale = now - self._hb_time > self.stale_after_s
        if stale and not self._was_stale:
            self.counters.inc("link_lost")
            log.warning("vehicle %s on %s: no heartbeat for %.1f s, state is stale",
                        self.sysid, self.endpoint, now - self._hb_time)
        self._was_stale = stale

    def _request_streams(self) -> None:
        hz = self.stream_hz
        wanted = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: hz,
                  mavlink.MAVLINK_MSG_ID_ATTITUDE: hz,
                  mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
                  mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
                  mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0}
        with self._send_lock:
            mav = self._conn.mav
            for msg_id, rate in wanted.items():
                mav.command_long_send(self.sysid, self.compid,
                                      mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                      1e6 / rate, 0, 0, 0, 0, 0)

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            kind = classify_bad_data(str(getattr(msg, "reason", "")))
            self.counters.inc(kind)
            self._rlog.log(kind, logging.WARNING, "%s: dropped bad input (%s): %s",
                           self.endpoint, kind, getattr(msg, "reason", ""))
            return
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self.sysid is None and mtype == "HEARTBEAT" and self._is_vehicle(msg):
            self.sysid = src
            if self._source_from_vehicle:
                self.source_system = self._conn.mav.srcSystem = src
            log.info("%s: locked onto autopilot sysid %d", self.endpoint, src)
        if src != self.sysid:
            self.counters.inc("other_sysid")
            self._rlog.log("other_sysid", logging.INFO,
                           "%s: ignoring %s from sysid %d (vehicle is %s)", self.endpoint,
                           mtype, src, self.sysid)
            return
        if comp != self.compid:
            self.counters.inc("other_component")
            return
        self.counters.inc("messages")
        handler = getattr(self, "_on_" + mtype.lower(), None)
        if handler is not None:
            handler(msg)

    @staticmethod
    def _is_vehicle(msg) -> bool:
        return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_VEHICLES

    def _on_heartbeat(self, msg) -> None:
        if not self._is_vehicle(msg):
            return
        now = time.monotonic()
        recovered = self._was_stale and self._heard.is_set()
        with self._lock:
            self._hb_time = now
            self._fields.update(armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                                custom_mode=int(msg.custom_mode),
                                mode=_MODE_NAMES.get(int(msg.custom_mode),
                                                     f"MODE{msg.custom_mode}"))
            if self._state is not None:
                self._state = replace(self._state, armed=self._fields["armed"],
                                      custom_mode=self._fields["custom_mode"],
                                      mode=self._fields["mode"])
        self._was_stale = False
        if recovered:
            self.counters.inc("link_recovered")
            log.warning("vehicle %s on %s: heartbeat is back", self.sysid, self.endpoint)
            self._next_streams = 0.0  # re-request at once
        self._heard.set()

    def _on_global_position_int(self, msg) -> None:
        lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
        if not (-90 < lat < 90 and -180 <= lon <= 180) or (msg.lat == 0 and msg.lon == 0):
            self.counters.inc("bad_position")
            return
        boot_ms = int(msg.time_boot_ms)
        if self._boot_ms is not None and boot_ms + REBOOT_BACKSTEP_MS < self._boot_ms:
            self._reboots += 1
            self.counters.inc("autopilot_reboot")
            log.warning("vehicle %s on %s: the autopilot rebooted (its clock went from %d to "
                        "%d ms)", self.sysid, self.endpoint, self._boot_ms, boot_ms)
            self._next_streams = 0.0  # a rebooted autopilot streams at its defaults
        self._boot_ms = boot_ms
        # no frame (no mission yet): east/north 0, lat/lon true
        frame = self.frame
        e, n = frame.to_local(lat, lon) if frame is not None else (0.0, 0.0)
        with self._lock:
            self._state_frame = frame
            f = self._fields
            if msg.hdg != 65535 and "yaw" not in f:
                f["heading"] = math.radians(msg.hdg / 100.0)
            self._state = VehicleState(
                sysid=self.sysid, east=float(e), north=float(n), lat=lat, lon=lon,
                heading=float(f.get("heading", 0.0)), vel_east=msg.vy / 100.0,
                vel_north=msg.vx / 100.0, fix_type=int(f.get("fix_type", 0)),
                satellites=int(f.get("satellites", 0)), armed=bool(f.get("armed", False)),
                mode=str(f.get("mode", "UNKNOWN")), custom_mode=int(f.get("custom_mode", -1)),
                mission_seq=int(f.get("mission_seq", 0)),
                last_reached_seq=int(f.get("reached", -1)), time_boot_ms=boot_ms,
                position_time=time.monotonic(), heartbeat_time=self._hb_time,
                wall_time=time.time(), stale=False, reboots=self._reboots)

    def _on_attitude(self, msg) -> None:
        if math.isfinite(msg.yaw):
            self._set_field(yaw=True, heading=float(msg.yaw) % (2 * math.pi))

    def _on_gps_raw_int(self, msg) -> None:
        self._set_field(fix_type=int(msg.fix_type), satellites=int(msg.satellites_visible))

    def _on_mission_current(self, msg) -> None:
        self._set_field(mission_seq=int(msg.seq))

    def _on_mission_item_reached(self, msg) -> None:
        self._set_field(reached=int(msg.seq))

    def _set_field(self, **kv: object) -> None:
        with self._lock:
            self._fields.update(kv)
            if self._state is None:
                return
            mapping = {"heading": "heading", "fix_type": "fix_type", "satellites": "satellites",
                       "mission_seq": "mission_seq", "reached": "last_reached_seq"}
            upd = {mapping[k]: v for k, v in kv.items() if k in mapping}
            self._state = replace(self._state, **upd)

    def _on_command_ack(self, msg) -> None:
        inbox = self._acks.get(int(msg.command))
        if inbox is not None:
            inbox.put(msg)
        elif msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if msg.result != mavlink.MAV_RESULT_ACCEPTED:
                self._rlog.log("stream_refused", logging.INFO,
                               "vehicle %s refused a stream rate: %s", self.sysid,
                               _result_name(msg.result))
        else:
            self.counters.inc("unexpected_ack")

    def _mission_msg(self, msg) -> None:
        inbox = self._mission_inbox
        if inbox is not None:
            inbox.put(msg)

    _on_mission_request_int = _mission_msg
    _on_mission_request = _mission_msg
    _on_mission_ack = _mission_msg
