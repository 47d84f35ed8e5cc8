"""``pfleet preflight``: the pure verdicts directly, then the real command against nothing
(a missing autopilot) and against a real ``pfleet vehicle-sim`` and a real Zenoh peer."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agent.preflight import (
    FAIL,
    PASS,
    SKIP,
    WARN,
    Check,
    check_clock,
    check_config,
    check_disk,
    check_gps,
    check_heartbeat,
    check_peers,
    exit_code,
    is_own_endpoint,
    split_endpoint,
)
from protocol.ports import free_port

ROOT = Path(__file__).resolve().parents[1]
LAT, LON = 42.2935, -71.7480


# ------------------------------------------------------------------------- pure verdicts
def test_config_verdict() -> None:
    assert check_config("a.toml", None, "agent a1, 3 filters").status == PASS
    bad = check_config("a.toml", "vehicle.id: required key missing")
    assert bad.status == FAIL and "vehicle.id" in bad.detail and bad.fix


def test_heartbeat_verdict() -> None:
    ok = check_heartbeat("/dev/ttyACM0,115200", 5, True, sysid=3, mode="HOLD")
    assert ok.status == PASS and "sysid 3" in ok.detail
    miss = check_heartbeat("udpin:0.0.0.0:14550", 2.5, False)
    assert miss.status == FAIL and "no autopilot heartbeat" in miss.detail
    assert "2.5 s" in miss.detail
    err = check_heartbeat("/dev/ttyACM0", 5, False, "No such file or directory")
    assert err.status == FAIL and "cannot open /dev/ttyACM0" in err.detail
    assert "dialout" in err.fix and "SERIAL" in err.fix


@pytest.mark.parametrize(("fix", "sats", "status"), [
    (3, 10, PASS), (6, 6, PASS), (3, 5, FAIL), (2, 12, FAIL), (0, 0, FAIL), (None, None, FAIL),
])
def test_gps_verdict(fix: int | None, sats: int | None, status: str) -> None:
    c = check_gps(fix, sats, min_satellites=6, timeout_s=5)
    assert c.status == status
    if status == FAIL:
        assert c.fix


def test_peers_verdict() -> None:
    eps = {"tcp/192.168.50.10:7447": "ok", "tcp/192.168.50.11:7447": "self",
           "tcp/192.168.50.12:7447": "ok", "quic/192.168.50.13:7447": "unchecked"}
    ok = check_peers("a1", eps, ["a1", "a2", "base"])
    assert ok.status == PASS and "2/2 endpoints reachable" in ok.detail and "a2, base" in ok.detail
    down = check_peers("a1", {**eps, "tcp/192.168.50.12:7447": "Connection refused"}, ["a1"])
    assert down.status == FAIL and "192.168.50.12:7447: Connection refused" in down.detail
    missing = check_peers("a1", eps, ["a2"], expect=["a2", "t"])
    assert missing.status == FAIL and "not seen: t" in missing.detail
    assert check_peers("a1", {}, ["a1"]).status == FAIL       # multicast, nobody seen
    assert check_peers("a1", {}, ["a1", "t"]).status == PASS  # multicast, someone seen


def test_clock_verdict() -> None:
    assert check_clock({}, 0.25, 3).status == WARN
    good = check_clock({"a2": [0.01, 0.02, 0.015], "t": [-0.05]}, 0.25)
    assert good.status == PASS and "a2 +0.015 s" in good.detail
    off = check_clock({"a2": [0.01], "t": [1.9, 2.0, 2.1, 40.0]}, 0.25)
    assert off.status == WARN and "t is off by +2.050 s" in off.detail  # median, not mean
    assert "chrony" in off.fix


def test_disk_verdict() -> None:
    assert check_disk("/r", "/", 10**10, True, 2048).status == PASS
    low = check_disk("/r", "/", 10**8, True, 2048)
    assert low.status == FAIL and "need 2048 MB" in low.detail
    assert check_disk("/r", "/", 10**10, False).status == FAIL
    assert check_disk("/r", "/", None, False, error="Permission denied").status == FAIL


def test_exit_code_and_endpoint_helpers() -> None:
    p, w, f, s = (Check("x", st, "") for st in (PASS, WARN, FAIL, SKIP))
    assert exit_code([p, s]) == 0
    assert exit_code([p, w]) == 1 and exit_code([p, w], allow_warn=True) == 0
    assert exit_code([p, f], allow_warn=True) == 1
    assert split_endpoint("tcp/10.0.0.2:7447") == ("tcp", "10.0.0.2", 7447)
    assert split_endpoint("tls/[::1]:7447") == ("tls", "::1", 7447)
    assert split_endpoint("serial//dev/ttyUSB0") is None
    assert is_own_endpoint("127.0.0.1", 7447, ["tcp/0.0.0.0:7447"])
    assert not is_own_endpoint("127.0.0.1", 7448, ["tcp/0.0.0.0:7447"])
    assert not is_own_endpoint("192.0.2.1", 7447, ["tcp/0.0.0.0:7447"])  # not this machine


# ------------------------------------------------------------------------- real processes
def _free_port(kind: int) -> int:
    return free_port(kind)


def _config(tmp: Path, mport: int, zlisten: int, zpeer: int) -> Path:
    """deploy/config/a1.toml with loopback MAVLink and Zenoh endpoints, run dir and
    mission cache in tmp."""
    text = (ROOT / "deploy" / "config" / "a1.toml").read_text()
    text = re.sub(r'^endpoint = .*$', f'endpoint = "udpin:127.0.0.1:{mport}"', text, flags=re.M)
    text = re.sub(r'^run_dir = .*$', f'run_dir = "{tmp / "runs"}"', text, flags=re.M)
    text = re.sub(r'^mission_cache = .*$', f'mission_cache = "{tmp / "a1.mission"}"', text,
                  flags=re.M)  # never the host's /var/lib/pfleet
    text = re.sub(r'^config_file = "zenoh.json5".*\nlisten = .*$',
                  f'listen = ["tcp/127.0.0.1:{zlisten}"]\n'
                  f'connect = ["tcp/127.0.0.1:{zpeer}"]\nmulticast_scouting = false',
                  text, flags=re.M)
    # a bench: these checks are about the autopilot and the mesh (security: its own test)
    text = re.sub(r"^\[security\].*", "[security]\ninsecure = true", text,
                  flags=re.M | re.S)
    text = re.sub(r"^(sysid|signing_key_file) = .*\n", "", text, flags=re.M)
    path = tmp / "a1.toml"
    path.write_text(text)
    return path


def _preflight(cfg: Path, *extra: str, timeout: float = 60) -> tuple[int, dict]:
    r = subprocess.run([sys.executable, "-m", "pfleet_cli", "preflight", "--config", str(cfg),
                        "--json", *extra], capture_output=True, text=True, timeout=timeout,
                       cwd=ROOT)
    assert r.stdout.strip(), r.stderr
    return r.returncode, json.loads(r.stdout)


def _by_name(doc: dict) -> dict[str, dict]:
    return {c["name"]: c for c in doc["checks"]}


@pytest.fixture
def vehicle_sim() -> Iterator[int]:
    """A real ``pfleet vehicle-sim`` sending MAVLink to 127.0.0.1:PORT; yields PORT."""
    port = _free_port(socket.SOCK_DGRAM)
    p = subprocess.Popen([sys.executable, "-m", "pfleet_cli", "vehicle-sim", "--id", "a1",
                          "--mavlink", f"udpout:127.0.0.1:{port}", "--lat", str(LAT),
                          "--lon", str(LON), "--satellites", "11", "--duration", "60"],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield port
    finally:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.mark.integration
def test_missing_autopilot_is_reported_clearly(tmp_path: Path) -> None:
    mport = _free_port(socket.SOCK_DGRAM)
    cfg = _config(tmp_path, mport, _free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_STREAM))
    code, doc = _preflight(cfg, "--heartbeat-timeout", "1", "--listen", "0.5",
                           "--peer-timeout", "0.5")
    assert code == 1 and doc["ok"] is False
    c = _by_name(doc)
    assert c["config"]["status"] == PASS
    hb = c["heartbeat"]
    assert hb["status"] == FAIL
    assert f"no autopilot heartbeat on udpin:127.0.0.1:{mport} within 1 s" in hb["detail"]
    assert hb["fix"]
    assert c["gps"]["status"] == SKIP
    assert c["peers"]["status"] == FAIL and "Connection refused" in c["peers"]["detail"]
    assert c["disk"]["status"] == PASS
    # the human form says the same on one line per check, with the fix
    r = subprocess.run([sys.executable, "-m", "pfleet_cli", "preflight", "--config", str(cfg),
                        "--heartbeat-timeout", "1", "--skip", "peers", "--skip", "clock"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 1
    lines = r.stdout.splitlines()
    assert any(ln.startswith("FAIL  heartbeat  no autopilot heartbeat") for ln in lines)
    assert any(ln.strip().startswith("fix: is the autopilot powered") for ln in lines)
    assert lines[-1] == "preflight: NOT ready: security, heartbeat"  # insecure bench: WARN


@pytest.mark.integration
def test_a_missing_signing_key_is_a_failed_check_not_a_crash(tmp_path: Path) -> None:
    # preflight is what a field team runs before the keys are in place: it crashed
    # with a traceback when the MAVLink signing key file was missing
    cfg = _config(tmp_path, _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM),
                  _free_port(socket.SOCK_STREAM))
    missing = tmp_path / "no-such.mavlink.key"
    cfg.write_text(cfg.read_text().replace(
        "[mavlink]\n", f'[mavlink]\nsigning_key_file = "{missing}"\n', 1))
    code, doc = _preflight(cfg, "--heartbeat-timeout", "1", "--skip", "peers", "--skip",
                           "clock")
    assert code == 1
    hb = _by_name(doc)["heartbeat"]
    assert hb["status"] == FAIL and f"cannot read signing key file {missing}" in hb["detail"]
    assert _by_name(doc)["gps"]["status"] == SKIP
    assert _by_name(doc)["disk"]["status"] == PASS  # the checks after it still ran


@pytest.mark.integration
def test_bad_config_fails_first_line(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text((ROOT / "deploy" / "config" / "t.toml").read_text()
                   .replace('id = "t"', 'id = "t"\ncolour = "red"'))
    code, doc = _preflight(cfg)
    c = _by_name(doc)
    assert code == 1 and c["config"]["status"] == FAIL
    assert "vehicle.colour: unknown key" in c["config"]["detail"]
    assert all(c[n]["status"] == SKIP for n in ("heartbeat", "gps", "peers", "clock", "disk"))


@pytest.mark.integration
def test_passes_against_vehicle_sim_and_a_peer(tmp_path: Path, vehicle_sim: int) -> None:
    """Heartbeat and GPS pass on a real vehicle-sim; a real Zenoh peer whose clock runs
    1.5 s ahead is reachable, seen by liveliness, and its clock offset is flagged."""
    from protocol.keys import Keys
    from protocol.mesh import Mesh
    from protocol.messages import Health

    zpeer = _free_port(socket.SOCK_STREAM)
    cfg = _config(tmp_path, vehicle_sim, _free_port(socket.SOCK_STREAM), zpeer)
    keys = Keys("pfleet")
    with Mesh({"listen": [f"tcp/127.0.0.1:{zpeer}"], "multicast_scouting": False}, keys) as m:
        m.declare_token(keys.liveliness("a2", "agent"))
        pub = m.publisher(keys.health("a2"))
        proc = subprocess.Popen(
            [sys.executable, "-m", "pfleet_cli", "preflight", "--config", str(cfg), "--json",
             "--heartbeat-timeout", "10", "--gps-timeout", "10", "--listen", "3",
             "--expect", "a2"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        try:
            while proc.poll() is None:
                pub.put(Health("a2", "agent", time.time() + 1.5))
                time.sleep(0.1)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    doc = json.loads(out)
    c = _by_name(doc)
    assert c["heartbeat"]["status"] == PASS, c["heartbeat"]
    assert "sysid 1" in c["heartbeat"]["detail"]
    assert c["gps"]["status"] == PASS and "11 satellites" in c["gps"]["detail"]
    assert c["peers"]["status"] == PASS, c["peers"]
    assert c["peers"]["data"]["members"] == ["a2"]
    clock = c["clock"]
    assert clock["status"] == WARN, clock
    assert clock["data"]["median_offset_s"]["a2"] == pytest.approx(1.5, abs=0.3)
    assert proc.returncode == 1  # the warning keeps it from passing ...
    assert doc["ok"] is False


def test_security_check_fails_without_keys_or_signing_unless_insecure(tmp_path: Path) -> None:
    """The shipped a1.toml asks for keys, MAVLink signing and a pinned sysid."""
    from agent.config import load_config
    from agent.preflight import Check
    from agent.preflight_security import check_security
    from protocol.pki import init_ca, issue

    def check(text: str) -> Check:
        p = tmp_path / "a1.toml"
        p.write_text(text)
        return check_security(load_config(p), Check, PASS, WARN, FAIL)

    shipped = (ROOT / "deploy" / "config" / "a1.toml").read_text()
    c = check(shipped)  # no /etc/pfleet/keys on this machine
    assert c.status == FAIL and "a1" in c.detail and c.fix
    keys = tmp_path / "keys"
    init_ca(keys)
    issue(keys, "a1", "agent")
    ours = shipped.replace("/etc/pfleet/keys", str(keys))
    assert check(ours).status == PASS, check(ours).detail
    unsigned = re.sub(r"^signing_key_file = .*\n", "", ours, flags=re.M)
    assert check(unsigned).status == FAIL and "signing" in check(unsigned).detail
    unpinned = re.sub(r"^sysid = .*\n", "", ours, flags=re.M)
    assert check(unpinned).status == FAIL and "sysid" in check(unpinned).detail
    bench = re.sub(r"^\[security\].*", "[security]\ninsecure = true\n", unsigned,
                   flags=re.M | re.S)
    assert check(bench).status == WARN and "INSECURE" in check(bench).detail


def test_security_check_fails_when_the_services_user_cannot_read_the_keys(tmp_path: Path):
    """Keys installed for root only (before the units ran as ``pfleet``) would stop the
    service at start: preflight says so, with the command that fixes it."""
    from agent.config import load_config
    from agent.preflight import Check
    from agent.preflight_security import check_security, key_files, readable_by
    from tests.fleetdoc import shipped_a1_with_keys

    # under /tmp (searchable by everyone), not pytest's own 0700 directory
    top = Path(tempfile.mkdtemp(prefix="pfleet-keys-", dir="/tmp"))
    try:
        top.chmod(0o755)
        keys = top / "keys"
        cfg = load_config(shipped_a1_with_keys(keys, tmp_path / "a1.toml"))
        service = (54321, {54321})  # owns none of these files, in none of their groups
        for p in key_files(cfg):
            p.chmod(0o600)  # the owner's alone, as the install before the change left them
        assert not readable_by(keys / "a1.key", *service)
        c = check_security(cfg, Check, PASS, WARN, FAIL, service)
        assert c.status == FAIL and "cannot read" in c.detail
        assert "install.sh --keys DIR --id a1" in c.detail
        assert check_security(cfg, Check, PASS, WARN, FAIL, None).status == PASS  # no user
        if os.geteuid() == 0:  # only root can hand files to another group: as install.sh
            for p in [keys, *key_files(cfg)]:
                os.chown(p, -1, 54321)
                p.chmod(0o750 if p.is_dir() else 0o640)
            assert readable_by(keys / "a1.key", *service)
            assert check_security(cfg, Check, PASS, WARN, FAIL, service).status == PASS
    finally:
        shutil.rmtree(top, ignore_errors=True)
