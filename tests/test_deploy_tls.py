"""The shipped mesh config is secure as documented: deploy/README.md's `pfleet keys`
commands, run as written, give identities with which deploy/zenoh/peer-wifi.json5
(addresses substituted; certificates and access control filled in by pfleet, as at
start) carries data over mutual TLS on 127.0.0.1, and a host without a fleet
certificate is kept out.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from protocol.fleet_security import FleetSecurity
from protocol.ports import free_port

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    return free_port()


def _readme_keys_commands() -> list[list[str]]:
    """The README's `pfleet keys --dir fleet-keys ...` lines, as argument lists."""
    text = (ROOT / "deploy" / "README.md").read_text()
    lines = re.findall(r"^pfleet keys --dir fleet-keys ([^#\n]*)", text, re.M)
    assert len(lines) >= 6, "deploy/README.md lost its fleet-keys commands"
    return [["keys", "--dir", "fleet-keys", *ln.split()] for ln in lines]


def _config(keys: Path, who: str, listen: int | None, connect: list[int]):
    text = (ROOT / "deploy" / "zenoh" / "peer-wifi.json5").read_text()
    text = re.sub(r'"tls/192\.168\.50\.\d+:7447",?\s*', "", text)  # the field addresses
    spec = {"config_file": str(keys / "zenoh.json5"),
            "listen": [f"tcp/127.0.0.1:{listen}"] if listen else [],
            "connect": [f"tcp/127.0.0.1:{p}" for p in connect]}
    (keys / "zenoh.json5").write_text(text)
    return FleetSecurity(who, "pfleet", keys).zenoh_config(spec)


def _received(sub_conf, pub_conf, wait: float) -> list[bytes]:
    got: list[bytes] = []
    ev = threading.Event()

    def on_sample(s):
        got.append(s.payload.to_bytes())
        ev.set()

    with zenoh.open(sub_conf) as a, zenoh.open(pub_conf) as b:
        a.declare_subscriber("pfleet/**", on_sample, allowed_origin=zenoh.Locality.REMOTE)
        deadline = time.time() + wait
        while time.time() < deadline and not ev.is_set():
            b.put("pfleet/a2/state", b"over mTLS")
            ev.wait(0.2)
    return got


def test_readme_keys_and_shipped_config_carry_data_and_keep_strangers_out(tmp_path):
    for args in _readme_keys_commands():
        r = subprocess.run([sys.executable, "-m", "pfleet_cli", *args], cwd=tmp_path,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    keys = tmp_path / "fleet-keys"
    for v in ("base", "a1", "a2", "t", "tool"):
        assert (keys / f"{v}.pem").exists() and (keys / f"{v}.key").stat().st_mode & 0o77 == 0

    pa = _free_port()
    got = _received(_config(keys, "a1", pa, []), _config(keys, "a2", None, [pa]), wait=10.0)
    assert got and got[0] == b"over mTLS"

    pc = _free_port()
    stranger = zenoh.Config.from_json5(
        '{mode: "peer", scouting: {multicast: {enabled: false}}, '
        f'connect: {{endpoints: ["tls/127.0.0.1:{pc}"]}}, '
        f'transport: {{link: {{tls: {{root_ca_certificate: "{keys / "ca.pem"}"}}}}}}}}')
    # 3 s is ample: the fleet peers above exchanged data well within it on loopback
    assert _received(_config(keys, "a1", pc, []), stranger, wait=3.0) == []
