"""The process shell of every long-running pfleet process (a MOOS app, in spirit).

An agent or target (:class:`agent.node.AgentNode`), the base station
(:class:`basestation.main.BaseStation`), ``pfleet dropout``
(:class:`basestation.dropout.Dropout`), ``pfleet view``
(:class:`basestation.viewer.Viewer`) and the vehicle simulator
(:class:`sim.vehicle_sim.server.VehicleServer`, whose mail is its MAVLink socket:
:meth:`Process.wait`) are small subclasses of :class:`Process`; the shell owns the
plumbing they used to write each:

* **mail in**: Zenoh callbacks only decode and enqueue (:class:`protocol.inbox.Inbox`);
  each loop turn drains at most ``drain_batch`` items into :meth:`Process.on_mail`;
* **tick**: :meth:`Process.every` timers scheduled on the **monotonic** clock of the
  one :class:`protocol.clock.Clock` (a wall-clock step cannot freeze or race a loop);
  a timer more than one period late counts an overrun and re-anchors;
  :meth:`Process.on_poll` runs every turn;
* **publish-and-record**: :meth:`Process.publish` (one publisher per key, declared on
  first use; a failed put is counted, never fatal) and :meth:`Process.record`;
* **counters, health, rate limiters**: :class:`Counters`, :class:`RateLimiter`,
  :meth:`Process.health_counters` / :meth:`Process.health_status`; unexpected errors in
  a unit of work are counted (``errors.<what>``) and logged rate-limited
  (:meth:`Process.guarded`);
* **disk**: :meth:`Process.open_log` runs without a log (and says so in Health) when
  the run directory cannot be written at start; write failures later are counted by
  the :class:`protocol.log.LogWriter` and shown in Health (``log.lost``,
  ``status["log"]``);
* **clean shutdown**: ``run()`` opens what :meth:`Process.on_open` puts on an
  ``ExitStack``, loops until ``stop`` is set (SIGINT/SIGTERM via
  :func:`stop_on_signals`) or ``duration`` passes, then closes in reverse order.

Time: :meth:`Clock.now_ns` stamps messages and records; timers get it as their
argument. Nothing here knows about agents, missions or filters.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from collections import OrderedDict
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .clock import Clock
from .codec import encode
from .inbox import Inbox, LivelinessEvent, Received
from .messages import Message

#: exit status of a configuration error: systemd does not restart it
#: (``RestartPreventExitStatus=2`` in deploy/systemd); every other failure is 1.
EXIT_CONFIG = 2
#: environment variable: "1" = continue an existing run log in a new segment
APPEND_ENV = "PFLEET_LOG_APPEND"


class Counters:
    """Thread-safe named counters (non-negative ints, as Health wants them)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, int] = {}

    def inc(self, name: str, n: int = 1) -> None:
        """Add ``n`` to ``name``."""
        with self._lock:
            self._c[name] = self._c.get(name, 0) + n

    def set(self, name: str, value: int) -> None:
        """Set a gauge."""
        with self._lock:
            self._c[name] = int(value)

    def get(self, name: str) -> int:
        """Current value of ``name`` (0 if never counted)."""
        with self._lock:
            return self._c.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        """A copy of all counters."""
        with self._lock:
            return dict(self._c)


class RateLimiter:
    """At most ``burst`` events per key per ``interval`` seconds; counts the suppressed.

    ``now`` is any monotonic seconds (default: the monotonic clock). At most
    ``max_keys`` keys are remembered (oldest forgotten), so keys taken from untrusted
    input cannot grow it without bound.
    """

    def __init__(self, interval: float, burst: int = 1, max_keys: int = 256) -> None:
        self.interval = float(interval)
        self.burst = int(burst)
        self.max_keys = int(max_keys)
        self._events: OrderedDict[str, list[float]] = OrderedDict()
        self.suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: str, now: float | None = None) -> bool:
        """True if an event under ``key`` may happen now (and counts it)."""
        if now is None:
            import time

            now = time.monotonic()
        with self._lock:
            ev = [x for x in self._events.pop(key, []) if now - x < self.interval]
            ok = len(ev) < self.burst
            if ok:
                ev.append(now)
            else:
                if len(self.suppressed) < self.max_keys or key in self.suppressed:
                    self.suppressed[key] = self.suppressed.get(key, 0) + 1
            self._events[key] = ev
            while len(self._events) > self.max_keys:
                self._events.popitem(last=False)
            return ok

    def take_suppressed(self, key: str) -> int:
        """How many were suppressed under ``key`` since the last call (resets it)."""
        with self._lock:
            return self.suppressed.pop(key, 0)

    def log(self, logger: logging.Logger, key: str, level: int, msg: str, *args: object,
            exc_info: bool = False) -> bool:
        """Log ``msg % args`` under ``key`` unless one was logged recently; the next line
        says how many were skipped."""
        if not self.allow(key):
            return False
        n = self.take_suppressed(key)
        suffix = f" (+{n} similar suppressed)" if n else ""
        logger.log(level, msg + suffix, *args, exc_info=exc_info)
        return True


