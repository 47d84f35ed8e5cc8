"""The pfleet message types: frozen dataclasses, valid by construction.

Every message validates and normalises its fields in ``__post_init__`` and raises
:class:`~protocol.errors.MessageError` if anything is wrong, so a message object
that exists is a valid one, whether built in code or decoded from the wire.
Arrays become read-only numpy arrays; dicts are plain-type copies (treat as read-only).

Frames and units are those of :mod:`agent.geo`: positions east/north metres in the
mission frame, bearings global math angles (rad, CCW from east), headings compass
(rad, CW from north), hull-relative bearings rad CW from the bow; times are float
seconds on the sender's clock (Unix epoch live, simulation clock in sim/replay).
The field-by-field wire description is ``protocol/README.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from . import _check as c
from .errors import MessageError
from .limits import MAX_BEARINGS, MAX_GRID_TILES, MAX_PARTICLES, MAX_TILES, MAX_WAYPOINTS
from .linkspec import validate_link_spec

#: Roles a process announces (vehicle state, health, liveliness).
ROLES = ("agent", "target", "base", "tool")
#: VehicleCommand kinds.
COMMAND_KINDS = ("goto", "station_keep", "waypoints", "stop", "mode", "arm")
#: LinkCommand actions: apply a spec, or clear all rules on the spec's links.
LINK_ACTIONS = ("apply", "clear")


#: Largest certificate (DER) a signed message may carry, bytes.
MAX_CERT_BYTES = 4096


def _bulk(dtype: str) -> Any:
    """Field marker: a bulk array sent as typed little-endian binary."""
    return field(metadata={"bulk": dtype})


class Message:
    """Base of all message types: type name, array-aware equality, setter for coercion."""

    TYPE: ClassVar[str] = ""

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
                    return False
                if a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False, kw_only=True)
class SignedCommand(Message):
    """Base of the commands (Mission, VehicleCommand, LinkCommand): their signature fields.

    Keyword-only, so they follow each command's own fields; all empty/zero = unsigned
    (schema v2, protocol/README.md "Signed commands"; made by protocol/auth.py).
    """

    # signed commands (schema v2; all empty/zero = unsigned): protocol/README.md
    issuer: str = ""  # id of the issuing identity (its certificate's CN)
    issued: float = 0.0  # issue time, Unix s on the issuer's clock
    seq: int = 0  # per-issuer sequence, strictly increasing across restarts
    expires: float = 0.0  # not valid after this Unix time
    cert: bytes = b""  # the issuer's certificate (DER), issued by the fleet CA
    sig: bytes = b""  # Ed25519 signature (protocol/auth.py)


def _check_auth(m: Any) -> None:
    """The authentication fields of a command (protocol/README.md, "Signed commands")."""
    m._set("issuer", "" if m.issuer == "" else c.ident("issuer", m.issuer))
    m._set("issued", c.real("issued", m.issued))
    m._set("seq", c.integer("seq", m.seq, 0, 2**63 - 1))
    m._set("expires", c.real("expires", m.expires))
    m._set("cert", c.blob("cert", m.cert, MAX_CERT_BYTES))
    m._set("sig", c.blob("sig", m.sig, 64))


@dataclass(frozen=True, eq=False)
class VehicleState(Message):
    """A vehicle's own state (from its autopilot); the target's is the ground truth."""

    TYPE: ClassVar[str] = "vehicle_state"
    vehicle: str
    role: str
    time: float
    east: float
    north: float
    lat: float  # degrees WGS-84
    lon: float  # degrees WGS-84
    heading: float  # compass, rad CW from north
    vel_east: float = 0.0  # m/s
    vel_north: float = 0.0  # m/s
    fix: int = 0  # GPS fix type as MAVLink GPS_FIX_TYPE (0 none, 3 3D, ...)
    stale: bool = False  # autopilot data older than the node's freshness limit
    mode: str = ""  # autopilot flight mode name, e.g. "GUIDED" ("" = unknown)
    armed: bool = False
    #: autopilot reboots the node has seen since it started (its clock went back); the
    #: base station re-sends the mission and the current command when it grows
    autopilot_reboots: int = 0

    def __post_init__(self) -> None:
        self._set("vehicle", c.ident("vehicle", self.vehicle))
        self._set("role", c.choice("role", self.role, ROLES))
        for n in ("time", "east", "north", "heading", "vel_east", "vel_north"):
            self._set(n, c.real(n, getattr(self, n)))
        self._set("lat", c.real("lat", self.lat, -90.0, 90.0))
        self._set("lon", c.real("lon", self.lon, -180.0, 180.0))
        self._set("fix", c.integer("fix", self.fix, 0, 255))
        self._set("stale", c.boolean("stale", self.stale))
        self._set("mode", c.text("mode", self.mode, 32))
        self._set("armed", c.boolean("armed", self.armed))
        self._set("autopilot_reboots", c.integer("autopilot_reboots", self.autopilot_reboots,
                                                 0, 2**31 - 1))


@dataclass(frozen=True, eq=False)
class Bearing(Message):
    """One DoA measurement of an agent, as a global bearing from the agent's position."""

    TYPE: ClassVar[str] = "bearing"
    agent: str
    time: float
    bearing: float  # global math angle, rad CCW from east
    sigma: float  # measurement std, rad (> 0)
    agent_east: float
    agent_north: float
    relative: float | None = None  # hull-relative, rad CW from the bow (if measured so)
    heading: float | None = None  # compass heading used to make it global, rad

    def __post_init__(self) -> None:
        self._set("agent", c.ident("agent", self.agent))
        for n in ("time", "bearing", "agent_east", "agent_north"):
            self._set(n, c.real(n, getattr(self, n)))
        self._set("sigma", c.real("sigma", self.sigma, lo=1e-9))
        self._set("relative", c.opt_real("relative", self.relative))
        self._set("heading", c.opt_real("heading", self.heading))


