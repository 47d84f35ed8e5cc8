"""``pfleet bench fleet``: the scale curve of a loopback fleet (CPU, memory, overruns).

``pfleet bench fleet [--agents 2,4,8,12,16] [--duration 40] [--warmup auto] [--mission 1]
[--out DIR] [--json] [--figure PNG]``

For each K it runs ``pfleet loopback --mission 1 --agents K`` (default rates and the
mission's filters with 2,000 particles per particle filter, no dropout; ``--mission``
another number or a mission file), and while it runs samples
every process of the fleet from ``/proc``:

* CPU share: ``(utime + stime)`` from ``/proc/<pid>/stat`` over a measurement window
  that starts ``--warmup`` s after the fleet's start-up (when every vehicle has
  accepted the mission, as ``pfleet loopback`` defines it; ``auto`` = 3 + 0.25 K s),
  as % of one core, per process and per process kind (agent, base, target,
  vehicle-sim: mean per process and total);
* resident memory: ``VmRSS`` from ``/proc/<pid>/status`` at the end of the window;
* step overruns: the agents' ``step_overruns`` (a 10 Hz step that started more than
  one period late, agent/node.py) and step counts, between their first and last Health
  messages inside the window;
* consensus messages per second per agent: the Health counters ``consensus_in.*``
  (messages accepted for the filters) over the window, wall clock;
* RMSE per filter (worst agent) from the run's summary.

Prints a markdown table per K and the curve; writes ``OUT/bench_fleet.json`` (also to
stdout with ``--json``) and, with ``--figure``, a PNG of the curve. Numbers depend on
what else the machine runs: the load average is recorded, and so is the CPU time a
hypervisor gave other guests during the window ("CPU stolen", % of a core, from
``/proc/stat``: a virtual machine's 2 cores are less than 2 cores when it is high);
nothing asserts on them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from protocol import Health
from protocol.log import read_log

CLK_TCK = os.sysconf("SC_CLK_TCK")
ROOT = Path(__file__).resolve().parents[1]


#: longest wait for the fleet's start-up before sampling anyway
STARTUP_TIMEOUT_S = 120.0


def cpu_ticks(pid: int) -> int | None:
    """utime + stime of ``pid`` in clock ticks (None if gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12])  # fields 14 and 15 of stat(5)


