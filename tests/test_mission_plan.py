"""Plans -> vehicle commands, and the default agent layout (pure)."""

from __future__ import annotations

import math

import pytest

from agent.layout import with_agents
from agent.mission import MissionError, PlanStep, Vehicle, parse, waypoint_count
from basestation.plan import (
    FollowWaypoints,
    StationKeep,
    expected_duration,
    is_complete,
    plan_commands,
    position_at,
    step_waypoints,
)
from tests.test_mission import BASE


def _v(*steps: PlanStep, start=(0.0, 0.0)) -> Vehicle:
    return Vehicle("x", "target", 9, start, 0.0, tuple(steps))


def test_empty_plan_is_station_keep_at_start() -> None:
    cmds = plan_commands(_v(start=(3.0, 4.0)))
    assert cmds == [StationKeep(3.0, 4.0, 3.0, None)]


def test_back_and_forth_unrolls_and_ends_holding() -> None:
    step = PlanStep("back_and_forth", ((0.0, 0.0), (10.0, 0.0)), (1.0, 2.0), repeat=2)
    cmds = plan_commands(_v(step))
    assert isinstance(cmds[0], FollowWaypoints) and isinstance(cmds[1], StationKeep)
    pts = [(w.east, w.north) for w in cmds[0].waypoints]
    assert pts == [(0, 0), (10, 0), (0, 0), (10, 0), (0, 0)]
    assert [w.speed for w in cmds[0].waypoints] == [1.0, 2.0, 1.0, 2.0, 1.0]
    assert (cmds[1].east, cmds[1].north) == (0.0, 0.0)
    # 10 m at 2 m/s + 10 m at 1 m/s, twice
    assert expected_duration(cmds[0], (0.0, 0.0)) == pytest.approx(30.0)


def test_moves_merge_and_station_keep_splits() -> None:
    m = parse(BASE)
    cmds = plan_commands(m.target)
    kinds = [type(c).__name__ for c in cmds]
    assert kinds == ["FollowWaypoints", "StationKeep", "FollowWaypoints", "StationKeep"]
    assert cmds[1] == StationKeep(20.0, 40.0, 2.0, 5.0)  # holds where the goto ended
    assert len(cmds[2].waypoints) == 5


def test_loop_closes_and_orbit_stays_on_circle() -> None:
    loop = PlanStep("loop", ((0.0, 0.0), (10.0, 0.0), (10.0, 10.0)), (1.0,) * 3, repeat=2)
    pts = [(w.east, w.north) for w in plan_commands(_v(loop))[0].waypoints]
    assert pts[0] == pts[-1] == (0.0, 0.0) and len(pts) == 7
    orbit = PlanStep(
        "orbit",
        (),
        (1.0,),
        repeat=1,
        centre=(5.0, 5.0),
        radius=10.0,
        segments=8,
        start_deg=90.0,
        clockwise=True,
    )
    wps = plan_commands(_v(orbit))[0].waypoints
    assert all(math.isclose(math.dist((w.east, w.north), (5.0, 5.0)), 10.0) for w in wps)
    assert (wps[0].east, wps[0].north) == pytest.approx((5.0, 15.0))
    assert (wps[1].east, wps[1].north) == pytest.approx(
        (5.0 + 10 / math.sqrt(2), 5.0 + 10 / math.sqrt(2))
    )


def test_completion_rules() -> None:
    cmd = FollowWaypoints(
        plan_commands(_v(PlanStep("back_and_forth", ((0.0, 0.0), (10.0, 0.0)), (1.0, 1.0))))[
            0
        ].waypoints
    )
    nominal = expected_duration(cmd, (0.0, 0.0))
    assert nominal == pytest.approx(20.0)
    assert not is_complete(cmd, 1.0, (0.0, 0.0), nominal)  # at the end point, but too early
    assert is_complete(cmd, 19.0, (0.5, 0.0), nominal)
    assert not is_complete(cmd, 19.0, (10.0, 0.0), nominal)
    assert is_complete(cmd, 60.0, None, nominal)  # timeout
    assert is_complete(StationKeep(0, 0, 2, 5.0), 5.0, None, None)
    assert not is_complete(StationKeep(0, 0, 2, None), 1e6, None, None)


def test_position_at_follows_legs() -> None:
    cmds = plan_commands(_v(PlanStep("back_and_forth", ((0.0, 0.0), (10.0, 0.0)), (1.0, 1.0))))
    assert position_at(cmds, (0.0, 0.0), 5.0) == pytest.approx((5.0, 0.0))
    assert position_at(cmds, (0.0, 0.0), 15.0) == pytest.approx((5.0, 0.0))
    assert position_at(cmds, (0.0, 0.0), 100.0) == pytest.approx((0.0, 0.0))


