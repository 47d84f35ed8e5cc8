"""Thin Zenoh adapter shared by the agent and the base station.

* :func:`make_config` builds a ``zenoh.Config`` from a plain dict (or a JSON5 file).
* :class:`Mesh` owns one session; always use it as a context manager (an unclosed
  Zenoh 1.x session hangs the interpreter at exit). Never fork after opening one.
* Telemetry publishers use ``CongestionControl.DROP`` (a slow link never stalls the
  filter loop); command publishers ``BLOCK`` + ``RELIABLE`` + high priority.
* Subscriber callbacks only decode (and check the key), then count and enqueue on
  an :class:`~protocol.inbox.Inbox`; the main loop drains it.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zenoh

from .codec import decode, encode
from .dialling import apply_dialling
from .errors import MessageError
from .inbox import Inbox, LivelinessEvent, Received, TransportChange
from .keys import Keys
from .mesh_security import harden
from .messages import Message
from .reconnect import apply_reconnect

MODES = ("peer", "client", "router")
#: key kinds (protocol.keys) whose samples do not wake a process loop at once: high-rate
#: gossip and telemetry the loop takes in one batch at its next turn (Inbox.wait_urgent)
LAZY_KINDS = frozenset({"state", "bearing", "particles", "tiles", "estimate", "health"})
CONFIG_KEYS = ("mode", "listen", "connect", "multicast_scouting", "gossip_scouting",
               "config_file")


class MeshConfigError(ValueError):
    """A bad mesh configuration; the message names the offending key."""


def _endpoints(name: str, v: Any) -> list[str]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, (list, tuple)) or not all(isinstance(e, str) and "/" in e for e in v):
        raise MeshConfigError(f"zenoh.{name}: expected a list of endpoints like "
                              f"'tcp/127.0.0.1:7447', got {v!r}")
    return list(v)


def make_config(spec: Mapping[str, Any] | str | os.PathLike | zenoh.Config | None = None
                ) -> zenoh.Config:
    """A ``zenoh.Config`` from a plain dict, a JSON5 file path, or an existing Config.

    Dict keys (all optional): ``mode`` (peer|client|router, default peer), ``listen``
    and ``connect`` (endpoint lists), ``multicast_scouting`` and ``gossip_scouting``
    (bool), ``config_file`` (a Zenoh JSON5 file loaded first; the other keys override it).
    Every config built here gets the radio link tuning of :mod:`protocol.reconnect`
    (connect retry, lease, keep-alive) where it does not set its own, and dials only
    the endpoints the fixed per-pair direction of :mod:`protocol.dialling` gives it.
    """
    if isinstance(spec, zenoh.Config):
        return spec
    if spec is None:
        spec = {}
    if isinstance(spec, (str, os.PathLike)):
        spec = {"config_file": str(spec)}
    if not isinstance(spec, Mapping):
        raise MeshConfigError(f"zenoh: expected a table, got {type(spec).__name__}")
    unknown = set(spec) - set(CONFIG_KEYS)
    if unknown:
        raise MeshConfigError(f"zenoh: unknown keys {sorted(unknown)} (known: {CONFIG_KEYS})")
    if "config_file" in spec:
        path = Path(spec["config_file"])
        if not path.is_file():
            raise MeshConfigError(f"zenoh.config_file: no such file {str(path)!r}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as e:  # zenoh raises ZError for bad JSON5
            raise MeshConfigError(f"zenoh.config_file: {e}") from e
    else:
        conf = zenoh.Config()
    mode = spec.get("mode", "peer" if "config_file" not in spec else None)
    if mode is not None:
        if mode not in MODES:
            raise MeshConfigError(f"zenoh.mode: expected one of {MODES}, got {mode!r}")
        conf.insert_json5("mode", json.dumps(mode))
    for name, path in (("listen", "listen/endpoints"), ("connect", "connect/endpoints")):
        if name in spec:
            conf.insert_json5(path, json.dumps(_endpoints(name, spec[name])))
    for name, path in (("multicast_scouting", "scouting/multicast/enabled"),
                       ("gossip_scouting", "scouting/gossip/enabled")):
        if name in spec:
            if not isinstance(spec[name], bool):
                raise MeshConfigError(f"zenoh.{name}: expected true/false")
            conf.insert_json5(path, json.dumps(spec[name]))
    apply_reconnect(conf)
    apply_dialling(conf)
    return harden(conf)


class MeshPublisher:
    """A declared publisher on one key; ``put`` returns the exact bytes sent (to log)."""

    def __init__(self, mesh: Mesh, key: str, pub: zenoh.Publisher) -> None:
        self.key = key
        self._mesh = mesh
        self._pub = pub

    def put(self, msg: Message | bytes) -> bytes:
        """Encode (if a Message) and publish; returns the payload."""
        self._mesh._check_pid()
        data = encode(msg) if isinstance(msg, Message) else bytes(msg)
        self._pub.put(data)
        return data


class Mesh:
    """One Zenoh session plus the pfleet conventions on top of it.

    ``with Mesh({"listen": ["tcp/127.0.0.1:7447"]}, Keys("pfleet")) as mesh: ...``
    """

    def __init__(self, config: Mapping[str, Any] | str | os.PathLike | zenoh.Config | None = None,
                 keys: Keys | None = None) -> None:
        self.keys = keys or Keys()
        self._pid = os.getpid()
        self._entities: list[Any] = []
        self._session: zenoh.Session | None = zenoh.open(make_config(config))

    # --- lifecycle -------------------------------------------------------------
    def __enter__(self) -> Mesh:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for anything this adapter does not wrap)."""
        self._check_pid()
        if self._session is None:
            raise RuntimeError("mesh is closed")
        return self._session

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._session is None

    def _check_pid(self) -> None:
        if os.getpid() != self._pid:
            raise RuntimeError("a Zenoh session must not be used after fork()")

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self._session is None or os.getpid() != self._pid:
            return
        for ent in reversed(self._entities):
            with contextlib.suppress(Exception):  # best effort while closing
                ent.undeclare()
        self._entities.clear()
        s, self._session = self._session, None
        s.close()

    def undeclare(self, entity: Any) -> None:
        """Undeclare a publisher, subscriber or token made by this mesh."""
        if isinstance(entity, MeshPublisher):
            entity = entity._pub
        if entity in self._entities:
            self._entities.remove(entity)
        entity.undeclare()

    # --- publishing ------------------------------------------------------------
    def publisher(self, key: str, command: bool = False) -> MeshPublisher:
        """Declare a publisher: telemetry (DROP, best effort) or ``command`` (BLOCK, reliable)."""
        if command:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH, reliability=zenoh.Reliability.RELIABLE,
                express=True)
        else:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA, reliability=zenoh.Reliability.BEST_EFFORT)
        self._entities.append(pub)
        return MeshPublisher(self, key, pub)

    # --- subscribing -----------------------------------------------------------
    def subscribe(self, key_expr: str, inbox: Inbox,
                  expected_type: type[Message] | tuple[type[Message], ...] | None | str = "auto",
                  check_key: bool = True, local: bool = False,
                  urgent: bool | None = None) -> Any:
        """Subscribe; each sample is decoded and enqueued on ``inbox`` or counted as rejected.

        ``expected_type="auto"`` takes the type from the concrete key (a sample on a key
        this fleet does not define is rejected); ``check_key`` also requires the
        message's sender/filter to match the key. ``local=False`` ignores this
        session's own publications. ``urgent``: whether a sample wakes the process loop
        at once (:meth:`Inbox.wait_urgent`); None: by key kind, every kind but
        ``LAZY_KINDS`` (gossip and telemetry, taken at the loop's next turn).
        """
        keys = self.keys

        def on_sample(sample: zenoh.Sample) -> None:
            key = "?"
            payload = b""
            kind = "unknown"
            try:
                key = str(sample.key_expr)
                payload = sample.payload.to_bytes()
                info = keys.parse(key)
                kind = info.kind if info is not None else "unknown"
                exp = keys.message_type(key) if expected_type == "auto" else expected_type
                if expected_type == "auto" and exp is None:
                    raise MessageError(f"no message type is defined for key {key!r:.120}")
                msg = decode(payload, exp)  # type: ignore[arg-type]
                if check_key:
                    keys.check(key, msg)
                inbox.accept(f"received.{kind}", Received(key, payload, msg, inbox.clock()),
                             urgent if urgent is not None else kind not in LAZY_KINDS)
            except MessageError as e:
                inbox.reject(kind, key, payload, str(e))
            except Exception as e:  # never let anything escape into Zenoh's thread
                inbox.reject(kind, key, payload, f"{type(e).__name__}: {e}")

        origin = zenoh.Locality.ANY if local else zenoh.Locality.REMOTE
        sub = self.session.declare_subscriber(key_expr, on_sample, allowed_origin=origin)
        self._entities.append(sub)
        return sub

    # --- liveliness ------------------------------------------------------------
    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token (kept until undeclared or the mesh closes)."""
        tok = self.session.liveliness().declare_token(key)
        self._entities.append(tok)
        return tok

    def watch_liveliness(self, key_expr: str, inbox: Inbox, history: bool = True) -> Any:
        """Enqueue a LivelinessEvent whenever a matching token appears or goes away."""
        keys = self.keys

        def on_token(sample: zenoh.Sample) -> None:
            try:
                key = str(sample.key_expr)
                alive = sample.kind == zenoh.SampleKind.PUT
                inbox.accept("liveliness", LivelinessEvent(key, alive, inbox.clock(),
                                                           keys.parse(key)))
            except Exception as e:
                inbox.reject("liveliness", "?", b"", f"{type(e).__name__}: {e}")

        sub = self.session.liveliness().declare_subscriber(key_expr, on_token, history=history)
        self._entities.append(sub)
        return sub

    def watch_transports(self, inbox: Inbox, history: bool = True) -> Any:
        """Enqueue a :class:`TransportChange` whenever a Zenoh transport opens or closes.

        A transport is this session's link to one other Zenoh node (by its Zenoh id):
        it closes when the peer's lease expires and reopens when the connect retry
        reaches it again (:mod:`protocol.reconnect`).
        """

        def on_event(ev: Any) -> None:
            try:
                tr = ev.transport
                inbox.accept("transport", TransportChange(
                    str(tr.zid), ev.kind == zenoh.SampleKind.PUT, inbox.clock(),
                    str(tr.whatami)))
            except Exception as e:
                inbox.reject("transport", "?", b"", f"{type(e).__name__}: {e}")

        listener = self.session.info.declare_transport_events_listener(on_event,
                                                                        history=history)
        self._entities.append(listener)
        return listener

    def alive(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens currently matching ``key_expr``."""
        out = []
        for reply in self.session.liveliness().get(key_expr, timeout=timeout):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr))
        return sorted(out)