def steal_ticks() -> int | None:
    """CPU time the hypervisor gave other guests, all CPUs, in clock ticks (the 8th
    value of ``/proc/stat``'s ``cpu`` line; None where there is none)."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return None


def rss_kib(pid: int) -> int | None:
    """VmRSS of ``pid`` in KiB (None if gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _pids(run: Path) -> dict[str, tuple[int, str]]:
    try:
        info = json.loads((run / "fleet.json").read_text())
    except (OSError, ValueError):
        return {}
    return {n: (p["pid"], p["kind"]) for n, p in info["processes"].items() if p.get("pid")}


def _healths(path: Path, vid: str) -> list[Health]:
    """Every Health message ``vid`` recorded, in order."""
    if not path.is_file():
        return []
    return [r.message for r in read_log(path)
            if isinstance(r.message, Health) and r.message.process == vid]


def _consensus_in(h: Health) -> int:
    return sum(v for c, v in h.counters.items() if c.startswith("consensus_in."))


def consensus_rate(healths: list[Health], since: float) -> float | None:
    """Consensus messages accepted per second (wall clock) between the first Health at or
    after ``since`` (Unix s) and the last one."""
    window = [h for h in healths if h.time >= since]
    if len(window) < 2 or window[-1].time <= window[0].time:
        return None
    return (_consensus_in(window[-1]) - _consensus_in(window[0])) / (
        window[-1].time - window[0].time)


def window_steps(healths: list[Health], t_a: float, t_b: float) -> tuple[int | None, int | None]:
    """(step overruns, steps) between the first and the last Health inside the sampling
    window [t_a, t_b] (the counters are cumulative since the process started: start-up's
    own overruns are left out); (None, None) without two such Health messages."""
    inside = [h for h in healths if t_a <= h.time <= t_b]
    if len(inside) < 2:
        return None, None
    first, last = inside[0], inside[-1]
    return (last.step_overruns - first.step_overruns,
            int(last.counters.get("steps", 0)) - int(first.counters.get("steps", 0)))


def bench(k: int, duration: float, warmup: float, out: Path,
          mission: str = "1") -> dict[str, Any]:
    """One fleet of ``k`` agents flying ``mission`` (loopback's --mission); per-process
    figures."""
    run = out / f"k{k}"
    if (run / "fleet.json").exists():  # a previous run's pids must not be sampled
        shutil.rmtree(run)
    cmd = [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", mission, "--agents", str(k),
           "--duration", str(duration), "--run-dir", str(run), "--view", "none",
           "--dropout-schedule", "none"]
    t_launch = time.time()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    n_expected = 2 * (k + 1) + 1
    # loopback's --duration counts from the end of its start-up (every vehicle has
    # accepted the mission: one cache file each); a K = 16 start-up takes ~30 s here
    ready_by = t_launch + STARTUP_TIMEOUT_S
    while (len(list((run / "cache").glob("*.mission"))) < k + 1 and proc.poll() is None
           and time.time() < ready_by):
        time.sleep(0.2)
    t_ready = time.time()
    while time.time() - t_ready < warmup and proc.poll() is None:
        time.sleep(0.2)
    pids = _pids(run)
    t_a = time.time()
    a = {n: cpu_ticks(pid) for n, (pid, _) in pids.items()}
    steal_a = steal_ticks()
    window = max(5.0, duration - (t_a - t_ready) - 3.0)
    time.sleep(window)
    t_b = time.time()
    b = {n: cpu_ticks(pid) for n, (pid, _) in pids.items()}
    steal_b = steal_ticks()
    load = os.getloadavg()[0]
    steal = None if steal_a is None or steal_b is None else \
        100.0 * (steal_b - steal_a) / CLK_TCK / (t_b - t_a)
    rss = {n: rss_kib(pid) for n, (pid, _) in pids.items()}
    try:
        stdout, stderr = proc.communicate(timeout=duration + 60)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)  # loopback stops its whole fleet on Ctrl-C
        try:
            proc.communicate(timeout=15)
        finally:
            proc.kill()
        raise
    rows = []
    for n, (pid, kind) in sorted(pids.items(), key=lambda x: (x[1][1], x[0])):
        share = None
        if a.get(n) is not None and b.get(n) is not None:
            share = 100.0 * (b[n] - a[n]) / CLK_TCK / (t_b - t_a)
        hs = _healths(run / f"{n}.mcap", n) if kind == "agent" else []
        overruns, steps = window_steps(hs, t_a, t_b)
        rows.append({
            "process": n, "kind": kind, "pid": pid, "cpu_pct": share,
            "rss_mib": None if rss.get(n) is None else rss[n] / 1024.0,
            "step_overruns": overruns,
            "steps": steps,
            "consensus_in_per_s": consensus_rate(hs, t_a) if hs else None,
        })
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() \
        else {}
    return {"k": k, "processes_expected": n_expected, "processes": len(pids),
            "window_s": t_b - t_a, "startup_s": t_ready - t_launch,
            "exit": proc.returncode, "load_avg": load, "steal_pct": steal,
            "particles": summary.get("particles"),
            "rows": rows, "rmse": {f"{r['agent']}/{r['filter']}": r["rmse"]
                                   for r in summary.get("rows", [])},
            "stderr_tail": stderr.splitlines()[-5:]}


KINDS = ("agent", "base", "target", "vehicle-sim")
#: the worst-RMSE column, in this order (a filter the mission does not run shows "-")
FILTERS = ("pf", "pf-spread", "bayes", "pf-fused")


