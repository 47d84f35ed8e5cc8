"""Every shipped deploy file parses and validates: agent configs, the mission, Zenoh JSON5
and the systemd units (key fields, and ``systemd-analyze verify`` where available)."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from agent.applied import applied
from agent.config import load_config
from agent.mission import load as load_mission
from protocol.limits import ZENOH_RX_MAX_MESSAGE_SIZE

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
UNITS = ("pfleet-agent@.service", "pfleet-target@.service", "pfleet-base.service")
REFERENCE = {"base": "192.168.50.10", "a1": "192.168.50.11", "a2": "192.168.50.12",
             "t": "192.168.50.13"}


def _unit(name: str) -> configparser.ConfigParser:
    """A unit file as sections of keys (systemd's syntax is ini-like enough for this)."""
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # keep key case
    cp.read_string((DEPLOY / "systemd" / name).read_text())
    return cp


def _shipped() -> list[Path]:
    """Every TOML file the project ships: deploy configs, agent examples, missions."""
    return sorted([*(DEPLOY / "config").glob("*.toml"), *(ROOT / "agent" / "examples")
                   .glob("*.toml"), *(ROOT / "sim" / "missions").glob("*.toml")])


@pytest.mark.parametrize("path", _shipped(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_shipped_file_loads_through_the_real_loaders(path: Path) -> None:
    """A mission file loads as a mission (filters through the estimator factory); a
    vehicle config as a vehicle config in the field form (no mission settings in it)."""
    import tomllib

    data = tomllib.loads(path.read_text())
    if "vehicles" in data:
        m = load_mission(path)
        assert m.agents and m.agent.filters
    else:
        cfg = load_config(path)
        assert cfg.deprecations == (), cfg.deprecations
        assert set(data) <= {"seed", "run_dir", "mission_cache", "vehicle", "mavlink", "zenoh",
                             "mesh", "sensor", "security"}


@pytest.mark.parametrize("name", ["a1", "a2", "t"])
def test_vehicle_configs_run_the_field_mission(name: str) -> None:
    cfg = load_config(DEPLOY / "config" / f"{name}.toml")
    mission = load_mission(DEPLOY / "config" / "mission.toml")
    assert cfg.vehicle.id == name
    ap = applied(cfg, mission)  # the vehicle accepts it (listed, same role, same prefix)
    assert ap.frame.lat0 == mission.datum[0]
    # the field Zenoh config, next to the file (a symlink to peer-wifi.json5 in the repo)
    assert cfg.zenoh.config_file == DEPLOY / "config" / "zenoh.json5"
    assert cfg.zenoh.config_file.resolve() == (DEPLOY / "zenoh" / "peer-wifi.json5").resolve()
    assert cfg.mavlink.endpoint.startswith("/dev/tty")
    assert cfg.mission_cache_path.parent == Path("/var/lib/pfleet/runs")  # the unit's state dir
    if cfg.is_agent:
        assert [f.name for f in ap.filters] == [f.name for f in mission.agent.filters]
        # what the boats ran before the mission became the one source: r_max 0.8 m
        # default, Bayes tiles at 1 Hz
        assert ap.filter("pf").params.get("r_max") is None
        assert ap.filter("bayes").gossip_rate_hz == 1.0


def test_agent_configs_differ_only_in_identity() -> None:
    a1 = load_config(DEPLOY / "config" / "a1.toml")
    a2 = load_config(DEPLOY / "config" / "a2.toml")
    assert a1.vehicle.id != a2.vehicle.id and a1.seed != a2.seed
    assert a1.sensor.seed != a2.sensor.seed
    assert a1.prefix == a2.prefix and a1.security == a2.security
    assert a1.zenoh.config_file == a2.zenoh.config_file and a1.zenoh.listen != a2.zenoh.listen
    # each its own autopilot (sysid pin, MAVLink signing key), the rest alike
    assert (a1.mavlink.sysid, a2.mavlink.sysid) == (1, 2)
    assert a1.mavlink.signing_key_file != a2.mavlink.signing_key_file
    assert replace(a1.mavlink, sysid=None, signing_key_file=None) == \
        replace(a2.mavlink, sysid=None, signing_key_file=None)


def test_commented_mavlink_alternatives_are_valid_endpoints() -> None:
    """The commented serial/UDP examples are pymavlink strings the config accepts."""
    from agent.config import parse_config

    text = (DEPLOY / "config" / "a1.toml").read_text()
    alts = re.findall(r'^# endpoint = "([^"]+)"', text, re.M)
    assert any(a.startswith("udpin:") for a in alts) and any(",921600" in a for a in alts)
    import tomllib

    data = tomllib.loads(text)
    for alt in alts:
        data["mavlink"]["endpoint"] = alt
        assert parse_config(data, DEPLOY / "config").mavlink.endpoint == alt


def test_mission_validates() -> None:
    m = load_mission(DEPLOY / "config" / "mission.toml")
    assert {v.id for v in m.vehicles} == {"a1", "a2", "t"}
    assert m.target.id == "t" and len(m.agents) == 2
    assert m.dropouts, "the field mission carries the paper's dropout schedule"


@pytest.mark.parametrize("path", sorted((DEPLOY / "zenoh").glob("*.json5")), ids=lambda p: p.name)
def test_zenoh_configs_load(path: Path) -> None:
    import json

    import zenoh

    from protocol.mesh import make_config

    conf = zenoh.Config.from_file(str(path))
    assert make_config({"config_file": str(path)}) is not None
    mode = json.loads(conf.get_json("mode"))
    assert mode in ("peer", "router")
    # each host listens on its own address (its vehicle config / --listen), never 0.0.0.0
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert not re.search(r"/(0\.0\.0\.0|\[::\]):", path.read_text())
    if path.name != "peer-multicast.json5":
        connect = json.loads(conf.get_json("connect/endpoints"))
        assert all(e.startswith("tls/") and e.endswith(":7447") for e in connect)
        hosts = {e.split("/")[1].rsplit(":", 1)[0] for e in connect}
        expected = set(REFERENCE.values()) - ({REFERENCE["base"]} if mode == "router" else set())
        assert hosts == expected, "every fleet member's reference address"
        assert not json.loads(conf.get_json("scouting/multicast/enabled"))
    else:
        assert json.loads(conf.get_json("scouting/multicast/enabled"))
    # secure and bounded by default (docs/security.md)
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == \
        ZENOH_RX_MAX_MESSAGE_SIZE
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


@pytest.mark.parametrize("name", ["a1", "a2", "t"])
def test_vehicle_configs_are_secure_by_default(name: str) -> None:
    cfg = load_config(DEPLOY / "config" / f"{name}.toml")
    assert not cfg.security.insecure and cfg.security.keys_dir == Path("/etc/pfleet/keys")
    assert cfg.mavlink.signing_key_file == Path(f"/etc/pfleet/keys/{name}.mavlink.key")
    assert cfg.mavlink.sysid == {"a1": 1, "a2": 2, "t": 10}[name]
    assert cfg.zenoh.listen == (f"tls/{REFERENCE[name]}:7447",)
    assert not re.search(r"0\.0\.0\.0:", (DEPLOY / "config" / f"{name}.toml").read_text())


@pytest.mark.parametrize("name", UNITS)
def test_unit_key_fields(name: str) -> None:
    u = _unit(name)
    svc = u["Service"]
    start = svc["ExecStart"]
    assert "/opt/pfleet/bin/pfleet" in start
    if name == "pfleet-base.service":
        assert "pfleet base --mission /etc/pfleet/mission.toml" in start
    else:
        assert "pfleet agent --config /etc/pfleet/%i.toml" in start
    assert "--run-dir" in start and "${STATE_DIRECTORY}/runs/" in start
    assert svc["StateDirectory"] == "pfleet"  # /var/lib/pfleet survives reboots, pfleet's
    # not root: its own user, no privileges to gain, the system read-only
    assert svc["User"] == svc["Group"] == "pfleet"
    assert svc["NoNewPrivileges"] == "yes" and svc["CapabilityBoundingSet"] == ""
    assert svc["ProtectSystem"] == "strict" and svc["ProtectHome"] == "yes"
    assert svc["Restart"] == "on-failure"
    assert u["Unit"]["StartLimitIntervalSec"] == "0"  # restarts never stop (late WiFi)
    assert svc["StandardOutput"] == "journal" and svc["StandardError"] == "journal"
    assert svc["KillSignal"] == "SIGTERM"
    assert 0 < int(svc["TimeoutStopSec"]) <= 10
    assert u["Install"]["WantedBy"] == "multi-user.target"
    assert "network-online.target" in u["Unit"]["After"]


def test_everything_the_services_write_lies_in_their_state_directory() -> None:
    """ProtectSystem=strict leaves only StateDirectory (/var/lib/pfleet) writable: every
    path a shipped config or unit writes must lie there, or that write fails on the boat."""
    state = Path("/var/lib/pfleet")
    for name in ("a1", "a2", "t"):
        cfg = load_config(DEPLOY / "config" / f"{name}.toml")
        for path in (cfg.run_dir, cfg.mission_cache_path, cfg.security.state_dir):
            assert path.is_relative_to(state), (name, path)
    base = _unit("pfleet-base.service")["Service"]["ExecStart"]
    (state_dir,) = re.findall(r"--state-dir (\S+)", base)
    assert Path(state_dir).is_relative_to(state)


@pytest.mark.parametrize("name", UNITS)
def test_units_are_sandboxed(name: str, tmp_path: Path) -> None:
    """``systemd-analyze security``'s exposure score (0 safe .. 10 unsafe): the units ran
    as root unsandboxed at 9.6 ("UNSAFE"); 3 keeps them within its "OK" band."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed")
    unit = tmp_path / name.replace("@", "@x")
    unit.write_text((DEPLOY / "systemd" / name).read_text()
                    .replace("/opt/pfleet/bin/pfleet", shutil.which("true") or "/bin/true"))
    r = subprocess.run([tool, "security", "--offline=yes", str(unit)], capture_output=True,
                       text=True, timeout=60)
    if "--offline" in r.stderr and "unrecognized" in r.stderr:
        pytest.skip("systemd-analyze security has no --offline (systemd < 250)")
    level = re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout)
    assert level, r.stdout + r.stderr
    assert float(level.group(1)) <= 3.0, r.stdout


def test_units_verify_with_systemd_analyze(tmp_path: Path) -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed")
    true = shutil.which("true")
    assert true is not None
    names = {"pfleet-agent@.service": "pfleet-agent@a1.service",
             "pfleet-target@.service": "pfleet-target@t.service",
             "pfleet-base.service": "pfleet-base.service"}
    for src, dst in names.items():
        # the real binary lives under /opt/pfleet only after install.sh: stand in /bin/true
        text = (DEPLOY / "systemd" / src).read_text().replace("/opt/pfleet/bin/pfleet", true)
        (tmp_path / dst).write_text(text)
    r = subprocess.run([tool, "verify", "--man=no", *[str(tmp_path / d) for d in names.values()]],
                       capture_output=True, text=True, timeout=60)
    complaints = [ln for ln in (r.stdout + r.stderr).splitlines()
                  if "pfleet" in ln or "Unknown" in ln or "Invalid" in ln]
    assert r.returncode == 0 and not complaints, r.stdout + r.stderr
