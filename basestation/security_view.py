"""What the base station's view says about security (pure).

One line per concern, empty when all is well (:func:`alert_lines` adds the processes'
own Health status lines for both live views): processes running insecure (their
Health ``insecure`` flag, the base station's own included), commands a vehicle refused
(``auth.refused.<reason>`` / ``bounds.refused`` counters of its Health) and forged or
unverifiable acks the base station threw away.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def refusals(counters: Mapping[str, int]) -> dict[str, int]:
    """``{reason: count}`` of the refusal counters in one process's Health counters."""
    out: dict[str, int] = {}
    for k, v in counters.items():
        if k.startswith("auth.refused."):
            out[k.removeprefix("auth.refused.")] = int(v)
        elif k == "bounds.refused":
            out["out_of_bounds"] = int(v)
    return out


def security_lines(health: Mapping[str, tuple[float, Any]], base_insecure: bool,
                   base_counters: Mapping[str, int]) -> list[str]:
    """The view's security lines (``health``: process -> (received at, Health))."""
    lines = []
    insecure = sorted({p for p, (_, h) in health.items() if h.insecure}
                      | ({"base"} if base_insecure else set()))
    if insecure:
        lines.append(f"!! INSECURE (no TLS, unsigned commands): {', '.join(insecure)}")
    refused = []
    for proc, (_, h) in sorted(health.items()):
        r = refusals(h.counters)
        if r:
            refused.append(f"{proc} " + ",".join(f"{k} {n}" for k, n in sorted(r.items())))
    if refused:
        lines.append("refused commands: " + "; ".join(refused))
    for what in ("ack", "link"):
        forged = {k.removeprefix(f"auth.bad_{what}."): v for k, v in base_counters.items()
                  if k.startswith(f"auth.bad_{what}.")}
        if forged:
            lines.append(f"{what}s thrown away: " + ", ".join(
                f"{k} {n}" for k, n in sorted(forged.items())))
    return lines


def alert_lines(health: Mapping[str, tuple[float, Any]], base_insecure: bool,
                base_counters: Mapping[str, int]) -> list[str]:
    """What needs an operator's eye, in both live views (tty and web): why a process is
    degraded (its Health ``status``: a stale autopilot link, a lost base station, a
    second process using its id, ...), then the security lines above."""
    lines = [f"!! {proc} {k}: {t}" for proc, (_rt, h) in sorted(health.items())
             for k, t in sorted(h.status.items())]
    return lines + security_lines(health, base_insecure, base_counters)
