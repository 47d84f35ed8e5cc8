"""``pfleet vehicle-sim``: one simulated USV per process, speaking MAVLink 2 like ArduPilot
Rover in boat mode. The kinematics and autopilot are the pure :mod:`sim.usv`; this
package is the shell (:mod:`sim.vehicle_sim.server`) and the command line.
See docs/mavlink.md.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys

from agent.clitools import EXIT_INTERRUPTED, deprecated_alias
from agent.geo import LocalFrame
from agent.mavlink.common import SigningKeyError, load_signing_key, open_connection
from protocol.shell import stop_on_signals
from sim.usv import Autopilot, Mode, UsvParams
from sim.vehicle_sim.server import ServerConfig, VehicleServer

__all__ = ["build_parser", "main"]

_D = UsvParams()


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``pfleet vehicle-sim``."""
    ap = argparse.ArgumentParser(
        prog="pfleet vehicle-sim",
        description="Run one simulated USV speaking MAVLink 2 like an ArduPilot Rover "
        "(boat): HEARTBEAT (SURFACE_BOAT, modes MANUAL/HOLD/LOITER/AUTO/GUIDED), "
        "GLOBAL_POSITION_INT, ATTITUDE, GPS_RAW_INT, SYS_STATUS, VFR_HUD, commands, "
        "SET_POSITION_TARGET_GLOBAL_INT and the mission protocol. Details: docs/mavlink.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    g = ap.add_argument_group("identity and link")
    g.add_argument("--id", default="usv", help="vehicle id (used in log lines)")
    g.add_argument("--mavlink", required=True, metavar="ENDPOINT",
                   help="pymavlink connection string, e.g. udpout:127.0.0.1:14550 (send "
                   "to a listening GCS/agent), udpin:127.0.0.1:14551 (listen), "
                   "tcpin:127.0.0.1:5760, /dev/ttyUSB0,57600")
    g.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1..255)")
    g.add_argument("--compid", type=int, default=1, help="MAVLink component id")
    g.add_argument("--signing-key-file", default=None,
                   help="enable MAVLink 2 signing with this key (32 raw bytes, 64 hex "
                   "digits or a passphrase hashed with SHA-256); unsigned or wrongly signed "
                   "input is then rejected")
    g = ap.add_argument_group("start")
    g.add_argument("--lat", type=float, required=True, help="start latitude, deg (also home)")
    g.add_argument("--lon", type=float, required=True, help="start longitude, deg")
    g.add_argument("--heading", type=float, default=0.0, help="start heading, deg from north")
    modes = [m.name for m in Mode if m != Mode.AUTO]
    g.add_argument("--start-mode", dest="start_mode", choices=modes, default="HOLD",
                   help="the autopilot's mode at start")
    deprecated_alias(g, "--mode", "--start-mode", "start_mode", choices=modes)
    g.add_argument("--armed", action="store_true", help="start armed")
    g = ap.add_argument_group("kinematics (sim/usv.py UsvParams)")
    g.add_argument("--max-speed", type=float, default=_D.max_speed,
                   help="hull speed limit through the water, m/s")
    g.add_argument("--cruise-speed", type=float, default=_D.cruise_speed,
                   help="default GUIDED/AUTO speed (WP_SPEED), m/s")
    g.add_argument("--accel", type=float, default=_D.max_accel, help="acceleration limit, m/s^2")
    g.add_argument("--decel", type=float, default=_D.max_decel,
                   help="deceleration limit and coasting deceleration with thrust off, m/s^2")
    g.add_argument("--turn-rate", type=float, default=_D.max_turn_rate_deg,
                   help="turn-rate limit, deg/s")
    g.add_argument("--heading-gain", type=float, default=_D.heading_gain,
                   help="heading controller gain, (rad/s) per rad of error")
    g.add_argument("--wp-radius", type=float, default=_D.wp_radius,
                   help="default waypoint acceptance radius (WP_RADIUS), m")
    g.add_argument("--loiter-radius", type=float, default=_D.loiter_radius,
                   help="default station-keeping radius (LOIT_RADIUS), m")
    g.add_argument("--loiter-speed", type=float, default=_D.loiter_speed,
                   help="speed used to drive back into the station-keeping circle, m/s")
    g.add_argument("--current", type=float, default=0.0,
                   help="water current speed, m/s (the boat drifts with it)")
    g.add_argument("--current-dir", type=float, default=0.0,
                   help="direction the current flows TOWARDS, deg from north")
    g.add_argument("--gps-noise", type=float, default=_D.gps_noise_m,
                   help="reported-position error standard deviation per axis, m")
    g.add_argument("--gps-noise-tau", type=float, default=_D.gps_noise_tau_s,
                   help="correlation time of the GPS error, s (0 = white)")
    g.add_argument("--satellites", type=int, default=_D.gps_satellites,
                   help="satellites reported in GPS_RAW_INT")
    g.add_argument("--mission-done", choices=["HOLD", "LOITER"], default="HOLD",
                   help="mode after the last mission item")
    g.add_argument("--seed", type=int, default=_D.seed, help="seed of the GPS noise")
    g = ap.add_argument_group("time")
    g.add_argument("--time-scale", type=float, default=1.0,
                   help="simulated seconds per wall-clock second (1 = real time); message "
                   "rates stay in wall-clock time")
    g.add_argument("--tick-hz", type=float, default=50.0, help="simulation loop rate (wall)")
    g.add_argument("--duration", type=float, default=None,
                   help="exit after this many wall-clock seconds (default: run until killed)")
    ap.add_argument("--log-level", default="INFO", help="logging level")
    return ap


