"""Who dials whom: one fixed dialling direction per pair of fleet hosts.

When both hosts of a pair dial each other, a reconnection after an outage is two
simultaneous handshakes; in a bare two-host benchmark about a third of those came back
as a session that carried no data for more than 2 s (docs/reconnect.md). So pfleet
fixes the direction:

**The rule.** A process that listens, and whose ``connect`` list names one of its own
listen endpoints (the fleet's shared list: ``deploy/zenoh/peer-wifi.json5`` lists every
host, each host listens on its own address), dials only the endpoints that sort *after*
its own; the hosts before it dial it. Endpoints sort by address (IPv4 before IPv6 before
host names, then numerically), then port; the scheme (``tcp``/``tls``) does not count.
Every other process (one that listens nowhere, like ``pfleet dropout --no-listen``, or
whose list does not name itself: observers, tools, benches) dials every endpoint it
lists, as before.

Applied by :func:`protocol.mesh.make_config` to every config pfleet builds. It needs
every host of the fleet to listen and to list the same hosts: a host missing from one
host's list is never dialled by it (add a boat to every host's ``zenoh.json5``).
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Iterable
from typing import Protocol


def endpoint_key(endpoint: str) -> tuple[int, int | str, int] | None:
    """Sort key of ``proto/host:port`` (None when it has no ``host:port``)."""
    _, sep, rest = endpoint.partition("/")
    if not sep:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return None
    host = host.strip("[]")
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return (99, host.lower(), int(port))
    return (ip.version, int(ip), int(port))


def dial_targets(listen: Iterable[str], connect: Iterable[str]) -> list[str]:
    """The endpoints of ``connect`` a process listening on ``listen`` dials (module doc)."""
    connect = list(connect)
    own = [k for k in (endpoint_key(e) for e in listen) if k is not None]
    keys = [endpoint_key(e) for e in connect]
    if not own or not any(k in own for k in keys):
        return connect
    me = min(own)
    return [e for e, k in zip(connect, keys, strict=True)
            if k is None or (k > me and k not in own)]


class _Config(Protocol):
    def get_json(self, key: str) -> str: ...
    def insert_json5(self, key: str, value: str) -> None: ...


def _endpoint_list(conf: _Config, path: str) -> list[str] | None:
    value = json.loads(conf.get_json(path))
    if isinstance(value, dict):  # per-mode lists: this process's mode
        mode = json.loads(conf.get_json("mode")) or "peer"
        value = value.get(mode)
    return value if isinstance(value, list) else None


def apply_dialling(conf: _Config) -> _Config:
    """Drop from a ``zenoh.Config``'s connect endpoints those the rule leaves to the peer."""
    listen = _endpoint_list(conf, "listen/endpoints") or []
    connect = _endpoint_list(conf, "connect/endpoints")
    if connect is None:
        return conf
    targets = dial_targets(listen, connect)
    if targets != connect:
        conf.insert_json5("connect/endpoints", json.dumps(targets))
    return conf


def dial_plan(endpoints: dict[str, str], listed: Iterable[str] | None = None
              ) -> dict[str, list[str]]:
    """Who dials whom in a fleet where host ``h`` listens on ``endpoints[h]`` and every
    host lists ``listed`` (default: every endpoint): {host: hosts it dials}."""
    shared = list(endpoints.values()) if listed is None else list(listed)
    by_endpoint = {e: h for h, e in endpoints.items()}
    return {h: [by_endpoint.get(e, e) for e in dial_targets([e], shared)]
            for h, e in endpoints.items()}
