"""A run's summary from its recorded logs (``summary.json`` of ``pfleet loopback``).

Everything is recomputed from the MCAP logs of the run directory, so the summary can
be checked against (and regenerated from) the logs:

* ground truth: the target's published states that are not stale (``<target>.mcap``,
  else ``base.mcap``);
* per agent and filter (``<agent>.mcap``): the estimates the agent published; error =
  distance of the estimate's ``mean`` (and ``tiled_mean``) from the truth at the
  estimate's time (linear interpolation); ``estimates`` counts every one, the errors
  only those the truth covers (not the last instants of a run the target left first);
  ``rmse`` / ``max_error`` over the estimates after the warm-up (``warmup_s`` after the
  agent's first estimate: the filters start from a uniform prior over the search area),
  ``rmse_all`` over all of them;
* consensus ``received``: gossip records from other agents for that filter (every
  message the agent took off the mesh is recorded, dropped ones included);
  ``dropped``: the agent's ``local/<id>/drop`` records for that filter (link emulator);
  ``rejected``: the filter's estimator rejections (last Health) plus the agent's
  malformed-payload count (``inbox.rejected.*``, per agent, same for each filter);
* link-loss windows: the LinkCommands in ``base.mcap`` (first publication + duration)
  and, from the agents' logs, the ones they received from other tools; every drop is
  classified as inside a window (0.5 s slack for delivery) or outside;
* real outages (``real_outages``), beside those commanded windows: per directed link
  ``sender>receiver``, every time the receiving agent heard nothing at all from the
  sender for :data:`protocol.peers.SILENT_AFTER_S` (its log records every message it
  took off the mesh, with its arrival time as the record's publish time, so a stalled
  main loop does not fake or shift an outage, and an emulated dropout, which drops
  after receipt, never shows here): ``start`` = last arrival before, ``end`` = first
  after (None: still out at the end of the receiver's log, kept only when it began 5 s
  before that end).
"""

from __future__ import annotations

import bisect
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from protocol import Estimate, Health, Keys, LinkCommand, VehicleState
from protocol.log import read_log
from protocol.peers import SENDER_KINDS, SILENT_AFTER_S, Outage, outages
from protocol.topics import LOCAL_DROP, local_topic

WARMUP_S = 10.0
#: Refusals that are no link loss: our own echo, an agent that is not a consensus
#: neighbour (taken before the mission narrowed the subscriptions), a filter this agent
#: does not run (yet: before its mission is applied, or after a switch).
NOT_LINK_DROPS = ("self", "unknown_filter", "not_neighbour")
WINDOW_SLACK_S = 0.5


def _truth(paths: list[Path], target: str, keys: Keys) -> tuple[list[float], list[tuple]]:
    for p in paths:
        if not p.is_file():
            continue
        pts = sorted((r.message.time, r.message.east, r.message.north)
                     for r in read_log(p, [keys.state(target)])
                     if isinstance(r.message, VehicleState)
                     and not r.message.stale)  # no datum yet, or old autopilot data
        if pts:
            return [x[0] for x in pts], pts
    return [], []


def _interp(times: list[float], pts: list[tuple], t: float) -> tuple[float, float] | None:
    if not times or t < times[0] - 1.0 or t > times[-1] + 1.0:
        return None
    i = bisect.bisect_left(times, t)
    if i == 0:
        return pts[0][1], pts[0][2]
    if i == len(times):
        return pts[-1][1], pts[-1][2]
    (ta, ea, na), (tb, eb, nb) = pts[i - 1], pts[i]
    f = (t - ta) / (tb - ta) if tb > ta else 0.0
    return ea + f * (eb - ea), na + f * (nb - na)


def link_windows(run_dir: Path, agents: list[str], keys: Keys) -> list[tuple[float, float]]:
    """(start, end) Unix times of every link-loss window applied during the run."""
    groups: dict[str, tuple[float, float]] = {}
    sources = [run_dir / "base.mcap", *(run_dir / f"{a}.mcap" for a in agents)]
    topics = [keys.link_command(a) for a in (*agents, "all")]  # decode only these
    for p in sources:
        if not p.is_file():
            continue
        for r in read_log(p, topics):
            m = r.message
            if not isinstance(m, LinkCommand) or m.action != "apply":
                continue
            group = m.command_id.rsplit(".", 1)[0]
            t = r.log_time_ns / 1e9
            dur = m.spec.get("duration")
            end = t + dur if dur is not None else math.inf
            if group not in groups or t < groups[group][0]:
                groups[group] = (t, end)
    return sorted(groups.values())


