"""Restart policy of ``pfleet loopback --restart on-failure`` (what the systemd units do).

Pure: :class:`RestartPolicy` decides, from a process's exit status and its recent
restarts, whether and when to start it again, as ``Restart=on-failure`` +
``RestartPreventExitStatus=2`` + a start limit do in deploy/systemd:

* exit 0 (a clean stop) and exit 2 (a configuration error: restarting cannot fix it)
  are not restarted; any other exit code or a signal is;
* the delay doubles from ``base_s`` (1 s) up to ``max_s`` (8 s) with each restart in a
  row, and resets once the process has run ``reset_after_s`` (30 s);
* more than ``burst`` (5) restarts within ``window_s`` (60 s) is a crash loop: the
  process is given up on and reported (systemd's ``start-limit-hit``); the rest of
  the fleet keeps running.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

EXIT_CONFIG = 2  # protocol.shell.EXIT_CONFIG (sim/ may not import basestation's copy)


@dataclass
class RestartPolicy:
    """Per-process restart bookkeeping."""

    base_s: float = 1.0
    max_s: float = 8.0
    reset_after_s: float = 30.0
    burst: int = 5
    window_s: float = 60.0
    restarts: deque[float] = field(default_factory=deque)
    streak: int = 0
    gave_up: str | None = None

    def on_exit(self, rc: int, now: float, started: float) -> float | None:
        """The process exited with ``rc`` (negative: killed by that signal) at ``now``
        after starting at ``started``; returns the restart delay, or None for never."""
        if rc == 0:
            return None
        if rc == EXIT_CONFIG:
            self.gave_up = "configuration error (exit 2): not restarted"
            return None
        if now - started >= self.reset_after_s:
            self.streak = 0
        while self.restarts and now - self.restarts[0] > self.window_s:
            self.restarts.popleft()
        if len(self.restarts) >= self.burst:
            self.gave_up = (f"crash loop: {len(self.restarts) + 1} failures within "
                            f"{self.window_s:g} s; not restarted")
            return None
        delay = min(self.max_s, self.base_s * (2 ** self.streak))
        self.streak += 1
        self.restarts.append(now)
        return delay
