"""DoA sensors: the simulated one (pure) and the interface a real driver implements.

Angles follow :mod:`agent.geo`: a *global* bearing is a math angle (rad, CCW from
east); a *relative* bearing is what an array on the hull measures (rad, CW from the
bow); ``global = pi/2 - (heading + relative)`` with the compass heading.

Simulated sensor (the paper's field test): the bearing from the agent's own position
to the target's published position (ground truth), plus a constant ``bias`` and
Gaussian noise ``N(0, sigma^2)``, wrapped to (-pi, pi], sampled at ``rate_hz``. With
``relative=True`` it reports the hull-relative angle (bias and noise added in that
frame) so that the same heading conversion as for a real array is exercised. It
reports nothing while the ground truth is older than ``max_truth_age`` seconds.

Real sensor: implement :class:`DoaSensor` (``poll`` returns the readings that arrived
since the last call, never blocks; ``close`` releases the device) and name it in the
config as ``[sensor] kind = "driver"``, ``driver = "package.module:Class"``; the class
is constructed with ``**driver_params``. Readings are normally relative to the hull
(``relative=True``): the agent converts them with its heading interpolated at the
reading's time ``t`` (Unix seconds, :mod:`agent.alignment`). A driver may also offer
``counters() -> dict[str, int]`` and ``status() -> dict`` (shown in Health).

Built-in real drivers (:mod:`agent.doa_drivers`): ``kind = "krakensdr"`` polls a
KrakenSDR DoA server over HTTP (:mod:`agent.krakensdr` parses it), ``kind = "net"``
reads JSON lines over UDP or TCP (:mod:`agent.netdoa`).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from agent.geo import bearing as geo_bearing
from agent.geo import coincident, global_to_relative_bearing, wrap_angle

#: Scheduling slack so that a sensor at the step rate never skips a step to float error.
_SLACK = 1e-6


class ReadingError(ValueError):
    """A receiver's output that is not a usable reading; ``reason`` is a counter name."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class DoaReading:
    """One DoA measurement."""

    t: float  # seconds (the caller's clock)
    bearing: float  # rad: relative (CW from bow) if ``relative`` else global (CCW from east)
    sigma: float  # standard deviation, rad
    relative: bool = True
    confidence: float | None = None  # the receiver's own quality figure, if it gives one


@runtime_checkable
class DoaSensor(Protocol):
    """What a real DoA sensor driver provides to the agent shell."""

    def poll(self, now: float) -> list[DoaReading]:
        """Readings received since the last call (possibly none); must not block."""

    def close(self) -> None:
        """Release the device."""


class SimulatedDoa:
    """Bearing from the target's published state plus bias and noise (pure, seeded)."""

    def __init__(
        self,
        sigma: float,
        rate_hz: float,
        rng: np.random.Generator,
        bias: float = 0.0,
        relative: bool = False,
        max_truth_age: float = 1.0,
    ) -> None:
        if not (sigma > 0 and math.isfinite(sigma)):
            raise ValueError(f"sigma must be > 0, got {sigma}")
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.sigma = float(sigma)
        self.period = 1.0 / float(rate_hz)
        self.bias = float(bias)
        self.relative = bool(relative)
        self.max_truth_age = float(max_truth_age)
        self._rng = rng
        self._next: float | None = None

    def due(self, t: float) -> bool:
        """Whether a sample is due at ``t`` (the first call is always due)."""
        return self._next is None or t >= self._next - _SLACK

    def sample(
        self,
        t: float,
        own_pos: np.ndarray,
        heading: float,
        truth_pos: np.ndarray | None,
        truth_t: float | None,
    ) -> DoaReading | None:
        """A reading at ``t`` if one is due and the truth is fresh, else None.

        The noise draw happens only when a reading is produced, so the random stream
        depends only on the sequence of produced readings.
        """
        if not self.due(t):
            return None
        if truth_pos is None or truth_t is None or t - truth_t > self.max_truth_age:
            return None
        self._next = (self._next if self._next is not None else t) + self.period
        if self._next < t:  # fell behind (a gap in time): no burst of catch-up samples
            self._next = t + self.period
        own = np.asarray(own_pos, dtype=float)
        truth = np.asarray(truth_pos, dtype=float)
        if coincident(own, truth):
            return None  # bearing undefined at zero range
        true_global = float(geo_bearing(own, truth))
        angle = global_to_relative_bearing(true_global, heading) if self.relative else true_global
        noisy = float(wrap_angle(angle + self.bias + self.sigma * self._rng.standard_normal()))
        return DoaReading(t, noisy, self.sigma, self.relative)


def load_driver(spec: str, params: dict[str, Any] | None = None) -> DoaSensor:
    """Construct a real driver from ``"package.module:Class"`` with ``**params``."""
    module_name, _, class_name = spec.partition(":")
    if not module_name or not class_name:
        raise ValueError(f"driver must be 'module:Class', got {spec!r}")
    cls = getattr(importlib.import_module(module_name), class_name)
    driver = cls(**(params or {}))
    if not isinstance(driver, DoaSensor):
        raise TypeError(f"{spec} does not implement DoaSensor (poll(now), close())")
    return driver