def aggregate(res: dict[str, Any]) -> dict[str, Any]:
    """One K's curve point: per process kind CPU % (mean per process, total) and RSS,
    overruns, consensus messages/s per agent, worst RMSE per filter."""
    kinds: dict[str, Any] = {}
    for kind in KINDS:
        rows = [r for r in res["rows"] if r["kind"] == kind]
        cpu = [r["cpu_pct"] for r in rows if r["cpu_pct"] is not None]
        rss = [r["rss_mib"] for r in rows if r["rss_mib"] is not None]
        kinds[kind] = {
            "processes": len(rows),
            "cpu_pct_mean": sum(cpu) / len(cpu) if cpu else None,
            "cpu_pct_total": sum(cpu) if cpu else None,
            "rss_mib_mean": sum(rss) / len(rss) if rss else None,
            "rss_mib_total": sum(rss) if rss else None,
        }
    agents = [r for r in res["rows"] if r["kind"] == "agent" and r["steps"]]
    steps = sum(r["steps"] for r in agents)
    overruns = sum(r["step_overruns"] or 0 for r in agents)
    rates = [r["consensus_in_per_s"] for r in agents if r["consensus_in_per_s"] is not None]
    worst: dict[str, float] = {}
    for key, v in res["rmse"].items():
        f = key.split("/", 1)[1]
        if v is not None:
            worst[f] = max(worst.get(f, 0.0), v)
    return {
        "k": res["k"], "kinds": kinds,
        "cpu_pct_total": sum(r["cpu_pct"] or 0.0 for r in res["rows"]),
        "rss_mib_total": sum(r["rss_mib"] or 0.0 for r in res["rows"]),
        "steps": steps, "step_overruns": overruns,
        "overrun_pct": 100.0 * overruns / steps if steps else None,
        "consensus_in_per_s_per_agent": sum(rates) / len(rates) if rates else None,
        "rmse_worst": worst, "processes": res["processes"],
        "processes_expected": res["processes_expected"], "exit": res["exit"],
        "load_avg": res.get("load_avg"), "steal_pct": res.get("steal_pct"),
    }


