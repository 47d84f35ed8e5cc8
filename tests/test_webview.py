"""The web view's pure parts: snapshot, ellipses, grid, link rates, control parsing and
gating; the server's gate on a real socket; the tty repaint."""

from __future__ import annotations

import json
import math
import socket
import urllib.error
import urllib.request

import numpy as np
import pytest

from basestation.mission import load
from basestation.monitor import Monitor
from basestation.tracker import CommandTracker
from basestation.view import tty_frame
from basestation.web import control
from basestation.web.hook import WebHook, area_box, commands, parse_web
from basestation.web.picture import CLOUD_POINTS, Frame, Picture, ellipse, latlon_grid, snapshot
from basestation.web.server import WebServer, _host_is_local
from protocol import Bearing, CommandAck, Estimate, Health, ParticleSubset, VehicleState

MISSION = "sim/missions/mission1.toml"


def _state(vid: str, role: str, t: float, e: float, n: float) -> VehicleState:
    return VehicleState(vid, role, t, e, n, 42.0, -71.0, math.radians(90.0), 1.0, 0.0,
                        3, False, "GUIDED", True)


def test_ellipse_axes_and_angle():
    # cov = R diag(9, 1) R^T with R a 30 deg rotation: 2-sigma semi-axes 6 and 2
    a = math.radians(30.0)
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    cov = r @ np.diag([9.0, 1.0]) @ r.T
    major, minor, ang = ellipse(cov)
    assert major == pytest.approx(6.0) and minor == pytest.approx(2.0)
    assert math.tan(ang) == pytest.approx(math.tan(a))  # axis direction (sign-free)


def test_latlon_grid_lines_are_constant_latitude_and_longitude():
    m = load(MISSION)
    g = latlon_grid(m.frame, area_box(m.area))
    assert len(g["lat"]) >= 3 and len(g["lon"]) >= 3
    for line in g["lat"]:
        lat, _ = m.frame.to_latlon(*np.array(line["line"]).T)
        assert np.allclose(lat, line["deg"], atol=1e-7)  # 1e-7 deg ~ 1 cm (rounding)
    for line in g["lon"]:
        _, lon = m.frame.to_latlon(*np.array(line["line"]).T)
        assert np.allclose(lon, line["deg"], atol=1e-7)


def test_picture_and_snapshot():
    m = load(MISSION)
    mon, pic = Monitor(target="t"), Picture()
    msgs = [
        _state("a1", "agent", 1.0, 0.0, 0.0), _state("t", "target", 1.0, 5.0, 45.0),
        _state("t", "target", 2.0, 6.0, 45.0),
        Estimate("a1", "pf", 2.0, np.array([6.0, 44.0]), np.eye(2) * 4.0,
                 np.array([6.0, 44.0])),
        ParticleSubset("a1", "pf", 2.0, np.random.default_rng(0).normal(
            size=(500, 2)).astype("<f4"), 2000),
        Bearing("a1", 2.0, 1.4, 0.02, 0.0, 0.0),
        Health("a2", "agent", 10.0, {"link.a1.ok": 10, "link.a1.lost": 0}),
        Health("a2", "agent", 12.0, {"link.a1.ok": 13, "link.a1.lost": 3}),
    ]
    for msg in msgs:
        mon.on_message("k", msg, 2.0)
        pic.on_message("k", msg, 2.0)
    tr = CommandTracker(m, 0.0)
    tr.inject({"links": ["a1>a2"], "model": "dropout", "params": {}, "duration": 5.0}, 1.0)
    f = Frame(m.name, 2.0, tuple((v.id, v.role) for v in m.vehicles),
              windows=tuple(tr.active_windows(2.0)), commands=commands(tr.outbox),
              controls=True)
    s = json.loads(json.dumps(snapshot(mon, pic, 2.5, f, 7), allow_nan=False))
    assert s["seq"] == 7 and s["controls"] is True
    v = {x["id"]: x for x in s["vehicles"]}
    assert v["a1"]["heading_deg"] == 90.0 and v["a1"]["mode"] == "GUIDED" and v["a1"]["armed"]
    assert not v["a2"]["heard"] and v["a2"]["silent"]
    assert s["truth"]["id"] == "t" and len(s["truth"]["trail"]) == 2
    (est,) = s["estimates"]
    assert est["ellipse"][:2] == [4.0, 4.0] and est["error"] == pytest.approx(1.0)
    assert len(s["clouds"][0]["points"]) == CLOUD_POINTS
    assert s["bearings"][0]["bearing"] == 1.4
    cell = next(c for c in s["links"]["cells"] if c["from"] == "a1" and c["to"] == "a2")
    assert cell["rate"] == 3.0 and cell["drop_pct"] == 50.0 and cell["rules"] == ["dropout"]
    back = next(c for c in s["links"]["cells"] if c["from"] == "a2")
    assert back["rate"] is None and back["rules"] == []
    assert s["windows"][0]["left"] == 3.5
    assert any(c["label"].startswith("link dropout") and c["state"] == "pending"
               for c in s["commands"])


