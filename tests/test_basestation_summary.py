"""basestation.summary.link_windows: link-loss windows from the LinkCommands in a run's logs."""

from __future__ import annotations

from basestation.summary import link_windows
from protocol import Keys, LinkCommand
from protocol.log import LogWriter
from protocol.samples import examples

K = Keys("pfleet")
SPEC = {"links": ["*"], "model": "dropout", "duration": 5.0}


def test_windows_from_base_and_agent_logs(tmp_path):
    with LogWriter(tmp_path / "base.mcap") as w:
        for m in examples():
            w.write(K.state("t"), m, 10**9)  # other traffic is skipped
        w.write(K.link_command("a1"), LinkCommand("b1.link.schedule.1.a1", SPEC), 20 * 10**9)
    with LogWriter(tmp_path / "a1.mcap") as w:  # the same group heard later: first one counts
        w.write(K.link_command("a1"), LinkCommand("b1.link.schedule.1.a1", SPEC), 21 * 10**9)
        w.write(K.link_command("all"), LinkCommand("dropout-9.all", SPEC), 30 * 10**9)
        w.write(K.link_command("a1"), LinkCommand("dropout-7.a1", SPEC, "clear"), 40 * 10**9)
    assert link_windows(tmp_path, ["a1", "a2"], K) == [(20.0, 25.0), (30.0, 35.0)]


def test_real_outages_per_directed_link_beside_the_commanded_windows(tmp_path):
    """a2 heard a1 at 5 Hz except for 20 s; a1 heard a2 throughout; an emulated dropout
    (messages still arrive and are recorded) is a commanded window, never a real one."""
    from basestation.summary import summarize, table
    from protocol import VehicleState

    def state(v: str, t: float) -> VehicleState:
        return VehicleState(v, "agent", t, 0.0, 0.0, 42.0, -71.0, 0.0, 0.0, 0.0, 3, False)

    with LogWriter(tmp_path / "a2.mcap") as w:
        for i in range(300):  # 0 .. 59.8 s
            t = i / 5
            if not 10.0 < t < 30.0:
                w.write(K.state("a1"), state("a1", t), int(t * 1e9))
        w.write(K.link_command("a2"), LinkCommand("b1.link.schedule.1.a2", SPEC), 40 * 10**9)
    with LogWriter(tmp_path / "a1.mcap") as w:
        for i in range(300):
            w.write(K.state("a2"), state("a2", i / 5), int(i / 5 * 1e9))
    s = summarize(tmp_path, ["a1", "a2"], "t", ["pf"], t0=0.0)
    assert s["real_outages"] == [{"link": "a1>a2", "start": 10.0, "end": 30.0, "length": 20.0}]
    assert s["link_windows"] == [[40.0, 45.0]]
    assert "real outages (s from start, sender>receiver): a1>a2 10.0-30.0" in table(s)


def test_the_printed_table_lists_at_most_twenty_real_outages():
    """A starved fleet can have a thousand silences: the table names the first 20 and
    how many more summary.json holds."""
    from basestation.summary import MAX_OUTAGES_PRINTED, table

    rows = [{"link": f"a{i}>a1", "start": float(i), "end": i + 1.5, "length": 1.5}
            for i in range(MAX_OUTAGES_PRINTED + 7)]
    text = table({"rows": [], "real_outages": rows})
    assert "a0>a1 0.0-1.5" in text and f"a{MAX_OUTAGES_PRINTED}>a1" not in text
    assert f"... and 7 more (all {MAX_OUTAGES_PRINTED + 7} in summary.json)" in text


def test_the_printed_table_says_when_the_machine_did_not_keep_up():
    """Overruns from each agent's last Health: a few are listed, more than 1 % of the
    steps also say the machine was too small (a starved K = 16 fleet tracked at 15 m
    and the table did not say why)."""
    from basestation.summary import table

    def rows(overruns: int) -> list[dict]:
        return [{"agent": a, "filter": "pf", "rmse": 1.0, "max_error": 2.0, "rmse_tiled": 1.0,
                 "estimates": 600, "consensus_received": 100, "consensus_dropped": 0,
                 "rejected": 0, "step_overruns": o, "steps": 600}
                for a, o in (("a1", overruns), ("a2", 0))]

    assert "step overruns" not in table({"rows": rows(0)})
    few = table({"rows": rows(3)})
    assert "step overruns: 3 of 1200 steps (a1 3/600)" in few and "keep up" not in few
    many = table({"rows": rows(60)})
    assert "step overruns: 60 of 1200 steps (a1 60/600) -- this machine did not keep up" in many


def test_the_printed_table_says_why_an_rmse_is_missing():
    """A run shorter than the warm-up printed '-' for every RMSE, unexplained."""
    from basestation.summary import table

    row = {"agent": "a1", "filter": "pf", "rmse": None, "max_error": None,
           "rmse_tiled": None, "estimates": 80, "consensus_received": 16,
           "consensus_dropped": 0, "rejected": 0}
    assert "no estimate after the 10 s warm-up" in table({"rows": [row], "warmup_s": 10.0})
    scored = dict(row, rmse=1.0, max_error=2.0, rmse_tiled=1.0)
    assert "warm-up" not in table({"rows": [scored], "warmup_s": 10.0})


def test_every_estimate_counts_but_only_those_the_truth_covers_have_an_error(tmp_path):
    """The target's node stopped first: a1's last estimates have no truth to compare
    with. They count in ``estimates`` (what a1 published), not in the RMSE (a loopback
    run once had 405 estimates in its log and 401 in its summary)."""
    import numpy as np

    from basestation.summary import summarize
    from protocol import Estimate, VehicleState

    with LogWriter(tmp_path / "t.mcap") as w:
        for i in range(51):  # truth 0 .. 10 s at (0, 0)
            w.write(K.state("t"), VehicleState("t", "target", i / 5, 0.0, 0.0, 42.0, -71.0,
                                               0.0, 0.0, 0.0, 3, False), int(i / 5 * 1e9))
    with LogWriter(tmp_path / "a1.mcap") as w:
        for i in range(120):  # estimates 0 .. 11.9 s, 3 m off
            t = i / 10
            e = Estimate("a1", "pf", t, np.array([3.0, 0.0]), np.eye(2),
                         np.array([3.0, 0.0]), None, 0.0, False)
            w.write(K.estimate("a1", "pf"), e, int(t * 1e9))
    (row,) = summarize(tmp_path, ["a1"], "t", ["pf"], t0=0.0, warmup_s=0.0)["rows"]
    assert row["estimates"] == 120
    assert row["rmse"] == row["rmse_all"] == row["max_error"] == 3.0

