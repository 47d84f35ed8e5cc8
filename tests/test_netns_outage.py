"""Real radio outages between two boats on network-namespace hosts (tests/netns_lab.py).

Two labs run side by side (one lab per variant, so the plain and the TLS case share one
run's wall time): hosts ``base``, ``a1``, ``a2``, ``t`` at the lab's own addresses, and
in ``a1`` and ``a2`` a real ``pfleet vehicle-sim`` (the autopilot, on the namespace's
own 127.0.0.1) plus ``pfleet agent`` with the shipped ``deploy/config/<id>.toml`` and the
shipped Zenoh config, ``deploy/zenoh/peer-wifi.json5``: as shipped (mutual TLS, access
control, signed commands, MAVLink signing; fleet keys made as deploy/README.md says) or
in the insecure bench mode (plain TCP), only the reference addresses (and the key paths)
replaced. Test-only edits: the autopilot endpoint, small particle counts, and the TLS
send buffer of a stock kernel (:data:`TLS_SO_SNDBUF`). ``base`` and ``t`` stay empty
(nothing listens: their endpoints refuse, as a powered-off host's would not, which only
makes the agents' retries cheaper).

The schedule (one run, both variants at once):

1. a2's radio off for :data:`OUTAGE_S` = 20 s (its interface down: a2's own connection
   attempts fail at once, a1's packets to it vanish), then on again;
2. then a one-way cut a1 -> a2 only (nftables in a2's namespace drops what a1 sends,
   silently, as out of radio range; a2's packets to a1 still arrive) for
   :data:`ONEWAY_S`, then restored.

What it proves, from the agents' own run logs (MCAP):

* the outage costs at most :data:`HEAL_BUDGET_S` (0.5 s) beyond its own length: every
  gossip message (pf-spread particles) the sender published from 0.5 s after the link
  returned on reached the receiver; the Zenoh session (transport) was back within
  0.5 s plus a handshake slack (:data:`HANDSHAKE_SLACK_S`: a1 is the pair's one dialler
  (protocol/dialling.py) and the host that stayed, the worse case: its next attempt is
  at most open timeout + retry period = 0.45 s away, then TCP, TLS and Zenoh's
  handshake on a loaded machine); the first gossip received
  after the return is reported (it also waits for the sender's own 2 Hz schedule);
* liveliness reports the peer lost within ``protocol.reconnect.peer_lost_within_s()``
  (lease + one keep-alive: 3.75 s) plus scheduling slack, and back on return;
* the run summary (``basestation.summary``) lists the real outage per directed link
  beside the (here: no) commanded windows;
* a one-way cut: a2 hears nothing from a1 from the cut on and its filters go to dropout
  ("starved"); over TCP the reverse direction stops too, soon after (a1's
  acknowledgements never reach a2, whose send window fills; then a2's lease of a1
  expires): a one-way radio loss is a two-way Zenoh outage. Both directions show in the
  summary as separate directed windows, a1>a2 from the cut, a2>a1 no earlier.

Figures measured here: docs/reconnect.md (``pytest -s`` prints them).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from protocol.mesh_security import STOCK_WMEM_MAX
from protocol.reconnect import peer_lost_within_s
from tests.netns_lab import (
    NetnsLab,
    Procs,
    cut_unavailable_reason,
    deploy_vehicle_config,
    deploy_zenoh_config,
    fleet_keys,
    read_records,
)

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
HOSTS = ["base", "a1", "a2", "t"]  # lab .10 .. .13 = reference .10 .. .13
REFERENCE = {"base": "192.168.50.10", "a1": "192.168.50.11", "a2": "192.168.50.12",
             "t": "192.168.50.13"}
AGENTS = ("a1", "a2")
FILTER = "pf-spread"
NUM_PARTICLES = 300  # the shipped 2000, cut for four agents on a 2-core CI machine
OUTAGE_S = 20.0
ONEWAY_S = 6.0
SETTLE_S = 4.0  # before the first cut, between the phases and after the last
HEAL_BUDGET_S = 0.5
HANDSHAKE_SLACK_S = 0.3
GOSSIP_PERIOD_S = 0.5  # the mission's gossip_hz = 2
SCHEDULING_SLACK_S = 0.2  # a 10 Hz step (0.1 s) plus delivery on a loaded machine
#: scheduling slack on a loaded 2-core machine for times measured by the processes'
#: main loops (liveliness events are handled at most 0.1 s late, Health ticks at 1 Hz)
SLACK_S = 1.5
#: The TLS variant is the shipped default (mutual TLS with Ed25519 fleet keys, access
#: control, signed commands); without a send buffer that holds a lease of traffic,
#: Zenoh's TLS lease did not expire during the outage (docs/reconnect.md "Diagnosis").
#: It requests a stock kernel's wmem_max as its so_sndbuf, so that its links get exactly
#: the buffer a stock field kernel grants the shipped 4 MiB request (2 x 212992 B), the
#: smallest pfleet preflight accepts, whatever this machine's wmem_max (if >= that).
VARIANTS = ("plain", "tls")
TLS_SO_SNDBUF = STOCK_WMEM_MAX


@dataclass
class Run:
    """One variant's lab run: where its logs are and when the links were cut."""

    variant: str
    lab: NetnsLab
    dir: Path
    marks: dict[str, float] = field(default_factory=dict)
    logs: dict[str, list] = field(default_factory=dict)
    summary: dict = field(default_factory=dict)

    @property
    def run_dir(self) -> Path:
        return self.dir / "run"