#: real outages listed in the printed table (a starved K = 16 fleet had over a thousand)
MAX_OUTAGES_PRINTED = 20
#: more overruns than this share of the steps: the table says the machine did not keep up
OVERLOADED_SHARE = 0.01


def _inside(t: float, windows: list[tuple[float, float]]) -> bool:
    return any(a - WINDOW_SLACK_S <= t <= b + WINDOW_SLACK_S for a, b in windows)


def summarize(run_dir: str | Path, agents: list[str], target: str, filters: list[str],
              prefix: str = "pfleet", warmup_s: float = WARMUP_S,
              t0: float | None = None,
              silent_after_s: float = SILENT_AFTER_S) -> dict[str, Any]:
    """The summary dict of a run (see module docstring)."""
    run_dir = Path(run_dir)
    keys = Keys(prefix)
    times, pts = _truth([run_dir / f"{target}.mcap", run_dir / "base.mcap"], target, keys)
    windows = link_windows(run_dir, agents, keys)
    if t0 is None:
        t0 = times[0] if times else (windows[0][0] if windows else 0.0)
    t_start = t0
    rows: list[dict[str, Any]] = []
    real: list[Outage] = []
    for a in agents:
        path = run_dir / f"{a}.mcap"
        est: dict[str, list[tuple[float, float, float | None]]] = defaultdict(list)
        received: dict[str, int] = defaultdict(int)
        drops: dict[str, list[float]] = defaultdict(list)
        health: Health | None = None
        heard: list[tuple[float, str, str]] = []
        last_t: float | None = None
        if path.is_file():
            for r in read_log(path):
                m = r.message
                info = keys.parse(r.topic)
                last_t = r.log_time_ns / 1e9
                if m is not None and info is not None and info.kind in SENDER_KINDS \
                        and info.owner != a:  # publish time: its arrival (agent/node.py)
                    heard.append((r.publish_time_ns / 1e9, info.owner, info.kind))
                if isinstance(m, Estimate) and m.agent == a:
                    # every estimate counts; its error only where the truth covers its
                    # time (not in the last instants of a run the target left first)
                    p = _interp(times, pts, m.time)
                    err = terr = None
                    if p is not None:
                        err = math.hypot(float(m.mean[0]) - p[0], float(m.mean[1]) - p[1])
                        terr = math.hypot(float(m.tiled_mean[0]) - p[0],
                                          float(m.tiled_mean[1]) - p[1])
                    est[m.filter].append((m.time, err, terr))
                elif (info is not None and info.kind in ("particles", "tiles")
                      and info.owner != a and info.filter is not None):
                    received[info.filter] += 1
                elif r.topic == local_topic(a, LOCAL_DROP) and isinstance(r.data, dict) \
                        and r.data.get("reason") not in NOT_LINK_DROPS:
                    drops[str(r.data.get("filter"))].append(r.log_time_ns / 1e9)
                elif isinstance(m, Health) and m.process == a:
                    health = m
        real += outages(sorted(heard), a, silent_after_s, end=last_t)
        malformed = 0
        if health is not None:
            malformed = sum(v for k, v in health.counters.items()
                            if k.startswith("inbox.rejected"))
        first = min((e[0][0] for e in est.values() if e), default=None)
        for f in filters:
            e = est.get(f, [])
            kept = [x for x in e if first is not None and x[0] >= first + warmup_s]
            est_rej = int((health.filters.get(f, {}) if health else {}).get("rejected", 0) or 0)
            d = drops.get(f, [])
            rows.append({
                "agent": a, "filter": f,
                "estimates": len(e),
                "rmse": _rms([x[1] for x in kept]),
                "max_error": max((x[1] for x in kept if x[1] is not None), default=None),
                "rmse_tiled": _rms([x[2] for x in kept]),
                "rmse_all": _rms([x[1] for x in e]),
                "consensus_received": received.get(f, 0),
                "consensus_dropped": len(d),
                "dropped_outside_windows": sum(not _inside(t, windows) for t in d),
                "rejected": est_rej + malformed,
                "step_overruns": health.step_overruns if health else None,
                "steps": int(health.counters.get("steps", 0)) if health else None,
            })
    return {
        "run_dir": str(run_dir),
        "target": target,
        "agents": agents,
        "filters": filters,
        "warmup_s": warmup_s,
        "truth_samples": len(times),
        "t0": t_start,
        "link_windows": [[round(a - t_start, 3), round(b - t_start, 3) if math.isfinite(b)
                          else None] for a, b in windows],
        "real_outages": [_outage_row(o, t_start) for o in sorted(real, key=lambda o: o.start)],
        "rows": rows,
    }


