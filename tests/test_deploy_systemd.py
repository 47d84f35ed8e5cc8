"""The shipped units under a real systemd: the reference field setup (base station, a1,
a2, target) started by ``systemctl`` on one host, with deploy/'s configs, units and
sandbox as they ship (:mod:`tests.systemd_lab`: a private systemd on an overlay of the
machine, in its own network namespace holding the reference addresses).

What the lab installs in place of ``install.sh``'s venv (which needs the package index):
``/opt/pfleet/venv`` from the system's ``/usr/bin/python3`` whose ``.pth`` adds this
checkout (read-only at ``/opt/pfleet/src``) and the test venv's dependencies (read-only
at ``/opt/pfleet/deps``); ``/opt/pfleet/bin/pfleet`` as install.sh links it. The keys go
in with ``install.sh --keys`` (which creates the ``pfleet`` user inside the lab). Test
edits of the shipped configs: each autopilot on its own UDP port (the four hosts share
one loopback), and ``pfleet vehicle-sim`` behind it as a transient unit.

What it proves: every service runs as ``pfleet`` with the sandbox applied (seccomp
filter, no new privileges, no capabilities), writes only under ``/var/lib/pfleet``,
logs to the journal without a permission error, forms the mesh and applies the
mission; a killed agent is restarted into a new run directory; a configuration error
(exit 2) is not restarted; ``systemctl stop`` ends every service cleanly.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.netns_lab import estimate_errors, fleet_keys, read_records
from tests.systemd_lab import LabUnavailable, SystemdLab, unavailable_reason

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
VEHICLES = ("a1", "a2", "t")
PORTS = {"a1": 14551, "a2": 14552, "t": 14553}  # one loopback for the four hosts
SERVICES = ("pfleet-base.service", "pfleet-agent@a1.service", "pfleet-agent@a2.service",
            "pfleet-target@t.service")
SYSTEM_PYTHON = Path("/usr/bin/python3")
TRACK_M = 8.0  # as tests/test_deploy_netns.py
#: the agents' unit sets Nice=-5 (their filters ahead of other work), the others none
NICE = {s: -5 if "agent@" in s else 0 for s in SERVICES}
#: journal lines that mean the sandbox or the install is in the way
TROUBLE = re.compile(r"Traceback|Permission denied|Operation not permitted|"
                     r"Read-only file system|No such file or directory")


def _skip_reason() -> str | None:
    reason = unavailable_reason()
    if reason is not None:
        return reason
    if not SYSTEM_PYTHON.exists():
        return f"no {SYSTEM_PYTHON} to build the lab's /opt/pfleet/venv on"
    minor = subprocess.run([str(SYSTEM_PYTHON), "-c", "import sys; print(sys.version_info[:2])"],
                           capture_output=True, text=True).stdout.strip()
    if minor != str(sys.version_info[:2]):
        return (f"{SYSTEM_PYTHON} is Python {minor}, the test venv's dependencies are built "
                f"for {sys.version_info[:2]}")
    return None


def _install(lab: SystemdLab, keys: Path) -> None:
    """/opt/pfleet as install.sh lays it out, the fleet keys, configs and units."""
    lab.run(str(SYSTEM_PYTHON), "-m", "venv", "--without-pip", "/opt/pfleet/venv")
    site = lab.run("/opt/pfleet/venv/bin/python", "-c",
                   "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip()
    (lab.path(site) / "pfleet-lab.pth").write_text(
        "/opt/pfleet/src\nimport site; site.addsitedir('/opt/pfleet/deps')\n")
    script = lab.path("/opt/pfleet/venv/bin/pfleet")
    script.write_text("#!/opt/pfleet/venv/bin/python\nimport sys\nfrom pfleet_cli import main\n"
                      "sys.exit(main())\n")
    script.chmod(0o755)
    lab.path("/opt/pfleet/bin").mkdir()
    lab.path("/opt/pfleet/bin/pfleet").symlink_to("/opt/pfleet/venv/bin/pfleet")

    shutil.copytree(keys, lab.path("/var/tmp/fleet-keys"))
    for vid in ("base", *VEHICLES):
        lab.run("/opt/pfleet/src/deploy/install.sh", "--keys", "/var/tmp/fleet-keys",
                "--id", vid)
    etc = lab.path("/etc/pfleet")
    shutil.copy(DEPLOY / "config" / "mission.toml", etc)
    shutil.copy(DEPLOY / "config" / "zenoh.json5", etc)
    for vid in VEHICLES:
        text, n = re.subn(r"^endpoint = .*$", f'endpoint = "udpin:127.0.0.1:{PORTS[vid]}"',
                          (DEPLOY / "config" / f"{vid}.toml").read_text(), flags=re.M)
        assert n == 1
        (etc / f"{vid}.toml").write_text(text)
    for unit in (DEPLOY / "systemd").glob("*.service"):
        shutil.copy(unit, lab.path("/etc/systemd/system"))
    lab.run("systemctl", "daemon-reload")


def _simulator(vid: str, mavlink: str) -> list[str]:
    """``vid``'s autopilot: the ``pfleet vehicle-sim`` command on ``mavlink``, signing
    with the vehicle's MAVLink key, at its mission start."""
    from agent.geo import LocalFrame
    from agent.mission import parse

    mission = parse((DEPLOY / "config" / "mission.toml").read_text())
    v = mission.vehicle(vid)
    lat, lon = (float(x) for x in LocalFrame(*mission.datum).to_latlon(*v.start))
    return ["/opt/pfleet/bin/pfleet", "vehicle-sim", "--id", vid, "--sysid", str(v.sysid),
            "--mavlink", mavlink, "--lat", f"{lat:.9f}", "--lon", f"{lon:.9f}",
            "--heading", str(v.heading_deg),
            "--signing-key-file", f"/var/tmp/fleet-keys/{vid}.mavlink.key"]


