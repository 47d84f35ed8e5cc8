"""What the web page draws, as one JSON-able snapshot (pure: no I/O, no clock).

:class:`Picture` folds the messages the base station hears into what the page needs
beyond :class:`basestation.monitor.Monitor`: each vehicle's trail, each particle
filter's latest gossiped subset (a bounded sample of it), each agent's latest bearing,
and per directed link the message rate and loss fraction, from the receivers'
``link.<sender>.ok|lost`` Health counters (protocol/README.md). :func:`snapshot`
turns a Monitor, a Picture and a :class:`Frame` (what the caller knows of the mission
and its commands) into the dict the page receives over the WebSocket
(docs/webview.md lists its fields).

Positions are local east/north metres; the latitude/longitude grid is computed here
(:func:`latlon_grid`) so the page needs no map tiles and works offline.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from basestation.monitor import Monitor
from basestation.outages import real_outages
from protocol import Bearing, Health, Message, ParticleSubset, VehicleState

#: trail points kept per vehicle, one per TRAIL_STEP_M moved (~2 min at 1 m/s)
TRAIL_KEEP = 240
TRAIL_STEP_M = 0.5
#: particles of a gossiped subset drawn on the page (the subset itself is ~100)
CLOUD_POINTS = 200
#: events shown on the page (newest last)
EVENTS_SHOWN = 40


@dataclass
class LinkRates:
    """Per directed link ``sender>receiver``: messages/s and loss fraction (receiver's view)."""

    last: dict[str, tuple[float, dict[str, tuple[int, int]]]] = field(default_factory=dict)
    rates: dict[tuple[str, str], tuple[float, float | None]] = field(default_factory=dict)

    def on_health(self, h: Health) -> None:
        """Difference ``h``'s link counters against the receiver's previous Health."""
        counts: dict[str, tuple[int, int]] = {}
        for k, v in h.counters.items():
            parts = k.split(".")
            if len(parts) == 3 and parts[0] == "link" and parts[2] in ("ok", "lost"):
                ok, lost = counts.get(parts[1], (0, 0))
                counts[parts[1]] = (ok + v, lost) if parts[2] == "ok" else (ok, lost + v)
        prev = self.last.get(h.process)
        self.last[h.process] = (h.time, counts)
        if prev is None or h.time <= prev[0]:
            return
        dt = h.time - prev[0]
        for sender, (ok, lost) in counts.items():
            ok0, lost0 = prev[1].get(sender, (0, 0))
            d_ok, d_lost = max(ok - ok0, 0), max(lost - lost0, 0)
            n = d_ok + d_lost
            self.rates[(sender, h.process)] = (n / dt, d_lost / n if n else None)


@dataclass
class Picture:
    """Trails, clouds, bearings and link rates (see module docstring)."""

    trails: dict[str, deque[tuple[float, float, float]]] = field(default_factory=dict)
    clouds: dict[tuple[str, str], tuple[float, np.ndarray]] = field(default_factory=dict)
    bearings: dict[str, tuple[float, Bearing]] = field(default_factory=dict)
    links: LinkRates = field(default_factory=LinkRates)

    def on_message(self, key: str, msg: Message, now: float) -> None:
        """A valid message heard at local time ``now``."""
        if isinstance(msg, VehicleState):
            tr = self.trails.setdefault(msg.vehicle, deque(maxlen=TRAIL_KEEP))
            if not tr or math.hypot(msg.east - tr[-1][1], msg.north - tr[-1][2]) >= TRAIL_STEP_M:
                tr.append((msg.time, msg.east, msg.north))
        elif isinstance(msg, ParticleSubset):
            p = msg.particles
            if p.shape[0] > CLOUD_POINTS:  # evenly spaced rows: the subset is already random
                p = p[np.linspace(0, p.shape[0] - 1, CLOUD_POINTS).astype(int)]
            self.clouds[(msg.sender, msg.filter)] = (now, p)
        elif isinstance(msg, Bearing):
            self.bearings[msg.agent] = (now, msg)
        elif isinstance(msg, Health):
            self.links.on_health(msg)


@dataclass(frozen=True)
class Frame:
    """What the caller knows beyond what it heard (mission, commands, events)."""

    mission: str
    mission_time: float | None
    vehicles: tuple[tuple[str, str], ...]  # (id, role) expected, in order ((): as heard)
    area: dict[str, float] | None = None  # search area xmin/ymin/xmax/ymax
    grid: dict[str, Any] | None = None  # latlon_grid()
    status: dict[str, str] = field(default_factory=dict)  # vehicle -> command status text
    windows: tuple[tuple[float, float, dict[str, Any], str], ...] = ()  # active link loss
    commands: tuple[dict[str, Any], ...] = ()  # commands in flight / acked (hook.commands)
    events: tuple[str, ...] = ()
    controls: bool = False  # whether this server accepts commands at all
    alerts: tuple[str, ...] = ()  # basestation.security_view.alert_lines


def ellipse(cov: np.ndarray, k: float = 2.0) -> tuple[float, float, float]:
    """The ``k``-sigma ellipse of a 2x2 covariance: (semi-major, semi-minor, angle rad).

    Semi-axes are ``k * sqrt(eigenvalue)``; the angle is the major axis' math angle
    (CCW from east), as the page draws it.
    """
    c = np.asarray(cov, dtype=float)
    c = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    return (k * math.sqrt(w[1]), k * math.sqrt(w[0]), math.atan2(v[1, 1], v[0, 1]))


def _nice_step(span_deg: float, lines: int = 4) -> float:
    """The largest 1/2/5 x 10^k step giving at least ``lines`` lines across ``span_deg``."""
    raw = max(span_deg / lines, 1e-9)
    p = 10.0 ** math.floor(math.log10(raw))
    return next(m * p for m in (5.0, 2.0, 1.0) if m * p <= raw * (1 + 1e-9))


def latlon_grid(frame: Any, box: tuple[float, float, float, float]) -> dict[str, Any]:
    """Lines of constant latitude and longitude across ``box`` (xmin, ymin, xmax, ymax).

    ``frame`` is an :class:`agent.geo.LocalFrame` (``to_latlon`` -> lat, lon arrays;
    ``to_local`` -> (..., 2) east/north).
    Returns ``{"lat": [{"deg", "line": [[e, n], ...]}], "lon": [...], "step_deg"}``.
    """
    x0, y0, x1, y1 = box
    lats, lons = frame.to_latlon(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]))
    la0, la1 = float(np.min(lats)), float(np.max(lats))
    lo0, lo1 = float(np.min(lons)), float(np.max(lons))
    step = _nice_step(min(la1 - la0, lo1 - lo0))
    out: dict[str, Any] = {"lat": [], "lon": [], "step_deg": step}
    s = np.linspace(0.0, 1.0, 5)
    for deg in np.arange(math.ceil(la0 / step) * step, la1, step):
        en = frame.to_local(np.full(5, deg), lo0 + s * (lo1 - lo0))
        out["lat"].append({"deg": round(float(deg), 7), "line": _pts(en)})
    for deg in np.arange(math.ceil(lo0 / step) * step, lo1, step):
        en = frame.to_local(la0 + s * (la1 - la0), np.full(5, deg))
        out["lon"].append({"deg": round(float(deg), 7), "line": _pts(en)})
    return out


