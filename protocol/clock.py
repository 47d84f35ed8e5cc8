"""The one clock source of a pfleet process: monotonic scheduling, a steppable wall clock.

Every long-running process (agent, target, base station, ``pfleet dropout``) reads
time only through one :class:`Clock`:

* :meth:`Clock.mono_ns` — ``time.monotonic_ns()``: what loops schedule on (timers,
  re-send intervals, staleness). It never jumps.
* :meth:`Clock.now_ns` — the process timeline used for message time stamps, record
  log times and the agent core's ``t``: the wall clock read *once* at start, advanced
  by the monotonic clock. It follows NTP slewing (which Linux applies to the monotonic
  clock too) but not a wall-clock **step** (chrony ``makestep``, a GPS time fix, a
  mistyped ``date -s``): a step of the system clock after start changes nothing the
  process schedules or stamps. The step is measured (:meth:`Clock.check`) and reported
  in Health (``clock.steps`` and ``status["clock"]``); a restart re-anchors.
* :meth:`Clock.system_wall_ns` — what the system clock says now (plus the test offset).

Tests and ``pfleet loopback --faults clock:...`` step a process's clock without touching
the machine's: the environment variable ``PFLEET_CLOCK_CONTROL`` (or ``control_file``)
names a file holding an offset in seconds (one float). The clock re-reads it at most
once a second and adds it to every system-clock read, which is exactly what a step of
the system clock does to ``time.time_ns()``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

#: environment variable naming the control file of the emulated clock offset
CONTROL_ENV = "PFLEET_CLOCK_CONTROL"
#: a disagreement between the system clock and the timeline beyond this is a step
STEP_THRESHOLD_NS = 1_000_000_000
_POLL_NS = 1_000_000_000


class Clock:
    """Monotonic scheduling + a wall-anchored timeline + an emulated system-clock offset."""

    def __init__(self, control_file: str | os.PathLike | None = None,
                 wall_ns: Callable[[], int] = time.time_ns,
                 mono_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self._wall = wall_ns
        self._mono = mono_ns
        env = os.environ.get(CONTROL_ENV)
        self.control_file = Path(control_file) if control_file is not None else (
            Path(env) if env else None)
        self.offset_ns = 0
        self._control_mtime: int | None = None
        self._next_poll = 0
        self._read_control()
        self._mono0 = self._mono()
        self._wall0 = self._wall() + self.offset_ns
        self.steps = 0
        self.step_ns = 0  # system clock minus timeline at the last check

    # ------------------------------------------------------------------ reads
    def mono_ns(self) -> int:
        """Monotonic nanoseconds (for scheduling only; arbitrary origin)."""
        return self._mono()

    def monotonic(self) -> float:
        """Monotonic seconds (for scheduling only)."""
        return self._mono() / 1e9

    def now_ns(self) -> int:
        """The process timeline in Unix nanoseconds (time stamps, record times)."""
        return self._wall0 + (self._mono() - self._mono0)

    def time(self) -> float:
        """:meth:`now_ns` in seconds."""
        return self.now_ns() / 1e9

    def system_wall_ns(self) -> int:
        """What the (possibly emulated-stepped) system clock says now."""
        return self._wall() + self.offset_ns

    # ------------------------------------------------------------------ steps
    def set_offset(self, seconds: float) -> None:
        """Emulate a system-clock step to ``seconds`` from the real one (tests)."""
        self.offset_ns = int(round(seconds * 1e9))

    def _read_control(self) -> None:
        f = self.control_file
        if f is None:
            return
        try:
            st = f.stat()
            if st.st_mtime_ns == self._control_mtime:
                return
            text = f.read_text().strip()
            self._control_mtime = st.st_mtime_ns
            self.set_offset(float(text) if text else 0.0)
        except (OSError, ValueError):
            return  # a missing or half-written control file changes nothing

    def check(self) -> bool:
        """Re-read the control file (at most 1/s) and measure the system clock against the
        timeline; True when a new step (> 1 s change) was seen since the last check."""
        mono = self._mono()
        if mono >= self._next_poll:
            self._next_poll = mono + _POLL_NS
            self._read_control()
        diff = self.system_wall_ns() - self.now_ns()
        stepped = abs(diff - self.step_ns) > STEP_THRESHOLD_NS
        if stepped:
            self.steps += 1
            self.step_ns = diff
        return stepped

    def status(self) -> str | None:
        """A line for Health when the system clock disagrees with the timeline."""
        if abs(self.step_ns) <= STEP_THRESHOLD_NS:
            return None
        return (f"system clock stepped {self.step_ns / 1e9:+.1f} s since start; "
                "timeline kept (restart to re-anchor)")