@dataclass(frozen=True, eq=False)
class ParticleSubset(Message):
    """A particle filter's gossip: M_j particles drawn uniformly from its M.

    ``pf-fused`` sends no particles but the bearings it applied (optional fields
    ``bearing_seq`` / ``bearings``, absent from the wire when None; protocol/README.md).
    """

    TYPE: ClassVar[str] = "particle_subset"
    sender: str
    filter: str  # the sender's filter name (config name, also in the key)
    time: float
    particles: np.ndarray = _bulk("<f4")  # (M_j, 2) float32 east/north
    total: int  # M, the sender's particle count (receiver weights M / M_j)
    #: (N,) uint32: the sender's number of each bearing (0, 1, ... in the order applied)
    bearing_seq: np.ndarray | None = field(default=None, metadata={"bulk": "<u4"})
    #: (N, 5) float32: age (s before ``time``), east, north (m), bearing, sigma (rad)
    bearings: np.ndarray | None = field(default=None, metadata={"bulk": "<f4"})

    def __post_init__(self) -> None:
        self._set("sender", c.ident("sender", self.sender))
        self._set("filter", c.ident("filter", self.filter))
        self._set("time", c.real("time", self.time))
        has_b = self.bearings is not None or self.bearing_seq is not None
        p = c.bulk_array("particles", self.particles, "<f4", (None, 2), MAX_PARTICLES,
                         0 if has_b else 1)
        self._set("particles", p)
        self._set("total", c.integer("total", self.total, lo=p.shape[0]))
        if has_b:
            if self.bearings is None or self.bearing_seq is None:
                raise MessageError("bearing_seq and bearings: both or neither")
            seq = c.bulk_array("bearing_seq", self.bearing_seq, "<u4", (None,), MAX_BEARINGS)
            b = c.bulk_array("bearings", self.bearings, "<f4", (None, 5), MAX_BEARINGS)
            if seq.shape[0] != b.shape[0]:
                raise MessageError(f"bearing_seq {seq.shape} and bearings {b.shape} differ")
            if seq.size and np.unique(seq).size != seq.size:
                raise MessageError("bearing_seq: duplicate")
            if b.size and (float(b[:, 0].min()) < 0.0 or float(b[:, 4].min()) <= 0.0):
                raise MessageError("bearings: age must be >= 0 and sigma > 0")
            self._set("bearing_seq", seq)
            self._set("bearings", b)