def _pts(en: np.ndarray) -> list[list[float]]:
    return np.round(np.asarray(en, dtype=float), 2).tolist()


def _r(x: float | None, nd: int = 2) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def covers(spec: dict[str, Any], sender: str, receiver: str) -> bool:
    """Whether a link spec's ``links`` include ``sender>receiver``."""
    links = spec.get("links", ())
    return "*" in links or f"{sender}>{receiver}" in links


def rule_text(spec: dict[str, Any]) -> str:
    """``dropout`` / ``bernoulli(p=0.3)``: a link rule in a few characters."""
    params = ",".join(f"{k}={v:g}" for k, v in spec.get("params", {}).items())
    return f"{spec.get('model', '?')}{'(' + params + ')' if params else ''}"


def snapshot(m: Monitor, pic: Picture, now: float, f: Frame, seq: int = 0) -> dict[str, Any]:
    """The page's view of the fleet at ``now`` (see docs/webview.md)."""
    vehicles = list(f.vehicles) or sorted(
        (vid, st.role) for vid, (_, st) in m.states.items())
    target = m.target
    vrows = []
    for vid, role in vehicles:
        rec = m.states.get(vid)
        st = rec[1] if rec else None
        trail = pic.trails.get(vid, ())
        vrows.append({
            "id": vid, "role": role, "heard": st is not None,
            "east": _r(st.east) if st else None, "north": _r(st.north) if st else None,
            "heading_deg": _r(math.degrees(st.heading) % 360.0, 1) if st else None,
            "speed": _r(math.hypot(st.vel_east, st.vel_north)) if st else None,
            "mode": st.mode if st else "", "armed": bool(st.armed) if st else False,
            "stale": bool(st.stale) if st else False, "silent": m.silent(vid, now),
            "age": _r(now - rec[0], 1) if rec else None,
            "status": f.status.get(vid, ""), "target": vid == target,
            "trail": [[round(e, 2), round(n, 2)] for _, e, n in trail],
        })
    estimates = []
    for (agent, filt), row in sorted(m.estimates.items()):
        e = row.estimate
        a, b, ang = ellipse(e.cov)
        estimates.append({
            "agent": agent, "filter": filt, "east": _r(float(e.mean[0])),
            "north": _r(float(e.mean[1])), "ellipse": [_r(a), _r(b), _r(ang, 4)],
            "error": _r(row.error), "dropout": bool(e.dropout),
            "lambda_max": _r(e.lambda_max), "spread_scale": _r(e.spread_scale),
            "age": _r(now - row.received, 1),
        })
    clouds = [{"agent": a, "filter": fl, "age": _r(now - t, 1),
               "points": np.round(p.astype(float), 1).tolist()}
              for (a, fl), (t, p) in sorted(pic.clouds.items())]
    bearings = [{"agent": a, "east": _r(b.agent_east), "north": _r(b.agent_north),
                 "bearing": _r(b.bearing, 4), "sigma": _r(b.sigma, 4), "age": _r(now - t, 1)}
                for a, (t, b) in sorted(pic.bearings.items())]
    agents = [vid for vid, role in vehicles if role == "agent"]
    real = {o.link: o for o in real_outages(m)}
    cells = []
    for s in agents:
        for r in agents:
            if s == r:
                continue
            rate, lost = pic.links.rates.get((s, r), (None, None))
            out = real.get(f"{s}>{r}")
            cells.append({"from": s, "to": r, "rate": _r(rate, 1),
                          "drop_pct": None if lost is None else round(100.0 * lost, 1),
                          "rules": [rule_text(w[2]) for w in f.windows if covers(w[2], s, r)],
                          "real_outage": None if out is None else _r(out.seconds, 1)})
    windows = [{"links": list(w[2].get("links", [])), "rule": rule_text(w[2]), "source": w[3],
                "left": None if math.isinf(w[1]) else _r(w[1] - now, 1)} for w in f.windows]
    return {
        "seq": seq, "time": round(now, 3), "mission": f.mission,
        "mission_time": _r(f.mission_time, 1), "controls": f.controls,
        "heard": sum(m.rx.values()), "rejected": m.rejected,
        "area": f.area, "grid": f.grid, "vehicles": vrows,
        "truth": next((v for v in vrows if v["target"]), None),
        "estimates": estimates, "clouds": clouds, "bearings": bearings,
        "links": {"agents": agents, "cells": cells}, "windows": windows,
        "real_outages": [{"link": o.link, "from": o.sender, "to": o.receiver,
                          "seconds": _r(o.seconds, 1), "gone": o.gone} for o in real.values()],
        "commands": list(f.commands), "events": list(f.events[-EVENTS_SHOWN:]),
        "alerts": list(f.alerts),
    }
