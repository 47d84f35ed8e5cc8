"""The mission: the one schema of what a fleet runs (pure, no I/O but ``load``).

The mission is the single source of truth: the base station reads it from a TOML
file, sends it to every vehicle as the ``document`` of a :class:`protocol.Mission`
message (:func:`to_document` / :func:`from_dict`), and each vehicle process runs exactly
it (``agent/applied.py``); sim/ builds its fleets and replays from it. It lives in
agent/ because its filter parameters are validated through the estimator factory
(:mod:`agent.estimators.factory`) and protocol/ may import nothing of ours; the base
station and sim/ import it from here (``basestation.mission`` re-exports it).

A mission says where (datum, search area), who (vehicles, roles, start positions,
MAVLink system ids), what each vehicle does (its plan), how agents estimate (filters,
rates, sigma, subset size) and when links fail (an optional dropout schedule).
``docs/missions.md`` is the reference for every key; errors name the bad key as a
path, e.g. ``vehicles.t.plan[2].speed: expected number > 0``.

Positions anywhere in the file are either local metres ``[east, north]`` (around the
datum, the frame of :mod:`agent.geo`) or a table ``{lat = .., lon = ..}`` (degrees,
WGS-84), converted here with :class:`agent.geo.LocalFrame`; after parsing everything
is local metres.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from agent.bounds import DEFAULT_MAX_SPEED
from agent.estimators.api import FILTER_KINDS, Area
from agent.estimators.factory import COMMON_DEFAULTS, PF_DEFAULTS
from agent.geo import LocalFrame
from protocol.limits import MAX_WAYPOINTS
from protocol.linkspec import LinkSpec, LinkSpecError, parse_link_spec
from protocol.linkspec import parse_links as _parse_links

ROLES = ("agent", "target")
STEP_KINDS = ("goto", "waypoints", "back_and_forth", "loop", "orbit", "station_keep")
_ID_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
MAX_AGENTS = 16  # pfleet loopback runs up to 16 on one 2-core machine (docs/performance.md)
#: ``[agents]`` keys besides ``filters`` (one name per setting; see docs/missions.md).
AGENT_KEYS = ("step_hz", "gossip_hz", "subset_size", "sigma_deg", "bearing_hz", "state_hz",
              "health_hz", "starved_after_s", "neighbours")
#: Stated once, in the estimator factory: bearing noise, particle count, subset size.
DEFAULT_SIGMA_DEG = float(COMMON_DEFAULTS["sigma_deg"])
DEFAULT_PARTICLES = int(PF_DEFAULTS["M"])
DEFAULT_SUBSET = int(PF_DEFAULTS["M_j"])

Point = tuple[float, float]


class MissionError(ValueError):
    """A mission file that does not validate; the message starts with the bad key's path."""


# ---------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class PlanStep:
    """One step of a vehicle's plan (see ``STEP_KINDS``); unused fields stay at defaults.

    * ``goto``: ``points = (at,)`` at ``speeds[0]``.
    * ``waypoints``: ``points`` in order, one speed per point.
    * ``back_and_forth``: ``points = (a, b)``, ``repeat`` round trips a->b->a.
    * ``loop``: closed polygon ``points`` driven ``repeat`` times, ending where it began.
    * ``orbit``: circle ``centre``/``radius`` approximated by ``segments`` waypoints,
      ``repeat`` laps, counter-clockwise unless ``clockwise``, from ``start_deg``
      (math angle, degrees CCW from east).
    * ``station_keep``: hold ``points[0]`` within ``radius`` for ``duration`` s
      (``None``: until the end of the mission; only allowed as the last step).
    """

    kind: str
    points: tuple[Point, ...] = ()
    speeds: tuple[float, ...] = ()
    repeat: int = 1
    centre: Point | None = None
    radius: float = 0.0
    segments: int = 16
    clockwise: bool = False
    start_deg: float = 0.0
    duration: float | None = None
    accept_radius: float = 2.0


@dataclass(frozen=True)
class Vehicle:
    """One vehicle of the mission."""

    id: str
    role: str  # "agent" | "target"
    sysid: int  # MAVLink system id
    start: Point  # local metres
    heading_deg: float  # initial compass heading (deg CW from north)
    plan: tuple[PlanStep, ...]


