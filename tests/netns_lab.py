"""Test hosts in Linux network namespaces: one per vehicle, veth pairs on a bridge.

Only the namespaces' own addresses (10.231.<net>.0/24, made here and nowhere else) are
used; the bridge has no address, so nothing crosses into the host's own network.
Needs root and iproute2; :func:`unavailable_reason` says why a lab can't be built.

Radio outages, two kinds:

* :meth:`NetnsLab.radio_off` / :meth:`NetnsLab.radio_on`: a host's own interface goes
  down (its radio lost the network: its connection attempts fail at once, the others'
  packets to it vanish) and comes back up with its address;
* :meth:`NetnsLab.cut` takes directed links ``(sender, receiver)`` down,
:meth:`NetnsLab.restore` brings them back. A directed link is cut by an nftables rule in
the receiver's namespace dropping every IPv4 packet from the sender (silently, as a
radio out of range: the sender's packets just vanish); a one-way cut leaves the other
direction's packets flowing. Needs ``nft`` (Debian package ``nftables``, which
``make lab-deps`` installs); :func:`cut_unavailable_reason` says why not.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

_ROOT = Path(__file__).resolve().parents[1]


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True)


def unavailable_reason() -> str | None:
    """None if network namespaces can be made here, else why not."""
    if shutil.which("ip") is None:
        return "iproute2 'ip' not found"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"pfprobe{os.getpid() % 100000}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"'ip netns add' failed: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


def cut_unavailable_reason() -> str | None:
    """None if links can be cut (nft works inside a namespace), else why not."""
    reason = unavailable_reason()
    if reason is not None:
        return reason
    if shutil.which("nft") is None:
        return "nft not found (apt-get install nftables, or `make lab-deps`)"
    probe = f"pfnft{os.getpid() % 100000}"
    _ip("netns", "add", probe, check=False)
    try:
        r = subprocess.run(["ip", "netns", "exec", probe, "nft", "-f", "-"],
                           input=_ruleset([]), capture_output=True, text=True)
        if r.returncode != 0:
            return f"nft does not work in a namespace: {r.stderr.strip()[:200]}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


def _ruleset(drop_from: Iterable[str]) -> str:
    """The receiver's whole nftables ruleset: drop IPv4 from each address in ``drop_from``."""
    rules = "".join(f"    ip saddr {a} drop\n" for a in sorted(drop_from))
    return ("flush ruleset\n"
            "table inet pfcut {\n  chain input {\n"
            "    type filter hook input priority 0; policy accept;\n"
            f"{rules}  }}\n}}\n")


