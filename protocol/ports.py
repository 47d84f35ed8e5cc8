"""Free local ports for processes started later (loopback fleets, benchmarks, tests).

Binding port 0 and closing hands out a port from the kernel's *ephemeral* range, the
same range every outgoing TCP connection takes its source port from. A fleet of 16
agents opens hundreds of such connections while it starts, so a port picked that way
is often taken by one of them before the process it was meant for listens on it
("Address already in use"). :func:`free_port` therefore picks below the ephemeral
range (read from ``/proc/sys/net/ipv4/ip_local_port_range``), from a random start and
then in order, never twice in one process, and checks each port by binding it.
"""

from __future__ import annotations

import random
import socket
import threading
from pathlib import Path

#: lowest port handed out (above the registered services most machines run)
LOWEST = 20_000
_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_lock = threading.Lock()
_given: set[tuple[int, int]] = set()
_next: list[int] = []


def ephemeral_start() -> int:
    """The first port of the kernel's ephemeral range (32768 where it cannot be read)."""
    try:
        return int(_RANGE_FILE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32_768


def _bindable(port: int, kind: int, host: str) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(kind: int = socket.SOCK_STREAM, host: str = "127.0.0.1") -> int:
    """A port on ``host`` that can be bound right now (TCP or UDP), outside the
    ephemeral range and not handed out before by this process."""
    hi = ephemeral_start()
    lo = LOWEST if hi > LOWEST + 1_000 else 1_024
    span = hi - lo
    with _lock:
        if not _next:
            _next.append(random.randrange(span))
        for _ in range(span):
            port = lo + _next[0] % span
            _next[0] += 1
            if (port, kind) not in _given and _bindable(port, kind, host):
                _given.add((port, kind))
                return port
    with socket.socket(socket.AF_INET, kind) as s:  # nothing free below: any port
        s.bind((host, 0))
        return s.getsockname()[1]