@dataclass(frozen=True, eq=False)
class TileMessage(Message):
    """A Bayes filter's gossip: probabilities of listed tiles of a hex grid.

    Tile index = row * cols + col on the grid ``shape = (rows, cols)``; how (row, col)
    maps to a hex centre is the Bayes filter's layout (see agent/estimators) anchored
    at ``origin`` with ``tile_side`` metres. Unlisted tiles have ``default_prob``.
    """

    TYPE: ClassVar[str] = "tiles"
    sender: str
    filter: str
    time: float
    origin: tuple[float, float]  # east/north metres of tile (0, 0)'s reference point
    tile_side: float  # metres (> 0)
    shape: tuple[int, int]  # (rows, cols)
    indices: np.ndarray = _bulk("<u4")  # (K,) uint32, unique, < rows * cols
    probs: np.ndarray = _bulk("<f4")  # (K,) float32, finite, >= 0
    default_prob: float = 0.0  # probability of every tile not listed

    def __post_init__(self) -> None:
        self._set("sender", c.ident("sender", self.sender))
        self._set("filter", c.ident("filter", self.filter))
        self._set("time", c.real("time", self.time))
        o = self.origin
        if not isinstance(o, (list, tuple, np.ndarray)) or len(o) != 2:
            raise MessageError("origin: expected [east, north]")
        self._set("origin", (c.real("origin[0]", o[0]), c.real("origin[1]", o[1])))
        self._set("tile_side", c.real("tile_side", self.tile_side, lo=1e-6))
        s = self.shape
        if not isinstance(s, (list, tuple)) or len(s) != 2:
            raise MessageError("shape: expected [rows, cols]")
        rows, cols = c.integer("shape[0]", s[0], 1), c.integer("shape[1]", s[1], 1)
        if rows * cols > MAX_GRID_TILES:
            raise MessageError(f"shape: grid of {rows * cols} tiles > {MAX_GRID_TILES}")
        self._set("shape", (rows, cols))
        idx = c.bulk_array("indices", self.indices, "<u4", (None,), MAX_TILES)
        pr = c.bulk_array("probs", self.probs, "<f4", (None,), MAX_TILES)
        if idx.shape != pr.shape:
            raise MessageError(f"indices {idx.shape} and probs {pr.shape} differ in length")
        if idx.size and int(idx.max()) >= rows * cols:
            raise MessageError("indices: tile index outside the grid")
        if idx.size > 1 and not bool((idx[1:] > idx[:-1]).all()):  # ours are sorted: O(n)
            srt = np.sort(idx)  # any order is valid; only duplicates are not
            if bool((srt[1:] == srt[:-1]).any()):
                raise MessageError("indices: duplicate tile index")
        if pr.size and float(pr.min()) < 0.0:
            raise MessageError("probs: negative probability")
        self._set("indices", idx)
        self._set("probs", pr)
        self._set("default_prob", c.real("default_prob", self.default_prob, lo=0.0))


@dataclass(frozen=True, eq=False)
class Estimate(Message):
    """What one filter of one agent estimates (mirrors agent.estimators.api.Estimate)."""

    TYPE: ClassVar[str] = "estimate"
    agent: str
    filter: str
    time: float
    mean: np.ndarray  # (2,) float64 east/north
    cov: np.ndarray  # (2, 2) float64
    tiled_mean: np.ndarray  # (2,) float64, the paper's tiled estimate
    lambda_max: float | None = None  # at the last consensus received, None if none yet
    spread_scale: float = 0.0  # spreading scale at the last predict (0 if none)
    dropout: bool = False  # filter in dropout mode

    def __post_init__(self) -> None:
        self._set("agent", c.ident("agent", self.agent))
        self._set("filter", c.ident("filter", self.filter))
        self._set("time", c.real("time", self.time))
        self._set("mean", c.small_vector("mean", self.mean, (2,)))
        self._set("cov", c.small_vector("cov", self.cov, (2, 2)))
        self._set("tiled_mean", c.small_vector("tiled_mean", self.tiled_mean, (2,)))
        self._set("lambda_max", c.opt_real("lambda_max", self.lambda_max))
        self._set("spread_scale", c.real("spread_scale", self.spread_scale))
        self._set("dropout", c.boolean("dropout", self.dropout))

    @classmethod
    def from_estimator(cls, agent: str, filter: str, time: float, est: Any) -> Estimate:
        """Wrap an ``agent.estimators.api.Estimate`` (duck-typed) for the wire."""
        return cls(agent, filter, time, est.mean, est.cov, est.tiled_mean,
                   est.lambda_max, est.spread_scale, est.dropout)