@dataclass
class NetnsLab:
    """Hosts named ``hosts`` on one bridge; ``address[host]`` is each one's IPv4 address.

    ``tag`` tells two labs of one process apart (names of bridges and namespaces).
    """

    hosts: list[str]
    net: int = field(default_factory=lambda: 1 + os.getpid() % 250)
    address: dict[str, str] = field(default_factory=dict)
    tag: str = ""

    def __post_init__(self) -> None:
        tag = f"{os.getpid() % 100000}{self.tag}"
        self._cut: set[tuple[str, str]] = set()
        self.bridge = f"pfbr{tag}"
        self.ns = {h: f"pf{tag}-{h}" for h in self.hosts}
        self._veth = {h: f"pv{tag}{i}" for i, h in enumerate(self.hosts)}
        self.address = {h: f"10.231.{self.net}.{10 + i}" for i, h in enumerate(self.hosts)}

    def __enter__(self) -> NetnsLab:
        try:
            _ip("link", "add", self.bridge, "type", "bridge")
            _ip("link", "set", self.bridge, "up")
            for h in self.hosts:
                ns, veth = self.ns[h], self._veth[h]
                _ip("netns", "add", ns)
                _ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("link", "set", veth, "master", self.bridge, "up")
                _ip("-n", ns, "addr", "add", f"{self.address[h]}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def command(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` prefixed so that it runs inside ``host``'s namespace."""
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def _apply(self, receivers: Iterable[str]) -> None:
        for r in set(receivers):
            ruleset = _ruleset(self.address[s] for s, rr in self._cut if rr == r)
            subprocess.run(["ip", "netns", "exec", self.ns[r], "nft", "-f", "-"],
                           input=ruleset, check=True, capture_output=True, text=True)

    def radio_off(self, hosts: Iterable[str]) -> None:
        """Take each host's interface down (all its links, both directions)."""
        for h in hosts:
            _ip("-n", self.ns[h], "link", "set", "eth0", "down")

    def radio_on(self, hosts: Iterable[str]) -> None:
        """Bring each host's interface back up (its address and route return with it)."""
        for h in hosts:
            _ip("-n", self.ns[h], "link", "set", "eth0", "up")

    def cut(self, links: Iterable[tuple[str, str]]) -> None:
        """Take the directed links ``(sender, receiver)`` down (all at once per receiver)."""
        links = [(s, r) for s, r in links]
        self._cut.update(links)
        self._apply(r for _, r in links)

    def restore(self, links: Iterable[tuple[str, str]] | None = None) -> None:
        """Bring the directed links back (every cut link for None)."""
        links = sorted(self._cut) if links is None else [(s, r) for s, r in links]
        self._cut.difference_update(links)
        self._apply(r for _, r in links)

    @property
    def cut_links(self) -> set[tuple[str, str]]:
        """The directed links currently down."""
        return set(self._cut)

    def tear_down_host(self, host: str) -> None:
        """Remove one host from the network (its veth and namespace)."""
        _ip("link", "del", self._veth[host], check=False)
        _ip("netns", "del", self.ns[host], check=False)

    def close(self) -> None:
        for h in self.hosts:
            self.tear_down_host(h)
        _ip("link", "del", self.bridge, check=False)


#: The reference field addresses the shipped deploy files use.
REFERENCE = {"base": "192.168.50.10", "a1": "192.168.50.11", "a2": "192.168.50.12",
             "t": "192.168.50.13"}


def _lab_edits(text: str, lab: NetnsLab | None, keys: Path | None) -> str:
    """Reference addresses -> the lab's; keys: the test's fleet keys, else plain TCP."""
    if lab is not None:
        for host, ref in REFERENCE.items():
            text = text.replace(f"tls/{ref}:", f"tls/{lab.address[host]}:")
    if keys is not None:
        return text.replace("/etc/pfleet/keys", str(keys))
    return text.replace('"tls/', '"tcp/')


def deploy_vehicle_config(vid: str, num_particles: int = 2000, lab: NetnsLab | None = None,
                          keys: Path | None = None, state: Path | None = None, *,
                          cache: Path, seed_mission: bool = False) -> str:
    """The shipped ``deploy/config/<vid>.toml`` with the lab's edits: the autopilot on the
    namespace's own ``udpin:127.0.0.1:14550`` (what mavlink-router would feed), the lab's
    addresses and, with ``keys``, the test's fleet keys and ``state`` directory (the
    simulator must then sign with ``<keys>/<vid>.mavlink.key``); without ``keys`` the
    insecure bench mode (plain TCP, no MAVLink signing). The mission cache is at ``cache``
    (never the host's /var/lib/pfleet); ``seed_mission``: put the shipped mission (with
    ``num_particles``) in that cache, as if accepted before, so the vehicle runs it
    without a base station."""
    text = (_ROOT / "deploy" / "config" / f"{vid}.toml").read_text()
    text, n = re.subn(r"^endpoint = .*$", 'endpoint = "udpin:127.0.0.1:14550"', text,
                      flags=re.M)
    assert n == 1
    text, n = re.subn(r"^mission_cache = .*$", f'mission_cache = "{cache}"', text, flags=re.M)
    assert n == 1
    text = _lab_edits(text, lab, keys)
    if keys is not None and state is not None:
        text = text.replace("/var/lib/pfleet/state", str(state / vid))
    if keys is None:
        text = re.sub(r"^signing_key_file = .*\n", "", text, flags=re.M)
        text = re.sub(r"^\[security\].*", "[security]\ninsecure = true\n", text,
                      flags=re.M | re.S)
    if seed_mission:
        from agent.mission import parse, to_document
        from agent.mission_cache import store
        from protocol.messages import Mission

        mission_text = (_ROOT / "deploy" / "config" / "mission.toml").read_text()
        m = parse(mission_text.replace("num_particles = 2000", f"num_particles = {num_particles}"))
        store(cache, Mission(m.name, 1, to_document(m)))
    return text


def deploy_zenoh_config(lab: NetnsLab, keys: Path | None, so_sndbuf: int | None = None) -> str:
    """The shipped ``deploy/zenoh/peer-wifi.json5`` with the lab's addresses (and the
    test's fleet CA; without ``keys`` plain TCP). ``so_sndbuf``: the TLS send buffer to
    request instead of the shipped one (the kernel grants 2 x min(it, wmem_max), so
    ``protocol.mesh_security.STOCK_WMEM_MAX`` gets exactly a stock kernel's buffer)."""
    text = _lab_edits((_ROOT / "deploy" / "zenoh" / "peer-wifi.json5").read_text(), lab, keys)
    if so_sndbuf is not None:
        text, n = re.subn(r"so_sndbuf: \d+", f"so_sndbuf: {so_sndbuf}", text)
        assert n == 1
    assert "192.168.50." not in text.split("{", 1)[1], "every reference address replaced"
    return text


def fleet_keys(root: Path, ids: Iterable[tuple[str, str]] = (
        ("base", "base"), ("a1", "agent"), ("a2", "agent"), ("t", "target"))) -> Path:
    """deploy/README.md's identities in ``root/keys`` (protocol.pki: what `pfleet keys` runs)."""
    from protocol.pki import init_ca, issue

    keys = root / "keys"
    init_ca(keys)
    for vid, role in ids:
        issue(keys, vid, role)
    return keys


class Procs:
    """Processes started in the lab's namespaces; ``stop()`` ends every one of them."""

    def __init__(self, lab: NetnsLab, root: Path) -> None:
        self.lab, self.root = lab, root
        self.procs: dict[str, subprocess.Popen] = {}
        self.files: list[IO[bytes]] = []

    def start(self, name: str, host: str, args: list[str]) -> subprocess.Popen:
        out = open(self.root / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop()
        self.files.append(out)
        env = {**os.environ, "PYTHONPATH": str(_ROOT), "PYTHONUNBUFFERED": "1"}
        # `ip netns exec` execs the command: the pid is the process's own
        p = subprocess.Popen(self.lab.command(host, [sys.executable, "-m", "pfleet_cli", *args]),
                             stdout=out, stderr=subprocess.STDOUT, env=env, cwd=self.root)
        self.procs[name] = p
        return p

    def stop_one(self, name: str, timeout: float = 5.0) -> int | None:
        p = self.procs[name]
        if p.poll() is None:
            p.terminate()
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait(5)

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for name in self.procs:
            self.stop_one(name)
        for f in self.files:
            f.close()

    def alive(self) -> dict[str, bool]:
        return {n: p.poll() is None for n, p in self.procs.items()}

    def log(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")[-3000:]


def read_records(path: Path) -> list:
    """A run log's protocol messages and ``local/`` records."""
    from protocol.log import read_log

    return [r for r in read_log(path) if r.message is not None or r.topic.startswith("local/")]


def estimate_errors(recs: list, vid: str, filter_name: str, t_from: float,
                    t_to: float) -> list[float]:
    """Distance of ``vid``'s ``filter_name`` estimates (message time in ``[t_from, t_to]``)
    to the target's state heard at about the same time, from one run log's records."""
    truth = [(r.message.time, r.message.east, r.message.north) for r in recs
             if r.topic == "pfleet/t/state" and r.message is not None]
    ests = [r.message for r in recs
            if r.topic == f"pfleet/{vid}/filter/{filter_name}/estimate" and r.message is not None
            and t_from <= r.message.time <= t_to]
    out = []
    for e in ests:
        near = min(truth, key=lambda s: abs(s[0] - e.time), default=None)
        if near is not None and abs(near[0] - e.time) < 0.5:
            out.append(float(((e.mean[0] - near[1]) ** 2 + (e.mean[1] - near[2]) ** 2) ** 0.5))
    return out