def _start_simulator(lab: SystemdLab, vid: str, mavlink: str) -> None:
    """:func:`_simulator` as a transient unit ``sim-<vid>``."""
    lab.run("systemd-run", f"--unit=sim-{vid}", "--collect", *_simulator(vid, mavlink))


def _wait(what: str, ok, timeout: float, why=lambda: "") -> None:
    deadline = time.monotonic() + timeout
    while not ok():
        assert time.monotonic() < deadline, f"{what} not within {timeout:.0f} s: {why()}"
        time.sleep(0.3)


def _status(lab: SystemdLab, pid: str) -> dict[str, str]:
    text = lab.path(f"/proc/{pid}/status").read_text()
    return dict(line.split(":\t", 1) for line in text.splitlines() if ":\t" in line)


def _runs(lab: SystemdLab, vid: str) -> list[Path]:
    return sorted(lab.path("/var/lib/pfleet/runs").glob(f"*-{vid}"))


@contextlib.contextmanager
def _installed_lab(tmp_path: Path, multi_user: bool = False) -> Iterator[SystemdLab]:
    """A booted systemd lab with pfleet, the fleet keys, configs and units installed."""
    reason = _skip_reason()
    if reason is not None:
        pytest.skip(f"systemd lab unavailable: {reason}")
    keys = fleet_keys(tmp_path)
    deps = Path(sysconfig.get_paths()["purelib"])
    binds = {ROOT: "/opt/pfleet/src", deps: "/opt/pfleet/deps"}
    booted = SystemdLab(tmp_path / "lab", binds=binds, multi_user=multi_user)
    try:
        booted.__enter__()
    except LabUnavailable as e:  # this machine cannot host one (not pfleet's doing)
        pytest.skip(f"systemd lab unavailable: {str(e)[:500]}")
    try:
        _install(booted, keys)
        yield booted
    finally:
        booted.close()


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[SystemdLab]:
    with _installed_lab(tmp_path) as booted:
        yield booted