def test_snapshot_shows_real_outages_apart_from_emulated_link_loss():
    """A receiver's Health says it hears nothing from a peer (protocol/peers.py): the
    snapshot lists it under real_outages and in its matrix cell, apart from the
    commanded windows and rules (the page draws the two differently)."""
    m = load(MISSION)
    mon, pic = Monitor(target="t"), Picture()
    peers = {"a1": {"up": False, "alive": False, "heard_age": 12.0, "lost": 1,
                    "down_since": 20.0},
             "t": {"up": False, "alive": True, "heard_age": 1.5, "lost": 1,
                   "down_since": 30.5},
             "base": {"up": True, "alive": True, "heard_age": 0.1, "lost": 0,
                      "down_since": None}}
    msg = Health("a2", "agent", 32.0, {}, peers=peers)
    mon.on_message("k", msg, 32.0)
    pic.on_message("k", msg, 32.0)
    f = Frame(m.name, 40.0, tuple((v.id, v.role) for v in m.vehicles))
    s = json.loads(json.dumps(snapshot(mon, pic, 32.5, f), allow_nan=False))
    assert s["windows"] == []  # nothing commanded ...
    assert s["real_outages"] == [
        {"link": "a1>a2", "from": "a1", "to": "a2", "seconds": 12.0, "gone": True},
        {"link": "t>a2", "from": "t", "to": "a2", "seconds": 1.5, "gone": False}]
    cells = {(c["from"], c["to"]): c for c in s["links"]["cells"]}
    assert cells[("a1", "a2")]["real_outage"] == 12.0 and cells[("a1", "a2")]["rules"] == []
    assert cells[("a2", "a1")]["real_outage"] is None  # a1 sent no Health: not known


def test_control_parse():
    agents, vehicles = ("a1", "a2"), ("a1", "a2", "t")
    c = control.parse({"action": "dropout", "links": ["a1>a2"], "seconds": 5}, agents, vehicles)
    assert c.spec["links"] == ["a1>a2"] and c.spec["duration"] == 5.0
    assert c.spec["model"] == "dropout"
    c = control.parse({"action": "dropout", "links": ["*"], "seconds": 3, "model": "bernoulli",
                       "params": {"p": 0.5}}, agents, vehicles)
    assert c.spec["params"] == {"p": 0.5}
    assert control.parse({"action": "clear", "links": ["*"]}, agents, vehicles).action == "clear"
    c = control.parse({"action": "vehicle", "vehicle": "a1", "kind": "mode",
                       "params": {"mode": "HOLD"}}, agents, vehicles)
    assert c.kind == "mode" and c.params == {"mode": "HOLD"}
    for bad in ({"action": "dropout", "links": ["*"], "seconds": 0},
                {"action": "dropout", "links": ["*"], "seconds": 1e9},
                {"action": "dropout", "links": ["a1>x9"], "seconds": 5},
                {"action": "dropout", "links": ["*"], "seconds": 5, "model": "bernoulli",
                 "params": {"p": 2}},
                {"action": "vehicle", "vehicle": "zz", "kind": "stop"},
                {"action": "vehicle", "vehicle": "a1", "kind": "goto"},
                {"action": "vehicle", "vehicle": "a1", "kind": "arm", "params": {"arm": "x"}},
                {"action": "reboot"}, ["not", "a", "dict"]):
        with pytest.raises(control.ControlError):
            control.parse(bad, agents, vehicles)


def test_control_gate():
    assert control.allowed("127.0.0.1", None, "tok")
    assert control.allowed("::1", None, "tok")
    assert not control.allowed("10.0.0.5", None, "tok")
    assert not control.allowed("10.0.0.5", "wrong", "tok")
    assert control.allowed("10.0.0.5", "tok", "tok")
    assert not control.allowed("10.0.0.5", "", "")  # no token configured: no remote control
    assert _host_is_local("127.0.0.1:8765") and _host_is_local("localhost:1")
    assert _host_is_local("[::1]:8765")
    assert not _host_is_local("evil.example:8765")  # DNS rebinding


