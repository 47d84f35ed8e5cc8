"""Link checks of ``pfleet preflight``: the TLS send buffer, and room for a handshake.

``sndbuf``: is the TLS send buffer big enough?

Zenoh 1.10's TLS link only expires its lease on a dead peer while its writes are not
blocked on a full socket send buffer (docs/reconnect.md "Diagnosis"); pfleet asks for
``transport.link.tls.so_sndbuf`` (4 MiB, :data:`protocol.mesh_security.TLS_SO_SNDBUF`)
and Linux gives 2 * min(that, ``net.core.wmem_max``):

* PASS: the request is not capped (``deploy/sysctl/90-pfleet-net.conf`` installed);
* WARN: capped, but at least a stock kernel's 425984 B, which the netns lab measured
  to be enough for the shipped mission (a 3.5x margin over what it queued), with less
  headroom for a heavier mission;
* FAIL: below a stock kernel's: a returning boat may go unheard for seconds;
* SKIP: plain TCP (insecure bench; its close does not wait for a blocked write), or a
  kernel whose ``wmem_max`` cannot be read.

:func:`handshake_room` turns a passing ``peers`` check into a WARN when a TCP connect to
a peer took so long (about one round trip) that a whole handshake, TCP + TLS + Zenoh's
own (:data:`protocol.reconnect.HANDSHAKE_ROUND_TRIPS`), would not fit the open timeout:
every connection attempt to that peer would time out (protocol/reconnect.py).
"""

from __future__ import annotations

from typing import Any

from protocol.mesh_security import (
    FIELD_WMEM_MAX,
    STOCK_WMEM_MAX,
    TLS_SO_SNDBUF,
    effective_sndbuf,
)
from protocol.reconnect import HANDSHAKE_ROUND_TRIPS

SYSCTL_FILE = "deploy/sysctl/90-pfleet-net.conf"
FIX = (f"sudo cp {SYSCTL_FILE} /etc/sysctl.d/ && sudo sysctl --system "
       f"(net.core.wmem_max = {FIELD_WMEM_MAX}; deploy/README.md \"Reconnection\")")


def check_sndbuf(tls: bool, requested: int | None, wmem_max: int | None,
                 check_cls: Any, passed: str, warn: str, fail: str, skip: str) -> Any:
    """One Check (``check_cls(name, status, detail, fix, data)``) from what was read."""
    if not tls:
        return check_cls("sndbuf", skip, "plain TCP: no TLS send buffer to size")
    if wmem_max is None:
        return check_cls("sndbuf", skip, "net.core.wmem_max not readable (not Linux?)")
    req = requested if requested else TLS_SO_SNDBUF
    got = effective_sndbuf(req, wmem_max)
    floor = effective_sndbuf(TLS_SO_SNDBUF, STOCK_WMEM_MAX)
    data = {"requested": req, "wmem_max": wmem_max, "effective": got}
    what = (f"TLS send buffer {got} B (so_sndbuf {req} requested, net.core.wmem_max "
            f"{wmem_max})")
    if got < floor:
        return check_cls("sndbuf", fail, f"{what}: below a stock kernel's {floor} B, a "
                         "boat back from an outage can stay unheard for seconds over TLS",
                         FIX, data)
    if got >= 2 * req:
        return check_cls("sndbuf", passed, what, data=data)
    return check_cls("sndbuf", warn, f"{what}: capped by the kernel; enough for the "
                     "shipped mission as measured, little headroom for a heavier one",
                     FIX, data)


def gather_sndbuf(cfg: Any, check_cls: Any, passed: str, warn: str, fail: str,
                  skip: str) -> Any:
    """Read this host's kernel and the vehicle's secured Zenoh config, then judge."""
    import json

    from agent.node import zenoh_spec
    from agent.security import agent_security
    from protocol.mesh_security import read_wmem_max

    tls = not cfg.security.insecure
    requested = None
    if tls:
        try:
            conf = agent_security(cfg).zenoh_config(zenoh_spec(cfg))
            requested = json.loads(conf.get_json("transport/link/tls/so_sndbuf"))
        except Exception:  # no keys, bad file: the security / peers checks say why
            requested = None
    return check_sndbuf(tls, requested, read_wmem_max(), check_cls, passed, warn, fail, skip)


def open_timeout_s(cfg: Any) -> float | None:
    """The vehicle's Zenoh ``transport/unicast/open_timeout`` (s; None if unreadable)."""
    import json

    from agent.node import zenoh_spec
    from protocol.mesh import make_config

    try:
        ms = json.loads(make_config(zenoh_spec(cfg)).get_json("transport/unicast/open_timeout"))
    except Exception:  # a bad config: the peers check reports the session error
        return None
    return ms / 1000.0 if isinstance(ms, (int, float)) else None


def handshake_room(peers: Any, endpoints: dict[str, str], connect_s: dict[str, float],
                   open_timeout: float | None, check_cls: Any, warn: str) -> Any:
    """``peers`` as it is, or a WARN naming the endpoints too slow for the open timeout."""
    if peers.status != "pass" or not open_timeout:
        return peers
    slow = {e: t for e, t in connect_s.items()
            if endpoints.get(e) == "ok" and t * HANDSHAKE_ROUND_TRIPS > open_timeout}
    if not slow:
        return peers
    listed = ", ".join(f"{e} {1000 * t:.0f} ms" for e, t in sorted(slow.items()))
    return check_cls("peers", warn, f"{peers.detail}; TCP connect slow ({listed}): a TLS + "
                     f"Zenoh handshake (~{HANDSHAKE_ROUND_TRIPS:g} round trips) may not fit "
                     f"the {1000 * open_timeout:.0f} ms open timeout",
                     "move closer / check the WiFi (ping); or raise transport.unicast."
                     "open_timeout in zenoh.json5 (deploy/README.md \"Reconnection\")",
                     {**peers.data, "connect_ms": {e: round(1000 * t, 1) for e, t in
                                                   connect_s.items()}})
