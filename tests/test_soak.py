"""sim/soak.py's RSS slope (the "MB per hour" figure of docs/faults.md)."""

from __future__ import annotations

import pytest

from sim.soak import slope_per_hour


def test_slope_is_mb_per_hour_of_a_least_squares_line():
    samples = [(t, 100.0 + 2.0 * t / 3600.0 + (0.3 if t % 40 else -0.3))
               for t in range(0, 7200, 20)]
    assert slope_per_hour(samples) == pytest.approx(2.0, abs=0.01)  # noise +-0.3 MB cancels
    assert slope_per_hour([(0.0, 1.0), (1.0, 2.0)]) is None  # too few samples
    assert slope_per_hour([(5.0, 1.0)] * 4) is None  # no time spread
