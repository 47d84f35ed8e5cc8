"""``pfleet preflight --config FILE.toml``: the checks a field team runs before launch.

One line per check, in this order, each PASS / WARN / FAIL / SKIP with what was seen
and, when it did not pass, what to do:

``config``     the vehicle config loads and validates (:mod:`agent.config`).
``sndbuf``     the kernel gives TLS links the send buffer they ask for
               (``net.core.wmem_max``; :mod:`agent.preflight_link`): WARN when capped
               at a stock kernel's, FAIL below it; SKIP over plain TCP.
``heartbeat``  a HEARTBEAT from the autopilot on ``[mavlink] endpoint`` within
               ``--heartbeat-timeout`` seconds.
``gps``        GPS fix type >= 3 (3D) with at least ``--min-satellites`` satellites
               within ``--gps-timeout`` seconds (GPS_RAW_INT, via the vehicle link).
``peers``      every Zenoh ``connect`` endpoint of the vehicle's Zenoh config (except
               this machine's own addresses) accepts a TCP connection within
               ``--peer-timeout`` s; fleet members seen through liveliness tokens
               are listed, and ``--expect a2,t,base`` makes them required. With no
               connect endpoint (multicast scouting) at least one fleet member must be
               seen.
``clock``      offset of the peers' clocks: for every VehicleState / Health heard during
               ``--listen`` s, ``message.time - local receive time`` (clock offset plus
               one-way latency); the median per peer must stay within
               ``--max-clock-offset`` s, else WARN (fix: chrony/NTP, with the base station
               as the fleet's time server).
``sensor``     a real DoA receiver (``[sensor] kind = "krakensdr"``, ``"net"``,
               ``"driver"``) gives at least one usable reading within ``--sensor-listen``
               s, not older than the config's ``max_age_s`` (the clocks agree); SKIP
               for a simulated sensor. Unreachable / unreadable receivers FAIL, a
               reachable one with no usable reading (transmitter off, frequency,
               confidence) WARNs.
``disk``       the run directory (``--run-dir``, default the config's ``run_dir``) or its
               nearest existing parent is writable and has ``--min-free-mb`` free.

Exit code 0 only when every check that ran passed (``--allow-warn``: warnings too);
``--skip NAME`` (repeatable) leaves a check out. ``--json`` prints one JSON document
instead of the lines. The verdicts are pure functions of observations (``check_*``,
tested directly); :func:`gather` is the shell that makes the observations.

Run it with the vehicle's own agent service stopped: the autopilot's serial port (or a
``udpin`` port) can only be opened by one process at a time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import socket
import statistics
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from agent.clitools import add_log_level, deprecated_alias, setup_logging

CHECKS = ("config", "security", "sndbuf", "heartbeat", "gps", "peers", "clock", "sensor", "disk")
PASS, WARN, FAIL, SKIP = "pass", "warn", "fail", "skip"
#: Rough recording volume of one agent with the default three filters, MB per hour
#: (states, gossip received, tiles, own publications, step records).
RECORD_MB_PER_HOUR = 400.0


@dataclass(frozen=True)
class Check:
    """One verdict: ``status`` is pass / warn / fail / skip; ``fix`` says what to do."""

    name: str
    status: str
    detail: str
    fix: str = ""
    data: Mapping[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether the check did not fail (pass, warn or skip)."""
        return self.status != FAIL


# =============================================================================== verdicts
def check_config(path: str, error: str | None, summary: str = "") -> Check:
    """The config check from the result of loading ``path`` (``error`` None: it loaded)."""
    if error is not None:
        return Check("config", FAIL, f"{path}: {error}",
                     "fix the key named in the message (agent/config.py documents every "
                     "key; deploy/config/ has complete files)")
    return Check("config", PASS, f"{path}: {summary}".rstrip(": "))


