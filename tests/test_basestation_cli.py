"""`pfleet base` and `pfleet dropout` as real processes on a real Zenoh mesh (127.0.0.1).

The test process is one more Zenoh peer playing a vehicle process / agent: it
acknowledges (or not) what it receives, exactly as the wire protocol says. These tests
are about re-sending, recording and reporting, so the tools run ``--insecure`` (plain
TCP, unsigned); the secure paths are tests/test_agent_live.py and test_security_*.py.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol import CommandAck, Keys, LinkCommand, Mission, VehicleCommand
from protocol.log import read_log, scan_log
from protocol.ports import free_port

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[1]
MISSION1 = ROOT / "sim" / "missions" / "mission1.toml"


def _port() -> int:
    return free_port()


def _pfleet(*args: str, **kw) -> subprocess.Popen:
    args = (*args, "--insecure")  # the test peer plays an unsigned vehicle (docstring)
    return subprocess.Popen([sys.executable, "-m", "pfleet_cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kw)


def _peer(listen: int, connect: int | None = None):
    from protocol.mesh import Mesh

    spec = {"mode": "peer", "listen": [f"tcp/127.0.0.1:{listen}"],
            "multicast_scouting": False}
    if connect is not None:
        spec["connect"] = [f"tcp/127.0.0.1:{connect}"]
    return Mesh(spec, Keys("pfleet"))


def _serve(mesh, vid: str, role: str, seconds: float, ack_ok: bool = True,
           ack_first_only_after: float = 0.0, on_first=None):
    """Act as vehicle process ``vid`` for ``seconds``: ack commands (only those received
    ``ack_first_only_after`` s after the first one; ``on_first()`` runs at the first);
    returns what came (seconds after the first, key, message)."""
    from protocol.inbox import Inbox

    keys = mesh.keys
    inbox = Inbox()
    for k in keys.commands_for(vid):
        mesh.subscribe(k, inbox)
    mesh.declare_token(keys.liveliness(vid, role))
    ack_pub = mesh.publisher(keys.ack(vid), command=True)
    got, t_end, t0 = [], time.time() + seconds, None
    while time.time() < t_end:
        for item in inbox.drain():
            msg = item.message
            if t0 is None:
                t0 = time.time()
                if on_first is not None:
                    on_first()
            got.append((time.time() - t0, item.key, msg))
            if time.time() - t0 < ack_first_only_after:
                continue
            if isinstance(msg, VehicleCommand | LinkCommand):
                ack_pub.put(CommandAck(msg.command_id, vid, ack_ok, "" if ack_ok else "nope"))
            elif isinstance(msg, Mission):
                ack_pub.put(CommandAck(msg.mission_id, vid, True))
        time.sleep(0.02)
    return got


def test_base_resends_until_acked_records_and_stops_on_sigterm(tmp_path: Path) -> None:
    """... and its re-sends go on through a -1 h step of its system clock (emulated through
    its own clock source, protocol/clock.py: the machine's clock is untouched)."""
    pb, pv = _port(), _port()
    run = tmp_path / "run"
    clock = tmp_path / "clock"
    base = _pfleet("base", "--mission", str(MISSION1), "--run-dir", str(run), "--view", "plain",
                   "--listen", f"tcp/127.0.0.1:{pb}", "--connect", f"tcp/127.0.0.1:{pv}",
                   "--no-multicast-scouting", "--start-timeout", "0",
                   env={**os.environ, "PFLEET_CLOCK_CONTROL": str(clock)})
    try:
        with _peer(pv) as mesh:
            # the vehicle ignores everything for 3 s after the first command, then acks;
            # the base station's clock steps back 1 h at that first command
            got = _serve(mesh, "t", "target", 6.0, ack_first_only_after=3.0,
                         on_first=lambda: clock.write_text("-3600"))
        t_kill = time.time()
        base.send_signal(signal.SIGTERM)
        out, err = base.communicate(timeout=10)
        assert time.time() - t_kill < 2.5, "base must exit within 2 s of SIGTERM"
        assert base.returncode == 0, err
    finally:
        if base.poll() is None:
            os.killpg(base.pid, signal.SIGKILL)
    cmds = [(t, m) for t, k, m in got if isinstance(m, VehicleCommand)]
    missions = [(t, m) for t, k, m in got if isinstance(m, Mission)]
    assert missions and missions[0][1].document["vehicles"]["t"]["role"] == "target"
    assert cmds[0][1].kind == "waypoints" and cmds[0][1].target == "t"
    before = [t for t, _ in cmds if t < 3.0]
    after = [t for t, _ in cmds if t > 4.1]  # acked at ~3 s: quiet from then on
    # re-sent every 1 s: at ~1 s and ~2 s, the second after the step was seen (the clock
    # source re-reads its control file at most once a second; 1 s of slack for a load)
    assert len(before) >= 3 and before[-1] > 1.5 and after == []
    assert all(m.command_id == cmds[0][1].command_id for _, m in cmds)
    # recorded: its own commands and the acks it heard; the log is complete
    info = scan_log(run / "base.mcap")
    assert info.complete
    assert info.topics["pfleet/t/cmd/vehicle"] >= len(cmds)
    acks = [r.message for r in read_log(run / "base.mcap", ["pfleet/t/ack"])]
    assert {a.command_id for a in acks} >= {cmds[0][1].command_id}
    assert (run / "mission.toml").read_text() == MISSION1.read_text()
    assert "mission mission1" in out and "1/2 wpts x5 ok" in out
    # its own Health, about 1 Hz over the ~5 s run (peers' preflight reads its clock)
    health = [r.message for r in read_log(run / "base.mcap", ["pfleet/base/health"])]
    assert 3 <= len(health) <= 9 and all(h.role == "base" for h in health)
    assert health[-1].counters.get("received.ack", 0) >= 1
    # the step was seen and reported (about -1 h: a shared VM's clock may step by a few
    # seconds by itself, test_loopback_faults.py); the time stamps kept the timeline
    assert health[-1].counters["clock.steps"] >= 1
    step = float(re.search(r"stepped ([-+0-9.]+) s", health[-1].status["clock"]).group(1))
    assert abs(step + 3600) < 30
    times = [h.time for h in health]
    assert times == sorted(times) and abs(times[-1] - time.time()) < 30


def test_dropout_cli_reaches_agents_and_reports_acks(tmp_path: Path) -> None:
    pa = _port()
    with _peer(pa) as mesh:
        cli = _pfleet("dropout", "--for", "4", "--links", "a2>a1", "--loss", "0.5",
                      "--connect", f"tcp/127.0.0.1:{pa}", "--no-multicast-scouting",
                      "--run-dir", str(tmp_path), "--no-listen")  # connects out only
        got = _serve(mesh, "a1", "agent", 4.0)
        out, err = cli.communicate(timeout=15)
    assert cli.returncode == 0, out + err
    assert "a1: acknowledged apply bernoulli on a2>a1 for 4 s" in out
    links = [m for _, _, m in got if isinstance(m, LinkCommand)]
    assert links and links[0].spec["params"] == {"p": 0.5}
    assert 0 < links[0].spec["duration"] <= 4.0
    logs = list(tmp_path.glob("dropout-*.mcap"))
    assert len(logs) == 1
    topics = scan_log(logs[0]).topics
    assert topics.get("pfleet/a1/cmd/link", 0) >= 1 and topics.get("pfleet/a1/ack", 0) >= 1


def test_dropout_cli_names_agents_that_do_not_ack(tmp_path: Path) -> None:
    pa = _port()
    with _peer(pa) as mesh:
        cli = _pfleet("dropout", "--for", "3", "--agents", "a1,a2", "--timeout", "2",
                      "--connect", f"tcp/127.0.0.1:{pa}", "--no-multicast-scouting")
        _serve(mesh, "a1", "agent", 3.0)  # a2 does not exist
        out, err = cli.communicate(timeout=15)
    assert cli.returncode == 1
    assert "a1: acknowledged" in out and "a2: NOT acknowledged (no ack)" in out


def test_bad_mission_and_bad_dropout_args_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(MISSION1.read_text().replace("speed = 1.0", "speed = 0"))
    p = _pfleet("base", "--mission", str(bad), "--run-dir", str(tmp_path), "--no-view")
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "vehicles.t.plan[0].speed: expected number in (0, 20]" in err
    # a number, as loopback takes it: the error says where the paper's file is
    p = _pfleet("base", "--mission", "1", "--run-dir", str(tmp_path), "--no-view")
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "ships as sim/missions/mission1.toml" in err, err
    p = _pfleet("dropout", "--for", "3", "--links", "a1-a2")
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "--links[0]" in err


def test_restarted_vehicle_gets_mission_and_current_command_again(tmp_path: Path) -> None:
    pb, pv = _port(), _port()
    base = _pfleet("base", "--mission", str(MISSION1), "--run-dir", str(tmp_path), "--no-view",
                   "--listen", f"tcp/127.0.0.1:{pb}", "--connect", f"tcp/127.0.0.1:{pv}",
                   "--no-multicast-scouting", "--start-timeout", "0")
    try:
        with _peer(pv) as mesh:
            first = _serve(mesh, "a1", "agent", 3.5)  # acks everything
        time.sleep(1.0)  # token gone: the vehicle process "crashed"
        with _peer(pv) as mesh:  # ... and restarted (new session, same endpoint)
            second = _serve(mesh, "a1", "agent", 3.0)
        base.send_signal(signal.SIGTERM)
        base.communicate(timeout=10)
    finally:
        if base.poll() is None:
            os.killpg(base.pid, signal.SIGKILL)
    c1 = [m for _, _, m in first if isinstance(m, VehicleCommand)]
    c2 = [m for _, _, m in second if isinstance(m, VehicleCommand)]
    sent = [t for t, _, m in first if isinstance(m, VehicleCommand)]
    # relative to the first receipt: on a loaded machine the base may need > 2 s to start
    late = [t for t in sent if t > sent[0] + 1.5]
    assert c1 and late == []  # acked early: no re-sends while it stayed up
    assert [m for _, _, m in second if isinstance(m, Mission)], "mission re-sent on restart"
    assert c2 and c2[0].command_id == c1[0].command_id and c2[0].kind == "station_keep"
