"""The built-in real DoA drivers (the shell side: HTTP, sockets, one thread each).

* :class:`KrakenSdrDriver` polls a KrakenSDR DoA server's ``DOA_value.html`` over HTTP
  (parsing: :mod:`agent.krakensdr`),
* :class:`NetDoaDriver` reads JSON lines (:mod:`agent.netdoa`) from UDP datagrams it
  listens for, or from a TCP stream it connects to (and reconnects to).

Both implement :class:`agent.sensor.DoaSensor`: a background thread does the I/O and
queues readings (bounded); ``poll(now)`` only takes them and never blocks. Every
failure (unreachable server, timeout, oversize or malformed document, refused reading,
reconnect) is counted (``counters()``, shown in Health as ``sensor.<name>``) and
logged on the ``pfleet.sensor`` logger when the link state changes (not per failure),
and nothing of it ever raises into the agent's loop.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

from agent.krakensdr import KrakenFilter, Parser
from agent.netdoa import MAX_LINE, NetParseError, NetRules, parse_line
from agent.sensor import DoaReading

log = logging.getLogger("pfleet.sensor")

#: A refused line / reading is logged at most once per reason per this many seconds.
BAD_LOG_S = 10.0

#: Readings queued between two polls at most (the oldest go first, counted ``overflow``).
MAX_QUEUE = 1000
#: Largest ``DOA_value.html`` read (16 VFO lines with spectra are ~60 kB).
MAX_DOCUMENT = 1 << 20


class _Base:
    """Queue, counters and link-state logging shared by both drivers."""

    name = "sensor"

    def __init__(self, where: str, clock: Callable[[], float]) -> None:
        self.where = where
        self._clock = clock
        self._lock = threading.Lock()
        self._queue: deque[DoaReading] = deque()
        self._counts: Counter = Counter()
        self._stop = threading.Event()
        self._up: bool | None = None
        self._last_error = ""
        self._last_reading: float | None = None
        self._bad_logged: dict[str, float] = {}
        self._thread = threading.Thread(target=self._run_guarded, name=f"doa-{self.name}",
                                        daemon=True)

    def _run(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _run_guarded(self) -> None:
        while not self._stop.is_set():
            try:
                self._run()
            except Exception as e:  # a bug in the driver must not kill bearings for good
                self._count("driver_errors")
                log.exception("%s driver error (restarting): %s", self.name, e)
                self._stop.wait(1.0)

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._counts[key] += n

    def _bad(self, reason: str, detail: str) -> None:
        """Log a refused input, at most once per reason per ``BAD_LOG_S`` (counted anyway)."""
        now = time.monotonic()
        if now - self._bad_logged.get(reason, -math.inf) >= BAD_LOG_S:
            self._bad_logged[reason] = now
            log.warning("%s at %s: refused (%s): %.200s (counted as %s; logged at most every "
                        "%g s)", self.name, self.where, reason, detail, reason, BAD_LOG_S)

    def _fail(self, counter: str, why: str) -> None:
        """A failed exchange: the link is down (state first, then the counter)."""
        self._state(False, why)
        self._count(counter)

    def _state(self, up: bool, why: str = "") -> None:
        """Log the link state when it changes (the counters say how often)."""
        if not up:
            self._last_error = why[:200]
        if up == self._up:
            return
        if up:
            log.info("%s at %s: receiving", self.name, self.where)
        else:
            log.warning("%s at %s: %s (retrying)", self.name, self.where, why[:200])
        self._up = up

    def _put(self, readings: list[DoaReading]) -> None:
        if not readings:
            return
        with self._lock:
            self._queue.extend(readings)
            over = len(self._queue) - MAX_QUEUE
            for _ in range(max(0, over)):
                self._queue.popleft()
            if over > 0:
                self._counts["overflow"] += over
            self._counts["readings"] += len(readings)
            self._last_reading = self._clock()

    # ------------------------------------------------------------------ DoaSensor
    def start(self) -> Any:
        self._thread.start()
        return self

    def poll(self, now: float) -> list[DoaReading]:
        """Readings received since the last call (never blocks)."""
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
        return out

    def close(self) -> None:
        self._stop.set()
        self._close_io()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _close_io(self) -> None:
        pass

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def status(self) -> dict[str, Any]:
        """For Health: connected, where, last error, seconds since the last reading."""
        with self._lock:
            last = self._last_reading
        age = None if last is None else round(max(0.0, self._clock() - last), 3)
        return {"driver": self.name, "where": self.where[:200], "connected": bool(self._up),
                "last_error": self._last_error, "last_reading_age_s": age}


class KrakenSdrDriver(_Base):
    """Polls ``url`` (``http://HOST:8081/DOA_value.html``) every ``1 / poll_hz`` s.

    A request that does not complete within ``timeout_s`` (connect, headers and body
    together) is abandoned and counted ``timeouts``; an unreachable server
    ``unreachable``; a non-200 answer ``http_errors``; a body over ``MAX_DOCUMENT``
    ``oversize``. Parse outcomes are counted under their names (``accepted``,
    ``unchanged``, ``malformed``, ``absurd``, ``wrong_frequency``, ``low_confidence``,
    ``empty``).
    """

    name = "krakensdr"

    def __init__(self, url: str, poll_hz: float = 10.0, timeout_s: float = 1.0,
                 rules: KrakenFilter | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        u = urllib.parse.urlsplit(url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"url must be http://HOST[:PORT]/PATH, got {url!r}")
        # what Health shows: never a password of the URL
        shown = u._replace(netloc=u.netloc.rpartition("@")[2]).geturl()
        super().__init__(shown, clock)
        self.url = url
        self.period = 1.0 / poll_hz
        self.timeout_s = timeout_s
        self._parser = Parser(rules or KrakenFilter())
        # the array is on the boat's own network: never through an environment proxy
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        self.start()

    def status(self) -> dict[str, Any]:
        """The base status plus the receiver's own frame latency (ms, latest line)."""
        return {**super().status(), "receiver_latency_ms": self._parser.latency_ms}

    def _fetch(self) -> str:
        deadline = time.monotonic() + self.timeout_s
        with self._opener.open(self.url, timeout=self.timeout_s) as r:
            chunks, size = [], 0
            while True:
                if time.monotonic() > deadline:
                    raise TimeoutError("body not complete in time")
                chunk = r.read(65536)
                if not chunk:
                    break
                size += len(chunk)
                if size > MAX_DOCUMENT:
                    raise _Oversize(f"document over {MAX_DOCUMENT} bytes")
                chunks.append(chunk)
        return b"".join(chunks).decode("utf-8", errors="replace")

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._count("polls")
            try:
                text = self._fetch()
            except _Oversize as e:
                self._fail("oversize", str(e))
            except urllib.error.HTTPError as e:
                self._fail("http_errors", f"HTTP {e.code}")
            except TimeoutError as e:
                self._fail("timeouts", f"timeout ({e})")
            except (urllib.error.URLError, OSError, ValueError) as e:
                reason = getattr(e, "reason", e)
                if isinstance(reason, TimeoutError):
                    self._fail("timeouts", f"timeout ({reason})")
                else:
                    self._fail("unreachable", f"unreachable ({reason})")
            else:
                self._state(True)
                parsed, counts = self._parser.parse(text, self._clock())
                with self._lock:
                    self._counts.update(counts)
                for reason, detail in self._parser.errors.items():
                    self._bad(reason, detail)
                self._parser.errors.clear()
                self._put([DoaReading(p.t, p.relative, p.sigma, True, p.confidence)
                           for p in parsed])
            next_t += self.period
            now = time.monotonic()
            if next_t < now:  # fell behind (a slow server): no burst of catch-up polls
                next_t = now
            self._stop.wait(next_t - now)


class _Oversize(ValueError):
    pass


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


class NetDoaDriver(_Base):
    """JSON lines over UDP (``protocol = "udp"``: listens on ``address``, one or more
    lines per datagram) or TCP (``"tcp"``: connects to ``address``, reconnects after a
    drop with a backoff from 0.2 s to 2 s).

    Counters: ``readings``, ``malformed``, ``absurd``, ``low_confidence``,
    ``oversize`` (a line over ``MAX_LINE`` bytes), ``connects``, ``disconnects``,
    ``connect_errors``.
    """

    name = "net"

    def __init__(self, protocol: str, address: str, rules: NetRules | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        if protocol not in ("udp", "tcp"):
            raise ValueError(f"protocol must be 'udp' or 'tcp', got {protocol!r}")
        super().__init__(f"{protocol}:{address}", clock)
        self.protocol = protocol
        self.address = _address(address)
        self.rules = rules or NetRules()
        self._sock: socket.socket | None = None
        if protocol == "udp":
            s = socket.socket(socket.AF_INET6 if ":" in self.address[0] else socket.AF_INET,
                              socket.SOCK_DGRAM)
            s.bind(self.address)  # errors here are config errors: raised to the caller
            s.settimeout(0.2)
            self._sock = s
        self.start()

    @property
    def port(self) -> int:
        """The UDP port listened on (useful with port 0)."""
        assert self._sock is not None
        return self._sock.getsockname()[1]

    def _lines(self, lines: list[bytes]) -> None:
        out = []
        for line in lines:
            if not line.strip():
                continue
            try:
                r = parse_line(line, self.rules)
            except NetParseError as e:
                self._count(e.reason)
                self._bad(e.reason, f"{e} in {line[:80]!r}")
                continue
            out.append(DoaReading(r.t, r.bearing, r.sigma, r.relative, r.confidence))
        self._put(out)

    def _run(self) -> None:
        if self.protocol == "udp":
            self._run_udp()
        else:
            self._run_tcp()

    def _run_udp(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data, _peer = self._sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                raise
            self._state(True)
            parts = data.split(b"\n")
            big = [p for p in parts if len(p) > MAX_LINE]
            if big:
                self._count("oversize", len(big))
                self._bad("oversize", f"a line of {len(big[0])} bytes > {MAX_LINE}")
            self._lines([p for p in parts if len(p) <= MAX_LINE])

    def _run_tcp(self) -> None:
        backoff = 0.2
        while not self._stop.is_set():
            try:
                sock = socket.create_connection(self.address, timeout=2.0)
            except OSError as e:
                self._fail("connect_errors", f"cannot connect ({e})")
                self._stop.wait(backoff)
                backoff = min(2.0, backoff * 2)
                continue
            backoff = 0.2
            self._count("connects")
            self._state(True)
            self._sock = sock
            why = self._read_stream(sock)
            with contextlib.suppress(OSError):
                sock.close()
            self._sock = None
            if self._stop.is_set():
                return
            self._fail("disconnects", why)
            self._stop.wait(backoff)

    def _read_stream(self, sock: socket.socket) -> str:
        """Read lines until EOF or an error; returns why it ended."""
        sock.settimeout(0.2)
        buf = b""
        skipping = False  # inside an oversize line: drop bytes up to its newline
        while not self._stop.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError as e:
                return f"connection lost ({e})"
            if not data:
                return "connection closed by the sender"
            buf += data
            *lines, buf = buf.split(b"\n")
            if skipping and lines:
                lines, skipping = lines[1:], False
            big = [x for x in lines if len(x) > MAX_LINE]
            if big:
                self._count("oversize", len(big))
            self._lines([x for x in lines if len(x) <= MAX_LINE])
            if len(buf) > MAX_LINE:
                if not skipping:
                    self._count("oversize")
                buf, skipping = b"", True
        return "stopped"

    def _close_io(self) -> None:
        s = self._sock
        if s is not None:
            with contextlib.suppress(OSError):
                s.close()
