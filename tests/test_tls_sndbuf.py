"""The TLS send buffer (protocol/mesh_security.py, agent/preflight_link.py), and
preflight's warning when a peer is too far for the open timeout's handshake.

A Zenoh 1.10 TLS link needs a send buffer that holds a lease of traffic into a dead
peer (docs/reconnect.md "Diagnosis"). These check the pieces that make sure it gets one:
what a config asks for, what the kernel grants, the shipped sysctl file and the
preflight verdict. The outage itself is measured in tests/test_netns_outage.py, with a
stock kernel's buffer.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import zenoh

from agent.preflight import FAIL, PASS, SKIP, WARN, Check
from agent.preflight_link import SYSCTL_FILE, check_sndbuf
from protocol.mesh import make_config
from protocol.mesh_security import (
    FIELD_WMEM_MAX,
    STOCK_WMEM_MAX,
    TLS_SO_SNDBUF,
    effective_sndbuf,
    read_wmem_max,
    use_tls,
)
from tests.test_reconnect import ROOT, SHIPPED  # the shipped deploy/zenoh/*.json5


def _verdict(tls: bool, requested: int | None, wmem_max: int | None) -> Check:
    return check_sndbuf(tls, requested, wmem_max, Check, PASS, WARN, FAIL, SKIP)


def test_the_kernel_grants_twice_the_capped_request() -> None:
    assert effective_sndbuf(TLS_SO_SNDBUF, STOCK_WMEM_MAX) == 425984  # a stock kernel
    assert effective_sndbuf(TLS_SO_SNDBUF, 4 * 1024 * 1024) == 8 * 1024 * 1024
    assert effective_sndbuf(1000, 4 * 1024 * 1024) == 2000


def test_read_wmem_max(tmp_path: Path) -> None:
    f = tmp_path / "wmem_max"
    f.write_text("212992\n")
    assert read_wmem_max(f) == 212992
    assert read_wmem_max(tmp_path / "absent") is None
    f.write_text("")
    assert read_wmem_max(f) is None
    real = read_wmem_max()  # this machine (Linux in CI): a positive number
    assert real is None or real > 0


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_asks_for_the_buffer(path: Path) -> None:
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json("transport/link/tls/so_sndbuf")) == TLS_SO_SNDBUF


def test_the_sysctl_file_lifts_the_cap_for_the_shipped_request() -> None:
    text = (ROOT / SYSCTL_FILE).read_text()
    values = re.findall(r"^net\.core\.wmem_max\s*=\s*(\d+)\s*$", text, flags=re.M)
    assert values == [str(FIELD_WMEM_MAX)]
    assert effective_sndbuf(TLS_SO_SNDBUF, FIELD_WMEM_MAX) == 2 * TLS_SO_SNDBUF
    # nothing else in it: it must not change more of a boat's kernel than that
    assert [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")] == \
        [f"net.core.wmem_max = {FIELD_WMEM_MAX}"]


def test_use_tls_asks_for_the_buffer_unless_the_config_sets_its_own(tmp_path: Path) -> None:
    keys = [tmp_path / n for n in ("ca.pem", "me.pem", "me.key")]
    plain = use_tls(make_config({"listen": ["tcp/127.0.0.1:7447"]}), *keys)
    assert json.loads(plain.get_json("transport/link/tls/so_sndbuf")) == TLS_SO_SNDBUF
    assert json.loads(plain.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    f = tmp_path / "z.json5"
    f.write_text((ROOT / "deploy" / "zenoh" / "peer-wifi.json5").read_text()
                 .replace(f"so_sndbuf: {TLS_SO_SNDBUF}", f"so_sndbuf: {STOCK_WMEM_MAX}"))
    own = use_tls(make_config(f), *keys)
    assert json.loads(own.get_json("transport/link/tls/so_sndbuf")) == STOCK_WMEM_MAX
    # the rest of the TLS table is the fleet's own (keys, mutual TLS)
    assert json.loads(own.get_json("transport/link/tls/connect_private_key")) == str(keys[2])
    assert json.loads(own.get_json("transport/link/tls/enable_mtls")) is True


def test_preflight_verdicts() -> None:
    assert _verdict(False, None, STOCK_WMEM_MAX).status == SKIP  # plain TCP
    assert _verdict(True, TLS_SO_SNDBUF, None).status == SKIP  # not Linux
    ok = _verdict(True, TLS_SO_SNDBUF, FIELD_WMEM_MAX)
    assert ok.status == PASS and ok.data["effective"] == 2 * TLS_SO_SNDBUF
    stock = _verdict(True, TLS_SO_SNDBUF, STOCK_WMEM_MAX)
    assert stock.status == WARN and "425984 B" in stock.detail
    assert "net.core.wmem_max = 4194304" in stock.fix and SYSCTL_FILE in stock.fix
    low = _verdict(True, TLS_SO_SNDBUF, 65536)
    assert low.status == FAIL and "below a stock kernel's 425984 B" in low.detail
    assert low.fix == stock.fix
    # a config that asks for less than the cap itself is judged on what it asked for
    assert _verdict(True, 65536, FIELD_WMEM_MAX).status == FAIL
    assert _verdict(True, None, FIELD_WMEM_MAX).status == PASS  # unset: pfleet's request


def test_preflight_reads_the_request_from_the_vehicles_secured_config(tmp_path: Path) -> None:
    """The shipped a1.toml + peer-wifi.json5 with the test's fleet keys: the request is
    the shipped one, or the file's own; the kernel's cap is this machine's."""
    from agent.config import load_config
    from agent.preflight_link import gather_sndbuf
    from tests.fleetdoc import shipped_a1_with_keys

    cfg = shipped_a1_with_keys(tmp_path / "keys", tmp_path / "a1.toml")
    zfile = tmp_path / "zenoh.json5"
    shipped = (ROOT / "deploy" / "zenoh" / "peer-wifi.json5").read_text()
    for text, want in ((shipped, TLS_SO_SNDBUF),
                       (shipped.replace(f"so_sndbuf: {TLS_SO_SNDBUF}", "so_sndbuf: 65536"),
                        65536)):
        zfile.write_text(text)
        c = gather_sndbuf(load_config(cfg), Check, PASS, WARN, FAIL, SKIP)
        if read_wmem_max() is None:
            assert c.status == SKIP
            continue
        assert c.data["requested"] == want and c.data["wmem_max"] == read_wmem_max(), c
        assert c.status == (FAIL if c.data["effective"] < 2 * STOCK_WMEM_MAX else
                            PASS if c.data["effective"] == 2 * want else WARN), c


