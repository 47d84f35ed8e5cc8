"""``pfleet bench [estimators|mesh|fleet] [--json] ...``: the benchmarks, one command.

* ``estimators`` (the default, so ``pfleet bench --json`` is the estimator figures):
  ns/particle per PF stage, ms per Bayes step, consensus fusion per step
  (:mod:`agent.bench_estimators`);
* ``mesh``: consensus latency over a loopback Zenoh link against a bare put ->
  callback in the same run, per-stage split, message sizes (:mod:`agent.bench_mesh`);
* ``fleet``: the scale curve of ``pfleet loopback`` for K = 2, 4, 8, 12, 16: CPU % of a
  core per process kind, RSS, step overruns, consensus messages/s per agent, RMSE
  (:mod:`sim.bench_fleet`).

``pfleet bench <kind> --help`` lists each one's options. Figures depend on the machine
and on what else it runs; nothing asserts on them (docs/performance.md).
"""

from __future__ import annotations

import importlib
import sys

KINDS = {
    "estimators": "agent.bench_estimators",
    "mesh": "agent.bench_mesh",
    "fleet": "sim.bench_fleet",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    kind = argv.pop(0) if argv and argv[0] in KINDS else "estimators"
    if argv and not argv[0].startswith("-"):
        print(f"pfleet bench: unknown benchmark {argv[0]!r}; one of {', '.join(KINDS)}",
              file=sys.stderr)
        return 2
    return int(importlib.import_module(KINDS[kind]).main(argv) or 0)


if __name__ == "__main__":
    sys.exit(main())
