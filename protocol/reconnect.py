"""Link tuning for a lossy radio: how fast a Zenoh session comes back after an outage.

Every Zenoh config pfleet builds goes through :func:`protocol.mesh.make_config`, which
calls :func:`apply_reconnect`; the shipped ``deploy/zenoh/*.json5`` carry the same values
literally (``tests/test_reconnect.py`` checks both). The settings (Zenoh 1.10 keys):

``connect/retry``                 ``period_init_ms`` 100, ``period_max_ms`` 150,
                                  ``period_increase_factor`` 1.5. Zenoh's default
                                  (1000 / 4000 / 2) leaves a returning boat unheard for
                                  2.6-3.0 s. With one dialler per pair
                                  (:mod:`protocol.dialling`) the dialler's attempts to a
                                  peer whose packets vanish each hang for the open timeout
                                  below, so an attempt starts every open timeout + period:
                                  0.3 + 0.15 s keeps the next attempt after a return
                                  within 0.45 s, plus the handshake.
``transport/link/tx/lease``       3000 ms (default 10000): a peer that sends nothing for
                                  this long is declared gone (its liveliness tokens
                                  vanish) and reconnected by the retry above.
``transport/link/tx/keep_alive``  4 (default): a keep-alive every lease / 4 = 750 ms on
                                  an otherwise idle link.
``transport/unicast/open_timeout`` 300 ms (default 10000): how long one connection
                                  attempt (TCP, TLS and Zenoh's handshake) may take. When
                                  the radio is out of range the peer's packets just
                                  vanish, so an attempt hangs until this timeout (TCP
                                  would resend its SYN only after 1 s); the next attempt
                                  only starts after it. 1000 ms gave heals of 0.9-1.3 s
                                  with one dialler (docs/reconnect.md "Dialling direction").

Trade-off (deploy/README.md, "Reconnection"): a shorter retry period costs connect
attempts to an absent peer (with our own radio off they fail locally, sending nothing;
to a silent peer each attempt is one TCP SYN, at most one per 0.45 s per pair with
the open timeout below; no TLS handshake until TCP connects); a shorter lease turns a radio
gap longer than 3 s into a "peer gone" event and a new session (handshake, TLS included,
re-declared subscribers and tokens; what was queued for that peer is lost), and an
outage shorter than the lease heals only when TCP retransmits (its back-off), so it can
cost up to about the lease on return. 3 s is the middle: a WiFi roam or a hull shadow of
a second or two keeps the session; a boat out of range is seen gone within 3-4 s. A
shorter open timeout retries a silent peer sooner but fails a handshake slower than it
(TCP + TLS + Zenoh's own: about 4-5 round trips, so 300 ms tolerates round trips up to
~60 ms; raise it at the edge of range where they are longer, at the price of heal time).

**On one machine** (every listen and connect endpoint on loopback: ``pfleet loopback``,
the benches, the tests) the open timeout is ``LOOPBACK_OPEN_TIMEOUT_MS`` = 5000 instead.
There no packet vanishes: a peer that is gone refuses the connection at once, so the
open timeout bounds only a live handshake, and 300 ms failed every handshake of a
loaded machine over and over (measured: ``pfleet loopback --agents 16`` on a 2-core
machine, where TLS handshakes wait for a CPU, left the base station linked to 1-2 of
the 17 vehicles for the whole run; with 3000 ms it linked to all within the start-up).
A peer that hangs (SIGSTOP) holds an attempt until it resumes or the timeout passes;
after it resumes the pending attempt completes.

Rule for a config file: a key the file does not set (or sets to Zenoh's own default)
gets the tuned value; a file that sets another value keeps it.
"""

from __future__ import annotations

import json
from typing import Any, Protocol

#: connect retry (ms, factor): ``connect/retry``
CONNECT_RETRY: dict[str, Any] = {"period_init_ms": 100, "period_max_ms": 150,
                                 "period_increase_factor": 1.5}
#: link lease (ms) and keep-alives per lease: ``transport/link/tx/{lease,keep_alive}``
LEASE_MS = 3000
KEEP_ALIVE = 4
#: one connection attempt at most (ms): ``transport/unicast/open_timeout``
OPEN_TIMEOUT_MS = 300
#: ... when every endpoint is on loopback (see the module docstring)
LOOPBACK_OPEN_TIMEOUT_MS = 5000
#: round trips of one connection attempt: TCP 1, TLS 1.3 with client certificates ~1.5,
#: Zenoh's init and open exchanges 2 (what must fit into OPEN_TIMEOUT_MS)
HANDSHAKE_ROUND_TRIPS = 4.5
#: Zenoh 1.10's own defaults (a file value equal to these counts as "not set")
ZENOH_DEFAULT_LEASE_MS = 10000
ZENOH_DEFAULT_KEEP_ALIVE = 4
ZENOH_DEFAULT_OPEN_TIMEOUT_MS = 10000

#: (config path, tuned value, Zenoh's default or None when the key is unset by default)
SETTINGS: tuple[tuple[str, Any, Any], ...] = (
    ("connect/retry", CONNECT_RETRY, None),
    ("transport/link/tx/lease", LEASE_MS, ZENOH_DEFAULT_LEASE_MS),
    ("transport/link/tx/keep_alive", KEEP_ALIVE, ZENOH_DEFAULT_KEEP_ALIVE),
    ("transport/unicast/open_timeout", OPEN_TIMEOUT_MS, ZENOH_DEFAULT_OPEN_TIMEOUT_MS),
)


def peer_lost_within_s() -> float:
    """Upper bound on how long after a link goes silent a peer is reported gone.

    The lease plus one keep-alive interval (Zenoh checks the lease on that period).
    """
    return (LEASE_MS + LEASE_MS / KEEP_ALIVE) / 1000.0


class _Config(Protocol):
    def get_json(self, key: str) -> str: ...
    def insert_json5(self, key: str, value: str) -> None: ...


def _endpoints(conf: _Config, path: str) -> list[str]:
    """The endpoint strings at ``path`` for the config's mode (a list, or Zenoh's table
    of lists per mode: unset listen endpoints are ``tcp/[::]:0`` for a peer)."""
    v = json.loads(conf.get_json(path))
    if isinstance(v, dict):
        v = v.get(json.loads(conf.get_json("mode")) or "peer", [])
    return [e for e in v if isinstance(e, str)] if isinstance(v, list) else []


def on_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``proto/host:port[#...]``) is on this machine's loopback."""
    addr = endpoint.split("#", 1)[0].split("/", 1)[-1]
    host = addr.rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


def all_on_loopback(conf: _Config) -> bool:
    """True if ``conf`` listens or connects somewhere and only on loopback."""
    eps = _endpoints(conf, "listen/endpoints") + _endpoints(conf, "connect/endpoints")
    return bool(eps) and all(on_loopback(e) for e in eps)


def apply_reconnect(conf: _Config) -> _Config:
    """Set the tuned values on a ``zenoh.Config`` where it does not set its own (the
    open timeout: ``LOOPBACK_OPEN_TIMEOUT_MS`` when every endpoint is on loopback)."""
    local = all_on_loopback(conf)
    for path, value, default in SETTINGS:
        current = json.loads(conf.get_json(path))
        if current is None or current == default:
            if local and path == "transport/unicast/open_timeout":
                value = LOOPBACK_OPEN_TIMEOUT_MS
            conf.insert_json5(path, json.dumps(value))
    return conf


def tuned(conf: _Config) -> dict[str, Any]:
    """The tuned settings as ``conf`` has them (for checks and preflight)."""
    return {path: json.loads(conf.get_json(path)) for path, _, _ in SETTINGS}
