"""The live view: a pure function of what the base station knows -> a text table.

``render(ViewInput)`` returns the whole screen as a string (no colours, no cursor
codes); :func:`tty_frame` wraps it for a terminal that is repainted in place, and with
``--view plain`` the shell just prints it. A
vehicle unheard for :data:`basestation.monitor.SILENT_AFTER_S` seconds is marked
``!! SILENT`` in its row and counted in the header; a vehicle whose Health names another
mission version than the one the base station sends (or none) is flagged ``!!`` in the
process table's ``mission`` column and named in the header (``!! OTHER MISSION``).

Two kinds of link loss are shown apart: ``LINK LOSS`` lists the emulated windows the
base station commanded (the receivers' link emulators drop consensus on purpose);
``REAL OUTAGES`` lists the directed links ``sender>receiver`` over which a receiver
reports, in its Health's ``peers`` map (``protocol/peers.py``), that it hears nothing
at all: a boat out of radio range, for how long (on the receiver's clock), and
``gone`` once the sender's liveliness expired too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from basestation.monitor import Monitor, counter_totals
from basestation.outages import real_outages as outages
from basestation.security_view import alert_lines
from protocol import Health


@dataclass(frozen=True)
class ViewInput:
    """Everything one frame shows."""

    monitor: Monitor
    now: float  # base station clock (same clock as Monitor's receive times)
    mission: str
    mission_time: float
    vehicles: tuple[tuple[str, str], ...]  # (id, role) expected in the fleet, in order
    command_status: dict[str, str] = field(default_factory=dict)  # id -> tracker status
    windows: tuple[tuple[float, float, dict[str, Any], str], ...] = ()  # active link loss
    events: tuple[str, ...] = ()  # recent log lines (newest last)
    mission_version: int | None = None  # the version the base station sends (None: unknown)
    clock_note: str = ""  # what the mission clock waits for / how it started ("" = all acked)
    insecure: bool = False  # the base station itself runs insecure
    security_counters: dict[str, int] = field(default_factory=dict)  # base's auth.* counters


#: cursor home; clear to end of line; clear to end of screen; synchronized update on/off
HOME, EOL, EOS = "\x1b[H", "\x1b[K", "\x1b[J"
SYNC_ON, SYNC_OFF = "\x1b[?2026h", "\x1b[?2026l"


def tty_frame(text: str) -> str:
    """``text`` as one in-place repaint without flicker.

    Instead of clearing the screen (a blank flash every frame), the cursor goes home
    and each line overwrites the last frame's, clearing only what is left of it to the
    right; then the rest of the screen below is cleared. The whole frame is wrapped in
    the synchronized-update mode (DEC 2026), which terminals without it ignore.
    """
    lines = text.rstrip("\n").split("\n")
    return SYNC_ON + HOME + "".join(f"{x}{EOL}\r\n" for x in lines) + EOS + SYNC_OFF


def _num(x: float | None, fmt: str = "{:7.1f}", none: str = "-") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return fmt.format(x)


def _age(x: float | None) -> str:
    return "never" if x is None else f"{x:.1f}s"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(header)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    out = [line, "-" * len(line)]
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return out


def _window_text(w: tuple[float, float, dict[str, Any], str], now: float) -> str:
    start, end, spec, source = w
    left = "until cleared" if math.isinf(end) else f"{end - now:.1f}s left"
    params = ",".join(f"{k}={v:g}" for k, v in spec.get("params", {}).items())
    return (f"{spec['model']}{'(' + params + ')' if params else ''} on "
            f"{','.join(spec['links'])} [{source}, {left}]")


def real_outages(m: Monitor) -> list[str]:
    """``sender>receiver <s>s[ gone]`` for each link a receiver's last Health reports out."""
    return [f"{o.link} {o.seconds:.0f}s{' gone' if o.gone else ''}" for o in outages(m)]


def mission_text(h: Health, version: int | None) -> tuple[str, bool]:
    """A process's applied mission as the view shows it, and whether it is another
    version than the base station's (``!!``): ``v12``, ``!! v11``, ``!! none``."""
    if h.role not in ("agent", "target"):
        return "-", False
    got = h.mission.get("version") if h.mission else None
    if got is None:
        return ("!! none", True) if version is not None else ("none", False)
    if version is not None and got != version:
        return f"!! v{got}", True
    return f"v{got}", False