def test_a_slow_tcp_connect_warns_that_the_handshake_may_not_fit_the_open_timeout() -> None:
    from agent.preflight import check_peers
    from agent.preflight_link import handshake_room
    from protocol.reconnect import HANDSHAKE_ROUND_TRIPS, OPEN_TIMEOUT_MS

    eps = {"tcp/192.168.50.10:7447": "ok", "tcp/192.168.50.11:7447": "self",
           "tcp/192.168.50.12:7447": "ok"}
    peers = check_peers("a1", eps, ["a1", "a2", "base"])
    assert peers.status == PASS
    timeout = OPEN_TIMEOUT_MS / 1000.0
    fast = {"tcp/192.168.50.10:7447": 0.004, "tcp/192.168.50.11:7447": 0.5,  # self: ignored
            "tcp/192.168.50.12:7447": 0.9 * timeout / HANDSHAKE_ROUND_TRIPS}
    assert handshake_room(peers, eps, fast, timeout, Check, WARN) is peers
    slow = {**fast, "tcp/192.168.50.12:7447": 0.08}  # 80 ms x 4.5 > 300 ms
    c = handshake_room(peers, eps, slow, timeout, Check, WARN)
    assert c.status == WARN and "tcp/192.168.50.12:7447 80 ms" in c.detail
    assert "300 ms open timeout" in c.detail and "open_timeout" in c.fix
    assert c.data["members"] == ["a2", "base"]
    assert c.data["connect_ms"]["tcp/192.168.50.12:7447"] == 80
    # a failing peers check stays what it is; no timeout known: nothing to say
    down = check_peers("a1", {**eps, "tcp/192.168.50.12:7447": "Connection refused"}, ["a1"])
    assert handshake_room(down, eps, slow, timeout, Check, WARN) is down
    assert handshake_room(peers, eps, slow, None, Check, WARN) is peers
