"""``python -m sim.soak``: run a loopback fleet for a long time and report each process's
RSS growth per hour (the "bounded memory" figure of docs/faults.md).

Starts ``pfleet loopback`` (any extra arguments are passed on), samples ``VmRSS`` of
every child named in ``RUN_DIR/fleet.json`` every ``--every`` seconds, and after the
run fits a least-squares line to each process's samples after ``--warmup`` seconds:
the slope in MB per hour. Writes ``RUN_DIR/soak.json`` and prints a table. A restarted
process (``--faults``) starts a new series under its new pid.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def rss_mb(pid: int) -> float | None:
    """Resident set size of ``pid`` in MB (None if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def slope_per_hour(samples: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (seconds, MB) samples, in MB per hour."""
    if len(samples) < 3:
        return None
    n = len(samples)
    mt = sum(t for t, _ in samples) / n
    mv = sum(v for _, v in samples) / n
    den = sum((t - mt) ** 2 for t, _ in samples)
    if den == 0:
        return None
    return 3600.0 * sum((t - mt) * (v - mv) for t, v in samples) / den


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.soak", description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=600.0, metavar="S")
    p.add_argument("--every", type=float, default=10.0, metavar="S")
    p.add_argument("--warmup", type=float, default=90.0, metavar="S")
    p.add_argument("--run-dir", required=True, metavar="DIR")
    args, rest = p.parse_known_args(argv)
    run = Path(args.run_dir).resolve()
    cmd = [sys.executable, "-m", "pfleet_cli", "loopback", "--duration", str(args.duration),
           "--run-dir", str(run), "--view", "none", *rest]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    series: dict[str, list[tuple[float, float]]] = {}
    interrupted = False
    try:
        while proc.poll() is None:
            time.sleep(args.every)
            try:
                info = json.loads((run / "fleet.json").read_text())
            except (OSError, ValueError):
                continue
            now = time.monotonic() - t0
            for name, d in info.get("processes", {}).items():
                if d.get("pid"):
                    mb = rss_mb(int(d["pid"]))
                    if mb is not None:
                        series.setdefault(f"{name}:{d['pid']}", []).append((now, mb))
            print(f"\r{now:6.0f} s sampled", end="", file=sys.stderr, flush=True)
    except KeyboardInterrupt:  # Ctrl-C: stop the fleet, keep what was sampled
        interrupted = True
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    print(file=sys.stderr)
    rows: dict[str, Any] = {}
    for key, s in sorted(series.items()):
        late = [x for x in s if x[0] >= args.warmup]
        rows[key] = {"first_mb": round(s[0][1], 1), "last_mb": round(s[-1][1], 1),
                     "samples": len(s), "mb_per_hour": None if slope_per_hour(late) is None
                     else round(slope_per_hour(late), 2)}
    out = {"duration_s": args.duration, "warmup_s": args.warmup, "loopback_exit": proc.returncode,
           "interrupted": interrupted,
           "processes": rows}
    (run / "soak.json").write_text(json.dumps(out, indent=2))
    print(f"{'process':<16} {'first MB':>9} {'last MB':>8} {'MB/hour':>8}")
    for k, r in rows.items():
        print(f"{k:<16} {r['first_mb']:>9} {r['last_mb']:>8} {r['mb_per_hour']!s:>8}")
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
