"""The run log against the disk: a full disk (RLIMIT_FSIZE), fsync, rotation, retention."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from protocol.disk import prune_runs
from protocol.log import LogWriter, read_log, scan_log, segments
from protocol.ports import free_port

ROOT = Path(__file__).resolve().parents[1]

# A child process (RLIMIT_FSIZE is per process): the log fills its 30 kB limit (EFBIG,
# what a full disk gives as ENOSPC), keeps being written to, then the limit is lifted.
# (The limit is per file, so a retried segment also gets 30 kB before it fails.)
_FULL = textwrap.dedent("""
    import json, resource, signal, sys, time
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    from protocol.log import LogWriter
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    w = LogWriter(sys.argv[1], flush_interval=0.05, chunk_size=4096, retry_s=0.1)
    resource.setrlimit(resource.RLIMIT_FSIZE, (30_000, hard))
    statuses = []
    for i in range(1500):
        w.write("local/x", {"i": i, "pad": "x" * 50}, log_time_ns=i)
        if w.status and not statuses:
            statuses.append(w.status)
        if i == 1000:
            resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
        time.sleep(0.0003)
    time.sleep(0.2)
    statuses.append(w.status)
    w.close()
    print(json.dumps({"count": w.count, "lost": w.lost, "errors": w.errors,
                      "segments": w.segments, "status": statuses}))
""")


def test_a_full_disk_never_raises_and_every_record_is_on_disk_or_counted_lost(tmp_path):
    import json

    path = tmp_path / "a1.mcap"
    out = subprocess.run([sys.executable, "-c", _FULL, str(path)], cwd=ROOT, check=True,
                         capture_output=True, text=True, timeout=60)
    r = json.loads(out.stdout)
    ids = [rec.data["i"] for rec in read_log(path)]
    assert r["count"] == 1500 and r["errors"] >= 1 and r["lost"] > 0
    # exact accounting: what a reader finds is what was written minus what was counted lost
    assert len(ids) == r["count"] - r["lost"]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    # the writer resumed in a new segment once the disk accepted writes again
    assert r["segments"] >= 2 and len(segments(path)) == r["segments"]
    assert ids[-1] == 1499
    assert r["status"][0] and "failing" in r["status"][0] and r["status"][1] is None


def test_fsync_with_every_flush_unless_turned_off(tmp_path, monkeypatch):
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd)))
    with LogWriter(tmp_path / "a.mcap", flush_interval=10) as w:
        w.write("local/x", {"i": 1})
        n0 = len(calls)
        w.flush()
        assert len(calls) == n0 + 1
    calls.clear()
    with LogWriter(tmp_path / "b.mcap", flush_interval=10, fsync=False) as w:
        w.write("local/x", {"i": 1})
        w.flush()
    assert calls == []


def test_rotation_by_size_and_by_time_and_the_readers_follow(tmp_path):
    path = tmp_path / "a1.mcap"
    with LogWriter(path, flush_interval=0.05, rotate_bytes=8192) as w:
        for i in range(2000):
            w.write("local/x", {"i": i, "pad": "y" * 40}, log_time_ns=i)
            if i % 100 == 0:
                w.flush()
    files = segments(path)
    assert len(files) >= 5 and all(f.stat().st_size < 8192 * 3 for f in files)
    assert [r.data["i"] for r in read_log(path)] == list(range(2000))
    info = scan_log(path)
    assert info.complete and info.count == 2000  # every segment closed with its footer
    path2 = tmp_path / "b.mcap"
    with LogWriter(path2, flush_interval=0.02, rotate_s=0.05) as w:
        for i in range(10):
            w.write("local/x", {"i": i})
            time.sleep(0.025)
    assert len(segments(path2)) >= 3
    assert [r.data["i"] for r in read_log(path2)] == list(range(10))


def _run(root: Path, name: str, size: int, age: float) -> Path:
    d = root / name
    d.mkdir()
    (d / "a1.mcap").write_bytes(b"x" * size)
    os.utime(d, (age, age))
    return d


def test_retention_keeps_the_newest_runs_of_this_process_within_budget(tmp_path):
    t = time.time()
    old = [_run(tmp_path, f"2026120{i}T000000Z-a1", 1000, t - 100 + i) for i in range(5)]
    other = _run(tmp_path, "20261201T000000Z-a2", 1000, t - 200)
    cur = tmp_path / "20261215T000000Z-a1"
    cur.mkdir()
    deleted = prune_runs(cur, keep=3)
    assert deleted == old[:3] and cur.exists() and other.exists()
    assert all(d.exists() for d in old[3:])
    # byte budget: 2 x 1000 B left + the current run; 1,500 B leaves only the newest one
    assert prune_runs(cur, max_bytes=1500) == [old[3]]
    assert old[4].exists() and other.exists()
    # a directory without a '<start>-<id>' name prunes nothing
    assert prune_runs(tmp_path / "latest", keep=1) == []


@pytest.mark.parametrize("bad", [["--keep-runs", "0"], ["--rotate-s", "0"]])
def test_bad_disk_options_exit_2(tmp_path, bad, capsys):
    from agent.main import main as agent_main
    from basestation.main import parse_args as base_args

    for parse in (lambda: agent_main(["--config", str(tmp_path / "x.toml"), *bad]),
                  lambda: base_args(["--mission", str(tmp_path / "m.toml"), *bad])):
        with pytest.raises(SystemExit) as e:
            parse()
        assert e.value.code == 2 and bad[0] in capsys.readouterr().err


@pytest.fixture
def full_disk(tmp_path):
    """A 64 kB tmpfs, filled (RLIMIT_FSIZE would also fail Zenoh's /dev/shm segment,
    which a full data disk does not)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs (needs root): {r.stderr.strip()}")
    try:
        with open(mnt / "fill", "wb", buffering=0) as f, contextlib.suppress(OSError):
            f.write(b"\0" * 200_000)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.integration