def check_heartbeat(endpoint: str, timeout_s: float, seen: bool, error: str | None = None,
                    sysid: int | None = None, mode: str | None = None) -> Check:
    """The autopilot check: a heartbeat on ``endpoint`` within ``timeout_s`` (or why not)."""
    data = {"endpoint": endpoint, "timeout_s": timeout_s, "sysid": sysid, "mode": mode}
    if seen:
        who = f"sysid {sysid}" if sysid is not None else "autopilot"
        return Check("heartbeat", PASS, f"{who} on {endpoint}" + (f", mode {mode}" if mode
                                                                   else ""), data=data)
    if error:
        detail = f"cannot open {endpoint}: {error}"
    else:
        detail = f"no autopilot heartbeat on {endpoint} within {timeout_s:g} s"
    fix = ("is the autopilot powered and the cable in? serial: right device (ls "
           "/dev/serial/by-id), baud = the autopilot's SERIALn_BAUD, MAVLink 2 protocol "
           "(SERIALn_PROTOCOL=2), user in group dialout, no other process on the port (stop "
           "pfleet-agent@ first); UDP: mavlink-router/MAVProxy running with an endpoint to "
           "this port; signing: same key on both sides")
    return Check("heartbeat", FAIL, detail, fix, data)


def check_gps(fix_type: int | None, satellites: int | None, min_satellites: int = 6,
              timeout_s: float | None = None) -> Check:
    """GPS: fix type >= 3 (3D) and at least ``min_satellites`` (None: nothing heard)."""
    data = {"fix_type": fix_type, "satellites": satellites, "min_satellites": min_satellites}
    if fix_type is None:
        waited = f" within {timeout_s:g} s" if timeout_s is not None else ""
        return Check("gps", FAIL, f"no GPS report (GPS_RAW_INT / GLOBAL_POSITION_INT){waited}",
                     "the autopilot sends no position: check its GPS wiring and GPS_TYPE, "
                     "and that it streams to this link (SRn_POSITION / SRn_EXT_STAT)", data)
    names = {0: "no GPS", 1: "no fix", 2: "2D fix", 3: "3D fix", 4: "DGPS", 5: "RTK float",
             6: "RTK fixed", 7: "static", 8: "PPP"}
    what = f"fix type {fix_type} ({names.get(fix_type, '?')}), {satellites} satellites"
    if fix_type >= 3 and (satellites or 0) >= min_satellites:
        return Check("gps", PASS, what, data=data)
    return Check("gps", FAIL, f"{what}; need fix type >= 3 and >= {min_satellites} satellites",
                 "give the GPS open sky (away from the hull's metal, the WiFi antenna and "
                 "the shore's trees) and wait: a cold start takes minutes", data)


def check_peers(own_id: str, endpoints: Mapping[str, str], alive: Iterable[str],
                expect: Sequence[str] = ()) -> Check:
    """Zenoh peers: ``endpoints`` maps each connect endpoint to ``"ok"``, ``"self"``,
    ``"unchecked"`` (not TCP-based) or the connection error; ``alive`` are the fleet
    members seen through liveliness (ids); ``expect`` ids must be among them."""
    others = {e: r for e, r in endpoints.items() if r not in ("self", "unchecked")}
    bad = {e: r for e, r in others.items() if r != "ok"}
    members = sorted(set(alive) - {own_id})
    missing = [x for x in expect if x not in members]
    data = {"endpoints": dict(endpoints), "members": members, "expect": list(expect)}
    seen = f"fleet members seen: {', '.join(members) if members else 'none'}"
    fix = ("is the peer powered and on the WiFi (ping it)? right address in zenoh.json5, "
           "TCP 7447 open in its firewall, its pfleet service running (peers listen only "
           "while their process runs)")
    if bad:
        listed = "; ".join(f"{e}: {r}" for e, r in bad.items())
        return Check("peers", FAIL, f"{len(bad)}/{len(others)} endpoints unreachable ({listed}); "
                     f"{seen}", fix, data)
    if missing:
        return Check("peers", FAIL, f"expected fleet members not seen: {', '.join(missing)}; "
                     f"{seen}", fix, data)
    if not others and not members:
        return Check("peers", FAIL, f"no connect endpoints and no fleet member seen ({seen})",
                     "with multicast scouting: is multicast forwarded by the access point? "
                     "else list the peers' endpoints (deploy/zenoh/peer-wifi.json5)", data)
    reach = f"{len(others)}/{len(others)} endpoints reachable; " if others else ""
    return Check("peers", PASS, reach + seen, data=data)