def _start(run: Run, procs: Procs, ca: Path | None) -> None:
    from agent.geo import LocalFrame
    from agent.mission import load as load_mission

    mission = load_mission(DEPLOY / "config" / "mission.toml")
    frame = LocalFrame(*mission.datum)
    for vid in AGENTS:
        host_dir = run.dir / vid
        host_dir.mkdir(parents=True)
        (host_dir / "zenoh.json5").write_text(deploy_zenoh_config(
            run.lab, ca, TLS_SO_SNDBUF if ca is not None else None))
        # no base station here: each vehicle runs the mission it cached (accepted before)
        (host_dir / f"{vid}.toml").write_text(deploy_vehicle_config(
            vid, NUM_PARTICLES, run.lab, ca, run.dir / "state",
            cache=host_dir / f"{vid}.mission", seed_mission=True))
        v = mission.vehicle(vid)
        lat, lon = (float(x) for x in frame.to_latlon(*v.start))
        procs.start(f"{run.variant}-sim-{vid}", vid, [
            "vehicle-sim", "--id", vid, "--sysid", str(v.sysid), "--mavlink",
            "udpout:127.0.0.1:14550", "--lat", f"{lat:.9f}", "--lon", f"{lon:.9f}",
            *(["--signing-key-file", str(ca / f"{vid}.mavlink.key")] if ca else [])])
        procs.start(f"{run.variant}-{vid}", vid, [
            "agent", "--config", str(host_dir / f"{vid}.toml"), "--run-dir", str(run.run_dir)])


def _schedule(runs: list[Run], procs: list[Procs]) -> None:
    """Cut and restore the links of every run at the same moments (see module doc)."""
    deadline = time.monotonic() + 60
    while not all((r.run_dir / f"{v}.mcap").exists() for r in runs for v in AGENTS):
        assert time.monotonic() < deadline, [p.log(n) for p in procs for n in p.procs]
        assert all(a for p in procs for a in p.alive().values()), [p.alive() for p in procs]
        time.sleep(0.2)
    time.sleep(SETTLE_S + 2.0)  # sessions up, filters stepping, gossip flowing

    def mark(name: str, action, links) -> None:
        t = time.time()  # before the change: a conservative mark for "returned"
        threads = [threading.Thread(target=action, args=(r.lab, links)) for r in runs]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        done = time.time()  # after it (``ip``/``nft`` can take a while on a loaded machine)
        for r in runs:
            r.marks[name] = t
            r.marks[f"{name}_done"] = done

    mark("cut", NetnsLab.radio_off, ["a2"])
    time.sleep(OUTAGE_S)
    mark("return", NetnsLab.radio_on, ["a2"])
    time.sleep(SETTLE_S)
    mark("oneway_cut", NetnsLab.cut, [("a1", "a2")])
    time.sleep(ONEWAY_S)
    mark("oneway_return", NetnsLab.restore, [("a1", "a2")])
    time.sleep(SETTLE_S)
    for r in runs:
        r.marks["end"] = time.time()
    alive = {n: a for p in procs for n, a in p.alive().items()}
    assert all(alive.values()), {n: p.log(n) for p in procs for n, a in p.alive().items()
                                 if not a}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Run]:
    reason = cut_unavailable_reason()
    if reason is not None:
        pytest.skip(f"network-namespace outages unavailable: {reason}")
    from basestation.summary import summarize

    root = tmp_path_factory.mktemp("outage")
    out: dict[str, Run] = {}
    procs: list[Procs] = []
    with NetnsLab(HOSTS, net=241, tag="p") as plain, NetnsLab(HOSTS, net=242, tag="s") as tls:
        try:
            ca = None
            for variant, lab in (("plain", plain), ("tls", tls)):
                if variant == "tls":  # while the plain fleet starts up
                    ca = fleet_keys(root)
                run = out[variant] = Run(variant, lab, root / variant)
                run.dir.mkdir()
                p = Procs(lab, run.dir)
                procs.append(p)
                _start(run, p, ca)
            _schedule(list(out.values()), procs)
        finally:
            for p in procs:
                p.stop()
    for run in out.values():
        run.logs = {v: read_records(run.run_dir / f"{v}.mcap") for v in AGENTS}
        run.summary = summarize(run.run_dir, list(AGENTS), "t", [FILTER], t0=run.marks["cut"])
    return out


