"""What the base station knows of the fleet, from what it hears (pure: no I/O, no clock).

:class:`Monitor` folds decoded mesh messages into the latest picture: each vehicle's
state and when it was heard, the target's recent ground-truth track, each agent and
filter's latest estimate with its error against the ground truth *at the estimate's
time* (linear interpolation of the target's published states), each process's latest
health, liveliness, and the base station's own receive / reject counters.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

from protocol import Estimate, Health, Message, VehicleState

#: a vehicle unheard for this long (s) is marked silent in the view
SILENT_AFTER_S = 3.0
#: ground-truth samples kept for time-aligned errors (5 Hz x 60 s)
TRUTH_KEEP = 300


@dataclass
class EstimateRow:
    """The latest estimate of one agent's filter and its error."""

    received: float
    estimate: Estimate
    error: float | None  # metres, None while the target's position is unknown
    tiled_error: float | None


def _counter_group(name: str) -> str | None:
    """Which column of the view a health counter adds to (``rx``, ``drop``, ``reject``)."""
    n = name.lower()
    if "reject" in n or "malformed" in n or "invalid" in n:
        return "reject"
    if "drop" in n:
        return "drop"
    if n.startswith(("consensus_in", "rx.")):
        return "rx"
    return None


def counter_totals(counters: dict[str, int]) -> dict[str, int]:
    """Sum a process's health counters into ``rx``, ``drop`` and ``reject``."""
    out = {"rx": 0, "drop": 0, "reject": 0}
    for k, v in counters.items():
        g = _counter_group(k)
        if g is not None:
            out[g] += int(v)
    return out


@dataclass
class Monitor:
    """The base station's picture of the fleet."""

    target: str | None = None  # id of the target vehicle (ground truth)
    states: dict[str, tuple[float, VehicleState]] = field(default_factory=dict)
    truth: deque[tuple[float, float, float]] = field(
        default_factory=lambda: deque(maxlen=TRUTH_KEEP))
    estimates: dict[tuple[str, str], EstimateRow] = field(default_factory=dict)
    health: dict[str, tuple[float, Health]] = field(default_factory=dict)
    alive: dict[str, bool] = field(default_factory=dict)
    first_heard: dict[str, float] = field(default_factory=dict)
    rx: Counter[str] = field(default_factory=Counter)
    rejected: int = 0
    last_reject: str = ""

    def on_message(self, key: str, msg: Message, now: float) -> None:
        """A valid message heard on ``key`` at local time ``now``."""
        self.rx[msg.TYPE] += 1
        if isinstance(msg, VehicleState):
            self.states[msg.vehicle] = (now, msg)
            self.first_heard.setdefault(msg.vehicle, now)
            if msg.vehicle == self.target or (self.target is None and msg.role == "target"):
                self.target = msg.vehicle
                if not msg.stale and (not self.truth or msg.time > self.truth[-1][0]):
                    self.truth.append((msg.time, msg.east, msg.north))
        elif isinstance(msg, Estimate):
            self.estimates[(msg.agent, msg.filter)] = EstimateRow(
                now, msg, self.error(msg.time, msg.mean), self.error(msg.time, msg.tiled_mean))
        elif isinstance(msg, Health):
            self.health[msg.process] = (now, msg)

    def on_reject(self, key: str, error: str) -> None:
        """A payload on ``key`` that did not decode / validate."""
        self.rejected += 1
        self.last_reject = f"{key}: {error}"[:120]

    def on_alive(self, process: str, alive: bool) -> None:
        """A liveliness token appeared or vanished."""
        self.alive[process] = alive

    def truth_at(self, t: float) -> tuple[float, float] | None:
        """Target position at time ``t`` (interpolated; nearest end if outside; 2 s max)."""
        if not self.truth:
            return None
        truth = self.truth
        i = len(truth)  # bisect_left by a walk from the newest sample (an estimate's time
        while i > 0 and truth[i - 1][0] >= t:  # is the latest's or just before: ~1 step,
            i -= 1  # where a list of the 300 times per call cost ~1 % of a core at K = 16)
        if i == 0:
            t1, e, n = self.truth[0]
            return (e, n) if t1 - t <= 2.0 else None
        if i == len(truth):
            t1, e, n = self.truth[-1]
            return (e, n) if t - t1 <= 2.0 else None
        (ta, ea, na), (tb, eb, nb) = self.truth[i - 1], self.truth[i]
        f = (t - ta) / (tb - ta) if tb > ta else 0.0
        return (ea + f * (eb - ea), na + f * (nb - na))

    def error(self, t: float, mean) -> float | None:
        """Distance of ``mean`` from the ground truth at time ``t``."""
        p = self.truth_at(t)
        if p is None:
            return None
        return math.hypot(float(mean[0]) - p[0], float(mean[1]) - p[1])

    def silent(self, vehicle: str, now: float) -> bool:
        """No state for ``SILENT_AFTER_S`` (or its liveliness token went away)."""
        if self.alive.get(vehicle) is False:
            return True
        s = self.states.get(vehicle)
        return s is None or now - s[0] > SILENT_AFTER_S