def check_clock(offsets: Mapping[str, Sequence[float]], max_offset_s: float = 0.25,
                listen_s: float | None = None) -> Check:
    """Clock offsets: per peer, samples of ``peer's message time - local receive time``."""
    medians = {p: statistics.median(v) for p, v in sorted(offsets.items()) if v}
    data = {"median_offset_s": medians, "max_offset_s": max_offset_s}
    fix = ("run chrony on every machine with the base station as the fleet's server "
           "(`server 192.168.50.10 iburst` in /etc/chrony/chrony.conf; on the base station "
           "`allow 192.168.50.0/24` and `local stratum 8`), then `chronyc tracking`")
    if not medians:
        waited = f" within {listen_s:g} s" if listen_s is not None else ""
        return Check("clock", WARN, f"no peer message heard{waited}: offset not measured",
                     "start at least one other vehicle's pfleet service and run again", data)
    text = ", ".join(f"{p} {m:+.3f} s" for p, m in medians.items())
    worst = max(medians, key=lambda p: abs(medians[p]))
    if abs(medians[worst]) > max_offset_s:
        return Check("clock", WARN, f"{worst} is off by {medians[worst]:+.3f} s (> "
                     f"{max_offset_s:g} s): {text}", fix, data)
    return Check("clock", PASS, f"within {max_offset_s:g} s: {text}", data=data)


#: Driver counters meaning "could not talk to the receiver" / "it answered".
_SENSOR_DOWN = ("unreachable", "timeouts", "http_errors", "connect_errors", "oversize")
_SENSOR_UNREADABLE = ("malformed", "absurd")


def check_sensor(kind: str, where: str, ages: Sequence[float], counters: Mapping[str, int],
                 listen_s: float, max_age_s: float, error: str | None = None) -> Check:
    """Verdict on a real DoA receiver from what its driver saw for ``listen_s`` seconds:
    ``ages`` (now - reading time) of the usable readings and the driver's counters."""
    if kind in ("simulated", "none"):
        return Check("sensor", SKIP, f"kind {kind}: no receiver")
    data = {"kind": kind, "where": where, "readings": len(ages),
            "counters": dict(counters)}
    if error is not None:
        return Check("sensor", FAIL, f"cannot open the {kind} driver: {error}",
                     "stop the vehicle's pfleet service first (it holds the port); check "
                     "[sensor] (docs/agent.md)", data)
    if ages:
        med = statistics.median(ages)
        data["median_age_s"] = round(med, 3)
        what = f"{len(ages)} readings in {listen_s:g} s from {where}, median age {med:.3f} s"
        if abs(med) > max_age_s:
            return Check("sensor", WARN, f"{what} (> max_age_s {max_age_s:g}): they would be "
                         "dropped", "synchronise the receiver's clock (chrony, deploy/README.md "
                         "'Clocks') or set time_source = \"arrival\"", data)
        return Check("sensor", PASS, what, data=data)
    down = {k: counters[k] for k in _SENSOR_DOWN if counters.get(k)}
    bad = {k: counters[k] for k in _SENSOR_UNREADABLE if counters.get(k)}
    seen = ", ".join(f"{k} {v}" for k, v in sorted(counters.items()) if v) or "nothing"
    if bad:
        return Check("sensor", FAIL, f"{where}: output not readable ({seen})",
                     "KrakenSDR: select the 'Kraken App' data format; net: one JSON object "
                     "per line (docs/agent.md)", data)
    if down and not counters.get("accepted") and not counters.get("unchanged") and \
            not counters.get("empty"):
        return Check("sensor", FAIL, f"cannot reach {where} ({seen})",
                     "is the receiver's software running, and the url / address right? "
                     "(deploy/README.md 'DoA receiver')", data)
    return Check("sensor", WARN, f"no usable reading from {where} in {listen_s:g} s ({seen})",
                 "is the transmitter on? check frequency_hz, min_confidence and the "
                 "receiver's squelch; net: is the sender pointed at this address?", data)