# ----------------------------------------------------------------------------- helpers
def _gossip(recs: list, sender: str) -> list[tuple[float, float]]:
    """(time, message time) of ``sender``'s FILTER gossip in one log: the time it arrived
    (a receiver's record) or was published (the sender's own)."""
    topic = f"pfleet/{sender}/filter/{FILTER}/particles"
    return [(r.publish_time_ns / 1e9, r.message.time) for r in recs
            if r.topic == topic and r.message is not None]


def _local(recs: list, vid: str, name: str) -> list[tuple[float, dict]]:
    return [(r.log_time_ns / 1e9, r.data) for r in recs
            if r.topic == f"local/{vid}/{name}" and isinstance(r.data, dict)]


def _other(vid: str) -> str:
    return "a2" if vid == "a1" else "a1"


def heal_figures(run: Run, receiver: str) -> dict[str, float | None]:
    """How the 20 s outage ended for ``receiver`` (s after the link returned)."""
    sender, t_ret = _other(receiver), run.marks["return"]
    rx = _gossip(run.logs[receiver], sender)
    transports = [d["at"] for _, d in _local(run.logs[receiver], receiver, "transport")
                  if d["opened"] and d["at"] >= t_ret]
    first_rx = min((t for t, _ in rx if t >= t_ret), default=None)
    sent = _gossip(run.logs[sender], sender)
    got = {mt for _, mt in rx}
    lost_after = [t for t, mt in sent if t >= t_ret and t < run.marks["oneway_cut"]
                  and mt not in got]
    return {
        "transport_back": None if not transports else transports[0] - t_ret,
        "first_gossip": None if first_rx is None else first_rx - t_ret,
        "last_lost_gossip_sent": None if not lost_after else max(lost_after) - t_ret,
    }


# ----------------------------------------------------------------------------- tests
@pytest.mark.integration
@pytest.mark.timeout(300)
@pytest.mark.parametrize("variant", VARIANTS)
def test_a_20s_outage_costs_at_most_half_a_second_beyond_its_length(runs, variant) -> None:
    run = runs[variant]
    t_cut, t_ret = run.marks["cut"], run.marks["return"]
    for receiver in AGENTS:
        sender = _other(receiver)
        rx = _gossip(run.logs[receiver], sender)
        assert any(t_cut - SETTLE_S <= t < t_cut for t, _ in rx), \
            f"{variant}: {receiver} heard no gossip from {sender} before the cut"
        during = [t for t, mt in rx if t_cut + 0.3 < mt < t_ret]  # sent during, arrived
        assert not during, f"{variant}: {receiver} heard {sender} during the outage"
        fig = heal_figures(run, receiver)
        print(f"{variant} {sender}>{receiver}: {fig}")  # the figures (pytest -s)
        assert fig["transport_back"] is not None, f"{variant}: no session back at {receiver}"
        # the session: a1's next connection attempt (at most open timeout + period_max_ms
        # = 0.45 s away: its attempts to the vanished a2 hang for the open timeout)
        # plus the handshake (TLS included), slower on a loaded 2-core machine
        assert fig["transport_back"] <= HEAL_BUDGET_S + HANDSHAKE_SLACK_S, (variant, fig)
        # every gossip message sent from 0.5 s after the return on got through
        assert fig["last_lost_gossip_sent"] is None or \
            fig["last_lost_gossip_sent"] <= HEAL_BUDGET_S, (variant, receiver, fig)
        # the first one arrives within one 2 Hz gossip period of the session's return
        # (plus the delivery and scheduling of a loaded machine, SCHEDULING_SLACK_S): the
        # sender publishes on its own schedule, whatever the link does; bounding it by
        # the budget alone charged the gossip period on top of a session that may take
        # up to HEAL_BUDGET_S + HANDSHAKE_SLACK_S (seen: back 0.42 s, first 1.018 s)
        assert fig["first_gossip"] is not None and fig["first_gossip"] <= \
            fig["transport_back"] + GOSSIP_PERIOD_S + SCHEDULING_SLACK_S, (variant, receiver, fig)