def _outage_row(o: Outage, t0: float) -> dict[str, Any]:
    return {"link": f"{o.sender}>{o.receiver}", "start": round(o.start - t0, 3),
            "end": None if o.end is None else round(o.end - t0, 3),
            "length": None if o.end is None else round(o.end - o.start, 3)}


def _rms(xs: list[float | None]) -> float | None:
    """Root mean square of the known values (None: no truth at that time)."""
    known = [x for x in xs if x is not None]
    return math.sqrt(sum(x * x for x in known) / len(known)) if known else None


def overrun_line(rows: list[dict[str, Any]]) -> str | None:
    """"step overruns: N of M steps (a1 n/m, ...)" from each agent's last Health, with a
    warning when more than :data:`OVERLOADED_SHARE` of the steps started late (a machine
    too small for the fleet: its estimates are not the filters'); None if there were none."""
    per: dict[str, tuple[int, int]] = {}
    for r in rows:
        if r.get("step_overruns") is not None and r.get("steps") is not None:
            per[r["agent"]] = (int(r["step_overruns"]), int(r["steps"]))
    late, steps = sum(o for o, _ in per.values()), sum(n for _, n in per.values())
    if late == 0:
        return None
    text = f"step overruns: {late} of {steps} steps (" + ", ".join(
        f"{a} {o}/{n}" for a, (o, n) in per.items() if o) + ")"
    if late > OVERLOADED_SHARE * max(steps, 1):
        text += (" -- this machine did not keep up with the fleet at the mission's rates: "
                 "fewer agents, fewer filters or a lower step_hz (docs/performance.md)")
    return text


def table(summary: dict[str, Any]) -> str:
    """The summary as a text table (what loopback prints)."""
    head = ["agent", "filter", "RMSE m", "max m", "RMSE(tiled)", "estimates", "cons.rx",
            "cons.dropped", "rejected"]
    rows = []
    for r in summary["rows"]:
        def f(x: float | None) -> str:
            return "-" if x is None else f"{x:.2f}"

        rows.append([r["agent"], r["filter"], f(r["rmse"]), f(r["max_error"]),
                     f(r["rmse_tiled"]), str(r["estimates"]), str(r["consensus_received"]),
                     str(r["consensus_dropped"]), str(r["rejected"])])
    widths = [max(len(h), *(len(x[i]) for x in rows)) if rows else len(h)
              for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("-" * len(lines[0]))
    lines += ["  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)) for x in rows]
    no_error = [r for r in summary["rows"] if r["rmse"] is None and r["estimates"]]
    if no_error:
        lines.append(f"RMSE '-': no estimate after the {summary.get('warmup_s', WARMUP_S):g} s "
                     "warm-up, or no ground truth to compare with (run longer, or check "
                     "that the target publishes its state)")
    if summary.get("link_windows"):
        lines.append("link-loss windows (s from start): " + ", ".join(
            f"{a:.1f}-{'end' if b is None else f'{b:.1f}'}" for a, b in summary["link_windows"]))
    overruns = overrun_line(summary["rows"])
    if overruns:
        lines.append(overruns)
    real = summary.get("real_outages") or []
    if real:
        more = len(real) - MAX_OUTAGES_PRINTED
        lines.append("real outages (s from start, sender>receiver): " + ", ".join(
            f"{o['link']} {o['start']:.1f}-" + ("end" if o["end"] is None else f"{o['end']:.1f}")
            for o in real[:MAX_OUTAGES_PRINTED])
            + (f", ... and {more} more (all {len(real)} in summary.json)" if more > 0 else ""))
    return "\n".join(lines)