@dataclass
class Timer:
    """A periodic unit of work on the monotonic clock."""

    name: str
    period_ns: int
    fn: Callable[[int], Any]
    next_ns: int
    overruns: int = 0
    enabled: bool = True

    def due(self, mono_ns: int) -> bool:
        return self.enabled and mono_ns >= self.next_ns

    def advance(self, mono_ns: int) -> None:
        """After firing at ``mono_ns``: the next slot, re-anchored when a period late."""
        self.next_ns += self.period_ns
        if mono_ns - self.next_ns > 0:
            self.next_ns = mono_ns + self.period_ns


def stop_on_signals(got: list[int] | None = None) -> threading.Event:
    """An event set by SIGINT or SIGTERM (main thread only); each signal is appended to
    ``got`` if given (so a caller can exit 130 after Ctrl-C). Also ignores SIGXFSZ, so a
    file-size limit makes writes fail with EFBIG (counted by the log) instead of
    killing the process."""
    ev = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        logging.getLogger("pfleet").info("signal %d: stopping", signum)
        if got is not None:
            got.append(signum)
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    with contextlib.suppress(AttributeError, ValueError):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    return ev


class Process:
    """The shell; subclasses fill in ``on_open``, ``on_mail``, ``on_poll``, timers."""

    #: inbox items handled per loop turn (a flood cannot starve the timers)
    drain_batch = 2000
    #: longest sleep of one loop turn (how fast ``stop`` is noticed)
    idle_wait_s = 0.1
    #: prefix of the inbox counters in :meth:`health_counters`
    inbox_prefix = "inbox."

    def __init__(self, name: str, role: str, stop: threading.Event | None = None,
                 clock: Clock | None = None, inbox: Inbox | None = None,
                 logger: logging.Logger | None = None, duration: float | None = None) -> None:
        self.name = name
        self.role = role
        self.stop = stop if stop is not None else threading.Event()
        self.clock = clock if clock is not None else Clock()
        self.inbox = inbox
        if inbox is not None:
            inbox.clock = self.clock.now_ns  # receive times on the process timeline
        self.logger = logger or logging.getLogger(f"pfleet.{role}")
        self.counters = Counters()
        self.limiter = RateLimiter(5.0)  # log lines: one per key per 5 s
        self.duration = duration
        self.mesh: Any = None
        self.log: Any = None  # protocol.log.LogWriter, or None when running without one
        self.log_status: str | None = None
        self._pubs: dict[str, Any] = {}
        self._timers: list[Timer] = []
        self._log_failing = False

    # ------------------------------------------------------------------ hooks
    def on_open(self, stack: ExitStack) -> None:
        """Open the mesh, the log, devices (push their closing onto ``stack``)."""

    def on_started(self) -> None:
        """Everything is open; the loop starts next."""

    def on_mail(self, item: Received | LivelinessEvent) -> None:
        """One inbox item."""

    def on_poll(self) -> None:
        """Every loop turn, after the mail (e.g. results from worker threads)."""

    def on_stopping(self) -> None:
        """The loop ended; the mesh and the log are still open."""

    # ------------------------------------------------------------------ services
    def every(self, period_s: float, fn: Callable[[int], Any], name: str,
              first_s: float = 0.0) -> Timer:
        """Call ``fn(now_ns)`` every ``period_s`` (first after ``first_s``)."""
        period = max(1, int(round(period_s * 1e9)))
        t = Timer(name, period, fn, self.clock.mono_ns() + int(round(first_s * 1e9)))
        self._timers.append(t)
        return t

    def open_mesh(self, stack: ExitStack, spec: Any, keys: Any) -> Any:
        """Open the Zenoh session (closed on exit)."""
        from .mesh import Mesh

        self.mesh = stack.enter_context(Mesh(spec, keys))
        return self.mesh

    def open_log(self, stack: ExitStack, path: str | Path, metadata: dict[str, str],
                 **policy: Any) -> Any:
        """Open the run log; on a disk that refuses (full, read-only, missing) run
        without one, log an error and report it in Health (``status["log"]``)."""
        from .log import LogWriter

        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # under a supervisor (pfleet loopback) a restart continues the log in its
            # next segment instead of overwriting it
            policy.setdefault("append", os.environ.get(APPEND_ENV) == "1")
            self.log = stack.enter_context(LogWriter(path, metadata=metadata, **policy))
        except OSError as e:
            self.log = None
            self.log_status = f"running without a log: cannot write {path}: {e.strerror or e}"
            self.counters.set("log.disabled", 1)
            self.logger.error("%s %s: %s", self.role, self.name, self.log_status)
        return self.log

    def record(self, topic: str, payload: Message | bytes | dict | list,
               t_ns: int | None = None, publish_ns: int | None = None) -> None:
        """Append to the run log at ``t_ns`` (default now; ``publish_ns``: the record's
        publish time, default the same); a no-op without a log; disk errors never raise."""
        if self.log is not None:
            self.log.write(topic, payload, log_time_ns=self.clock.now_ns() if t_ns is None
                           else t_ns, publish_time_ns=publish_ns)

    def publish(self, key: str, msg: Message, t_ns: int | None = None, command: bool = False,
                kind: str | None = None, record_failed: bool = True) -> bytes | None:
        """Encode, put on ``key`` and record; a failed put is counted (``send_failed.*``)
        and logged rate-limited, never raised. Returns the payload (None if not sent).
        ``command``: reliable, blocking publisher (protocol.mesh)."""
        kind = kind or msg.TYPE
        data = encode(msg)
        sent: bytes | None = data
        try:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.mesh.publisher(key, command=command)
            pub.put(data)
            self.counters.inc(f"sent.{kind}")
        except Exception as e:
            sent = None
            self.counters.inc(f"send_failed.{kind}")
            self.limiter.log(self.logger, "publish", logging.WARNING,
                             "publish on %s failed: %s", key, e)
        if sent is not None or record_failed:
            self.record(key, data, t_ns)
        return sent

    def guarded(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one unit of work; an unexpected error is counted and logged, never fatal."""
        try:
            return fn(*args)
        except Exception:
            self.counters.inc(f"errors.{what}")
            self.limiter.log(self.logger, f"error.{what}", logging.ERROR,
                             "unexpected error in %s (counted as errors.%s)", what, what,
                             exc_info=True)
            return None

    def health_counters(self) -> dict[str, int]:
        """Own counters + the inbox's + the log's + the clock's."""
        c = self.counters.snapshot()
        if self.inbox is not None:
            for k, v in self.inbox.counters().items():
                c[f"{self.inbox_prefix}{k}"] = v
        if self.log is not None:
            c.update(self.log.counters())
        c["clock.steps"] = self.clock.steps
        overruns = sum(t.overruns for t in self._timers)
        if overruns:
            c["timer.overruns"] = overruns
        return c

    def health_status(self) -> dict[str, str]:
        """Why this process is degraded, by subsystem (empty: all well)."""
        out: dict[str, str] = {}
        log_status = self.log_status or (self.log.status if self.log is not None else None)
        if log_status:
            out["log"] = log_status[:300]
        clock = self.clock.status()
        if clock:
            out["clock"] = clock
        return out

    # ------------------------------------------------------------------ main
    def run(self) -> int:
        """Open everything, loop until stopped, close everything (in reverse)."""
        with ExitStack() as stack:
            self.on_open(stack)
            self.on_started()
            try:
                self._loop()
            finally:
                self.on_stopping()
        return 0

    def _check_clock(self) -> None:
        if self.clock.check():
            self.counters.inc("clock.step_events")
            self.logger.warning("%s %s: the system clock stepped %+.1f s from this process's "
                                "timeline; scheduling is monotonic and time stamps keep the "
                                "timeline", self.role, self.name, self.clock.step_ns / 1e9)

    def _check_log(self) -> None:
        failing = self.log is not None and self.log.status is not None
        if failing != self._log_failing:
            self._log_failing = failing
            if failing:
                self.logger.error("%s %s: %s; tracking goes on", self.role, self.name,
                                  self.log.status)
            else:
                self.logger.warning("%s %s: log writes work again (%d records lost)",
                                    self.role, self.name, self.log.lost)

    def _loop(self) -> None:
        clock = self.clock
        end = None if self.duration is None else clock.mono_ns() + int(self.duration * 1e9)
        while not self.stop.is_set():
            if end is not None and clock.mono_ns() >= end:
                break
            if self.inbox is not None:
                for item in self.inbox.drain(self.drain_batch):
                    self.guarded("handle", self.on_mail, item)
            self.guarded("poll", self.on_poll)
            for t in self._timers:
                mono = clock.mono_ns()
                if t.due(mono):
                    if mono - t.next_ns > t.period_ns:
                        t.overruns += 1
                    self.guarded(t.name, t.fn, clock.now_ns())
                    t.advance(mono)
            self._check_clock()
            self._check_log()
            nxt = min((t.next_ns for t in self._timers if t.enabled), default=None)
            wait = self.idle_wait_s if nxt is None else \
                min(self.idle_wait_s, (nxt - clock.mono_ns()) / 1e9)
            if end is not None:
                wait = min(wait, (end - clock.mono_ns()) / 1e9)
            if wait > 0:
                self.wait(wait)

    def wait(self, seconds: float) -> None:
        """Sleep until urgent mail arrives, ``stop`` is set or ``seconds`` pass (gossip
        waits for the next turn: ``Inbox.wait_urgent``; a process whose mail is not an
        inbox, e.g. a MAVLink socket, waits on that instead)."""
        if self.inbox is not None:
            self.inbox.wait_urgent(seconds)
        else:
            self.stop.wait(seconds)
