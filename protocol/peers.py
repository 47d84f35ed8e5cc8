"""Who a process really hears: peers' silence, liveliness and Zenoh transports (pure).

Real outages, as opposed to the emulated ones of the link emulator (which drops
consensus *after* the message arrived and was recorded), show up as silence: nothing
at all heard from a peer. Every vehicle publishes its state at 5 Hz, so a receiver that
hears nothing from a sender for :data:`SILENT_AFTER_S` (five missed states) has lost
the directed link sender -> receiver. A peer heard only through its 1 Hz Health (the
base station publishes no state) gets :data:`SLOW_SILENT_AFTER_S` instead: at 1 s its
every next Health, arriving a few ms after the tick, had made it "lost" and "regained"
once a second. The same tracker runs live (the agent feeds it
every received message, its liveliness and transport events, ticks it at each Health)
and offline (:func:`outages` over a receiver's recorded log, for the run summary), so
both count the same windows.

* :meth:`PeerTracker.heard` a message owned by ``peer`` arrived at ``t``;
* :meth:`PeerTracker.liveliness` its liveliness token appeared / vanished (Zenoh
  removes it when the session's lease expires: ``protocol/reconnect.py``);
* :meth:`PeerTracker.transport` a Zenoh transport (session to another node, by its
  Zenoh id) opened or closed;
* :meth:`PeerTracker.tick` detects silence; every call returns the :class:`PeerEvent`
  it caused ("lost" / "regained", by "silence" or "liveliness").

An outage window is ``(last time heard, first time heard again)`` when that gap is at
least ``silent_after_s``. Time is always an argument (seconds, one clock). Memory is
bounded: at most :data:`MAX_PEERS` peers and :data:`MAX_WINDOWS` closed windows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from .inbox import LivelinessEvent, Received, TransportChange
from .keys import Keys

#: no message from a peer for this long (5 missed 5 Hz states) = the link is down
SILENT_AFTER_S = 1.0
#: no message for this long from a peer only ever heard through Health (1 Hz): three
#: missed
SLOW_SILENT_AFTER_S = 3.5
#: key kinds a peer publishes at its Health's 1 Hz only (a peer that sent nothing else
#: gets the slow threshold)
SLOW_KINDS = frozenset({"health", "ack"})
#: peers tracked at most (more are counted as ``peers.untracked``)
MAX_PEERS = 256
#: closed outage windows kept
MAX_WINDOWS = 1000
#: Zenoh transports tracked at most
MAX_TRANSPORTS = 1024
#: key kinds whose owner is the sender (commands are owned by their recipient)
SENDER_KINDS = frozenset({"state", "bearing", "ack", "health", "particles", "tiles",
                          "estimate"})
#: local record topics (``local/{id}/<name>``)
LOCAL_PEER = "peer"  # PeerEvent.as_record()
LOCAL_TRANSPORT = "transport"  # {"zid", "opened", "whatami", "at": Unix s of the event}


@dataclass(frozen=True)
class PeerEvent:
    """A peer lost or regained; ``since`` is when the outage began (last heard)."""

    peer: str
    kind: str  # "lost" | "regained"
    source: str  # "silence" | "liveliness"
    t: float
    since: float | None = None

    def as_record(self) -> dict[str, Any]:
        """The plain dict recorded as ``local/{id}/peer`` (docs: protocol/README.md)."""
        return {"peer": self.peer, "event": self.kind, "source": self.source,
                "since": self.since}


@dataclass(frozen=True)
class Outage:
    """A real outage of the directed link ``sender -> receiver`` (``end`` None: still on)."""

    sender: str
    receiver: str
    start: float
    end: float | None


@dataclass
class _Peer:
    last_heard: float | None = None
    silent_from: float | None = None  # open silence outage: last time heard
    alive: bool | None = None
    fast: bool = False  # sent something besides SLOW_KINDS (a vehicle's 5 Hz state)
    lost: int = 0
    regained: int = 0


class PeerTracker:
    """The peers of process ``me`` (see module docstring)."""

    def __init__(self, me: str, silent_after_s: float = SILENT_AFTER_S) -> None:
        self.me = me
        self.silent_after_s = float(silent_after_s)
        self._peers: dict[str, _Peer] = {}
        self._transports: set[str] = set()
        self._counters: dict[str, int] = {}
        self.windows: list[Outage] = []

    def _silent_after(self, p: _Peer) -> float:
        return self.silent_after_s if p.fast else max(self.silent_after_s,
                                                      SLOW_SILENT_AFTER_S)

    def _count(self, name: str, n: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + n

    def _peer(self, peer: str) -> _Peer | None:
        p = self._peers.get(peer)
        if p is None and peer != self.me:
            if len(self._peers) >= MAX_PEERS:
                self._count("peers.untracked")
                return None
            p = self._peers[peer] = _Peer()
        return p

    def _close(self, peer: str, p: _Peer, start: float, t: float) -> PeerEvent:
        p.silent_from = None
        p.regained += 1
        self._count("peers.regained")
        self.windows.append(Outage(peer, self.me, start, t))
        if len(self.windows) > MAX_WINDOWS:
            del self.windows[0]
        return PeerEvent(peer, "regained", "silence", t, start)

    def _lose(self, peer: str, p: _Peer, since: float, t: float) -> PeerEvent:
        p.silent_from = since
        p.lost += 1
        self._count("peers.lost")
        return PeerEvent(peer, "lost", "silence", t, since)

    # ------------------------------------------------------------------ inputs
    def heard(self, peer: str, t: float, kind: str | None = None) -> list[PeerEvent]:
        """A message owned by ``peer`` arrived at ``t``; ``kind`` its key kind (None:
        not one of ``SLOW_KINDS``)."""
        p = self._peer(peer)
        if p is None:
            return []
        events = []
        if p.silent_from is None and p.last_heard is not None \
                and t - p.last_heard >= self._silent_after(p):  # a gap no tick saw (offline)
            events.append(self._lose(peer, p, p.last_heard, t))
        if p.silent_from is not None:
            events.append(self._close(peer, p, p.silent_from, t))
        if p.last_heard is None or t > p.last_heard:
            p.last_heard = t
        p.fast = p.fast or kind not in SLOW_KINDS
        return events

    def liveliness(self, peer: str, alive: bool, t: float) -> list[PeerEvent]:
        """``peer``'s liveliness token appeared (``alive``) or vanished at ``t``."""
        p = self._peer(peer)
        if p is None or p.alive == alive:
            return []
        was, p.alive = p.alive, alive
        if alive and was is None:
            return []  # first sight: not a return
        self._count("liveliness.regained" if alive else "liveliness.lost")
        return [PeerEvent(peer, "regained" if alive else "lost", "liveliness", t)]

    def transport(self, zid: str, opened: bool, t: float) -> None:
        """A Zenoh transport to the node ``zid`` opened or closed at ``t``."""
        if opened:
            if len(self._transports) < MAX_TRANSPORTS:
                self._transports.add(zid)
            self._count("zenoh.transports_opened")
        else:
            self._transports.discard(zid)
            self._count("zenoh.transports_closed")

    def tick(self, t: float) -> list[PeerEvent]:
        """Silence detection at ``t``: a peer unheard for ``silent_after_s`` is lost
        (``SLOW_SILENT_AFTER_S`` if it was only ever heard through Health)."""
        return [self._lose(name, p, p.last_heard, t) for name, p in self._peers.items()
                if p.silent_from is None and p.last_heard is not None
                and t - p.last_heard >= self._silent_after(p)]

    # ------------------------------------------------------------------ state
    def open_outages(self) -> list[Outage]:
        """Outages still on (``end`` None), one per silent peer."""
        return [Outage(n, self.me, p.silent_from, None) for n, p in self._peers.items()
                if p.silent_from is not None]

    def snapshot(self, t: float) -> dict[str, dict[str, Any]]:
        """Health's ``peers`` field: per peer ``up``, ``alive``, ``heard_age``, ``lost``,
        ``down_since`` (see protocol/README.md)."""
        out = {}
        for name, p in sorted(self._peers.items()):
            out[name] = {
                "up": p.silent_from is None and p.last_heard is not None
                and t - p.last_heard < self._silent_after(p),
                "alive": p.alive,
                "heard_age": None if p.last_heard is None else round(max(0.0, t - p.last_heard), 3),
                "lost": p.lost,
                "down_since": p.silent_from,
            }
        return out

    def counters(self) -> dict[str, int]:
        """``peers.lost``/``peers.regained`` (silence), ``liveliness.lost``/``.regained``,
        ``zenoh.transports`` (open now), ``zenoh.transports_opened``/``_closed``."""
        return {**self._counters, "zenoh.transports": len(self._transports)}