def curve_table(points: list[dict[str, Any]]) -> str:
    """The scale curve as one markdown table."""
    def f(x: float | None, fmt: str = "{:.1f}") -> str:
        return "-" if x is None else fmt.format(x)

    lines = ["| K | agent CPU % (each) | base CPU % | sims CPU % (total) | fleet CPU % | "
             "fleet RSS MiB | agent RSS MiB (each) | overruns / steps | consensus in /s "
             "per agent | worst RMSE pf / pf-spread / bayes / pf-fused m | load avg | "
             "CPU stolen % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in points:
        k = p["kinds"]
        rm = p["rmse_worst"]
        lines.append(
            f"| {p['k']} | {f(k['agent']['cpu_pct_mean'])} | {f(k['base']['cpu_pct_mean'])} | "
            f"{f(k['vehicle-sim']['cpu_pct_total'])} | {f(p['cpu_pct_total'])} | "
            f"{f(p['rss_mib_total'], '{:.0f}')} | {f(k['agent']['rss_mib_mean'], '{:.0f}')} | "
            f"{p['step_overruns']} / {p['steps']} | "
            f"{f(p['consensus_in_per_s_per_agent'])} | "
            f"{' / '.join(f(rm.get(x), '{:.2f}') for x in FILTERS)} | "
            f"{f(p['load_avg'], '{:.1f}')} | {f(p.get('steal_pct'))} |")
    return "\n".join(lines)


def figure(points: list[dict[str, Any]], path: Path) -> None:
    """CPU per process kind, memory, overruns and consensus rate against K."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = [p["k"] for p in points]

    def series(fn):
        return [fn(p) if fn(p) is not None else float("nan") for p in points]

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    ax[0].plot(ks, series(lambda p: p["cpu_pct_total"]), "o-", label="whole fleet")
    ax[0].plot(ks, series(lambda p: p["kinds"]["agent"]["cpu_pct_total"]), "s-",
               label="agents (all)")
    ax[0].plot(ks, series(lambda p: p["kinds"]["vehicle-sim"]["cpu_pct_total"]), "^-",
               label="vehicle sims (all)")
    ax[0].plot(ks, series(lambda p: p["kinds"]["agent"]["cpu_pct_mean"]), "d--",
               label="one agent")
    ax[0].plot(ks, series(lambda p: p["kinds"]["base"]["cpu_pct_mean"]), "x--",
               label="base station")
    ax[0].axhline(100 * (os.cpu_count() or 1), color="grey", lw=0.8, ls=":")
    ax[0].set(xlabel="agents K", ylabel="CPU % of one core", title="CPU")
    ax[0].legend(fontsize=7)
    ax[1].plot(ks, series(lambda p: p["rss_mib_total"]), "o-", label="whole fleet")
    ax[1].plot(ks, series(lambda p: p["kinds"]["agent"]["rss_mib_total"]), "s-",
               label="agents (all)")
    ax[1].set(xlabel="agents K", ylabel="RSS MiB", title="memory")
    ax[1].legend(fontsize=7)
    ax[2].plot(ks, series(lambda p: p["consensus_in_per_s_per_agent"]), "o-",
               label="consensus msgs in /s per agent")
    ax[2].plot(ks, series(lambda p: p["overrun_pct"]), "s-", label="step overruns %")
    ax[2].set(xlabel="agents K", title="consensus rate, overruns")
    ax[2].legend(fontsize=7)
    fig.suptitle("pfleet loopback, 10 Hz, the mission's filters, 2,000 particles each "
                 f"({os.cpu_count()} cores)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def markdown(res: dict[str, Any]) -> str:
    """One K's table."""
    def f(x: float | None, fmt: str) -> str:
        return "-" if x is None else fmt.format(x)

    lines = [f"K = {res['k']} agents ({res['particles']} particles per PF, "
             f"window {res['window_s']:.0f} s, exit {res['exit']})", "",
             "| process | kind | CPU % of a core | RSS MiB | step overruns / steps |",
             "|---|---|---|---|---|"]
    for r in res["rows"]:
        miss = "-" if r["steps"] is None else f"{r['step_overruns']} / {r['steps']}"
        lines.append(f"| {r['process']} | {r['kind']} | {f(r['cpu_pct'], '{:.1f}')} | "
                     f"{f(r['rss_mib'], '{:.0f}')} | {miss} |")
    tot = sum(r["cpu_pct"] or 0.0 for r in res["rows"])
    mem = sum(r["rss_mib"] or 0.0 for r in res["rows"])
    lines.append(f"| **total** | | {tot:.1f} (of {100 * (os.cpu_count() or 1)}) | {mem:.0f} | |")
    return "\n".join(lines)


def _warmup(arg: str, k: int) -> float:
    return 3.0 + 0.25 * k if arg == "auto" else float(arg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pfleet bench fleet", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", default="2,4,8,12,16", help="comma-separated K values (1-16)")
    p.add_argument("--duration", type=float, default=40.0, help="loopback duration per K (s)")
    p.add_argument("--warmup", default="auto",
                   help="s after start-up (every vehicle runs the mission) before "
                        "sampling (auto: 3 + 0.25 K)")
    p.add_argument("--mission", default="1",
                   help="mission number or file, as for pfleet loopback (default 1)")
    p.add_argument("--out", default="runs/bench_fleet", help="output directory")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--figure", default=None, metavar="PNG", help="draw the curve to PNG")
    args = p.parse_args(argv)
    try:
        ks = [int(x) for x in args.agents.split(",")]
        _warmup(args.warmup, 1)
    except ValueError:
        p.error("--agents: comma-separated integers; --warmup: seconds or auto")
    if not all(1 <= k <= 16 for k in ks):
        p.error("--agents: every K must be 1 to 16")
    if args.duration < 10:
        p.error("--duration must be >= 10 s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, points = [], []
    try:
        for k in ks:
            print(f"pfleet bench fleet: K = {k} ...", file=sys.stderr, flush=True)
            res = bench(k, args.duration, _warmup(args.warmup, k), out, args.mission)
            results.append(res)
            points.append(aggregate(res))
            if not args.json:
                print(markdown(res), "\n", flush=True)
    except KeyboardInterrupt:
        print("pfleet bench fleet: interrupted; writing what was measured", file=sys.stderr)
        code = 130
    else:
        code = 0
    doc = {"machine": {"cpus": os.cpu_count()}, "mission": "mission1", "points": points,
           "runs": results}
    (out / "bench_fleet.json").write_text(json.dumps(doc, indent=2))
    if args.figure and points:
        figure(points, Path(args.figure))
    if args.json:
        print(json.dumps(doc, indent=2))
    elif points:
        print(curve_table(points))
    return code


if __name__ == "__main__":
    sys.exit(main())