def render(v: ViewInput) -> str:
    """The frame for ``v``."""
    m, now = v.monitor, v.now
    silent = [vid for vid, _ in v.vehicles if m.silent(vid, now)]
    other = sorted(p for p, (_, h) in m.health.items() if mission_text(h, v.mission_version)[1])
    lines = [
        f"pfleet base  mission {v.mission}"
        + (f" v{v.mission_version}" if v.mission_version is not None else "")
        + f"  t = {v.mission_time:7.1f} s   "
        f"heard {sum(m.rx.values())} msgs, rejected {m.rejected}"
        + (f"   !! {len(silent)} SILENT: {', '.join(silent)}" if silent else "")
        + (f"   !! OTHER MISSION: {', '.join(other)}" if other else ""),
    ]
    if v.clock_note:
        lines.append(v.clock_note)
    if v.windows:
        lines.append("LINK LOSS: " + "; ".join(_window_text(w, now) for w in v.windows))
    else:
        lines.append("links: nominal")
    real = real_outages(m)
    if real:
        lines.append("REAL OUTAGES (sender>receiver, as the receiver hears it): "
                     + "; ".join(real))
    lines.append("")

    rows = []
    for vid, role in v.vehicles:
        rec = m.states.get(vid)
        st = rec[1] if rec else None
        age = now - rec[0] if rec else None
        speed = math.hypot(st.vel_east, st.vel_north) if st else None
        mark = "!! SILENT" if vid in silent else ("stale" if st and st.stale else "ok")
        rows.append([
            vid, role,
            _num(st.east if st else None), _num(st.north if st else None),
            _num(math.degrees(st.heading) % 360 if st else None, "{:5.0f}"),
            _num(speed, "{:4.1f}"),
            (f"{st.mode or '?'}{'' if st.armed else ' (disarmed)'}" if st else "-"),
            v.command_status.get(vid, "-"), _age(age), mark,
        ])
    lines += _table(["vehicle", "role", "east", "north", "hdg", "m/s", "mode", "command",
                     "age", "state"], rows)
    lines.append("")

    rows = []
    truth = m.truth[-1] if m.truth else None
    for (agent, filt), row in sorted(m.estimates.items()):
        e = row.estimate
        h = m.health.get(agent)
        fh = h[1].filters.get(filt, {}) if h else {}
        dropout = "DROPOUT" if e.dropout else ("starved" if fh.get("dropout") else "-")
        rows.append([
            agent, filt, _num(float(e.mean[0])), _num(float(e.mean[1])),
            _num(row.error, "{:6.2f}"), _num(e.lambda_max, "{:8.2f}"),
            _num(e.spread_scale, "{:5.2f}"), dropout, _age(now - row.received),
        ])
    lines += _table(["agent", "filter", "est E", "est N", "err m", "lam_max", "scale",
                     "dropout", "age"], rows)
    if truth is not None:
        lines.append(f"ground truth ({m.target}): east {truth[1]:.1f} north {truth[2]:.1f}")
    lines.append("")

    rows = []
    for proc, (rt, h) in sorted(m.health.items()):
        tot = counter_totals(h.counters)
        rows.append([proc, h.role, mission_text(h, v.mission_version)[0], str(tot["rx"]),
                     str(tot["drop"]), str(tot["reject"]), str(h.step_overruns),
                     _num(h.mavlink_age, "{:.1f}s"), _age(now - rt),
                     "NO LOG" if h.counters.get("log.disabled") else
                     str(h.counters.get("log.lost", 0))])
    lines += _table(["process", "role", "mission", "rx", "dropped", "rejected", "overruns",
                     "mavlink", "health age", "log lost"], rows)
    lines += alert_lines(m.health, v.insecure, v.security_counters)
    if m.last_reject:
        lines.append(f"last rejected: {m.last_reject}")
    if v.events:
        lines.append("")
        lines += [f"  {e}" for e in v.events[-5:]]
    return "\n".join(lines) + "\n"