def check_disk(run_dir: str, probed: str, free_bytes: int | None, writable: bool,
               min_free_mb: float = 2048.0, error: str | None = None) -> Check:
    """Disk space for recording in ``run_dir`` (``probed``: its nearest existing parent)."""
    data = {"run_dir": run_dir, "probed": probed, "free_bytes": free_bytes,
            "min_free_mb": min_free_mb}
    if error is not None or free_bytes is None:
        return Check("disk", FAIL, f"{run_dir}: {error or 'cannot stat'}",
                     "create the run directory's parent (the systemd unit's StateDirectory "
                     "does: /var/lib/pfleet/runs)", data)
    free_mb = free_bytes / 1e6
    hours = free_mb / RECORD_MB_PER_HOUR
    what = (f"{free_mb / 1e3:.1f} GB free on {probed} (~{hours:.0f} h of recording at "
            f"~{RECORD_MB_PER_HOUR:g} MB/h)")
    if not writable:
        return Check("disk", FAIL, f"{probed} is not writable by this user; {what}",
                     "run as the service's user (root), or fix the directory's owner", data)
    if free_mb < min_free_mb:
        return Check("disk", FAIL, f"{what}; need {min_free_mb:g} MB",
                     "fetch and delete old runs (/var/lib/pfleet/runs/*), or a bigger card",
                     data)
    return Check("disk", PASS, what, data=data)


def exit_code(checks: Sequence[Check], allow_warn: bool = False) -> int:
    """0 when every check passed or was skipped (``allow_warn``: warnings too), else 1."""
    ok = {PASS, SKIP} | ({WARN} if allow_warn else set())
    return 0 if all(c.status in ok for c in checks) else 1


def format_line(c: Check) -> str:
    """One human-readable line (plus an indented ``fix:`` line when it did not pass)."""
    line = f"{c.status.upper():<4}  {c.name:<9}  {c.detail}"
    if c.fix and c.status in (WARN, FAIL):
        line += f"\n      {'':<9}  fix: {c.fix}"
    return line


# =============================================================================== helpers
def zenoh_endpoints(zspec: Mapping[str, Any], which: str = "connect") -> list[str]:
    """The ``connect`` (or ``listen``) endpoints of an agent's Zenoh spec (fields, or
    its JSON5 file)."""
    if which in zspec:
        return [str(e) for e in zspec[which]]
    if "config_file" in zspec:
        import zenoh

        conf = zenoh.Config.from_file(str(zspec["config_file"]))
        with contextlib.suppress(Exception):  # no such key: no endpoints
            got = json.loads(conf.get_json(f"{which}/endpoints"))
            return [str(e) for e in got] if isinstance(got, list) else []
    return []


def split_endpoint(endpoint: str) -> tuple[str, str, int] | None:
    """``"tcp/10.0.0.2:7447"`` -> ``("tcp", "10.0.0.2", 7447)``; None if not host:port."""
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return proto, host.strip("[]"), int(port)


def is_local_address(host: str) -> bool:
    """Whether ``host`` is an address of this machine (it can be bound here)."""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError:
        return False
    for family, _, _, _, addr in infos:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            try:
                s.bind((addr[0], 0))
                return True
            except OSError:
                continue
    return False


def is_own_endpoint(host: str, port: int, listen: Iterable[str]) -> bool:
    """Whether ``host:port`` is one of this vehicle's own ``listen`` endpoints (a listen
    address of 0.0.0.0 / :: stands for every local address)."""
    for e in listen:
        parts = split_endpoint(e)
        if parts is None or parts[2] != port:
            continue
        if parts[1] in ("0.0.0.0", "::", "") or parts[1] == host:
            return is_local_address(host)
    return False


def probe_endpoint(endpoint: str, timeout_s: float, listen: Iterable[str] = ()) -> str:
    """``"ok"``, ``"self"`` (one of our ``listen`` endpoints), ``"unchecked"`` (not TCP
    based) or the error of a TCP connect to ``endpoint``."""
    parts = split_endpoint(endpoint)
    if parts is None or parts[0] not in ("tcp", "tls"):
        return "unchecked"
    _, host, port = parts
    if is_own_endpoint(host, port, listen):
        return "self"
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return "ok"
    except TimeoutError:
        return f"timed out after {timeout_s:g} s"
    except OSError as e:
        return e.strerror or str(e)


