"""Thread-safe hand-off from Zenoh callbacks to the main loop, with counters.

Zenoh callbacks run on Zenoh's threads; they only decode-or-count and append here.
The main loop calls :meth:`Inbox.drain` (or :meth:`Inbox.get`) and does the work.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from .keys import KeyInfo
from .limits import MAX_PAYLOAD_BYTES
from .messages import LinkCommand, Message, Mission, VehicleCommand

#: Message types queued apart from telemetry and gossip (a flood cannot evict them).
COMMAND_TYPES = (VehicleCommand, LinkCommand, Mission)
#: A rejected payload is kept (``keep_rejected``) only up to this many bytes.
KEEP_REJECTED_BYTES = 1024
#: Default byte budget of the telemetry/gossip queue and of the command queue.
DEFAULT_MAX_BYTES = 4 * MAX_PAYLOAD_BYTES
DEFAULT_COMMAND_BYTES = 2 * MAX_PAYLOAD_BYTES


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


class _Queue:
    """A FIFO bounded by item count and by payload bytes; drops the oldest when full."""

    def __init__(self, maxlen: int, max_bytes: int) -> None:
        self.q: deque[Received | LivelinessEvent] = deque()
        self.maxlen, self.max_bytes = maxlen, max_bytes
        self.bytes = 0

    def push(self, item: Received | LivelinessEvent) -> int:
        """Append ``item``; returns how many old items were dropped to make room."""
        size = _size(item)
        dropped = 0
        while self.q and (len(self.q) >= self.maxlen or self.bytes + size > self.max_bytes):
            self.bytes -= _size(self.q.popleft())
            dropped += 1
        self.q.append(item)
        self.bytes += size
        return dropped

    def pop(self) -> Received | LivelinessEvent:
        item = self.q.popleft()
        self.bytes -= _size(item)
        return item


def _size(item: Received | LivelinessEvent) -> int:
    return len(item.payload) if isinstance(item, Received) else 0


class Inbox:
    """Two bounded FIFOs: commands (Mission, VehicleCommand, LinkCommand) and the rest.

    Each is bounded by item count and by payload bytes; when one is full its oldest
    item is dropped (counted as ``overflow``, or ``overflow.commands``), so a flood of
    gossip never evicts a queued command. Commands are handed out first.

    Waking: :meth:`wait` returns as soon as anything is queued; :meth:`wait_urgent`
    (what a process loop calls) only for an *urgent* item (commands, liveliness and
    transport events, and whatever ``accept(..., urgent=True)`` enqueues) or once
    ``wake_backlog`` items are queued. Gossip and telemetry are accepted with
    ``urgent=False`` (:mod:`protocol.mesh` chooses by key kind): they are decoded and
    validated on arrival, and the loop takes them in one batch at its next turn (at most
    its ``idle_wait_s`` later), so a receiver's cost does not include one thread wake
    and one loop turn per message (docs/performance.md, "Transport").

    Counters: ``received.<kind>`` (accepted), ``rejected.<kind>`` (bad messages),
    ``overflow``, ``overflow.commands``, ``liveliness``, ``transport``; ``last_error`` is
    the latest rejection reason. A rejected payload is kept (``keep_rejected``) truncated
    to ``KEEP_REJECTED_BYTES``.
    """

    def __init__(self, maxlen: int = 10_000, keep_rejected: bool = False,
                 max_bytes: int = DEFAULT_MAX_BYTES, command_maxlen: int = 1024,
                 command_max_bytes: int = DEFAULT_COMMAND_BYTES,
                 clock: Callable[[], int] = time.time_ns, wake_backlog: int = 256) -> None:
        #: what stamps ``recv_time_ns`` (a process shell sets its Clock.now_ns here)
        self.clock = clock
        self._main = _Queue(maxlen, max_bytes)
        self._cmds = _Queue(command_maxlen, command_max_bytes)
        self.keep_rejected = keep_rejected
        self._cond = threading.Condition()
        #: queued items that make wait_urgent() return before its timeout
        self.wake_backlog = wake_backlog
        self._wake = False
        self._any_waiters = 0  # threads in wait() / get(): they wake for any item
        self._counters: dict[str, int] = {}
        self.last_error: str | None = None

    def _count(self, name: str, n: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + n

    def _push(self, item: Received | LivelinessEvent, urgent: bool = True) -> None:
        is_cmd = isinstance(item, Received) and isinstance(item.message, COMMAND_TYPES)
        dropped = (self._cmds if is_cmd else self._main).push(item)
        if dropped:
            self._count("overflow.commands" if is_cmd else "overflow", dropped)
        if urgent or is_cmd or len(self._main.q) >= self.wake_backlog:
            self._wake = True
        if self._wake or self._any_waiters:  # (a lazy item must not wake wait_urgent's
            self._cond.notify_all()          # thread only for it to sleep again)

    def _pop(self) -> Received | LivelinessEvent:
        return self._cmds.pop() if self._cmds.q else self._main.pop()

    @property
    def queued_bytes(self) -> int:
        """Payload bytes currently queued (both queues)."""
        with self._cond:
            return self._main.bytes + self._cmds.bytes

    def accept(self, kind: str, item: Received | LivelinessEvent, urgent: bool = True) -> None:
        """Enqueue a valid item (called from Zenoh threads); ``urgent=False``: it may wait
        for the loop's next turn (see the class docstring)."""
        with self._cond:
            self._count(kind)
            self._push(item, urgent)

    def reject(self, kind: str, key: str, payload: bytes, error: str) -> None:
        """Count a bad message (and enqueue it if ``keep_rejected``)."""
        with self._cond:
            self._count(f"rejected.{kind}")
            self.last_error = f"{key}: {error}"
            if self.keep_rejected:
                kept = payload[:KEEP_REJECTED_BYTES]
                if len(kept) < len(payload):
                    error = f"{error} [payload of {len(payload)} bytes, kept {len(kept)}]"
                self._push(Received(key, kept, None, self.clock(), error), urgent=False)

    def drain(self, max_items: int | None = None) -> list[Received | LivelinessEvent]:
        """Take everything queued (or at most ``max_items``), oldest first; never blocks."""
        with self._cond:
            total = len(self._main.q) + len(self._cmds.q)
            n = total if max_items is None else min(max_items, total)
            out = [self._pop() for _ in range(n)]
            self._wake = n < total  # what is left is handled at once
            return out

    def get(self, timeout: float | None = None) -> Received | LivelinessEvent | None:
        """The oldest item, waiting up to ``timeout`` s (None: forever); None on timeout."""
        with self._cond:
            if not self._wait_any(timeout):
                return None
            return self._pop()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until something is queued; True if so."""
        with self._cond:
            return self._wait_any(timeout)

    def _wait_any(self, timeout: float | None) -> bool:
        self._any_waiters += 1
        try:
            return self._cond.wait_for(self._any, timeout)
        finally:
            self._any_waiters -= 1

    def wait_urgent(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for an urgent item (or a backlog); True if woken."""
        with self._cond:
            return self._cond.wait_for(lambda: self._wake, timeout)

    def _any(self) -> bool:
        return bool(self._main.q or self._cmds.q)

    def __len__(self) -> int:
        with self._cond:
            return len(self._main.q) + len(self._cmds.q)

    def counters(self) -> dict[str, int]:
        """A snapshot of the counters."""
        with self._cond:
            return dict(self._counters)