@dataclass(frozen=True)
class FilterSpec:
    """One named filter every agent runs (its name is its gossip key).

    ``params``: ``num_particles`` and estimator parameters (factory names); ``gossip_hz``
    and ``subset_size`` override ``[agents]``'s for this filter (None: those).
    """

    name: str
    kind: str  # one of FILTER_KINDS
    params: dict[str, Any] = field(default_factory=dict)
    gossip_hz: float | None = None
    subset_size: int | None = None


@dataclass(frozen=True)
class AgentParams:
    """What agents run with (defaults: docs/conventions.md "Default rates")."""

    filters: tuple[FilterSpec, ...]
    step_hz: float = 10.0
    gossip_hz: float = 2.0
    subset_size: int = DEFAULT_SUBSET
    sigma_deg: float = DEFAULT_SIGMA_DEG  # DoA bearing noise std (simulated sensor, filters)
    bearing_hz: float = 10.0
    state_hz: float = 5.0
    health_hz: float = 1.0
    starved_after_s: float = 2.0
    #: consensus fan-in: the nearest this many agents (None: every agent, a full mesh)
    neighbours: int | None = None


@dataclass(frozen=True)
class Mission:
    """A validated mission (everything in local metres of ``datum``)."""

    name: str
    description: str
    duration: float  # nominal length in seconds
    datum: tuple[float, float]  # (lat, lon) deg
    area: Area
    vehicles: tuple[Vehicle, ...]  # file order
    agent: AgentParams
    dropouts: tuple[LinkSpec, ...] = ()  # protocol.linkspec; start and duration always set
    prefix: str = "pfleet"
    max_speed: float = DEFAULT_MAX_SPEED  # m/s; the vehicles refuse faster commands
    #: ``[lost_link]``: what a vehicle does when it hears nobody for after_s (agent/lostlink.py)
    lost_link: tuple[float, str] = (30.0, "station_keep")

    @property
    def frame(self) -> LocalFrame:
        """The local frame around the datum."""
        return LocalFrame(*self.datum)

    @property
    def agents(self) -> tuple[Vehicle, ...]:
        """Vehicles with role ``agent``, file order."""
        return tuple(v for v in self.vehicles if v.role == "agent")

    @property
    def target(self) -> Vehicle:
        """The one vehicle with role ``target``."""
        return next(v for v in self.vehicles if v.role == "target")

    def vehicle(self, vid: str) -> Vehicle:
        """The vehicle with id ``vid`` (KeyError if none)."""
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(vid)


# ---------------------------------------------------------------------------- reader