@dataclass(frozen=True, eq=False)
class Mission(SignedCommand):
    """A mission document (the parsed mission TOML as plain types) and its identity."""

    TYPE: ClassVar[str] = "mission"
    mission_id: str
    version: int
    document: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._set("mission_id", c.ident("mission_id", self.mission_id))
        self._set("version", c.integer("version", self.version, lo=0))
        self._set("document", c.plain_dict("document", self.document))
        _check_auth(self)


def _check_command_params(kind: str, p: dict) -> None:
    """Per-kind required params of a VehicleCommand (extra params are allowed)."""

    def pos(prefix: str, d: dict) -> None:
        if "east" in d or "north" in d:
            c.real(f"{prefix}.east", d.get("east"))
            c.real(f"{prefix}.north", d.get("north"))
        elif "lat" in d or "lon" in d:
            c.real(f"{prefix}.lat", d.get("lat"), -90.0, 90.0)
            c.real(f"{prefix}.lon", d.get("lon"), -180.0, 180.0)
        elif kind == "goto":
            raise MessageError("params: goto needs east/north or lat/lon")

    if "speed" in p:
        c.real("params.speed", p["speed"], lo=0.0)
    if kind in ("goto", "station_keep"):
        pos("params", p)
        if "radius" in p:
            c.real("params.radius", p["radius"], lo=0.0)
    elif kind == "waypoints":
        pts = p.get("points")
        if not isinstance(pts, list) or not 1 <= len(pts) <= MAX_WAYPOINTS:
            raise MessageError("params.points: expected a non-empty list of [x, y]")
        for i, q in enumerate(pts):
            c.small_vector(f"params.points[{i}]", q, (2,))
        c.choice("params.frame", p.get("frame", "local"), ("local", "global"))
        if "loop" in p:
            c.boolean("params.loop", p["loop"])
    elif kind == "mode":
        c.text("params.mode", p.get("mode"), 64)
    elif kind == "arm":
        c.boolean("params.arm", p.get("arm"))


@dataclass(frozen=True, eq=False)
class VehicleCommand(SignedCommand):
    """A command to one vehicle, relayed to its autopilot and acknowledged (CommandAck).

    params by kind: goto ``{east, north}`` or ``{lat, lon}`` [+ ``speed``];
    station_keep [``east, north`` | ``lat, lon``] [+ ``radius``] (default: where it is);
    waypoints ``{points: [[x, y], ...], frame: "local"|"global", loop?, speed?}``
    (global points are [lat, lon]); stop ``{}``; mode ``{mode: str}``; arm ``{arm: bool}``.
    """

    TYPE: ClassVar[str] = "vehicle_command"
    command_id: str
    target: str  # vehicle id
    kind: str
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._set("command_id", c.ident("command_id", self.command_id))
        self._set("target", c.ident("target", self.target))
        self._set("kind", c.choice("kind", self.kind, COMMAND_KINDS))
        self._set("params", c.plain_dict("params", self.params))
        _check_command_params(self.kind, self.params)
        _check_auth(self)