def test_the_shipped_units_run_the_field_setup_under_systemd(lab: SystemdLab) -> None:
    journals = lambda: {s: lab.journal(s)[-2000:] for s in SERVICES}  # noqa: E731
    for vid in VEHICLES:
        _start_simulator(lab, vid, f"udpout:127.0.0.1:{PORTS[vid]}")
    lab.run("systemctl", "start", *SERVICES, timeout=120)
    _wait("every service active", lambda: all(
        lab.unit(s, "ActiveState")["ActiveState"] == "active" for s in SERVICES), 30,
        journals)
    # the mission reached every vehicle (each caches what it accepted)
    _wait("the mission accepted by every vehicle", lambda: all(
        lab.path(f"/var/lib/pfleet/runs/{v}.mission").exists() for v in VEHICLES), 60,
        journals)

    # every service is pfleet's, sandboxed, and only writes under /var/lib/pfleet
    uid = lab.run("id", "-u", "pfleet").stdout.strip()
    for s in SERVICES:
        pid = lab.unit(s, "MainPID")["MainPID"]
        st = _status(lab, pid)
        assert st["Uid"].split() == [uid] * 4, (s, st["Uid"])
        assert st["NoNewPrivs"] == "1" and st["Seccomp"] == "2", (s, st)
        assert int(st["CapEff"], 16) == 0 and int(st["CapBnd"], 16) == 0, (s, st)
        # the units' Nice= is applied before the capabilities go (field 19 of stat)
        stat = lab.path(f"/proc/{pid}/stat").read_text()
        nice = int(stat.rsplit(")", 1)[1].split()[16])
        assert nice == NICE[s], (s, nice)
    for vid in ("base", *VEHICLES):
        (run,) = _runs(lab, vid)
        assert run.stat().st_uid == int(uid)
    written = [str(p.relative_to(lab.upper)) for p in lab.upper.rglob("*")
               if p.lstat().st_uid == int(uid)]
    assert written and all(w.startswith("var/lib/pfleet") for w in written), written
    time.sleep(8.0)  # some tracking to record
    t_kill = time.time()

    # a killed agent is restarted, into a new run directory
    pid = lab.unit("pfleet-agent@a1.service", "MainPID")["MainPID"]
    lab.run("kill", "-KILL", pid)

    def restarted() -> bool:
        u = lab.unit("pfleet-agent@a1.service", "MainPID", "NRestarts", "ActiveState")
        return (u["ActiveState"] == "active" and u["NRestarts"] == "1"
                and u["MainPID"] not in ("0", pid))

    _wait("a1 restarted", restarted, 20, journals)
    _wait("a1's second run directory", lambda: len(_runs(lab, "a1")) == 2, 20, journals)

    # a configuration error (no /etc/pfleet/a9.toml: exit 2) is left failed
    lab.run("systemctl", "start", "pfleet-agent@a9.service", check=False)
    time.sleep(4.0)  # two RestartSec
    a9 = lab.unit("pfleet-agent@a9.service", "ActiveState", "NRestarts", "ExecMainStatus")
    assert a9["ActiveState"] == "failed" and a9["NRestarts"] == "0", a9

    # a clean stop: SIGTERM, exit 0, well inside TimeoutStopSec
    t0 = time.monotonic()
    lab.run("systemctl", "stop", *SERVICES, timeout=60)
    stopped = time.monotonic() - t0
    for s in SERVICES:
        u = lab.unit(s, "ActiveState", "Result")
        assert u == {"ActiveState": "inactive", "Result": "success"}, (s, u, journals()[s])
    assert stopped < 5.0, stopped
    for s, text in journals().items():
        bad = [ln for ln in text.splitlines() if TROUBLE.search(ln)]
        assert bad == [], (s, bad)

    # the mesh formed and the agents tracked: from the base station's record
    (base_run,) = _runs(lab, "base")
    recs = read_records(base_run / "base.mcap")
    topics = {r.topic for r in recs}
    assert {f"pfleet/{v}/state" for v in VEHICLES} <= topics, topics
    for vid in ("a1", "a2"):
        assert {f"pfleet/{vid}/filter/{f}/estimate" for f in ("pf", "pf-spread", "bayes")} \
            <= topics, topics
    # both on the target before a1 was killed (its restart starts its filters afresh,
    # which the paper's particle mixing then carries into a2's for a while): the area is
    # 120 m x 80 m, a fix of two agents is good to ~1-3 m
    for vid in ("a1", "a2"):
        err = estimate_errors(recs, vid, "pf-spread", t_kill - 3.0, t_kill)
        print(f"{vid}: {len(err)} estimates, max error {max(err, default=0):.2f} m")
        assert len(err) >= 10 and max(err) < TRACK_M, (vid, err)


A1 = "pfleet-agent@a1.service"


def test_an_agent_whose_wifi_comes_up_late_is_restarted_until_it_is(lab: SystemdLab) -> None:
    """a1 listens on its WiFi address (192.168.50.11), which is not there yet: it exits 1
    and the unit restarts it every 2 s (StartLimitIntervalSec=0: for ever), until the
    address comes and it runs."""
    lab.run("ip", "addr", "del", "192.168.50.11/32", "dev", "lo")
    lab.run("systemctl", "start", A1)
    _wait("three restarts", lambda: int(lab.unit(A1, "NRestarts")["NRestarts"]) >= 3, 30,
          lambda: lab.journal(A1)[-2000:])
    assert "Cannot assign requested address" in lab.journal(A1)
    lab.run("ip", "addr", "add", "192.168.50.11/32", "dev", "lo")

    def running() -> bool:
        runs = _runs(lab, "a1")
        return (lab.unit(A1, "SubState")["SubState"] == "running" and bool(runs)
                and (runs[-1] / "a1.mcap").exists())

    _wait("a1 running once its address is up", running, 20, lambda: lab.journal(A1)[-2000:])
    restarts = lab.unit(A1, "NRestarts")["NRestarts"]
    time.sleep(3.0)  # longer than RestartSec: a running agent is not restarted again
    assert lab.unit(A1, "NRestarts", "SubState") == {"NRestarts": restarts,
                                                      "SubState": "running"}