class _At:
    """A value with the key path it was read from, for error messages."""

    def __init__(self, value: Any, path: str) -> None:
        self.value = value
        self.path = path

    def fail(self, msg: str) -> MissionError:
        return MissionError(f"{self.path}: {msg}")

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def table(self) -> dict[str, Any]:
        if not isinstance(self.value, dict):
            raise self.fail(f"expected a table, got {_kind(self.value)}")
        return self.value

    def get(self, name: str, default: Any = ..., *, required: bool = False) -> _At | None:
        t = self.table()
        if name not in t:
            if required:
                raise MissionError(f"{self.key(name)}: required key missing")
            return None
        return _At(t[name], self.key(name))

    def unknown(self, allowed: set[str]) -> None:
        extra = sorted(set(self.table()) - allowed)
        if extra:
            raise MissionError(
                f"{self.key(extra[0])}: unknown key (allowed: {', '.join(sorted(allowed))})"
            )

    def number(
        self, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False
    ) -> float:
        v = self.value
        bound = _bound_text(lo, hi, lo_open)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(f"expected number{bound}, got {_kind(v)}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.fail(f"expected number{bound}, got {v}")
        if hi is not None and v > hi:
            raise self.fail(f"expected number{bound}, got {v}")
        return float(v)

    def integer(self, *, lo: int | None = None, hi: int | None = None) -> int:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(f"expected integer{_bound_text(lo, hi, False)}, got {_kind(v)}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.fail(f"expected integer{_bound_text(lo, hi, False)}, got {v}")
        return v

    def string(self, choices: tuple[str, ...] | None = None) -> str:
        v = self.value
        if not isinstance(v, str):
            raise self.fail(f"expected string, got {_kind(v)}")
        if choices is not None and v not in choices:
            raise self.fail(f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def boolean(self) -> bool:
        if not isinstance(self.value, bool):
            raise self.fail(f"expected true or false, got {_kind(self.value)}")
        return self.value

    def array(self, *, min_len: int = 0) -> list[_At]:
        if not isinstance(self.value, list):
            raise self.fail(f"expected an array, got {_kind(self.value)}")
        if len(self.value) < min_len:
            raise self.fail(f"expected at least {min_len} entries, got {len(self.value)}")
        return [_At(x, f"{self.path}[{i}]") for i, x in enumerate(self.value)]


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int | float):
        return f"{v!r}" if isinstance(v, float) and not math.isfinite(v) else type(v).__name__
    return {dict: "table", list: "array", str: "string"}.get(type(v), type(v).__name__)


def _bound_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is not None and hi is not None:
        return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f" <= {hi:g}"
    return ""


def _opt_num(t: _At, name: str, default: float, **bounds: Any) -> float:
    v = t.get(name)
    return default if v is None else v.number(**bounds)


# ---------------------------------------------------------------------------- parsing


def load(path: str | Path) -> Mission:
    """Read and validate a mission file (MissionError names the file and the bad key)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise MissionError(f"{p}: cannot read: {e.strerror or e}") from e
    return parse(text, source=str(p))


def parse(text: str, *, source: str = "<mission>") -> Mission:
    """Validate mission TOML text into a :class:`Mission`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise MissionError(f"{source}: invalid TOML: {e}") from e
    return from_dict(data)


def from_dict(data: dict[str, Any]) -> Mission:
    """Validate an already-decoded TOML document."""
    root = _At(data, "")
    root.unknown({"mission", "datum", "area", "vehicles", "agents", "dropout", "mesh",
                  "lost_link"})

    meta = root.get("mission") or _At({}, "mission")
    meta.unknown({"name", "description", "duration", "max_speed"})
    name = meta.get("name").string() if meta.get("name") else "mission"
    desc = meta.get("description").string() if meta.get("description") else ""
    duration = _opt_num(meta, "duration", 120.0, lo=0.0, lo_open=True)
    max_speed = _opt_num(meta, "max_speed", DEFAULT_MAX_SPEED, lo=0.0, hi=20.0, lo_open=True)

    datum = root.get("datum", required=True)
    datum.unknown({"lat", "lon"})
    lat = datum.get("lat", required=True).number(lo=-89.9, hi=89.9)
    lon = datum.get("lon", required=True).number(lo=-180.0, hi=180.0)
    frame = LocalFrame(lat, lon)

    area = _area(root.get("area", required=True))
    vehicles = _vehicles(root.get("vehicles", required=True), frame)
    _check_speeds(vehicles, max_speed)
    agent = _agent_params(root.get("agents") or _At({}, "agents"))
    # links may also name the default-layout agents a loopback adds (agent.layout)
    ids = {v.id for v in vehicles if v.role == "agent"} | {
        f"a{k}" for k in range(1, MAX_AGENTS + 1)
    }
    dropouts = tuple(
        link_spec(d.value, ids, d.path) for d in (root.get("dropout") or _At([], "dropout")).array()
    )
    prefix = "pfleet"
    mesh = root.get("mesh")
    if mesh is not None:
        mesh.unknown({"prefix"})
        if mesh.get("prefix") is not None:
            pv = mesh.get("prefix")
            prefix = pv.string()
            if not re.fullmatch(r"[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*", prefix):
                raise pv.fail(
                    f"expected key segments of [A-Za-z0-9_-] separated by /, got {prefix!r}"
                )
    return Mission(
        name=name,
        description=desc,
        duration=duration,
        datum=(lat, lon),
        area=area,
        vehicles=vehicles,
        agent=agent,
        dropouts=dropouts,
        prefix=prefix,
        max_speed=max_speed,
        lost_link=_lost_link(root.get("lost_link")),
    )


def _lost_link(t: _At | None) -> tuple[float, str]:
    """``[lost_link] after_s = 30.0, action = "station_keep" | "continue"``."""
    if t is None:
        return (30.0, "station_keep")
    t.unknown({"after_s", "action"})
    after = _opt_num(t, "after_s", 30.0, lo=0.0, lo_open=True)
    at = t.get("action")
    action = at.string(("station_keep", "continue")) if at is not None else "station_keep"
    return (after, action)


def _check_speeds(vehicles: tuple[Vehicle, ...], max_speed: float) -> None:
    """No plan faster than ``[mission] max_speed`` (the vehicles would refuse it)."""
    for v in vehicles:
        for i, step in enumerate(v.plan):
            fast = max(step.speeds, default=0.0)
            if fast > max_speed:
                raise MissionError(
                    f"vehicles.{v.id}.plan[{i}].speed: {fast:g} m/s is above "
                    f"mission.max_speed ({max_speed:g} m/s)")


def _area(t: _At) -> Area:
    t.unknown({"xmin", "ymin", "xmax", "ymax"})
    vals = {k: t.get(k, required=True).number() for k in ("xmin", "ymin", "xmax", "ymax")}
    if vals["xmax"] <= vals["xmin"]:
        raise MissionError(f"{t.key('xmax')}: expected number > xmin ({vals['xmin']:g})")
    if vals["ymax"] <= vals["ymin"]:
        raise MissionError(f"{t.key('ymax')}: expected number > ymin ({vals['ymin']:g})")
    if (vals["xmax"] - vals["xmin"]) * (vals["ymax"] - vals["ymin"]) > 4e6:
        raise t.fail("area larger than 4 km^2 (the Bayes grid has 1 m tiles)")
    return Area(**vals)


def point(t: _At, frame: LocalFrame) -> Point:
    """A position: ``[east, north]`` metres or ``{lat = .., lon = ..}`` degrees."""
    if isinstance(t.value, list):
        items = t.array()
        if len(items) != 2:
            raise t.fail(f"expected [east, north] (2 numbers), got {len(items)} entries")
        return (items[0].number(), items[1].number())
    if isinstance(t.value, dict):
        t.unknown({"lat", "lon"})
        la = t.get("lat", required=True).number(lo=-90.0, hi=90.0)
        lo = t.get("lon", required=True).number(lo=-180.0, hi=180.0)
        e, n = frame.to_local(la, lo)
        if math.hypot(e, n) > 50_000:
            raise t.fail(f"position is {math.hypot(e, n) / 1000:.0f} km from the datum (max 50 km)")
        return (float(e), float(n))
    raise t.fail(f"expected [east, north] or {{lat, lon}}, got {_kind(t.value)}")


def _vehicles(t: _At, frame: LocalFrame) -> tuple[Vehicle, ...]:
    table = t.table()
    if not table:
        raise t.fail("expected at least one agent and one target")
    out: list[Vehicle] = []
    sysids: dict[int, str] = {}
    for i, vid in enumerate(table):
        vt = _At(table[vid], t.key(vid))
        if not _ID_RE.match(vid):
            raise vt.fail("vehicle id must match [A-Za-z][A-Za-z0-9_-]{0,31}")
        vt.unknown({"role", "sysid", "start", "heading", "plan"})
        role = vt.get("role", required=True).string(ROLES)
        sv = vt.get("sysid")
        sysid = sv.integer(lo=1, hi=255) if sv is not None else i + 1
        if sysid in sysids:
            raise (sv or vt).fail(f"sysid {sysid} already used by {sysids[sysid]}")
        sysids[sysid] = vid
        start = point(vt.get("start", required=True), frame)
        heading = _opt_num(vt, "heading", 0.0, lo=-360.0, hi=360.0)
        pv = vt.get("plan")
        plan = _plan(pv, frame, start) if pv is not None else ()
        out.append(Vehicle(vid, role, sysid, start, heading, plan))
    roles = [v.role for v in out]
    if roles.count("target") != 1:
        raise t.fail(
            f'expected exactly one vehicle with role = "target", got {roles.count("target")}'
        )
    n_agents = roles.count("agent")
    if not 1 <= n_agents <= MAX_AGENTS:
        raise t.fail(f"expected 1 to {MAX_AGENTS} agents, got {n_agents}")
    return tuple(out)


def _speeds(t: _At, n: int) -> tuple[float, ...]:
    """``speed``: one number for all points, or an array of one per point."""
    if isinstance(t.value, list):
        items = t.array()
        if len(items) != n:
            raise t.fail(f"expected {n} speeds (one per point), got {len(items)}")
        return tuple(x.number(lo=0.0, hi=20.0, lo_open=True) for x in items)
    return (t.number(lo=0.0, hi=20.0, lo_open=True),) * n


def _plan(t: _At, frame: LocalFrame, start: Point) -> tuple[PlanStep, ...]:
    steps: list[PlanStep] = []
    items = t.array()
    run = 0  # waypoints of the movement steps merged into one command (basestation.plan)
    for i, s in enumerate(items):
        step = _step(s, frame, last=i == len(items) - 1)
        run = 0 if step.kind == "station_keep" else run + waypoint_count(step)
        if run > MAX_WAYPOINTS:
            raise s.fail(f"the movement steps up to here unroll into {run} waypoints, "
                         f"more than one waypoints command holds ({MAX_WAYPOINTS})")
        steps.append(step)
    return tuple(steps)


def waypoint_count(step: PlanStep) -> int:
    """How many waypoints a movement step unrolls into (``basestation.plan.step_waypoints``)."""
    if step.kind == "back_and_forth":
        return 1 + 2 * step.repeat
    if step.kind == "loop":
        return 1 + len(step.points) * step.repeat
    if step.kind == "orbit":
        return 1 + step.segments * step.repeat
    return len(step.points)


_COMMON = {"type", "accept_radius"}
_STEP_KEYS = {
    "goto": {"at", "speed"},
    "waypoints": {"points", "speed"},
    "back_and_forth": {"a", "b", "speed", "repeat"},
    "loop": {"points", "speed", "repeat"},
    "orbit": {"centre", "radius", "speed", "repeat", "segments", "clockwise", "start_deg"},
    "station_keep": {"at", "radius", "duration"},
}


def _step(s: _At, frame: LocalFrame, *, last: bool) -> PlanStep:
    kind = s.get("type", required=True).string(STEP_KINDS)
    s.unknown(_COMMON | _STEP_KEYS[kind])
    acc = _opt_num(s, "accept_radius", 2.0, lo=0.1, hi=100.0)
    rep_t = s.get("repeat")
    repeat = rep_t.integer(lo=1, hi=10_000) if rep_t is not None else 1
    if kind == "goto":
        at = point(s.get("at", required=True), frame)
        return PlanStep(kind, (at,), _speeds(s.get("speed", required=True), 1), accept_radius=acc)
    if kind in ("waypoints", "loop"):
        pts = tuple(
            point(p, frame)
            for p in s.get("points", required=True).array(min_len=1 if kind == "waypoints" else 2)
        )
        return PlanStep(
            kind,
            pts,
            _speeds(s.get("speed", required=True), len(pts)),
            repeat=repeat,
            accept_radius=acc,
        )
    if kind == "back_and_forth":
        a = point(s.get("a", required=True), frame)
        b = point(s.get("b", required=True), frame)
        if math.dist(a, b) < 2 * acc:
            raise s.fail(f"a and b are {math.dist(a, b):.2g} m apart, less than 2 x accept_radius")
        return PlanStep(
            kind,
            (a, b),
            _speeds(s.get("speed", required=True), 2),
            repeat=repeat,
            accept_radius=acc,
        )
    if kind == "orbit":
        c = point(s.get("centre", required=True), frame)
        r = s.get("radius", required=True).number(lo=1.0, hi=5000.0)
        seg_t = s.get("segments")
        seg = seg_t.integer(lo=3, hi=360) if seg_t is not None else 16
        cw_t = s.get("clockwise")
        cw = cw_t.boolean() if cw_t is not None else False
        start_deg = _opt_num(s, "start_deg", 0.0, lo=-360.0, hi=360.0)
        return PlanStep(
            kind,
            (),
            _speeds(s.get("speed", required=True), 1),
            repeat=repeat,
            centre=c,
            radius=r,
            segments=seg,
            clockwise=cw,
            start_deg=start_deg,
            accept_radius=acc,
        )
    # station_keep
    at_t = s.get("at")
    pts = (point(at_t, frame),) if at_t is not None else ()
    radius = _opt_num(s, "radius", 3.0, lo=0.5, hi=500.0)
    dur_t = s.get("duration")
    duration = dur_t.number(lo=0.0, lo_open=True) if dur_t is not None else None
    if duration is None and not last:
        raise s.fail("station_keep without duration holds forever: only allowed as the last step")
    return PlanStep(kind, pts, (), radius=radius, duration=duration, accept_radius=acc)


def _agent_params(t: _At) -> AgentParams:
    t.unknown(set(AGENT_KEYS) | {"filters"})
    step_hz = _opt_num(t, "step_hz", 10.0, lo=0.1, hi=100.0)
    sub_t = t.get("subset_size")
    a = AgentParams(
        filters=(),
        step_hz=step_hz,
        gossip_hz=_opt_num(t, "gossip_hz", 2.0, lo=0.01, hi=50.0),
        subset_size=sub_t.integer(lo=1, hi=100_000) if sub_t is not None else DEFAULT_SUBSET,
        sigma_deg=_opt_num(t, "sigma_deg", DEFAULT_SIGMA_DEG, lo=0.0, hi=90.0, lo_open=True),
        bearing_hz=_opt_num(t, "bearing_hz", step_hz, lo=0.1, hi=100.0),
        state_hz=_opt_num(t, "state_hz", 5.0, lo=0.1, hi=100.0),
        health_hz=_opt_num(t, "health_hz", 1.0, lo=0.01, hi=10.0),
        starved_after_s=_opt_num(t, "starved_after_s", 2.0, lo=0.0, lo_open=True),
        neighbours=(nb_t.integer(lo=1, hi=MAX_AGENTS - 1) if (nb_t := t.get("neighbours"))
                    is not None else None),
    )
    ft = t.get("filters")
    if ft is None:
        filters = tuple(FilterSpec(k, k) for k in ("pf", "pf-spread", "bayes"))
    else:
        filters = tuple(_filter(f) for f in ft.array(min_len=1))
    names = [f.name for f in filters]
    for i, n in enumerate(names):
        if names.index(n) != i:
            raise MissionError(f"agents.filters[{i}].name: duplicate filter name {n!r}")
    a = replace(a, filters=filters)
    paths = ft.array() if ft is not None else [None] * len(filters)
    for f, ft_i in zip(filters, paths, strict=True):
        _check_estimator(a, f, ft_i)
    return a


def _filter(f: _At) -> FilterSpec:
    f.unknown({"name", "kind", "params", "gossip_hz", "subset_size"})
    kind = f.get("kind", required=True).string(FILTER_KINDS)
    nt = f.get("name")
    name = nt.string() if nt is not None else kind
    if not re.fullmatch(r"[A-Za-z0-9_-]{1,32}", name):
        raise (nt or f).fail(f"filter name must match [A-Za-z0-9_-]{{1,32}}, got {name!r}")
    gt, st = f.get("gossip_hz"), f.get("subset_size")
    gossip = gt.number(lo=0.01, hi=50.0) if gt is not None else None
    subset = st.integer(lo=1, hi=100_000) if st is not None else None
    pt = f.get("params")
    params: dict[str, Any] = {}
    if pt is not None:
        for k, v in pt.table().items():
            vt = _At(v, pt.key(k))
            if isinstance(v, bool | str):
                params[k] = v
            else:
                params[k] = vt.integer() if isinstance(v, int) else vt.number()
    return FilterSpec(name, kind, params, gossip, subset)


def estimator_params(agent: AgentParams, f: FilterSpec) -> dict[str, Any]:
    """What :func:`agent.estimators.make_estimator` gets for filter ``f``.

    ``num_particles`` and the subset size (``f.subset_size``, else ``agents.subset_size``)
    become the factory's ``M`` and ``M_j``; ``sigma_deg`` defaults to ``agents.sigma_deg``
    and ``dt`` to ``1 / agents.step_hz``; every other key of ``params`` is an estimator
    parameter (``agent/estimators/factory.py``) passed as is.
    """
    p: dict[str, Any] = {"sigma_deg": agent.sigma_deg, "dt": 1.0 / agent.step_hz}
    p.update({k: v for k, v in f.params.items() if k != "num_particles"})
    if f.kind != "bayes":
        p["M"] = f.params.get("num_particles", DEFAULT_PARTICLES)
        p["M_j"] = f.subset_size if f.subset_size is not None else agent.subset_size
    return p


def consensus_neighbours(m: Mission, agent_id: str) -> tuple[str, ...]:
    """The agents whose consensus ``agent_id`` fuses, nearest first by start position
    (ties by id): every other agent, or its ``agents.neighbours`` nearest if set.

    The paper's agents exchange with their neighbours on a communication graph (Sec.
    II); the mission fixes that graph, so every agent (and a replay) derives the same
    one from the same document. Unset (the default) it is the full mesh of the paper's
    experiments. Set, it is directed (an agent listens to its nearest, which bounds what
    it receives and fuses whatever the fleet's size; on a line, as in the default
    layout, it is symmetric) and does not follow the vehicles' motion. It costs the
    agents far from the others accuracy (docs/missions.md "Consensus neighbours").
    """
    me = m.vehicle(agent_id)
    others = [v for v in m.agents if v.id != agent_id]
    others.sort(key=lambda v: (math.hypot(v.start[0] - me.start[0], v.start[1] - me.start[1]),
                               v.id))
    return tuple(v.id for v in others[:m.agent.neighbours])  # [:None]: all


def gossip_hz(agent: AgentParams, f: FilterSpec) -> float:
    """The gossip rate of filter ``f`` (its own ``gossip_hz``, else ``agents.gossip_hz``)."""
    return f.gossip_hz if f.gossip_hz is not None else agent.gossip_hz


def _check_estimator(agent: AgentParams, f: FilterSpec, at: _At | None) -> None:
    """Validate ``f`` through the estimator factory; errors name the mission key path."""
    from agent.estimators.factory import EstimatorConfigError, defaults, resolve_params

    where = at.path if at is not None else f"agents.filters[{f.name}]"
    params = f"{where}.params"
    valid = (set(defaults(f.kind)) - {"M", "M_j"}) | (
        {"num_particles"} if f.kind != "bayes" else set())
    for k in f.params:
        if k in ("M", "M_j"):
            own = "num_particles" if k == "M" else "subset_size (beside params)"
            raise MissionError(f"{params}.{k}: unknown key (use {own})")
        if k not in valid:
            raise MissionError(f"{params}.{k}: unknown key (valid: {', '.join(sorted(valid))})")
    ep = estimator_params(agent, f)
    try:
        resolved = resolve_params(f.kind, ep)
    except EstimatorConfigError as e:
        key, _, rest = str(e).partition(":")
        if key in f.params:
            raise MissionError(f"{params}.{key}:{rest}") from None
        if key == "M":
            raise MissionError(f"{params}.num_particles:{rest}") from None
        raise MissionError(f"{where}: {e}") from None
    if f.kind != "bayes" and resolved["M_j"] > resolved["M"]:
        raise MissionError(f"{where}.subset_size: expected <= num_particles "
                           f"({resolved['M']}), got {resolved['M_j']}")


def link_spec(data: Any, agent_ids: set[str] | None, path: str) -> LinkSpec:
    """A dropout-schedule entry: a link spec (:func:`protocol.linkspec.parse_link_spec`)
    with the mission's rules on top: ``model`` defaults to ``dropout``, ``start`` and
    ``duration`` are required, and :func:`parse_links` holds for ``links``."""
    t = _At(data, path)
    table = t.table()
    t.get("start", required=True)
    t.get("duration", required=True)
    try:
        spec = parse_link_spec({"model": "dropout", **table}, path)
    except LinkSpecError as e:
        raise MissionError(str(e)) from None
    parse_links(spec.links, agent_ids, t.key("links"))
    return spec


def parse_links(items: Any, agent_ids: set[str] | None, path: str) -> tuple[str, ...]:
    """Directed links ``"a1>a2"`` (or ``"*"``, standing alone) between agents of the mission
    (``agent_ids``; ``None`` skips that check); see :func:`protocol.linkspec.parse_links`."""
    try:
        links = _parse_links(items, path)
    except LinkSpecError as e:
        raise MissionError(str(e)) from None
    if agent_ids is not None:
        for i, link in enumerate(links):
            for p in link.split(">") if link != "*" else ():
                if p not in agent_ids:
                    raise MissionError(f"{path}[{i}]: {p!r} is not an agent of this mission")
    if "*" in links and len(links) > 1:
        raise MissionError(f'{path}: "*" already means every link; list nothing else')
    return links


# ---------------------------------------------------------------------------- document


def _filter_doc(f: FilterSpec) -> dict[str, Any]:
    d: dict[str, Any] = {"name": f.name, "kind": f.kind, "params": dict(f.params)}
    if f.gossip_hz is not None:
        d["gossip_hz"] = f.gossip_hz
    if f.subset_size is not None:
        d["subset_size"] = f.subset_size
    return d


def _step_doc(s: PlanStep) -> dict[str, Any]:
    d: dict[str, Any] = {"type": s.kind, "accept_radius": s.accept_radius}
    pts = [list(p) for p in s.points]
    if s.kind == "goto":
        d |= {"at": pts[0], "speed": s.speeds[0]}
    elif s.kind in ("waypoints", "loop"):
        d |= {"points": pts, "speed": list(s.speeds)}
        if s.kind == "loop":
            d["repeat"] = s.repeat
    elif s.kind == "back_and_forth":
        d |= {"a": pts[0], "b": pts[1], "speed": list(s.speeds), "repeat": s.repeat}
    elif s.kind == "orbit":
        assert s.centre is not None
        d |= {"centre": list(s.centre), "radius": s.radius, "speed": s.speeds[0],
              "repeat": s.repeat, "segments": s.segments, "clockwise": s.clockwise,
              "start_deg": s.start_deg}
    else:  # station_keep
        if pts:
            d["at"] = pts[0]
        d["radius"] = s.radius
        if s.duration is not None:
            d["duration"] = s.duration
    return d


def to_document(m: Mission) -> dict[str, Any]:
    """The mission as a TOML-shaped plain dict (parses back to an equal Mission)."""
    a = m.agent
    return {
        "mission": {"name": m.name, "description": m.description, "duration": m.duration,
                    "max_speed": m.max_speed},
        "datum": {"lat": m.datum[0], "lon": m.datum[1]},
        "area": {"xmin": m.area.xmin, "ymin": m.area.ymin, "xmax": m.area.xmax,
                 "ymax": m.area.ymax},
        "mesh": {"prefix": m.prefix},
        "lost_link": {"after_s": m.lost_link[0], "action": m.lost_link[1]},
        "agents": {
            "step_hz": a.step_hz, "gossip_hz": a.gossip_hz, "subset_size": a.subset_size,
            "sigma_deg": a.sigma_deg, "bearing_hz": a.bearing_hz, "state_hz": a.state_hz,
            "health_hz": a.health_hz, "starved_after_s": a.starved_after_s,
            **({} if a.neighbours is None else {"neighbours": a.neighbours}),
            "filters": [_filter_doc(f) for f in a.filters],
        },
        "vehicles": {
            v.id: {"role": v.role, "sysid": v.sysid, "start": list(v.start),
                   "heading": v.heading_deg, "plan": [_step_doc(s) for s in v.plan]}
            for v in m.vehicles
        },
        "dropout": [d.to_dict() for d in m.dropouts],
    }