def nearest_existing(path: Path) -> Path:
    """``path`` or its nearest existing parent."""
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def cached_mission_text(cfg: Any) -> str:
    """What the vehicle would run at start without a base station."""
    from agent.mission_cache import load_cached

    msg, why = load_cached(cfg.mission_cache_path)
    if msg is not None:
        return f"cached mission {msg.mission_id} v{msg.version}"
    return f"no cached mission ({why})" if why else "no cached mission: waits for the base"


# =============================================================================== shell
def _gather_autopilot(cfg: Any, a: argparse.Namespace) -> list[Check]:
    from agent.node import vehicle_link
    from agent.vehicle_link import VehicleLinkError, VehicleLinkTimeout

    m = cfg.mavlink
    out: list[Check] = []
    link = None
    try:
        try:
            link = vehicle_link(cfg, None)  # heartbeat and fix only: no mission frame needed
            link.start(timeout_s=a.heartbeat_timeout, wait=True)
        except VehicleLinkTimeout:
            out.append(check_heartbeat(m.endpoint, a.heartbeat_timeout, False))
        except (VehicleLinkError, OSError, ValueError) as e:
            out.append(check_heartbeat(m.endpoint, a.heartbeat_timeout, False, str(e)))
        if out:
            out.append(Check("gps", SKIP, "no autopilot"))
            return out
        deadline = time.monotonic() + a.gps_timeout
        st = link.state()
        while time.monotonic() < deadline:
            st = link.state()
            if st is not None and st.fix_type >= 3 and st.satellites >= a.min_satellites:
                break
            time.sleep(0.1)
        sysid = getattr(link, "sysid", None) or (st.sysid if st is not None else None)
        out.append(check_heartbeat(m.endpoint, a.heartbeat_timeout, True, sysid=sysid,
                                   mode=st.mode if st is not None else None))
        out.append(check_gps(st.fix_type if st else None, st.satellites if st else None,
                             a.min_satellites, a.gps_timeout))
    finally:
        if link is not None:
            link.close()
    return out


def _gather_mesh(cfg: Any, a: argparse.Namespace) -> tuple[dict[str, str], set[str],
                                                         dict[str, list[float]],
                                                         dict[str, float]]:
    """Endpoint probes, liveliness members, clock-offset samples and TCP connect times."""
    from agent.node import zenoh_spec
    from protocol.inbox import Inbox
    from protocol.keys import Keys
    from protocol.mesh import Mesh

    spec = zenoh_spec(cfg)
    listen = zenoh_endpoints(spec, "listen")
    endpoints: dict[str, str] = {}
    connect_s: dict[str, float] = {}
    for e in zenoh_endpoints(spec):
        t = time.monotonic()
        endpoints[e] = probe_endpoint(e, a.peer_timeout, listen)
        connect_s[e] = time.monotonic() - t
    keys = Keys(cfg.prefix)
    # Listen nowhere: the vehicle's own process may hold its listen port.
    session_spec = {**spec, "listen": []}
    offsets: dict[str, list[float]] = {}
    members: set[str] = set()
    from agent.security import agent_security

    with Mesh(agent_security(cfg).zenoh_config(session_spec), keys) as mesh:
        inbox = Inbox(maxlen=10_000)
        mesh.subscribe(keys.state(), inbox)
        mesh.subscribe(keys.health(), inbox)
        end = time.monotonic() + a.listen_for
        while time.monotonic() < end:
            inbox.wait(0.1)
            for item in inbox.drain():
                msg = getattr(item, "message", None)
                sender = getattr(msg, "vehicle", None) or getattr(msg, "process", None)
                t = getattr(msg, "time", None)
                if sender and sender != cfg.vehicle.id and isinstance(t, float):
                    offsets.setdefault(sender, []).append(t - item.recv_time_ns / 1e9)
        for key in mesh.alive(keys.liveliness(), timeout=max(a.peer_timeout, 0.5)):
            info = keys.parse(key)
            if info is not None:
                members.add(info.owner)
    return endpoints, members, offsets, connect_s


