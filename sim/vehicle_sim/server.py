"""Imperative shell of ``pfleet vehicle-sim``: the pure :class:`sim.usv.Autopilot` behind
a MAVLink 2 connection, in real (optionally scaled) time, speaking like ArduPilot Rover.
"""

from __future__ import annotations

import logging
import math
import threading
from contextlib import ExitStack
from dataclasses import dataclass, replace

from agent.mavlink.common import (
    classify_bad_data,
    mavlink,
    mavutil,
)
from protocol.shell import Process
from sim.usv import Autopilot, Mode
from sim.vehicle_sim.missions import (
    REQUEST_RETRIES,
    REQUEST_RETRY_S,
    RawItem,
    Upload,
    from_message,
    home_item,
    now,
    to_mission,
    validate,
)

log = logging.getLogger("pfleet.vehicle_sim")

#: message id -> default interval (s); streamed unless disabled (interval <= 0)
DEFAULT_INTERVALS: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.2,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 0.5,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
#: REQUEST_DATA_STREAM stream id -> messages (ArduPilot's grouping)
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT),
    mavlink.MAV_DATA_STREAM_POSITION: (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (mavlink.MAVLINK_MSG_ID_VFR_HUD,),
}
PARAMS = ("WP_SPEED", "WP_RADIUS", "LOIT_RADIUS", "SYSID_THISMAV")
POSITION_IGNORE = 0x3  # SET_POSITION_TARGET type_mask bits for x/y


@dataclass
class ServerConfig:
    """Shell settings (everything kinematic lives in :class:`sim.usv.UsvParams`)."""

    vehicle_id: str = "usv"
    sysid: int = 1
    compid: int = 1
    time_scale: float = 1.0
    tick_hz: float = 50.0
    home_lat: float = 0.0
    home_lon: float = 0.0