def test_default_layout_extends_the_baseline() -> None:
    m = parse(BASE)
    six = with_agents(m, 6)
    starts = {v.id: v.start for v in six.agents}
    assert list(starts) == ["a1", "a2", "a3", "a4", "a5", "a6"]
    assert starts["a3"] == pytest.approx((75.0, 0.0))
    assert starts["a4"] == pytest.approx((-25.0, 0.0))
    assert starts["a6"] == pytest.approx((-50.0, 0.0))
    assert len({v.sysid for v in six.vehicles}) == len(six.vehicles)
    assert all(plan_commands(v)[0].duration is None for v in six.agents[2:])
    one = with_agents(m, 1)
    assert [v.id for v in one.agents] == ["a1"] and one.target.id == "t"
    with pytest.raises(MissionError):
        with_agents(m, 17)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_sixteen_agents_for_every_mission(n: int) -> None:
    """K = 16 (issue 15): distinct ids, sysids and starts (> 5 m apart), every added
    agent on the mission's shore line, and its dropouts only name agents it has."""
    import sim.missions

    m = sim.missions.load(n)
    k16 = with_agents(m, 16)
    ids = [v.id for v in k16.agents]
    assert len(ids) == 16 and len(set(ids)) == 16
    assert ids[: len(m.agents)] == [v.id for v in m.agents]  # the listed ones first
    assert len({v.sysid for v in k16.vehicles}) == 17
    assert all(1 <= v.sysid <= 255 for v in k16.vehicles)
    starts = [v.start for v in k16.vehicles]
    assert min(math.dist(p, q) for i, p in enumerate(starts) for q in starts[i + 1:]) > 5.0
    first, last = m.agents[0].start, m.agents[-1].start
    for v in k16.agents[len(m.agents):]:  # collinear with the first and last listed
        cross = (last[0] - first[0]) * (v.start[1] - first[1]) - \
            (last[1] - first[1]) * (v.start[0] - first[0])
        assert abs(cross) < 1e-6 * max(1.0, math.dist(first, last) ** 2)
    for d in k16.dropouts:
        assert all(x == "*" or set(x.split(">")) <= set(ids) for x in d.links)


def test_a_mission_listing_sixteen_agents_keeps_its_layout() -> None:
    """A mission that lists more agents than K uses its own first K; listing 16 is valid."""
    extra = "".join(
        f'[vehicles.b{i}]\nrole = "agent"\nsysid = {20 + i}\nstart = [{10.0 * i}, -30.0]\n'
        for i in range(14))
    m = parse(BASE + extra)
    assert len(m.agents) == 16
    k12 = with_agents(m, 12)
    assert [v.id for v in k12.agents] == [v.id for v in m.agents][:12]
    assert [v.start for v in k12.agents] == [v.start for v in m.agents][:12]
    with pytest.raises(MissionError, match="1 to 16 agents"):
        parse(BASE + extra + '[vehicles.c1]\nrole = "agent"\nsysid = 99\nstart = [0, -60]\n')


def test_fewer_agents_drop_their_links() -> None:
    m = parse(
        BASE + '[[dropout]]\nstart = 1.0\nduration = 2.0\nlinks = ["a1>a2"]\n'
        "[[dropout]]\nstart = 5.0\nduration = 2.0\n"
    )
    one = with_agents(m, 1)
    assert [d.links for d in one.dropouts] == [("*",)]


def test_waypoint_count_matches_unrolling() -> None:
    steps = [
        PlanStep("goto", ((1.0, 2.0),), (1.0,)),
        PlanStep("waypoints", ((0.0, 0.0), (5.0, 0.0), (5.0, 5.0)), (1.0, 1.0, 1.0)),
        PlanStep("back_and_forth", ((0.0, 0.0), (9.0, 0.0)), (1.0, 1.0), repeat=3),
        PlanStep("loop", ((0.0, 0.0), (9.0, 0.0), (9.0, 9.0)), (1.0,) * 3, repeat=4),
        PlanStep("orbit", (), (1.0,), repeat=2, centre=(0.0, 0.0), radius=5.0, segments=7),
    ]
    for s in steps:
        assert waypoint_count(s) == len(step_waypoints(s)), s.kind


def test_plan_too_long_for_one_waypoints_command_is_a_mission_error() -> None:
    orbit = ('{ type = "orbit", centre = [20.0, 40.0], radius = 10.0, speed = 1.0, '
             'segments = 360, repeat = 20 }')
    text = BASE.replace('{ type = "goto", at = [20.0, 40.0], speed = 1.0 },',
                        f"{orbit}, {orbit},")
    with pytest.raises(MissionError, match=r"vehicles\.t\.plan\[1\]: .* 14402 waypoints"):
        parse(text)
    parse(BASE.replace('{ type = "goto", at = [20.0, 40.0], speed = 1.0 },', f"{orbit},"))
