"""The pure USV model and autopilot (sim/usv.py): no sockets, simulated time only."""

from __future__ import annotations

import math

import pytest

from agent.geo import LocalFrame
from sim.usv import Autopilot, ItemKind, MissionItem, Mode, UsvParams

FRAME = LocalFrame(47.0, 8.0)


def _fly(ap: Autopilot, seconds: float, dt: float = 0.1) -> list:
    events = []
    for _ in range(int(round(seconds / dt))):
        events += ap.step(dt)
    return events


def test_guided_goto_arrives_and_respects_limits() -> None:
    p = UsvParams(max_speed=2.0, cruise_speed=1.5, max_accel=0.5, max_turn_rate_deg=30.0)
    ap = Autopilot(p, FRAME)
    assert ap.goto(10, 0) is False  # not GUIDED yet: refused like ArduPilot
    ap.arm()
    assert ap.set_mode(Mode.GUIDED)
    assert ap.goto(40.0, 30.0)
    last_speed, max_rate, max_acc = 0.0, 0.0, 0.0
    for _ in range(1200):
        events = ap.step(0.1)
        s = ap.state
        max_acc = max(max_acc, (s.speed - last_speed) / 0.1)
        max_rate = max(max_rate, abs(s.turn_rate))
        last_speed = s.speed
        assert s.speed <= p.max_speed + 1e-9
        if any(e.kind == "guided_reached" for e in events):
            break
    else:
        pytest.fail("guided target never reached")
    assert math.hypot(ap.state.east - 40, ap.state.north - 30) <= p.wp_radius
    assert max_acc <= p.max_accel + 1e-6
    assert max_rate <= math.radians(p.max_turn_rate_deg) + 1e-9
    assert ap.current_center[:2] == (40.0, 30.0)  # boats loiter at the guided target


def test_disarmed_boat_does_not_drive() -> None:
    ap = Autopilot(UsvParams(), FRAME)
    ap.set_mode(Mode.GUIDED)
    ap.goto(50, 0)
    _fly(ap, 20)
    assert math.hypot(ap.state.east, ap.state.north) < 1e-9


def test_mission_hold_time_events_and_done_mode() -> None:
    p = UsvParams(max_speed=3.0, cruise_speed=3.0, max_accel=2.0, max_decel=2.0,
                  max_turn_rate_deg=90.0)
    ap = Autopilot(p, FRAME)
    items = [MissionItem(ItemKind.WAYPOINT, 20, 0, hold_s=3.0, accept_radius=1.0),
             MissionItem(ItemKind.CHANGE_SPEED, speed=1.0),
             MissionItem(ItemKind.WAYPOINT, 20, 20),
             MissionItem(ItemKind.WAYPOINT, 0, 20)]
    assert ap.set_mode(Mode.AUTO) is False  # no mission
    ap.load_mission(items)
    ap.arm()
    assert ap.start_mission()
    events = _fly(ap, 200)
    reached = [e for e in events if e.kind == "reached"]
    assert [e.index for e in reached] == [0, 2, 3]
    current = [e.index for e in events if e.kind == "current"]
    assert current == [1, 2, 3]
    # the hold: item 1 became current no earlier than 3 s after item 0 was reached
    t_cur1 = next(e.time_s for e in events if e.kind == "current" and e.index == 1)
    assert t_cur1 - reached[0].time_s >= 3.0 - 1e-6
    assert any(e.kind == "mission_done" for e in events)
    assert ap.mode == Mode.HOLD
    assert ap.cruise_speed == 1.0
    assert math.hypot(ap.state.east - 0, ap.state.north - 20) < 3.0


def _jump_mission(repeat: int) -> Autopilot:
    p = UsvParams(max_speed=3.0, cruise_speed=3.0, max_accel=2.0, max_decel=2.0,
                  max_turn_rate_deg=90.0)
    ap = Autopilot(p, FRAME)
    ap.load_mission([MissionItem(ItemKind.WAYPOINT, 15, 0, accept_radius=1.0),
                     MissionItem(ItemKind.WAYPOINT, 15, 15, accept_radius=1.0),
                     MissionItem(ItemKind.JUMP, jump_to=0, repeat=repeat),
                     MissionItem(ItemKind.WAYPOINT, 0, 15, accept_radius=1.0)])
    ap.arm()
    assert ap.start_mission()
    return ap


def test_a_jump_repeats_its_legs_the_given_times_then_the_mission_goes_on() -> None:
    events = _fly(_jump_mission(repeat=2), 200)
    reached = [e.index for e in events if e.kind == "reached"]
    assert reached == [0, 1, 0, 1, 0, 1, 3]  # two jumps back, then past the jump
    assert any(e.kind == "mission_done" for e in events)


def test_a_jump_repeated_forever_keeps_flying_the_loop() -> None:
    ap = _jump_mission(repeat=-1)
    events = _fly(ap, 200)
    reached = [e.index for e in events if e.kind == "reached"]
    assert len(reached) >= 8 and set(reached) == {0, 1}  # never past the jump
    assert not any(e.kind == "mission_done" for e in events)
    assert ap.mode == Mode.AUTO