def _params(a: argparse.Namespace) -> UsvParams:
    cdir = math.radians(a.current_dir)
    return UsvParams(
        max_speed=a.max_speed, cruise_speed=a.cruise_speed, max_accel=a.accel,
        max_decel=a.decel, max_turn_rate_deg=a.turn_rate, heading_gain=a.heading_gain,
        wp_radius=a.wp_radius, loiter_radius=a.loiter_radius, loiter_speed=a.loiter_speed,
        current_east=a.current * math.sin(cdir), current_north=a.current * math.cos(cdir),
        gps_noise_m=a.gps_noise, gps_noise_tau_s=a.gps_noise_tau, gps_satellites=a.satellites,
        mission_done_mode=Mode[a.mission_done], seed=a.seed,
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet vehicle-sim``."""
    parser = build_parser()
    a = parser.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not 1 <= a.sysid <= 255 or a.time_scale <= 0 or a.tick_hz <= 0:
        parser.error("need 1 <= --sysid <= 255, --time-scale > 0 and --tick-hz > 0")
    try:
        params = _params(a)
        frame = LocalFrame(a.lat, a.lon)
        key = load_signing_key(a.signing_key_file) if a.signing_key_file else None
    except (ValueError, SigningKeyError) as exc:
        parser.error(str(exc))
    autopilot = Autopilot(params, frame, 0.0, 0.0, math.radians(a.heading))
    autopilot.set_mode(Mode[a.start_mode])
    autopilot.arm(a.armed)
    try:
        conn = open_connection(a.mavlink, a.sysid, a.compid, signing_key=key)
    except Exception as exc:  # noqa: BLE001 - report any open failure cleanly
        print(f"pfleet vehicle-sim: cannot open {a.mavlink}: {exc}", file=sys.stderr)
        return 1
    cfg = ServerConfig(vehicle_id=a.id, sysid=a.sysid, compid=a.compid,
                       time_scale=a.time_scale, tick_hz=a.tick_hz, home_lat=a.lat,
                       home_lon=a.lon)
    got: list[int] = []
    server = VehicleServer(conn, autopilot, cfg, stop_on_signals(got))
    logging.getLogger("pfleet.vehicle_sim").info(
        "%s: sysid %d on %s at %.7f, %.7f%s", a.id, a.sysid, a.mavlink, a.lat, a.lon,
        " (signed)" if key else "")
    try:
        server.run(a.duration)
    finally:
        conn.close()
    return EXIT_INTERRUPTED if signal.SIGINT in got else 0