@pytest.mark.integration
@pytest.mark.parametrize("variant", VARIANTS)
def test_liveliness_reports_the_peer_lost_in_time_and_back_on_return(runs, variant) -> None:
    run = runs[variant]
    t_cut, t_ret = run.marks["cut"], run.marks["return"]
    for receiver in AGENTS:
        sender = _other(receiver)
        ev = [(t, d) for t, d in _local(run.logs[receiver], receiver, "peer")
              if d["peer"] == sender and d["source"] == "liveliness" and t_cut <= t]
        lost = [t for t, d in ev if d["event"] == "lost" and t < t_ret]
        back = [t for t, d in ev if d["event"] == "regained" and t >= t_ret]
        assert lost, f"{variant}: {receiver} never saw {sender}'s liveliness go"
        print(f"{variant} {receiver}: liveliness of {sender} lost {lost[0] - t_cut:.2f} s "
              f"after the cut, back {back[0] - t_ret if back else None} s after the return")
        assert lost[0] - t_cut <= peer_lost_within_s() + SLACK_S, (variant, lost[0] - t_cut)
        assert lost[0] - t_cut >= 1.0, "lost before the lease could expire?"
        assert back and back[0] - t_ret <= HEAL_BUDGET_S + SLACK_S, (variant, back)
        # silence: lost at the next Health tick after 1 s, the window starts at the cut
        sil = [(t, d) for t, d in _local(run.logs[receiver], receiver, "peer")
               if d["peer"] == sender and d["source"] == "silence" and t_cut <= t < t_ret]
        assert sil and abs(sil[0][1]["since"] - t_cut) <= 0.5, (variant, sil[:1])


@pytest.mark.integration
@pytest.mark.parametrize("variant", VARIANTS)
def test_the_summary_lists_the_real_outage_per_directed_link(runs, variant) -> None:
    run = runs[variant]
    real = run.summary["real_outages"]
    assert run.summary["link_windows"] == []  # nothing was commanded
    for link in ("a1>a2", "a2>a1"):
        w = [o for o in real if o["link"] == link and o["start"] < OUTAGE_S]
        assert len(w) == 1, (variant, link, real)
        # starts at the last message before the cut (5 Hz states: within 0.5 s; after it
        # by what was already queued when the nft rules took hold, 0.112 s once in a full
        # suite on the loaded 2-core machine, so 0.25 s) and ends at the first after the
        # return (heal budget + one state period + slack)
        assert -0.5 <= w[0]["start"] <= 0.25, (variant, w)
        assert OUTAGE_S <= w[0]["end"] <= OUTAGE_S + HEAL_BUDGET_S + 0.5, (variant, w)


@pytest.mark.integration
@pytest.mark.parametrize("variant", VARIANTS)
def test_a_one_way_cut(runs, variant) -> None:
    run = runs[variant]
    t0 = run.marks["cut"]
    c, r = run.marks["oneway_cut"] - t0, run.marks["oneway_return"] - t0
    c_done = run.marks["oneway_cut_done"] - t0
    # the windows the cut can have caused: not over before the cut was in place (a
    # scheduling stall of a loaded machine just before it is not the cut's)
    real = [o for o in run.summary["real_outages"] if o["start"] >= c - 1.0
            and (o["end"] is None or o["end"] > c_done)]
    print(f"{variant} one-way cut at {c:.2f}-{r:.2f}: {real}")
    fwd = [o for o in real if o["link"] == "a1>a2"]
    rev = [o for o in real if o["link"] == "a2>a1"]
    # a2 stops hearing a1 at the cut ...
    assert len(fwd) == 1 and c - 0.5 <= fwd[0]["start"] <= c_done + 0.1, (variant, real)
    # back after the return: a1 retries the silent a2 once per open timeout (0.3 s) +
    # 0.15 s; a generous 4 s bound, this is not the heal test
    assert r <= fwd[0]["end"] <= r + 4.0, (variant, real)
    # ... and a1 loses a2 too, but not before the cut, nor longer (TCP needs both ways)
    assert all(o["start"] >= c - 0.5 and o["end"] is not None and o["end"] <= fwd[0]["end"]
               + 0.5 for o in rev), (variant, real)
    # a2's filter went to dropout mode for lack of consensus (the receiver's own view)
    steps = _local(run.logs["a2"], "a2", "step_out")
    t_c, t_r = run.marks["oneway_cut"], run.marks["oneway_return"]
    starved = [t for t, d in steps if t_c < t < t_r and d["dropout"].get(FILTER) == "starved"]
    assert starved, f"{variant}: a2's {FILTER} never entered dropout during the one-way cut"