def test_a_mission_of_jumps_only_stops_instead_of_hanging() -> None:
    ap = Autopilot(UsvParams(), FRAME)
    ap.load_mission([MissionItem(ItemKind.JUMP, jump_to=1), MissionItem(ItemKind.JUMP)])
    ap.arm()
    assert ap.start_mission()
    _fly(ap, 5)  # returns: each step gives up after MAX_JUMPS_PER_STEP jumps
    assert math.hypot(ap.state.east, ap.state.north) < 1e-9


def test_station_keeping_holds_radius_against_current() -> None:
    p = UsvParams(current_east=0.2, current_north=-0.1, loiter_radius=5.0, loiter_speed=1.0)
    ap = Autopilot(p, FRAME, east=3.0, north=4.0)
    ap.arm()
    ap.loiter_at(0.0, 0.0, 6.0)
    worst, drove = 0.0, False
    for _ in range(3000):
        ap.step(0.1)
        worst = max(worst, math.hypot(ap.state.east, ap.state.north))
        drove = drove or ap.state.speed > 0.1
    assert drove  # it had to drive back (the current pushes it out)
    assert worst <= 6.0


def test_hold_drifts_with_current() -> None:
    ap = Autopilot(UsvParams(current_east=0.3), FRAME)
    ap.arm()
    ap.set_mode(Mode.HOLD)
    _fly(ap, 10)
    assert ap.state.east == pytest.approx(3.0, abs=1e-6)


def test_seeded_gps_noise_is_reproducible_and_bounded() -> None:
    def track(seed: int) -> list[tuple[float, float]]:
        ap = Autopilot(UsvParams(gps_noise_m=1.5, gps_noise_tau_s=1.0, seed=seed), FRAME)
        out = []
        for _ in range(200):
            ap.step(0.1)
            o = ap.observe()
            out.append((o.east, o.north))
            assert (o.true_east, o.true_north) == (0.0, 0.0)
        return out

    a, b, c = track(1), track(1), track(2)
    assert a == b
    assert a != c
    rms = math.sqrt(sum(e * e + n * n for e, n in a) / len(a) / 2)
    assert 0.3 < rms < 4.0


def test_observation_latlon_matches_frame() -> None:
    ap = Autopilot(UsvParams(), FRAME, east=100.0, north=-50.0, heading=math.pi / 2)
    o = ap.observe()
    e, n = FRAME.to_local(o.lat, o.lon)
    assert (float(e), float(n)) == pytest.approx((100.0, -50.0), abs=1e-3)


def test_bad_params_and_dt_rejected() -> None:
    with pytest.raises(ValueError):
        UsvParams(max_speed=0)
    with pytest.raises(ValueError):
        UsvParams(loiter_settle_frac=0.9, loiter_return_frac=0.5)
    with pytest.raises(ValueError):
        Autopilot(UsvParams(), FRAME).step(float("nan"))


def test_one_observation_per_state_and_a_new_one_when_the_boat_moves():
    """A simulator sends several messages per tick from one observation; it is made
    once per state (the lat/lon inverse is the costly part) and never goes stale."""
    ap = Autopilot(UsvParams(gps_noise_m=0.5, seed=3), FRAME)
    ap.arm()
    ap.set_mode(Mode.GUIDED)
    ap.goto(50.0, 0.0)
    first = ap.observe()
    assert ap.observe() is first
    ap.step(0.5)
    moved = ap.observe()
    assert moved is not first and moved.time_s == pytest.approx(0.5)
    lat, lon = FRAME.to_latlon(moved.east, moved.north)
    assert (moved.lat, moved.lon) == (lat, lon)


def test_an_uploaded_jump_must_point_inside_the_mission() -> None:
    from agent.mavlink.common import mavlink
    from sim.vehicle_sim.missions import RawItem, to_mission, validate

    def jump(target: float, times: float) -> RawItem:
        return RawItem(mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_DO_JUMP,
                       (target, times, 0.0, 0.0), 0, 0, 0.0)

    count = 4  # home + 3 items
    assert validate(jump(1, -1), count) == mavlink.MAV_MISSION_ACCEPTED
    assert validate(jump(3, 2), count) == mavlink.MAV_MISSION_ACCEPTED
    assert validate(jump(0, -1), count) == mavlink.MAV_MISSION_INVALID_PARAM1  # home
    assert validate(jump(4, -1), count) == mavlink.MAV_MISSION_INVALID_PARAM1  # past the end
    assert validate(jump(1.5, -1), count) == mavlink.MAV_MISSION_INVALID_PARAM1
    assert validate(jump(1, -2), count) == mavlink.MAV_MISSION_INVALID_PARAM2
    home = RawItem(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, (0.0,) * 4,
                   470000000, 80000000, 0.0)
    (item,) = to_mission([home, jump(1, 5)], FRAME)
    assert (item.kind, item.jump_to, item.repeat) == (ItemKind.JUMP, 0, 5)
