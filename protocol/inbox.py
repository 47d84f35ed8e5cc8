"""Thread-safe hand-off from Zenoh callbacks to the main loop, with counters.

Zenoh callbacks run on Zenoh's threads; they only decode-or-count and append here.
The main loop calls :meth:`Inbox.drain` (or :meth:`Inbox.get`) and does the work.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

from .keys import KeyInfo
from .messages import Message


@dataclass(frozen=True)
class Received:
    """A sample taken off the mesh: exact payload plus the validated message.

    ``message`` is None only for rejected samples (``error`` says why), which are
    enqueued only when the Inbox was made with ``keep_rejected=True``.
    """

    key: str
    payload: bytes
    message: Message | None
    recv_time_ns: int
    error: str | None = None


@dataclass(frozen=True)
class LivelinessEvent:
    """A liveliness token appeared (``alive``) or disappeared (not ``alive``)."""

    key: str
    alive: bool
    recv_time_ns: int
    info: KeyInfo | None = None


@dataclass(frozen=True)
class TransportChange:
    """A Zenoh transport (session with another node ``zid``) opened or closed."""

    zid: str
    opened: bool
    recv_time_ns: int
    whatami: str = ""


class Inbox:
    """Bounded FIFO; when full the oldest item is dropped (and counted as ``overflow``).

    Counters: ``received.<kind>`` (accepted), ``rejected.<kind>`` (bad messages),
    ``overflow``, ``liveliness``, ``transport``; ``last_error`` is the latest rejection reason.
    """

    def __init__(self, maxlen: int = 10_000, keep_rejected: bool = False) -> None:
        self._q: deque[Received | LivelinessEvent] = deque()
        self._maxlen = maxlen
        self.keep_rejected = keep_rejected
        self._cond = threading.Condition()
        self._counters: dict[str, int] = {}
        self.last_error: str | None = None

    def _count(self, name: str) -> None:
        self._counters[name] = self._counters.get(name, 0) + 1

    def _push(self, item: Received | LivelinessEvent) -> None:
        if len(self._q) >= self._maxlen:
            self._q.popleft()
            self._count("overflow")
        self._q.append(item)
        self._cond.notify()

    def accept(self, kind: str, item: Received | LivelinessEvent) -> None:
        """Enqueue a valid item (called from Zenoh threads)."""
        with self._cond:
            self._count(kind)
            self._push(item)

    def reject(self, kind: str, key: str, payload: bytes, error: str) -> None:
        """Count a bad message (and enqueue it if ``keep_rejected``)."""
        with self._cond:
            self._count(f"rejected.{kind}")
            self.last_error = f"{key}: {error}"
            if self.keep_rejected:
                self._push(Received(key, payload, None, time.time_ns(), error))

    def drain(self, max_items: int | None = None) -> list[Received | LivelinessEvent]:
        """Take everything queued (or at most ``max_items``), oldest first; never blocks."""
        with self._cond:
            n = len(self._q) if max_items is None else min(max_items, len(self._q))
            return [self._q.popleft() for _ in range(n)]

    def get(self, timeout: float | None = None) -> Received | LivelinessEvent | None:
        """The oldest item, waiting up to ``timeout`` s (None: forever); None on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._q), timeout):
                return None
            return self._q.popleft()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until something is queued; True if so."""
        with self._cond:
            return self._cond.wait_for(lambda: bool(self._q), timeout)

    def __len__(self) -> int:
        with self._cond:
            return len(self._q)

    def counters(self) -> dict[str, int]:
        """A snapshot of the counters."""
        with self._cond:
            return dict(self._counters)