def _gather_sensor(cfg: Any, listen_s: float) -> Check:
    """Open the vehicle's real DoA driver for ``listen_s`` s and judge what it read."""
    s = cfg.sensor
    if s.kind in ("simulated", "none") or not cfg.is_agent:
        return check_sensor(s.kind if cfg.is_agent else "none", "", [], {}, listen_s, 0.0)
    max_age = s.real.max_age_s if s.real is not None else 2.0
    where = (s.real.url or s.real.address or "") if s.real is not None else str(s.driver)
    try:
        if s.real is not None:
            from agent.doa_config import make_driver

            driver = make_driver(s.real, s.sigma_deg)
        else:
            from agent.sensor import load_driver

            driver = load_driver(str(s.driver), dict(s.driver_params))
    except Exception as e:  # bind refused, bad URL, import error: all reported
        return check_sensor(s.kind, where, [], {}, listen_s, max_age, f"{e}")
    ages: list[float] = []
    try:
        end = time.monotonic() + listen_s
        while time.monotonic() < end:
            time.sleep(0.05)
            now = time.time()
            ages += [now - r.t for r in driver.poll(now)]
        counters = driver.counters() if callable(getattr(driver, "counters", None)) else {}
    finally:
        driver.close()
    where = getattr(driver, "where", where)
    return check_sensor(s.kind, where, ages, counters, listen_s, max_age)


def _disk(run_dir: Path, min_free_mb: float) -> Check:
    probed = nearest_existing(run_dir)
    try:
        free = shutil.disk_usage(probed).free
    except OSError as e:
        return check_disk(str(run_dir), str(probed), None, False, min_free_mb, e.strerror)
    return check_disk(str(run_dir), str(probed), free, os.access(probed, os.W_OK | os.X_OK),
                      min_free_mb)


