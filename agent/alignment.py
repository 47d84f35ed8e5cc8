"""Time alignment of DoA readings with the hull's pose (pure: no I/O, no clock).

A bearing from a hull-mounted array arrives late (acquisition, processing, polling):
on a small boat that turns at 20-30 deg/s, converting it with the heading *at arrival*
biases it by the heading change over that latency. So the shell keeps a short history
of its own pose (:class:`StateHistory`, one sample per filter step from MAVLink) and
converts each reading with the heading and position interpolated at the reading's own
time (:func:`align`):

* heading: linear on the unwrapped compass heading (a turn through north is no jump),
* position: linear in east/north,
* slightly after the newest sample (the snapshot is older than the reading): linear
  extrapolation from the last two samples for at most ``max_extrapolation_s``.

A reading is refused (and the reason counted by the caller) when the autopilot link is
stale (``stale_link``: the lost-link rules say no bearings without a fresh pose), when
it is older than ``max_age_s`` at arrival (``too_old``), from the future beyond
``max_future_s`` (``future``: clocks not in sync), or outside the history or inside a
hole of it longer than ``max_gap_s`` (``no_state``: e.g. while the link was stale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.geo import relative_to_global_bearing


class StateHistory:
    """The last ``capacity`` own poses ``(t, east, north, compass heading)``, oldest first.

    ``push`` ignores non-finite values and times not after the newest sample.
    """

    def __init__(self, capacity: int = 128) -> None:
        if capacity < 2:
            raise ValueError("capacity must be >= 2")
        self._buf = np.zeros((capacity, 4))
        self._n = 0
        self.capacity = capacity

    def __len__(self) -> int:
        return self._n

    def push(self, t: float, east: float, north: float, heading: float) -> bool:
        """Append one pose; False (ignored) if non-finite or not newer than the last."""
        row = (t, east, north, heading)
        if not all(map(math.isfinite, row)):
            return False
        if self._n and t <= self._buf[self._n - 1, 0]:
            return False
        if self._n == self.capacity:
            self._buf[:-1] = self._buf[1:]
            self._n -= 1
        self._buf[self._n] = row
        self._n += 1
        return True

    def clear(self) -> None:
        self._n = 0

    @property
    def span(self) -> tuple[float, float] | None:
        """(oldest, newest) sample time, or None when empty."""
        if not self._n:
            return None
        return float(self._buf[0, 0]), float(self._buf[self._n - 1, 0])

    def at(self, t: np.ndarray | float, max_extrapolation_s: float = 0.5,
           max_gap_s: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose at times ``t`` (vectorised): ``(pos (n, 2), heading (n,), ok (n,))``.

        ``heading`` is compass in [0, 2 pi). ``ok`` is False outside
        ``[oldest, newest + max_extrapolation_s]`` and between two samples more than
        ``max_gap_s`` apart (a stale spell: no pose is known there); then pos/heading
        are NaN.
        """
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        n = self._n
        pos = np.full((tq.size, 2), np.nan)
        hdg = np.full(tq.size, np.nan)
        if n == 0:
            return pos, hdg, np.zeros(tq.size, bool)
        b = self._buf[:n]
        ts, un = b[:, 0], np.unwrap(b[:, 3])
        ok = (tq >= ts[0]) & (tq <= ts[-1] + max_extrapolation_s) & np.isfinite(tq)
        if n == 1:
            ok &= tq == ts[0]
            pos[ok] = b[0, 1:3]
            hdg[ok] = b[0, 3] % (2 * np.pi)
            return pos, hdg, ok
        j = np.clip(np.searchsorted(ts, tq, side="left"), 1, n - 1)
        on_sample = (tq == ts[j]) | (tq == ts[j - 1])
        ok &= (tq > ts[-1]) | on_sample | (ts[j] - ts[j - 1] <= max_gap_s)
        inside = ok & (tq <= ts[-1])
        after = ok & ~inside
        for j, col in ((0, 1), (1, 2)):
            pos[inside, j] = np.interp(tq[inside], ts, b[:, col])
        hdg[inside] = np.interp(tq[inside], ts, un)
        if after.any():
            dt = ts[-1] - ts[-2]
            # after a hole the last two poses say nothing of the motion: hold the last
            frac = (tq[after] - ts[-1]) / dt if dt <= max_gap_s else np.zeros(int(after.sum()))
            pos[after] = b[-1, 1:3] + frac[:, None] * (b[-1, 1:3] - b[-2, 1:3])
            hdg[after] = un[-1] + frac * (un[-1] - un[-2])
        hdg[ok] = np.mod(hdg[ok], 2 * np.pi)
        return pos, hdg, ok


@dataclass(frozen=True)
class AlignRules:
    """When a reading is too old / too new to use."""

    max_age_s: float = 2.0
    max_future_s: float = 0.5
    max_extrapolation_s: float = 0.5
    max_gap_s: float = 1.0  # no interpolation across a longer hole in the pose history


@dataclass(frozen=True)
class Aligned:
    """A reading made global with the pose at its own time."""

    t: float  # the reading's time
    bearing: float  # global, rad CCW from east
    sigma: float
    pos: np.ndarray  # (2,) own position at t
    heading: float | None  # compass heading at t (hull-relative readings)
    relative: float | None  # the hull-relative angle, rad CW from the bow


def align(
    t: np.ndarray, bearing: np.ndarray, sigma: np.ndarray, relative: np.ndarray,
    history: StateHistory, now: float, link_ok: bool, rules: AlignRules = AlignRules(),
) -> tuple[list[Aligned], list[str | None]]:
    """Align readings (arrays of equal length); returns the usable ones and, per input,
    None (used) or the refusal reason (``bad_value``, ``stale_link``, ``too_old``,
    ``future``, ``no_state``)."""
    t = np.asarray(t, float)
    bearing = np.asarray(bearing, float)
    sigma = np.asarray(sigma, float)
    relative = np.asarray(relative, bool)
    reasons: list[str | None] = [None] * t.size
    if t.size == 0:
        return [], reasons
    pos, hdg, ok = history.at(t, rules.max_extrapolation_s, rules.max_gap_s)
    finite = np.isfinite(t) & np.isfinite(bearing) & np.isfinite(sigma) & (sigma > 0)
    age = now - t
    out: list[Aligned] = []
    for i in range(t.size):  # a handful of readings per step
        if not finite[i]:
            reasons[i] = "bad_value"
        elif not link_ok:
            reasons[i] = "stale_link"
        elif age[i] > rules.max_age_s:
            reasons[i] = "too_old"
        elif -age[i] > rules.max_future_s:
            reasons[i] = "future"
        elif not ok[i]:
            reasons[i] = "no_state"
        elif relative[i]:
            g = relative_to_global_bearing(float(bearing[i]), float(hdg[i]))
            out.append(Aligned(float(t[i]), g, float(sigma[i]), pos[i].copy(), float(hdg[i]),
                               float(bearing[i])))
        else:
            out.append(Aligned(float(t[i]), float(bearing[i]), float(sigma[i]), pos[i].copy(),
                               None, None))
    return out, reasons