def test_an_agent_started_on_a_full_disk_runs_without_a_log_and_says_so(tmp_path, full_disk):
    import signal
    import socket

    from protocol import Health, Keys
    from protocol.inbox import Inbox
    from protocol.mesh import Mesh
    from tests.test_agent_live import _config

    ports = [free_port(), free_port()]
    mport = free_port(socket.SOCK_DGRAM)
    cfg = tmp_path / "a1.toml"
    text = _config("a1", {"a1": ports[0]}, mport, full_disk / "run", tmp_path / "keys")
    cfg.write_text(re.sub(r"keys_dir = .*", "insecure = true", text))  # plain TCP probe
    p = subprocess.Popen([sys.executable, "-m", "pfleet_cli", "agent", "--config", str(cfg)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        spec = {"listen": [f"tcp/127.0.0.1:{ports[1]}"], "multicast_scouting": False,
                "connect": [f"tcp/127.0.0.1:{ports[0]}"]}
        with Mesh(spec, Keys("pfleet")) as mesh:
            inbox = Inbox()
            mesh.subscribe(Keys("pfleet").health("a1"), inbox)
            health = None
            end = time.monotonic() + 30
            while health is None and time.monotonic() < end:
                item = inbox.get(timeout=0.5)
                if item is not None and isinstance(item.message, Health):
                    health = item.message
        assert health is not None, "no Health from the agent"
        assert "running without a log" in health.status.get("log", "")
        assert health.counters["log.disabled"] == 1
        p.send_signal(signal.SIGTERM)
        _out, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0 and "running without a log" in err


@pytest.mark.integration
def test_the_base_station_on_an_unwritable_run_dir_runs_without_a_log_and_says_so(caplog):
    """In-process, on a real Zenoh session: its Health (published, and shown in its own
    views) says why there is no log; it stops cleanly."""
    import socket

    from basestation.main import BaseStation
    from basestation.mission import load
    from protocol import Health, Keys
    from protocol.inbox import Inbox

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    m = load(ROOT / "sim" / "missions" / "mission1.toml")
    base = BaseStation(m, Keys(m.prefix), Inbox(keep_rejected=True), duration=0.5,
                       zenoh={"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"],
                              "multicast_scouting": False},
                       run_dir=Path("/proc/pfleet-no-such-dir/run"))
    assert base.run() == 0
    assert base.log is None and base.counters.get("log.disabled") == 1
    assert "running without a log" in base.health_status()["log"]
    _t, own = base.monitor.health["base"]  # what it published, and its views show
    assert isinstance(own, Health) and "running without a log" in own.status["log"]
    assert own.counters["log.disabled"] == 1
    assert "running without a log" in caplog.text
    assert "!! base log: running without a log" in base.frame(own.time)  # its live view