def _serial_a1(lab: SystemdLab) -> None:
    """a1 with the shipped a1.toml as it is (``/dev/ttyACM0,115200``) and the shipped
    mission in its cache (accepted before, so no base station is needed): the line a
    pseudo-terminal owned by group dialout (mode 0660, as udev makes a USB autopilot's),
    bridged to a simulator (tests/serial_bridge.py)."""
    from agent.mission import parse, to_document
    from agent.mission_cache import store
    from protocol.messages import Mission

    shutil.copy(DEPLOY / "config" / "a1.toml", lab.path("/etc/pfleet/a1.toml"))
    mission = parse((DEPLOY / "config" / "mission.toml").read_text())
    runs = lab.path("/var/lib/pfleet/runs")
    runs.mkdir(parents=True)
    store(runs / "a1.mission", Mission(mission.name, 1, to_document(mission)))
    port = 14561
    _start_simulator(lab, "a1", f"udpin:127.0.0.1:{port}")
    lab.run("systemd-run", "--unit=serial-a1", "--collect", "-p",
            "WorkingDirectory=/opt/pfleet/src", "/opt/pfleet/venv/bin/python", "-m",
            "tests.serial_bridge", "/dev/ttyACM0", str(port))
    # lexists: the link's absolute target is the lab's /dev/pts, not the host's
    _wait("/dev/ttyACM0", lambda: os.path.lexists(lab.path("/dev/ttyACM0")), 10,
          lambda: lab.journal("serial-a1.service"))


def _a1_states(lab: SystemdLab) -> list:
    """a1's own published states, from its (one) run log; a1 stopped first."""
    lab.run("systemctl", "stop", A1)
    (run,) = _runs(lab, "a1")
    return [r for r in read_records(run / "a1.mcap")
            if r.topic in ("pfleet/a1/state", "pfleet/a1/health") and r.message is not None]


def test_a_serial_autopilot_on_the_shipped_endpoint(lab: SystemdLab) -> None:
    """The unit reaches the dialout-owned line through ``SupplementaryGroups=dialout``."""
    _serial_a1(lab)
    lab.run("systemctl", "start", A1)
    _wait("a1 running its cached mission", lambda: "running mission" in lab.journal(A1), 20,
          lambda: lab.journal(A1)[-2000:])
    time.sleep(4.0)
    recs = _a1_states(lab)
    fresh = [r for r in recs if r.topic == "pfleet/a1/state" and not r.message.stale]
    # the state goes out at 5 Hz: most of ~4 s fresh, read over the serial line
    assert len(fresh) >= 10, (len(recs), lab.journal(A1)[-2000:])
    assert not any(TROUBLE.search(ln) for ln in lab.journal(A1).splitlines())


def test_a_serial_port_the_service_may_not_open_is_reported_and_tried_again(
        lab: SystemdLab) -> None:
    """A boat whose autopilot's device is in a group the unit does not have (a drop-in
    here takes dialout away): the agent stays up on the mesh (no restart loop), says why
    in the journal and in its Health, and opens the line once it may (the device given
    to the service's group), without a restart."""
    dropin = lab.path("/etc/systemd/system/pfleet-agent@a1.service.d")
    dropin.mkdir(parents=True)
    (dropin / "no-dialout.conf").write_text("[Service]\nSupplementaryGroups=\n")
    lab.run("systemctl", "daemon-reload")
    _serial_a1(lab)
    lab.run("systemctl", "start", A1)
    _wait("the refusal in the journal", lambda: "Permission denied" in lab.journal(A1), 20,
          lambda: lab.journal(A1)[-2000:])
    journal = lab.journal(A1)
    assert "/dev/ttyACM0" in journal and "dialout" in journal and "Traceback" not in journal
    time.sleep(3.0)  # longer than RestartSec: up, not restarted
    assert lab.unit(A1, "SubState", "NRestarts") == {"SubState": "running", "NRestarts": "0"}
    t_fix = time.time()
    tty = os.readlink(lab.path("/dev/ttyACM0"))
    lab.run("chgrp", "pfleet", tty)  # now the service's own group may open it
    _wait("the line opened", lambda: "/dev/ttyACM0,115200 open" in lab.journal(A1), 10,
          lambda: lab.journal(A1)[-2000:])
    time.sleep(3.0)
    recs = _a1_states(lab)
    said = [r.message.status.get("autopilot", "") for r in recs
            if r.topic == "pfleet/a1/health" and r.log_time_ns / 1e9 < t_fix]
    assert any("Permission denied" in a for a in said), said
    fresh = [r for r in recs if r.topic == "pfleet/a1/state" and not r.message.stale
             and r.log_time_ns / 1e9 > t_fix]
    assert len(fresh) >= 5, len(fresh)  # 5 Hz, within ~3 s of the line opening


