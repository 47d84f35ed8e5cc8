"""Time alignment of DoA readings (agent/alignment.py, agent/doa_intake.py): pure."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.alignment import AlignRules, StateHistory, align
from agent.doa_intake import BearingIntake
from agent.geo import bearing as geo_bearing
from agent.geo import global_to_relative_bearing, relative_to_global_bearing, wrap_angle
from agent.sensor import DoaReading

TARGET = np.array([80.0, 60.0])
RATE = math.radians(30.0)  # a small boat turning hard: 30 deg/s
R = 10.0  # on a 10 m circle


def hull(t):
    """Pose of a hull circling (0, 0) clockwise seen from above: compass heading grows."""
    t = np.asarray(t, float)
    heading = np.mod(RATE * t + 0.2, 2 * np.pi)  # passes through north (2 pi -> 0)
    ang = np.pi / 2 - heading + np.pi / 2  # centre on the boat's starboard side
    pos = np.stack([R * np.cos(ang), R * np.sin(ang)], axis=-1)
    return pos, heading


def filled_history(t0=0.0, t1=20.0, hz=10.0) -> StateHistory:
    h = StateHistory(capacity=512)
    for t in np.arange(t0, t1, 1.0 / hz):
        p, hd = hull(t)
        assert h.push(float(t), float(p[0]), float(p[1]), float(hd))
    return h


def test_history_interpolates_heading_through_north_and_position_linearly():
    h = StateHistory()
    h.push(0.0, 0.0, 0.0, math.radians(350.0))
    h.push(1.0, 10.0, -2.0, math.radians(10.0))
    pos, hdg, ok = h.at(np.array([0.5, 0.25, 1.2, 1.6, -0.1]), max_extrapolation_s=0.5)
    assert ok.tolist() == [True, True, True, False, False]
    assert math.degrees(hdg[0]) == pytest.approx(0.0, abs=1e-9) or \
        math.degrees(hdg[0]) == pytest.approx(360.0, abs=1e-9)  # not 180: no jump at north
    assert math.degrees(hdg[1]) == pytest.approx(355.0)
    assert math.degrees(hdg[2]) == pytest.approx(14.0)  # extrapolated past the newest
    assert pos[0].tolist() == pytest.approx([5.0, -1.0])
    assert pos[2].tolist() == pytest.approx([12.0, -2.4])
    assert np.isnan(pos[3]).all() and np.isnan(hdg[4])


def test_no_interpolation_across_a_hole_in_the_history():
    h = StateHistory()
    for t in (0.0, 0.1, 0.2, 5.0, 5.1):  # the link was stale from 0.2 s to 5 s
        h.push(t, t, 0.0, 0.0)
    pos, _hdg, ok = h.at(np.array([0.15, 0.2, 2.0, 4.99, 5.0, 5.05, 5.3]), max_gap_s=1.0)
    assert ok.tolist() == [True, True, False, False, True, True, True]
    assert pos[5, 0] == pytest.approx(5.05) and pos[6, 0] == pytest.approx(5.3)
    h.push(10.0, 10.0, 0.0, 0.0)  # another hole, then a reading just after it: held
    pos, _hdg, ok = h.at(np.array([10.2]), max_gap_s=1.0)
    assert ok[0] and pos[0, 0] == 10.0


def test_history_ignores_bad_and_out_of_order_samples_and_is_bounded():
    h = StateHistory(capacity=4)
    assert not h.push(0.0, math.nan, 0.0, 0.0)
    assert h.push(1.0, 0.0, 0.0, 0.0)
    assert not h.push(1.0, 1.0, 0.0, 0.0) and not h.push(0.5, 1.0, 0.0, 0.0)
    for t in range(2, 10):
        h.push(float(t), float(t), 0.0, 0.0)
    assert len(h) == 4 and h.span == (6.0, 9.0)


def test_turning_hull_bearings_are_converted_with_the_heading_at_their_own_time():
    h = filled_history()
    latency = 0.3
    t_read = np.linspace(5.03, 15.07, 60)  # between samples, not on them
    pos, heading = hull(t_read)
    rel = np.array([global_to_relative_bearing(float(geo_bearing(p, TARGET)), float(hd))
                    for p, hd in zip(pos, heading, strict=True)])
    truth = np.array([float(geo_bearing(p, TARGET)) for p in pos])
    now = t_read + latency
    errs_aligned, errs_arrival = [], []
    for i in range(t_read.size):
        used, reasons = align(t_read[i:i + 1], rel[i:i + 1], np.array([0.05]), np.array([True]),
                              h, float(now[i]), True)
        assert reasons == [None]
        a = used[0]
        errs_aligned.append(abs(wrap_angle(a.bearing - truth[i])))
        assert np.linalg.norm(a.pos - pos[i]) < 0.05  # chord vs arc at 10 Hz on a 10 m circle
        # the old behaviour: the heading at arrival
        _p, h_now = hull(now[i])
        errs_arrival.append(abs(wrap_angle(relative_to_global_bearing(rel[i], float(h_now))
                                           - truth[i])))
    # Linear interpolation of a 30 deg/s turn sampled at 10 Hz is exact in heading; the
    # small residual is the chord error of the position (<= 0.03 m at >= 70 m range).
    assert math.degrees(max(errs_aligned)) < 0.1
    # ... while the heading at arrival is off by the turn over the latency (9 deg)
    assert math.degrees(min(errs_arrival)) == pytest.approx(9.0, abs=0.5)


def test_align_refuses_and_says_why():
    h = filled_history(0.0, 10.0)
    t = np.array([9.9, 9.9, 7.0, 11.0, 10.3, 9.9])  # newest pose at 9.9
    b = np.array([0.1, np.nan, 0.1, 0.1, 0.1, 0.1])
    s = np.array([0.05, 0.05, 0.05, 0.05, 0.05, 0.0])
    rules = AlignRules(max_age_s=2.0, max_future_s=0.5, max_extrapolation_s=0.5)
    used, reasons = align(t, b, s, np.ones(6, bool), h, now=10.2, link_ok=True, rules=rules)
    assert reasons == [None, "bad_value", "too_old", "future", None, "bad_value"]
    assert len(used) == 2
    used, reasons = align(t[:1], b[:1], s[:1], np.ones(1, bool), h, now=11.2, link_ok=True,
                          rules=AlignRules(max_age_s=10.0, max_future_s=5.0))
    assert reasons == [None]
    used, reasons = align(np.array([11.0]), b[:1], s[:1], np.ones(1, bool), h, now=11.2,
                          link_ok=True, rules=rules)
    assert reasons == ["no_state"]  # 1.1 s past the newest pose: beyond extrapolation
    used, reasons = align(t[:1], b[:1], s[:1], np.ones(1, bool), h, now=6.0, link_ok=False)
    assert reasons == ["stale_link"] and used == []


def test_true_frame_readings_keep_their_bearing_and_get_the_position_at_their_time():
    h = filled_history(0.0, 10.0)
    used, _ = align(np.array([4.05]), np.array([1.0]), np.array([0.05]), np.array([False]), h,
                    now=4.5, link_ok=True)
    assert used[0].bearing == 1.0 and used[0].heading is None and used[0].relative is None
    assert np.linalg.norm(used[0].pos - hull(4.05)[0]) < 0.05


def test_intake_counts_every_reading_and_reports_latency():
    it = BearingIntake(AlignRules(max_age_s=1.0))
    for t in np.arange(0.0, 5.0, 0.1):
        p, hd = hull(t)
        it.on_own_state(float(t), float(p[0]), float(p[1]), float(hd))
    rs = [DoaReading(4.5, 0.2, 0.05), DoaReading(4.6, 0.2, 0.05), DoaReading(2.0, 0.2, 0.05),
          DoaReading(4.7, math.inf, 0.05)]
    used = it.take(rs, now=4.8, link_ok=True)
    assert len(used) == 2
    assert dict(it.counts) == {"used": 2, "too_old": 1, "bad_value": 1}
    st = it.status(4.8)
    assert st["latency_s"] == pytest.approx(0.2) and st["latency_max_s"] == pytest.approx(0.3)
    assert st["latency_mean_s"] == pytest.approx(0.25)
    assert it.take([DoaReading(4.75, 0.2, 0.05)], now=4.8, link_ok=False) == []
    assert it.counts["stale_link"] == 1