def gather(a: argparse.Namespace) -> list[Check]:
    """Run every check not in ``a.skip`` against the real autopilot, mesh and disk."""
    from agent.config import ConfigError, load_config

    skip = set(a.skip)
    try:
        cfg = load_config(a.config)
    except ConfigError as e:
        first = check_config(a.config, str(e).removeprefix(f"{a.config}: "))
        return [first] + [Check(n, SKIP, "config invalid") for n in CHECKS[1:]]
    checks = [check_config(a.config, None, f"{cfg.vehicle.role} {cfg.vehicle.id}, "
                                           f"{cached_mission_text(cfg)}")]
    from agent.preflight_security import check_security, service_user

    checks.append(Check("security", SKIP, "--skip") if "security" in skip
                  else check_security(cfg, Check, PASS, WARN, FAIL, service_user()))
    from agent.preflight_link import gather_sndbuf

    checks.append(Check("sndbuf", SKIP, "--skip") if "sndbuf" in skip
                  else gather_sndbuf(cfg, Check, PASS, WARN, FAIL, SKIP))
    if {"heartbeat", "gps"} - skip:
        got = _gather_autopilot(cfg, a)
        checks += [c if c.name not in skip else Check(c.name, SKIP, "--skip") for c in got]
    else:
        checks += [Check("heartbeat", SKIP, "--skip"), Check("gps", SKIP, "--skip")]
    if {"peers", "clock"} - skip:
        try:
            endpoints, members, offsets, connect_s = _gather_mesh(cfg, a)
        except Exception as e:  # a bad Zenoh config, a failed session
            err = f"cannot open the Zenoh session: {e}"
            fix = "check the [zenoh] section / zenoh.json5 (protocol/README.md, deploy/zenoh)"
            checks += [Check("peers", FAIL, err, fix), Check("clock", SKIP, "no Zenoh session")]
        else:
            expect = [x for x in a.expect.split(",") if x] if a.expect else []
            from agent.preflight_link import handshake_room, open_timeout_s

            checks.append(handshake_room(check_peers(cfg.vehicle.id, endpoints, members, expect),
                                         endpoints, connect_s, open_timeout_s(cfg), Check, WARN))
            checks.append(check_clock(offsets, a.max_clock_offset, a.listen_for))
        checks = [c if c.name not in skip else Check(c.name, SKIP, "--skip") for c in checks]
    else:
        checks += [Check("peers", SKIP, "--skip"), Check("clock", SKIP, "--skip")]
    checks.append(Check("sensor", SKIP, "--skip") if "sensor" in skip
                  else _gather_sensor(cfg, a.sensor_listen))
    run_dir = Path(a.run_dir) if a.run_dir else Path(cfg.run_dir)
    checks.append(Check("disk", SKIP, "--skip") if "disk" in skip
                  else _disk(run_dir, a.min_free_mb))
    return checks


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``pfleet preflight``."""
    ap = argparse.ArgumentParser(
        prog="pfleet preflight",
        description="Pre-launch checks of one vehicle: config valid, autopilot heartbeat, "
        "GPS fix, Zenoh peers reachable, clock offset to the peers, DoA receiver readings, "
        "disk space for "
        "recording. One PASS/WARN/FAIL line each; exit code 0 only if all pass. Stop the "
        "vehicle's pfleet service first (it holds the autopilot port).",
    )
    ap.add_argument("--config", required=True, metavar="FILE.toml", help="vehicle config")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--skip", action="append", default=[], choices=CHECKS[1:],
                    metavar="CHECK", help=f"leave a check out (repeatable): {CHECKS[1:]}")
    ap.add_argument("--allow-warn", action="store_true",
                    help="exit 0 with warnings (e.g. clock not measurable yet)")
    g = ap.add_argument_group("autopilot")
    g.add_argument("--heartbeat-timeout", type=float, default=5.0, metavar="S",
                   help="wait this long for a heartbeat (default 5)")
    g.add_argument("--gps-timeout", type=float, default=5.0, metavar="S",
                   help="wait this long for a 3D fix (default 5)")
    g.add_argument("--min-satellites", type=int, default=6, metavar="N",
                   help="satellites needed (default 6)")
    g = ap.add_argument_group("mesh")
    g.add_argument("--peer-timeout", type=float, default=2.0, metavar="S",
                   help="TCP connect / liveliness query timeout (default 2)")
    g.add_argument("--listen-for", dest="listen_for", type=float, default=3.0, metavar="S",
                   help="listen this long for peers' messages (clock offset, default 3)")
    deprecated_alias(g, "--listen", "--listen-for", "listen_for", type=float)
    g.add_argument("--expect", default="", metavar="ID[,ID]",
                   help="fleet members that must be seen (e.g. a2,t,base)")
    g.add_argument("--max-clock-offset", type=float, default=0.25, metavar="S",
                   help="warn above this clock offset to a peer (default 0.25)")
    g = ap.add_argument_group("sensor")
    g.add_argument("--sensor-listen", type=float, default=3.0, metavar="S",
                   help="read the DoA receiver this long (default 3)")
    g = ap.add_argument_group("disk")
    g.add_argument("--run-dir", default=None, metavar="DIR",
                   help="where runs are recorded (default: the config's run_dir; the "
                   "systemd units use /var/lib/pfleet/runs)")
    g.add_argument("--min-free-mb", type=float, default=2048.0, metavar="MB",
                   help="free space needed (default 2048)")
    add_log_level(ap, "WARNING")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point (``pfleet preflight``)."""
    a = build_parser().parse_args(argv)
    setup_logging(a.log_level)
    for name in ("heartbeat_timeout", "gps_timeout", "peer_timeout", "listen_for",
                 "max_clock_offset", "sensor_listen"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v > 0):
            build_parser().error(f"--{name.replace('_', '-')} must be > 0")
    checks = gather(a)
    code = exit_code(checks, a.allow_warn)
    if a.json:
        print(json.dumps({"config": a.config, "ok": code == 0,
                          "checks": [asdict(c) for c in checks]}, indent=2, default=str))
    else:
        for c in checks:
            print(format_line(c))
        print("preflight: " + ("all checks passed" if code == 0 else "NOT ready: " + ", ".join(
            c.name for c in checks if c.status in (FAIL, WARN))))
    sys.stdout.flush()
    return code


if __name__ == "__main__":
    sys.exit(main())