_SIM_UNIT = """[Unit]
Description=the autopilot of {vid} (pfleet vehicle-sim, test only)
[Service]
ExecStart={command}
[Install]
WantedBy=multi-user.target
"""


def test_an_enabled_fleet_starts_at_boot_and_a_boat_rebooted_alone_tracks_on(
        tmp_path: Path) -> None:
    """``systemctl enable``, then power cycles: at boot the enabled units start by
    themselves (their ``[Install]`` section) and the fleet runs its mission; the boats
    then reboot without the base station (disabled) and go on tracking from the
    mission each cached on its disk, into a new run directory per boot."""
    with _installed_lab(tmp_path, multi_user=True) as lab:
        for vid in VEHICLES:  # the autopilots, as units that start at boot too
            command = " ".join(_simulator(vid, f"udpout:127.0.0.1:{PORTS[vid]}"))
            lab.path(f"/etc/systemd/system/sim-{vid}.service").write_text(
                _SIM_UNIT.format(vid=vid, command=command))
        sims = [f"sim-{v}.service" for v in VEHICLES]
        lab.run("systemctl", "enable", *SERVICES, *sims)
        assert all(lab.unit(s, "ActiveState")["ActiveState"] == "inactive" for s in SERVICES)

        lab.reboot()  # nothing started by hand from here on
        boot = lambda s: lab.run("journalctl", "-b", "--no-pager", "-o", "cat", "-u", s,  # noqa: E731
                                 check=False).stdout[-2000:]
        _wait("every service up at boot", lambda: all(
            lab.unit(s, "SubState")["SubState"] == "running" for s in SERVICES), 30,
            lambda: {s: boot(s) for s in SERVICES})
        _wait("the mission accepted by every vehicle", lambda: all(
            lab.path(f"/var/lib/pfleet/runs/{v}.mission").exists() for v in VEHICLES), 60,
            lambda: {s: boot(s) for s in SERVICES})
        time.sleep(3.0)

        lab.run("systemctl", "disable", "pfleet-base.service")
        lab.reboot()  # the boats power-cycle; the base station stays off
        agents = [s for s in SERVICES if "agent@" in s or "target@" in s]
        _wait("the boats up again", lambda: all(
            lab.unit(s, "SubState")["SubState"] == "running" for s in agents), 30,
            lambda: {s: boot(s) for s in agents})
        assert lab.unit("pfleet-base.service", "ActiveState")["ActiveState"] == "inactive"
        for s in agents:
            _wait(f"{s} on its cached mission", lambda s=s: "running mission" in boot(s), 20,
                  lambda s=s: boot(s))
        time.sleep(8.0)  # from the uniform prior again: converge and track
        t_end = time.time()
        lab.run("systemctl", "stop", *agents, *sims, timeout=60)
        runs = {v: _runs(lab, v) for v in ("base", *VEHICLES)}
        recs = read_records(runs["a1"][-1] / "a1.mcap")
    assert len(runs["base"]) == 1 and all(len(runs[v]) == 2 for v in VEHICLES), runs
    # a1 heard a2's gossip and the target's state, and tracked, with no base station
    topics = {r.topic for r in recs}
    assert {"pfleet/t/state", "pfleet/a2/filter/pf-spread/particles"} <= topics, topics
    # the grid: from the uniform prior the particle filters' mixing takes from seconds to
    # minutes to converge (docs/estimators.md, "From the uniform start"), the product ~1 s
    err = estimate_errors(recs, "a1", "bayes", t_end - 3.0, t_end)
    print(f"a1 after a reboot without the base station: max error {max(err, default=0):.2f} m")
    assert len(err) >= 10 and max(err) < TRACK_M, err

