"""From a real driver's readings to time-aligned bearings for the core (pure).

The shell feeds :meth:`BearingIntake.on_own_state` with every fresh own pose (one per
filter step) and hands each poll's readings to :meth:`BearingIntake.take`, which
returns the usable ones aligned with :func:`agent.alignment.align` and counts the rest
by reason (``counts``: ``used``, ``bad_value``, ``stale_link``, ``too_old``, ``future``,
``no_state``). It also keeps the sensor latency (arrival - reading time) of the
readings it used: last, and mean / max over the last 50.
"""

from __future__ import annotations

from collections import Counter, deque
from typing import Any

import numpy as np

from agent.alignment import Aligned, AlignRules, StateHistory, align
from agent.sensor import DoaReading


class BearingIntake:
    """Own-pose history + alignment + counters of one agent's real sensor."""

    def __init__(self, rules: AlignRules | None = None, capacity: int = 128) -> None:
        self.rules = rules or AlignRules()
        self.history = StateHistory(capacity)
        self.counts: Counter = Counter()
        self._latency: deque[float] = deque(maxlen=50)
        self.last_used_t: float | None = None

    def on_own_state(self, t: float, east: float, north: float, heading: float) -> None:
        self.history.push(t, east, north, heading)

    def take(self, readings: list[DoaReading], now: float, link_ok: bool) -> list[Aligned]:
        """The usable readings of one poll, aligned; the others counted by reason."""
        if not readings:
            return []
        cols = np.array([(r.t, r.bearing, r.sigma) for r in readings], dtype=float)
        rel = np.array([r.relative for r in readings], dtype=bool)
        used, reasons = align(cols[:, 0], cols[:, 1], cols[:, 2], rel, self.history, now,
                              link_ok, self.rules)
        for why in reasons:
            self.counts[why or "used"] += 1
        for a in used:
            self._latency.append(now - a.t)
            self.last_used_t = a.t
        return used

    def status(self, now: float) -> dict[str, Any]:
        """Latency figures for Health (seconds, rounded to ms)."""
        lat = list(self._latency)
        age = None if self.last_used_t is None else round(now - self.last_used_t, 3)
        if not lat:
            return {"latency_s": None, "latency_mean_s": None, "latency_max_s": None,
                    "last_used_age_s": age}
        return {"latency_s": round(lat[-1], 3), "latency_mean_s": round(float(np.mean(lat)), 3),
                "latency_max_s": round(max(lat), 3), "last_used_age_s": age}