class VehicleServer(Process):
    """One simulated vehicle on one MAVLink connection, a small subclass of the process
    shell: mail = the MAVLink socket (drained every loop turn, waited on with
    ``select``), one timer at ``tick_hz`` on the monotonic clock (physics, streams,
    upload time-outs), the shell's counters and rate-limited log. :meth:`run` blocks."""

    def __init__(self, conn: mavutil.mavfile, autopilot: Autopilot, cfg: ServerConfig,
                 stop: threading.Event | None = None) -> None:
        super().__init__(cfg.vehicle_id, "vehicle-sim", stop, logger=log)
        self.conn = conn
        self.ap = autopilot
        self.cfg = cfg
        self.stop_event = self.stop
        self.intervals = dict(DEFAULT_INTERVALS)
        self._next_send: dict[int, float] = {}
        self._next_heartbeat = 0.0
        self.mission_raw: list[RawItem] = [home_item(cfg.home_lat, cfg.home_lon)]
        self.upload: Upload | None = None
        self._last_current = -1
        self._last_tick = 0.0

    # ---------------------------------------------------------------- main loop
    def run(self, duration_s: float | None = None) -> int:
        """Serve until :attr:`stop` is set (or for ``duration_s`` seconds)."""
        self.duration = duration_s
        return super().run()

    def on_open(self, stack: ExitStack) -> None:
        self._last_tick = now()
        self.every(1.0 / self.cfg.tick_hz, self._tick, "tick")

    def on_poll(self) -> None:
        self._drain()

    def wait(self, seconds: float) -> None:
        try:
            self.conn.select(seconds)
        except Exception:  # noqa: BLE001 - a dead fd must not kill the loop
            self.stop.wait(seconds)

    def _rlog(self, key: str, level: int, msg: str, *args: object) -> None:
        """Log at most one line per key every 5 s (the shell's rate limiter)."""
        self.limiter.log(log, key, level, msg, *args)

    def _tick(self, _t_ns: int) -> None:
        t = now()
        for ev in self.ap.step((t - self._last_tick) * self.cfg.time_scale):
            self._on_event(ev)
        self._last_tick = t
        self._send_streams(t)
        self._upload_timeouts(t)

    def _drain(self, limit: int = 500) -> None:
        for _ in range(limit):
            try:
                msg = self.conn.recv_msg()
            except Exception as exc:  # noqa: BLE001 - bad input never crashes the sim
                self.counters.inc("recv_error")
                self._rlog("recv_error", logging.WARNING, "%s: receive error: %s",
                                 self.cfg.vehicle_id, exc)
                return
            if msg is None:
                return
            try:
                self.handle(msg)
            except Exception as exc:  # noqa: BLE001
                self.counters.inc("handler_error")
                self._rlog("handler_error", logging.WARNING,
                                 "%s: could not handle %s: %s", self.cfg.vehicle_id,
                                 msg.get_type(), exc)

    # ---------------------------------------------------------------- incoming
    def handle(self, msg) -> None:
        """Dispatch one received message."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            kind = classify_bad_data(str(getattr(msg, "reason", "")))
            self.counters.inc(kind)
            self._rlog(kind, logging.WARNING, "%s: dropped bad input (%s): %s",
                          self.cfg.vehicle_id, kind, getattr(msg, "reason", ""))
            return
        if mtype.startswith("UNKNOWN"):
            self.counters.inc("unknown_message")
            return
        self.counters.inc("messages")
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.cfg.sysid):
            self.counters.inc("other_target")
            return
        handler = getattr(self, "_on_" + mtype.lower(), None)
        if handler is not None:
            handler(msg)

    def _peer(self, msg) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    def _on_command_long(self, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, int(msg.command), p, None)

    def _on_command_int(self, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, 0.0, 0.0, msg.z)
        self._command(msg, int(msg.command), p, (int(msg.x), int(msg.y)))

    def _command(self, msg, cmd: int, p: tuple[float, ...], xy: tuple[int, int] | None) -> None:
        comp = getattr(msg, "target_component", 0)
        if comp not in (0, self.cfg.compid):
            self.counters.inc("other_target")
            return
        result = self._execute(cmd, p, xy)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.counters.inc("command_refused")
            self._rlog(f"refused{cmd}", logging.INFO, "%s: command %s -> %s",
                          self.cfg.vehicle_id, _enum("MAV_CMD", cmd), _enum("MAV_RESULT", result))
        src, src_comp = self._peer(msg)
        self.conn.mav.command_ack_send(cmd, result, 0, 0, src, src_comp)

    def _execute(self, cmd: int, p: tuple[float, ...], xy: tuple[int, int] | None) -> int:
        m, ap = mavlink, self.ap
        ok, no = m.MAV_RESULT_ACCEPTED, m.MAV_RESULT_FAILED
        if cmd == m.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return m.MAV_RESULT_DENIED
            return ok if ap.set_mode(int(p[1])) else no
        if cmd == m.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return m.MAV_RESULT_DENIED
            return ok if ap.arm(p[0] == 1.0) else no
        if cmd == m.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] == -1 or p[1] == -2:
                return ok
            return ok if ap.set_speed(p[1]) else m.MAV_RESULT_DENIED
        if cmd == m.MAV_CMD_DO_REPOSITION:
            return self._reposition(p, xy)
        if cmd == m.MAV_CMD_MISSION_START:
            first = max(int(p[0]) - 1, 0) if p[0] > 0 else 0
            return ok if ap.start_mission(first) else no
        if cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(int(p[0]), p[1])
        if cmd == m.MAV_CMD_REQUEST_MESSAGE:
            return ok if self._send_message(int(p[0])) else no
        if cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_message(m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return ok
        return m.MAV_RESULT_UNSUPPORTED

    def _reposition(self, p: tuple[float, ...], xy: tuple[int, int] | None) -> int:
        m, ap = mavlink, self.ap
        lat, lon = (xy[0] * 1e-7, xy[1] * 1e-7) if xy else (p[4], p[5])
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
            return m.MAV_RESULT_DENIED
        if not (-90 < lat < 90 and -180 <= lon <= 180):
            return m.MAV_RESULT_DENIED
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        change_mode = flags & m.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if ap.mode != Mode.GUIDED and not change_mode:
            return m.MAV_RESULT_DENIED
        if not ap.set_mode(Mode.GUIDED):
            return m.MAV_RESULT_FAILED
        if math.isfinite(p[0]) and p[0] > 0:
            ap.set_speed(p[0])
        return m.MAV_RESULT_ACCEPTED if ap.goto_latlon(lat, lon) else m.MAV_RESULT_FAILED

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in DEFAULT_INTERVALS:
            return mavlink.MAV_RESULT_DENIED if msg_id != 0 else mavlink.MAV_RESULT_ACCEPTED
        if interval_us == 0:
            self.intervals[msg_id] = DEFAULT_INTERVALS[msg_id]
        elif interval_us < 0:
            self.intervals[msg_id] = 0.0
        else:
            self.intervals[msg_id] = max(interval_us * 1e-6, 0.01)
        self._next_send.pop(msg_id, None)
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, msg) -> None:
        sid = int(msg.req_stream_id)
        ids = (sorted({i for v in DATA_STREAMS.values() for i in v})
               if sid == mavlink.MAV_DATA_STREAM_ALL else DATA_STREAMS.get(sid, ()))
        rate = float(msg.req_message_rate)
        for i in ids:
            self.intervals[i] = 1.0 / rate if msg.start_stop and rate > 0 else 0.0
            self._next_send.pop(i, None)

    def _on_set_mode(self, msg) -> None:
        if int(msg.base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.ap.set_mode(int(msg.custom_mode))

    def _on_set_position_target_global_int(self, msg) -> None:
        if self.ap.mode != Mode.GUIDED:
            self.counters.inc("position_target_ignored")
            return
        if int(msg.type_mask) & POSITION_IGNORE:
            return
        self.ap.goto_latlon(msg.lat_int * 1e-7, msg.lon_int * 1e-7)

    # ---------------------------------------------------------------- params
    def _param_values(self) -> dict[str, float]:
        p = self.ap.params
        return {"WP_SPEED": self.ap.cruise_speed, "WP_RADIUS": p.wp_radius,
                "LOIT_RADIUS": p.loiter_radius, "SYSID_THISMAV": float(self.cfg.sysid)}

    def _send_param(self, name: str) -> None:
        values = self._param_values()
        self.conn.mav.param_value_send(name.encode(), values[name],
                                       mavlink.MAV_PARAM_TYPE_REAL32, len(PARAMS),
                                       PARAMS.index(name))

    def _on_param_request_list(self, msg) -> None:
        for name in PARAMS:
            self._send_param(name)

    def _on_param_request_read(self, msg) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        name = name.rstrip("\x00")
        if not name and 0 <= msg.param_index < len(PARAMS):
            name = PARAMS[msg.param_index]
        if name in PARAMS:
            self._send_param(name)

    def _on_param_set(self, msg) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        name, value = name.rstrip("\x00"), float(msg.param_value)
        if name not in PARAMS or not (math.isfinite(value) and value > 0):
            return
        if name == "WP_SPEED":
            self.ap.set_speed(value)
        elif name == "WP_RADIUS":
            self.ap.params = replace(self.ap.params, wp_radius=value)
        elif name == "LOIT_RADIUS":
            self.ap.params = replace(self.ap.params, loiter_radius=value)
        self._send_param(name)

    # ---------------------------------------------------------------- missions
    def _on_mission_count(self, msg) -> None:
        peer = self._peer(msg)
        if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
            self.conn.mav.mission_ack_send(*peer, mavlink.MAV_MISSION_UNSUPPORTED,
                                           msg.mission_type)
            return
        if msg.count == 0:
            self.mission_raw = self.mission_raw[:1]
            self.ap.load_mission([])
            self.conn.mav.mission_ack_send(*peer, mavlink.MAV_MISSION_ACCEPTED)
            return
        self.upload = Upload(count=int(msg.count), peer=peer)
        self._request_next(now())

    def _request_next(self, t: float) -> None:
        up = self.upload
        assert up is not None
        up.last_request = t
        self.conn.mav.mission_request_int_send(*up.peer, len(up.items))

    def _upload_timeouts(self, t: float) -> None:
        up = self.upload
        if up is None or t - up.last_request < REQUEST_RETRY_S:
            return
        up.retries += 1
        if up.retries > REQUEST_RETRIES:
            self._rlog("upload_timeout", logging.WARNING,
                          "%s: mission upload abandoned at item %d/%d", self.cfg.vehicle_id,
                          len(up.items), up.count)
            self.counters.inc("upload_timeout")
            self.upload = None
            return
        self._request_next(t)

    def _on_mission_item_int(self, msg) -> None:
        up = self.upload
        if up is None or getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        if msg.seq != len(up.items):
            self._request_next(now())
            return
        item = from_message(msg)
        # item 0 is home (ArduPilot overwrites it); the others must be usable
        result = mavlink.MAV_MISSION_ACCEPTED if msg.seq == 0 else validate(item, up.count)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self.upload = None
            self.counters.inc("mission_rejected")
            self._rlog("mission_rejected", logging.INFO, "%s: mission item %d rejected: %s",
                          self.cfg.vehicle_id, msg.seq, _enum("MAV_MISSION_RESULT", result))
            self.conn.mav.mission_ack_send(*up.peer, result)
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request_next(now())
            return
        self.upload = None
        self.mission_raw = [self.mission_raw[0], *up.items[1:]]
        self.ap.load_mission(to_mission(self.mission_raw, self.ap.frame))
        self._last_current = -1
        log.info("%s: mission of %d items loaded", self.cfg.vehicle_id, len(self.mission_raw) - 1)
        self.conn.mav.mission_ack_send(*up.peer, mavlink.MAV_MISSION_ACCEPTED)

    _on_mission_item = _on_mission_item_int

    def _on_mission_request_list(self, msg) -> None:
        self.conn.mav.mission_count_send(*self._peer(msg), len(self.mission_raw))

    def _on_mission_request_int(self, msg) -> None:
        if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        if not 0 <= msg.seq < len(self.mission_raw):
            self.conn.mav.mission_ack_send(*self._peer(msg), mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = self.mission_raw[msg.seq]
        current = int(msg.seq == self.ap.mission.index + 1)
        self.conn.mav.mission_item_int_send(*self._peer(msg), msg.seq, it.frame, it.command,
                                            current, 1, *it.params, it.x, it.y, it.z)

    _on_mission_request = _on_mission_request_int

    def _on_mission_clear_all(self, msg) -> None:
        self.mission_raw = self.mission_raw[:1]
        self.ap.load_mission([])
        self.conn.mav.mission_ack_send(*self._peer(msg), mavlink.MAV_MISSION_ACCEPTED)

    def _on_mission_set_current(self, msg) -> None:
        if self.ap.set_current(int(msg.seq) - 1):
            self._send_message(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)

    def _on_event(self, ev) -> None:
        if ev.kind == "reached":
            self.conn.mav.mission_item_reached_send(ev.index + 1)
            log.info("%s: reached mission item %d", self.cfg.vehicle_id, ev.index + 1)
        elif ev.kind == "current":
            self._send_message(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)
        elif ev.kind == "mission_done":
            log.info("%s: mission complete", self.cfg.vehicle_id)

    # ---------------------------------------------------------------- outgoing
    def _send_streams(self, t: float) -> None:
        if t >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = t + 1.0
        for msg_id, interval in self.intervals.items():
            if interval <= 0:
                continue
            due = self._next_send.get(msg_id, 0.0)
            if t >= due:
                self._send_message(msg_id)
                self._next_send[msg_id] = max(due + interval, t) if due else t + interval

    def _send_heartbeat(self) -> None:
        m, ap = mavlink, self.ap
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if ap.armed:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.mode in (Mode.GUIDED, Mode.AUTO):
            base |= m.MAV_MODE_FLAG_GUIDED_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = m.MAV_STATE_ACTIVE if ap.armed else m.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(m.MAV_TYPE_SURFACE_BOAT, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     base, int(ap.mode), status)

    def _send_message(self, msg_id: int) -> bool:
        """Send one message by id now; False if this simulator does not produce it."""
        m, mav = mavlink, self.conn.mav
        o = self.ap.observe()
        t_ms = int(o.time_s * 1000) & 0xFFFFFFFF
        lat, lon = int(round(o.lat * 1e7)), int(round(o.lon * 1e7))
        hdg_cdeg = int(round(math.degrees(o.heading) * 100)) % 36000
        if msg_id == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            mav.global_position_int_send(t_ms, lat, lon, 0, 0, int(round(o.vel_north * 100)),
                                         int(round(o.vel_east * 100)), 0, hdg_cdeg)
        elif msg_id == m.MAVLINK_MSG_ID_ATTITUDE:
            yaw = math.atan2(math.sin(o.heading), math.cos(o.heading))
            mav.attitude_send(t_ms, 0.0, 0.0, yaw, 0.0, 0.0, o.turn_rate)
        elif msg_id == m.MAVLINK_MSG_ID_GPS_RAW_INT:
            cog = int(round(math.degrees(o.course) * 100)) % 36000
            mav.gps_raw_int_send(int(o.time_s * 1e6), o.fix_type, lat, lon, 0, 80, 65535,
                                 int(round(o.ground_speed * 100)), cog, o.satellites)
        elif msg_id == m.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (m.MAV_SYS_STATUS_SENSOR_GPS | m.MAV_SYS_STATUS_SENSOR_3D_MAG
                       | m.MAV_SYS_STATUS_SENSOR_3D_GYRO)
            errors = min(sum(self.counters.get(k) for k in ("bad_data", "bad_crc",
                                                             "bad_signature")), 65535)
            # GEOFENCE healthy-but-absent, as ArduPilot reports it (else GCSs say "breach")
            health = sensors | m.MAV_SYS_STATUS_GEOFENCE
            mav.sys_status_send(sensors, sensors, health, 100, 12600, -1, -1, 0, errors,
                                0, 0, 0, 0)
        elif msg_id == m.MAVLINK_MSG_ID_VFR_HUD:
            mav.vfr_hud_send(o.ground_speed, o.ground_speed, hdg_cdeg // 100,
                             int(100 * self.ap.state.speed / self.ap.params.max_speed), 0.0, 0.0)
        elif msg_id == m.MAVLINK_MSG_ID_MISSION_CURRENT:
            total = len(self.mission_raw) - 1
            seq = min(self.ap.mission.index, total - 1) + 1 if total else 0
            mav.mission_current_send(seq, total)
        elif msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat()
        elif msg_id == m.MAVLINK_MSG_ID_HOME_POSITION:
            mav.home_position_send(int(round(self.cfg.home_lat * 1e7)),
                                   int(round(self.cfg.home_lon * 1e7)), 0, 0.0, 0.0, 0.0,
                                   [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
        elif msg_id == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (m.MAV_PROTOCOL_CAPABILITY_MISSION_INT | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                    | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
            mav.autopilot_version_send(caps, 0x04050000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                       0, 0, self.cfg.sysid)
        else:
            return False
        return True


def _enum(name: str, value: int) -> str:
    entry = mavlink.enums.get(name, {}).get(value)
    return entry.name if entry is not None else str(value)