@dataclass(frozen=True, eq=False)
class LinkCommand(SignedCommand):
    """Set (``apply``) or remove (``clear``) link-loss emulation on directed links.

    ``spec`` is the link spec of docs/conventions.md, normalised by
    :func:`protocol.linkspec.validate_link_spec`; for ``clear`` only ``links`` matters
    (``model`` may be omitted and is then set to ``"dropout"``).
    """

    TYPE: ClassVar[str] = "link_command"
    command_id: str
    spec: dict
    action: str = "apply"

    def __post_init__(self) -> None:
        self._set("command_id", c.ident("command_id", self.command_id))
        self._set("action", c.choice("action", self.action, LINK_ACTIONS))
        spec = self.spec
        if self.action == "clear" and isinstance(spec, dict) and "model" not in spec:
            spec = {**spec, "model": "dropout"}
        self._set("spec", validate_link_spec(spec))
        _check_auth(self)


@dataclass(frozen=True, eq=False)
class CommandAck(Message):
    """Acknowledgement of a VehicleCommand, LinkCommand or Mission by the process that got it."""

    TYPE: ClassVar[str] = "command_ack"
    command_id: str
    sender: str  # who acknowledges
    ok: bool
    detail: str = ""
    # schema v2: why a command was refused (protocol/README.md), and the ack's signature
    reason: str = ""  # "" (accepted or not a security refusal) or a refusal code
    time: float = 0.0  # when acknowledged, Unix s on the sender's clock
    cert: bytes = b""  # the acknowledging vehicle's certificate (DER)
    sig: bytes = b""  # Ed25519 signature (protocol/auth.py)

    def __post_init__(self) -> None:
        self._set("command_id", c.ident("command_id", self.command_id))
        self._set("sender", c.ident("sender", self.sender))
        self._set("ok", c.boolean("ok", self.ok))
        self._set("detail", c.text("detail", self.detail))
        self._set("reason", c.text("reason", self.reason, 32))
        self._set("time", c.real("time", self.time))
        self._set("cert", c.blob("cert", self.cert, MAX_CERT_BYTES))
        self._set("sig", c.blob("sig", self.sig, 64))


@dataclass(frozen=True, eq=False)
class Health(Message):
    """Periodic health of one process."""

    TYPE: ClassVar[str] = "health"
    process: str
    role: str
    time: float
    counters: dict = field(default_factory=dict)  # str -> int >= 0, e.g. "rx.particles"
    step_overruns: int = 0
    mavlink_age: float | None = None  # s since the last autopilot message; None = no link
    filters: dict = field(default_factory=dict)  # filter name -> plain dict of its state
    sensor: dict = field(default_factory=dict)  # real DoA sensor: kind, link, latency
    peers: dict = field(default_factory=dict)  # peer id -> plain dict (protocol/peers.py)
    insecure: bool = False  # schema v2: running without authentication (bench mode)
    mission: dict = field(default_factory=dict)  # applied mission {name, id, version}; {} none
    status: dict = field(default_factory=dict)  # subsystem -> why it is degraded (text)

    def __post_init__(self) -> None:
        self._set("process", c.ident("process", self.process))
        self._set("role", c.choice("role", self.role, ROLES))
        self._set("time", c.real("time", self.time))
        self._set("counters", c.counters("counters", self.counters))
        self._set("step_overruns", c.integer("step_overruns", self.step_overruns, lo=0))
        self._set("mavlink_age", c.opt_real("mavlink_age", self.mavlink_age, lo=0.0))
        for name in ("filters", "peers"):  # id -> plain map
            d = c.plain_dict(name, getattr(self, name))
            for k, v in d.items():
                c.ident(f"{name} key", k)
                if not isinstance(v, dict):
                    raise MessageError(f"{name}.{k}: expected a map")
            self._set(name, d)
        self._set("sensor", c.plain_dict("sensor", self.sensor))
        self._set("insecure", c.boolean("insecure", self.insecure))
        self._set("mission", c.plain_dict("mission", self.mission))
        st = c.plain_dict("status", self.status)
        if len(st) > 32:
            raise MessageError("status: at most 32 entries")
        self._set("status", {c.ident("status key", k): c.text(f"status.{k}", v, 500)
                             for k, v in st.items()})


#: wire type name -> class
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls
    for cls in (VehicleState, Bearing, ParticleSubset, TileMessage, Estimate, Mission,
                VehicleCommand, LinkCommand, CommandAck, Health)
}