def test_parse_web():
    assert parse_web("off") is None
    assert parse_web("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_web("[::1]:0") == ("::1", 0)
    for bad in ("8765", "host:", "h:99999"):
        with pytest.raises(ValueError):
            parse_web(bad)


def _post(url: str, body: bytes, headers: dict[str, str]) -> tuple[int, dict]:
    req = urllib.request.Request(url, body, headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        text = e.read()
        return e.code, json.loads(text) if text.startswith(b"{") else {"error": text.decode()}


@pytest.mark.integration
def test_a_taken_address_fails_unless_fallback_then_the_url_file_says_where(tmp_path):
    with socket.socket() as taker:
        taker.bind(("127.0.0.1", 0))
        taker.listen()
        where = f"127.0.0.1:{taker.getsockname()[1]}"
        with pytest.raises(OSError, match="cannot listen"):  # explicit: must bind
            WebHook.start(where, None, controls=False)
        url_file = tmp_path / "web_url"
        hook = WebHook.start(where, None, controls=False, fallback=True, url_file=url_file)
        try:
            assert hook.url != f"http://{where}/" and hook.url.startswith("http://127.0.0.1:")
            assert url_file.read_text() == hook.url + "\n"
            with urllib.request.urlopen(hook.url, timeout=5) as page:
                assert page.status == 200
        finally:
            hook.close()


def test_alerts_are_the_processes_status_and_security_lines_in_both_views():
    from basestation.security_view import alert_lines

    mon, pic = Monitor(target="t"), Picture()
    mon.on_message("k", Health("a2", "agent", 1.0, {"auth.refused.expired": 2},
                               status={"identity": "another process publishes as a2"}), 1.0)
    mon.on_message("k", Health("a1", "agent", 1.0, {}, insecure=True), 1.0)
    alerts = alert_lines(mon.health, False, {})
    assert alerts == ["!! a2 identity: another process publishes as a2",
                      "!! INSECURE (no TLS, unsigned commands): a1",
                      "refused commands: a2 expired 2"]
    f = Frame("m", 1.0, (("a1", "agent"), ("a2", "agent")), alerts=tuple(alerts))
    assert snapshot(mon, pic, 1.5, f)["alerts"] == alerts
    assert snapshot(mon, pic, 1.5, Frame("m", 1.0, ()))["alerts"] == []


def test_server_gates_controls_and_answers_through_the_owner():
    """A real server on 127.0.0.1: the owner's loop answers; bad requests never reach it."""
    m = load(MISSION)
    srv = WebServer("127.0.0.1", 0, controls=True, token="t0k")
    url = srv.start()
    hook = WebHook(srv, m)
    try:
        import threading

        class Base:  # the attributes WebHook reads of a BaseStation
            mission, tracker, external, events = m, CommandTracker(m, 0.0), {}, []
            monitor = Monitor()
            security, auth_counters = None, {}

            def note(self, text: str) -> None:
                self.events.append(text)

        base, stop = Base(), threading.Event()

        def owner() -> None:
            while not stop.wait(0.02):
                hook.tick(base, 1.0)

        th = threading.Thread(target=owner, daemon=True)
        th.start()
        js = {"Content-Type": "application/json"}
        ok = json.dumps({"action": "dropout", "links": ["*"], "seconds": 4}).encode()
        code, body = _post(url + "api/control", ok, js)
        assert code == 200 and body["ok"] and len(body["ids"]) == 2
        assert base.tracker.active_windows(1.5)[0][2]["duration"] == 4.0
        code, body = _post(url + "api/control", b'{"action": "reboot"}', js)
        assert code == 400 and "action" in body["error"]
        code, _ = _post(url + "api/control", ok, {"Content-Type": "text/plain"})
        assert code == 415
        code, body = _post(url + "api/control", ok, {**js, "Origin": "http://evil.example"})
        assert code == 403 and "cross-origin" in body["error"]
        code, _ = _post(url + "api/control", b"x" * 10_000, js)
        assert code == 413  # body limit
        with urllib.request.urlopen(url + "api/snapshot", timeout=5) as r:
            snap = json.loads(r.read())
        assert snap["mission"] == m.name and snap["controls"] is True
        ws = urllib.request.Request(url + "ws", headers={
            "Origin": "http://evil.example", "Connection": "Upgrade", "Upgrade": "websocket",
            "Sec-WebSocket-Version": "13", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(ws, timeout=5)
        assert e.value.code == 403  # no cross-site WebSocket hijacking
        stop.set()
        th.join()
    finally:
        srv.close()
    ro = WebServer("127.0.0.1", 0, controls=False)
    url = ro.start()
    try:
        code, body = _post(url + "api/control", ok, js)
        assert code == 403 and "read-only" in body["error"]
    finally:
        ro.close()


def test_tty_frame_repaints_in_place():
    out = tty_frame("a\nbb\n")
    assert "\x1b[2J" not in out  # no full clear: no blank flash
    assert out.startswith("\x1b[?2026h\x1b[H") and out.endswith("\x1b[J\x1b[?2026l")
    assert "a\x1b[K\r\nbb\x1b[K\r\n" in out


def test_tracker_clear_and_operator():
    m = load(MISSION)
    tr = CommandTracker(m, 0.0)
    tr.inject({"links": ["*"], "model": "dropout", "params": {}, "duration": 10.0}, 1.0)
    ids = tr.clear(["*"], 2.0, "web")
    assert len(ids) == 2 and not tr.active_windows(2.5)
    sent = dict(tr.tick(2.5))
    assert any(getattr(msg, "action", "") == "clear" for msg in sent.values())
    assert not any(getattr(msg, "action", "") == "apply" for msg in sent.values())
    cid = tr.operator("a1", "stop", {})
    assert "operator stop" in tr.status("a1") and "plan paused" in tr.status("a1")
    tr.on_ack(CommandAck(cid, "a1", True), 3.0)
    assert tr.status("a1").startswith("operator stop ok")
    new = tr.resume("a1")
    assert new != cid and "paused" not in tr.status("a1")


def test_base_station_logs_silences(caplog):
    """Events go to `logging` (stderr / journald): silent, heard again, never heard."""
    import logging

    from basestation.main import BaseStation
    from protocol import Keys

    m = load(MISSION)
    base = BaseStation(m, Keys(), None, 0.0)
    caplog.set_level(logging.INFO, logger="pfleet.base")
    base.monitor.on_message("k", _state("a1", "agent", 1.0, 0.0, 0.0), 1.0)
    base.watch_silence(2.0)
    assert not caplog.records
    base.watch_silence(5.0)  # a1 unheard for 4 s > 3 s
    (rec,) = caplog.records
    assert rec.levelname == "WARNING" and rec.getMessage().startswith("a1 SILENT")
    base.monitor.on_message("k", _state("a1", "agent", 5.5, 0.0, 0.0), 5.5)
    base.watch_silence(5.6)
    assert caplog.records[-1].getMessage() == "a1 heard again"
    base.watch_silence(10.5)  # a2 and t never heard
    never = [r.getMessage() for r in caplog.records if "not heard since" in r.getMessage()]
    assert sorted(x.split()[0] for x in never) == ["a2", "t"]
    base.watch_silence(11.0)
    assert len([r for r in caplog.records if "not heard since" in r.getMessage()]) == 2
    assert base.events[-1].endswith("(10 s)")  # the views show the same lines


def test_a_web_fault_never_reaches_the_base_station(caplog):
    """A snapshot that cannot be built is logged; the loop's tick returns normally."""

    class Broken:
        mission = load(MISSION)
        tracker = CommandTracker(mission, 0.0)
        external, events = {}, []
        monitor = None  # snapshot() fails on it

    class Srv:
        viewers = 0

        def pending(self):
            return []

        def publish(self, snap):
            raise AssertionError("not reached")

    hook = WebHook(Srv(), Broken.mission)
    hook.tick(Broken(), 1.0)
    assert "snapshot failed" in caplog.text


def test_snapshots_at_4_hz_on_the_loop_clock():
    """The hook hands the server a snapshot every 0.25 s of the loop's clock (>= 2 Hz)
    while a page is connected."""
    m = load(MISSION)

    class Srv:
        sent: list[float] = []
        viewers = 1

        def pending(self):
            return []

        def publish(self, snap):
            self.sent.append(snap["time"])

    class Base:
        mission, tracker, external, events = m, CommandTracker(m, 0.0), {}, []
        monitor = Monitor()
        security, auth_counters = None, {}

    srv = Srv()
    hook = WebHook(srv, m)
    for i in range(200):  # 10 s of a 20 Hz loop
        hook.tick(Base(), 100.0 + i * 0.05)
    assert len(srv.sent) == 40
    assert max(np.diff(srv.sent)) == pytest.approx(0.25)


def test_snapshots_come_at_4_hz_to_a_page_and_at_1_hz_to_nobody():
    """Building and encoding the snapshot grows with the fleet; with no page connected
    only /api/snapshot and a page's first frame use it."""
    from basestation.web.hook import IDLE_PUBLISH_S, PUBLISH_S

    class Srv:
        viewers = 0

    srv = Srv()
    hook = WebHook(srv)

    def due_times(t_end: float) -> list[float]:
        return [k * 0.05 for k in range(int(t_end / 0.05)) if hook.due(k * 0.05)]

    idle = due_times(5.0)
    assert len(idle) == 5 and IDLE_PUBLISH_S == 1.0  # 0, 1, 2, 3, 4 s
    srv.viewers, hook.next_publish = 1, 0.0
    watched = due_times(5.0)
    assert len(watched) == 20 and PUBLISH_S == 0.25
    server = WebServer("127.0.0.1", 0, controls=False)
    assert server.viewers == 0