def outages(heard: Iterable[tuple[float, str] | tuple[float, str, str]], receiver: str,
            silent_after_s: float = SILENT_AFTER_S, end: float | None = None,
            open_min_s: float = 5.0) -> list[Outage]:
    """Real outage windows into ``receiver`` from its ``(time, sender[, kind])``
    receptions (``kind``: the key kind, for :data:`SLOW_KINDS`).

    ``heard`` must be in time order. An outage still on at ``end`` (the receiver's last
    record) is kept (``end`` None) only if it began at least ``open_min_s`` before:
    peers stopping at the end of a run are not outages.
    """
    tr = PeerTracker(receiver, silent_after_s)
    for t, sender, *kind in heard:
        tr.heard(sender, t, *kind)
    out = list(tr.windows)
    if end is not None:
        tr.tick(end)
        out += [o for o in tr.open_outages() if end - o.start >= open_min_s]
    return sorted(out, key=lambda o: (o.start, o.sender))


class PeerWatch:
    """A process shell's glue: feed it every inbox item and tick it; it records what
    changed through ``record(name, payload, t_ns)`` (``name`` = :data:`LOCAL_PEER` or
    :data:`LOCAL_TRANSPORT`) and gives Health its counters and ``peers`` map."""

    def __init__(self, me: str, keys: Keys,
                 record: Callable[[str, dict[str, Any], int], None],
                 silent_after_s: float = SILENT_AFTER_S) -> None:
        self.keys = keys
        self.tracker = PeerTracker(me, silent_after_s)
        self._record = record

    def _emit(self, events: list[PeerEvent], t_ns: int) -> None:
        for e in events:
            self._record(LOCAL_PEER, e.as_record(), t_ns)

    def on_item(self, item: object, t_ns: int) -> None:
        """One inbox item (a valid Received, a LivelinessEvent or a TransportChange)."""
        t = t_ns / 1e9
        if isinstance(item, Received):
            info = self.keys.parse(item.key) if item.message is not None else None
            if info is not None and info.kind in SENDER_KINDS:  # heard when it arrived
                self._emit(self.tracker.heard(info.owner, min(t, item.recv_time_ns / 1e9),
                                              info.kind), t_ns)
        elif isinstance(item, LivelinessEvent):
            if item.info is not None:
                self._emit(self.tracker.liveliness(item.info.owner, item.alive, t), t_ns)
        elif isinstance(item, TransportChange):
            self.tracker.transport(item.zid, item.opened, t)
            self._record(LOCAL_TRANSPORT, {"zid": item.zid, "opened": item.opened,
                                           "whatami": item.whatami,
                                           "at": item.recv_time_ns / 1e9}, t_ns)

    def health(self, t_ns: int) -> tuple[dict[str, int], dict[str, dict[str, Any]]]:
        """Tick, then (counters, peers map) for the Health message."""
        self._emit(self.tracker.tick(t_ns / 1e9), t_ns)
        return self.tracker.counters(), self.tracker.snapshot(t_ns / 1e9)
