"""`pfleet log info|cat|export` on a short generated run (real MCAP logs, no network);
`pfleet generate` records real times."""

from __future__ import annotations

import csv
import io
import json

import pytest
from mcap.reader import make_reader

from basestation import logtool
from sim.generate import main as generate

START = 1_800_000_000.0  # 2027-01-15 08:00 UTC


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("logtool") / "run"
    assert generate(["--mission", "1", "--duration", "6", "--out", str(out), "--particles",
                     "200", "--start", str(START)]) == 0
    return out


def test_generate_records_real_times(run):
    d = logtool.info(run)
    assert d["start_unix"] == pytest.approx(START, abs=0.5)
    assert d["start"].startswith("2027-01-15 08:00:0")
    recs = list(logtool.records(run / "a1.mcap"))
    est = next(r for _, r in recs if r.message is not None and r.message.TYPE == "estimate")
    # message times moved with the log times (same clock, as a live run records)
    assert est.message.time == pytest.approx(est.log_time_ns / 1e9, abs=1e-3)
    assert generate(["--mission", "1", "--duration", "1", "--out", str(run.parent / "x"),
                     "--start", "yesterday"]) == 2


def test_info(run, capsys):
    d = logtool.info(run)
    assert d["mission"] == "mission1" and d["duration_s"] == pytest.approx(6.0, abs=0.3)
    assert {f["file"] for f in d["files"]} == {"a1.mcap", "a2.mcap", "t.mcap"}
    assert all(f["closed_cleanly"] for f in d["files"])
    topics = {t["topic"]: t for t in d["topics"]}
    st = topics["pfleet/t/state"]
    assert st["type"] == "vehicle_state" and st["rate_hz"] == pytest.approx(5.0, rel=0.05)
    assert st["largest_gap"] is None
    assert topics["pfleet/a1/filter/pf/estimate"]["type"] == "estimate"
    assert logtool.main(["info", str(run)]) == 0
    text = capsys.readouterr().out
    assert "pfleet/t/state" in text and "vehicle_state" in text and "Duration:" in text
    assert logtool.main(["info", str(run / "nope")]) == 2


def test_cat_filters_and_decodes(run):
    buf = io.StringIO()
    n = logtool.cat(run, "*/filter/pf/estimate", None, 3, buf)
    rows = [json.loads(x) for x in buf.getvalue().splitlines()]
    assert n == 3 and len(rows) == 3
    assert all(r["type"] == "estimate" and r["filter"] == "pf" for r in rows)
    assert len(rows[0]["mean"]) == 2 and len(rows[0]["cov"]) == 2
    assert [r["log_time"] for r in rows] == sorted(r["log_time"] for r in rows)
    buf = io.StringIO()
    logtool.cat(run, None, "local", 5, buf)
    assert all(json.loads(x)["topic"].startswith("local/") for x in buf.getvalue().splitlines())


def test_export_foxglove(run, tmp_path):
    out = tmp_path / "fox.mcap"
    assert logtool.main(["export", str(run), "--foxglove", "--out", str(out)]) == 0
    with open(out, "rb") as f:
        s = make_reader(f).get_summary()
    schema = {c.topic: s.schemas[c.schema_id].name for c in s.channels.values()}
    count = {c.topic: s.statistics.channel_message_counts[c.id] for c in s.channels.values()}
    assert schema["/vehicles/t"] == "foxglove.LocationFix"
    assert schema["/estimates/a1/pf"] == "foxglove.LocationFix"
    assert schema["/scene"] == "foxglove.SceneUpdate"
    assert schema["/particles/a1/pf"] == "foxglove.PointCloud"
    assert all(c.message_encoding == "protobuf" for c in s.channels.values())
    # each state once although every vehicle's log records it: 6 s at 5 Hz
    assert count["/vehicles/t"] == pytest.approx(31, abs=1)
    assert s.statistics.message_start_time / 1e9 == pytest.approx(START, abs=1.0)
    assert logtool.main(["export", str(run), "--foxglove", "--out", str(out)]) == 2  # exists


def test_export_csv(run, tmp_path):
    counts = logtool.export_csv(run, tmp_path)
    assert counts["states"] > 0 and counts["estimates"] > 0 and counts["bearings"] > 0
    with open(tmp_path / "estimates.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == counts["estimates"]
    assert {r["filter"] for r in rows} == {"pf", "pf-spread", "bayes"}
    assert float(rows[0]["log_time"]) >= START


def test_run_figure(run):
    """The loopback figure from a run's logs (here a generated one) and its summary."""
    from basestation.mission import load
    from basestation.run_figure import run_figure
    from basestation.summary import summarize

    m = load(run / "mission.toml")
    s = summarize(run, ["a1", "a2"], "t", [f.name for f in m.agent.filters], m.prefix)
    s["link_windows"] = [[2.0, 4.0]]  # shaded
    png = run_figure(run, s, m)
    data = png.read_bytes()
    assert png == run / "run.png" and data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    # `pfleet log plot`: the same for a run without summary.json (computed from the logs)
    out = run.parent / "plot.png"
    assert logtool.main(["plot", str(run), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert logtool.main(["plot", str(run.parent)]) == 2  # no mission.toml


@pytest.mark.integration
def test_live_foxglove_bridge_serves_what_it_is_fed():
    """`pfleet view --foxglove`: the SDK's WebSocket server on 127.0.0.1 advertises the
    channels the writer creates and sends a subscribed client their messages."""
    import asyncio
    import math
    import time

    import aiohttp

    from basestation.foxglove_export import start_live
    from basestation.mission import load
    from protocol import VehicleState
    from sim.loopback import free_port

    port = free_port()
    w = start_live("127.0.0.1", port, load("sim/missions/mission1.toml"))
    st = VehicleState("a1", "agent", 1.0, 0.0, 0.0, 42.29, -71.74, math.pi / 2)

    async def client() -> tuple[set[str], int]:
        topics: dict[int, str] = {}
        got = 0
        async with aiohttp.ClientSession() as s, s.ws_connect(
                f"http://127.0.0.1:{port}/",
                protocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
            end = time.time() + 5
            while time.time() < end and got < 3:
                w.write("test", "pfleet/a1/state", st, None, time.time_ns())
                try:
                    m = await ws.receive(timeout=0.2)
                except TimeoutError:
                    continue
                if m.type == aiohttp.WSMsgType.TEXT:
                    d = json.loads(m.data)
                    if d.get("op") == "advertise":
                        new = {c["id"]: c["topic"] for c in d["channels"]}
                        topics.update(new)
                        await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": i, "channelId": c} for i, c in enumerate(new)]}))
                elif m.type == aiohttp.WSMsgType.BINARY:
                    got += 1
        return set(topics.values()), got

    try:
        topics, got = asyncio.run(client())
    finally:
        w.server.stop()
    assert {"/vehicles/a1", "/scene"} <= topics
    assert got >= 3
