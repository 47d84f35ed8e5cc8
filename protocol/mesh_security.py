"""Security settings of a ``zenoh.Config``: size limits, mutual TLS, access control.

* :func:`harden` caps what one Zenoh message may cost a receiver
  (``transport.link.rx.max_message_size``, see :mod:`protocol.limits`) and turns off
  Zenoh's shared-memory transport, which bypasses that cap between processes of one host.
* :func:`use_tls` makes every endpoint ``tls/`` with mutual TLS against the fleet CA.

The access-control document itself is built (pure) by :func:`protocol.acl.access_control`.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from .limits import ZENOH_RX_MAX_MESSAGE_SIZE

#: SO_SNDBUF every TLS link asks for (4 MiB; Linux doubles it: an 8 MiB buffer where
#: ``net.core.wmem_max`` allows). Zenoh 1.10's TLS link does not expire its lease while a
#: write into a dead peer is blocked on a full send buffer (its close waits for the write
#: lock the blocked write holds): with the autotuned buffer a 20 s radio outage under
#: two-way gossip kept the stale transport alive until after the return
#: (docs/reconnect.md "Diagnosis"); a buffer that holds more than a lease of traffic does
#: not block. A config file's own ``transport.link.tls.so_sndbuf`` is kept.
TLS_SO_SNDBUF = 4 * 1024 * 1024
#: Linux doubles a requested SO_SNDBUF (bookkeeping overhead) after capping the request
#: at ``net.core.wmem_max``: the buffer a link gets is 2 * min(requested, wmem_max).
WMEM_MAX_PATH = "/proc/sys/net/core/wmem_max"
#: A stock kernel's ``net.core.wmem_max`` (212992): its TLS links get 425984 B whatever
#: is requested. Measured enough for the shipped mission (at most ~120 kB queued into a
#: dead peer before the lease expired, docs/reconnect.md); below it pfleet is untested.
STOCK_WMEM_MAX = 212992
#: What ``deploy/sysctl/90-pfleet-net.conf`` sets, so that TLS_SO_SNDBUF is not capped.
FIELD_WMEM_MAX = TLS_SO_SNDBUF


def harden(conf: Any) -> Any:
    """Apply pfleet's receive limits to a ``zenoh.Config`` (in place; returned)."""
    conf.insert_json5("transport/link/rx/max_message_size", str(ZENOH_RX_MAX_MESSAGE_SIZE))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def tls_settings(ca: Path | str, cert: Path | str, key: Path | str) -> dict[str, Any]:
    """The ``transport.link.tls`` table of a fleet member (mutual TLS, fleet CA)."""
    return {"root_ca_certificate": str(ca), "listen_private_key": str(key),
            "listen_certificate": str(cert), "connect_private_key": str(key),
            "connect_certificate": str(cert), "enable_mtls": True,
            "verify_name_on_connect": False, "so_sndbuf": TLS_SO_SNDBUF}


def tls_endpoint(endpoint: str) -> str:
    """``tcp/host:port`` -> ``tls/host:port`` (other schemes unchanged)."""
    return re.sub(r"^tcp/", "tls/", endpoint)


def effective_sndbuf(requested: int, wmem_max: int) -> int:
    """The send buffer (bytes) a socket gets for SO_SNDBUF ``requested`` on Linux."""
    return 2 * min(requested, wmem_max)


def read_wmem_max(path: Path | str = WMEM_MAX_PATH) -> int | None:
    """This kernel's ``net.core.wmem_max`` (None where it cannot be read: not Linux)."""
    try:
        return int(Path(path).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def use_tls(conf: Any, ca: Path | str, cert: Path | str, key: Path | str) -> Any:
    """Switch a ``zenoh.Config``'s endpoints to mutual TLS with the fleet CA (in place).

    The TLS link's send buffer is :data:`TLS_SO_SNDBUF` unless the config sets its own.
    """
    tls = tls_settings(ca, cert, key)
    own = json.loads(conf.get_json("transport/link/tls/so_sndbuf"))
    if isinstance(own, int) and own > 0:
        tls["so_sndbuf"] = own
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    for path in ("listen/endpoints", "connect/endpoints"):
        eps = json.loads(conf.get_json(path))
        if isinstance(eps, list):
            eps = [tls_endpoint(e) for e in eps]
        elif isinstance(eps, dict):  # per-mode lists
            eps = {m: [tls_endpoint(e) for e in v] for m, v in eps.items()}
        conf.insert_json5(path, json.dumps(eps))
    return conf
