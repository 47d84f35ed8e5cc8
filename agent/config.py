"""The vehicle config: who this process is and how it reaches its vehicle and the mesh.

It holds only the vehicle: id and role, the autopilot link, the Zenoh identity and
endpoints, the mesh prefix, the fleet identity (``[security]``), the DoA sensor driver,
the run directory, the seed and where the last accepted mission is cached. Everything
a fleet shares (datum, area, filters and their parameters, rates, subset size, sigma,
link rules) arrives in the Mission (:mod:`agent.mission`; applied by :mod:`agent.applied`).

``load_config(path)`` reads a file with :mod:`tomllib`; ``parse_config(data, base_dir)``
validates an already-parsed mapping. Every error is a :class:`ConfigError` whose
message starts with the dotted key at fault, e.g.
``mavlink.stale_after_s: expected number > 0, got -3``. Unknown keys are errors too
(a typo must not silently become a default). Keys of the old combined form that now
belong to the mission (``[datum]``, ``[filters.*]``, ``step_rate_hz``, ...) are
accepted, ignored and listed in :attr:`AgentConfig.deprecations`; so is the old
``[fleet] prefix`` spelling of ``[mesh] prefix``. Relative paths are resolved
against ``base_dir`` (the config file's directory). ``docs/agent.md`` lists every
key with its default; ``agent/examples/`` has complete files.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

ROLES = ("agent", "target")
ZENOH_MODES = ("peer", "client", "router")
SENSOR_KINDS = ("simulated", "driver", "krakensdr", "net", "none")
#: sensor kinds whose bearings a driver gives the shell (the core takes them as they come)
DRIVER_SENSOR_KINDS = ("driver", "krakensdr", "net")
#: ids and prefix segments become Zenoh key chunks (protocol/keys.py: <= 64)
_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_MISSING = object()
#: Keys of the old combined config that the mission sets now (accepted and ignored).
MOVED_TO_MISSION = {
    "step_rate_hz": "agents.step_hz", "gossip_rate_hz": "agents.gossip_hz",
    "subset_size": "agents.subset_size", "state_rate_hz": "agents.state_hz",
    "health_rate_hz": "agents.health_hz", "starved_after_s": "agents.starved_after_s",
    "datum": "[datum]", "area": "[area]", "filters": "[[agents.filters]]",
    "links": "[[dropout]] / pfleet dropout",
}
MOVED_SENSOR_KEYS = {"sigma_deg": "agents.sigma_deg", "rate_hz": "agents.bearing_hz"}


class ConfigError(ValueError):
    """A config problem; the message starts with the dotted key at fault."""


# --------------------------------------------------------------------------- schema
@dataclass(frozen=True)
class VehicleConfig:
    """``[vehicle]``: who this process is."""

    id: str
    role: str = "agent"


@dataclass(frozen=True)
class MavlinkConfig:
    """``[mavlink]``: the autopilot connection (pymavlink connection string)."""

    endpoint: str
    signing_key_file: Path | None = None
    stale_after_s: float = 2.0
    sysid: int | None = None  # the autopilot's system id; None = the first heard (bench)


@dataclass(frozen=True)
class ZenohConfig:
    """``[zenoh]``: either the fields, or a Zenoh JSON5 ``config_file`` used as is."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = True
    config_file: Path | None = None


@dataclass(frozen=True)
class SecurityConfig:
    """``[security]``: the fleet identity (docs/security.md). Secure unless ``insecure``.

    ``keys_dir`` holds ``ca.pem``, ``<id>.pem``, ``<id>.key`` and ``roster.json``
    (``pfleet keys``); ``state_dir`` keeps the replay memory across restarts
    (default: ``<run_dir>/../state``).
    """

    keys_dir: Path | None = None
    state_dir: Path | None = None
    insecure: bool = False


@dataclass(frozen=True)
class SensorConfig:
    """``[sensor]``: the DoA sensor (simulated from ground truth, a KrakenSDR, a network
    receiver, a driver class, or none).

    The bearing noise and rate of the simulated sensor are the mission's
    (``agents.sigma_deg``, ``agents.bearing_hz``); what is here is the hardware's
    (``sigma_deg``: the std of a real receiver's readings that carry none).
    """

    kind: str = "simulated"
    sigma_deg: float = 2.0
    bias_deg: float = 0.0
    seed: int | None = None
    relative: bool = False
    max_truth_age_s: float = 1.0
    driver: str | None = None
    driver_params: Mapping[str, Any] = field(default_factory=dict)
    real: Any = None  # agent.doa_config.RealSensorConfig for kind krakensdr / net

    @property
    def bias(self) -> float:
        """Bearing bias in radians."""
        return math.radians(self.bias_deg)


@dataclass(frozen=True)
class AgentConfig:
    """A validated vehicle config (agent or target)."""

    vehicle: VehicleConfig
    mavlink: MavlinkConfig
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    prefix: str = "pfleet"
    sensor: SensorConfig = field(default_factory=SensorConfig)
    run_dir: Path = Path("runs/latest")
    #: the last accepted mission (wire bytes); None: ``<run_dir>/../<id>.mission``
    mission_cache: Path | None = None
    seed: int = 0
    deprecations: tuple[str, ...] = field(default=(), compare=False)

    @property
    def is_agent(self) -> bool:
        return self.vehicle.role == "agent"

    @property
    def mission_cache_path(self) -> Path:
        """Where the last accepted mission is kept across restarts."""
        if self.mission_cache is not None:
            return self.mission_cache
        return Path(self.run_dir).parent / f"{self.vehicle.id}.mission"


# --------------------------------------------------------------------------- reader
def _describe(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return "a list"
    return repr(v)


class _Table:
    """Typed access to one TOML table that remembers which keys were read."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path}: expected a table, got {_describe(data)}")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise ConfigError(f"{self.where(key)}: required key missing")
        return default

    def has(self, key: str) -> bool:
        return key in self.data

    def _check(self, key: str, v: Any, ok: bool, what: str) -> Any:
        if not ok:
            raise ConfigError(f"{self.where(key)}: expected {what}, got {_describe(v)}")
        return v

    def int(
        self, key: str, default: Any = _MISSING, *, min: int | None = None, what: str = "int"
    ) -> Any:
        v = self.raw(key, default)
        if v is None and default is None:
            return None
        is_int = isinstance(v, int) and not isinstance(v, bool)
        return self._check(key, v, is_int and (min is None or v >= min), what)

    def float(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        check: Callable[[float], bool] | None = None,
        what: str = "number",
    ) -> Any:
        v = self.raw(key, default)
        if v is None and default is None:
            return None
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (check is None or check(float(v)))
        return float(self._check(key, v, ok, what))

    def str(
        self, key: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None
    ) -> Any:
        v = self.raw(key, default)
        if v is None and default is None:
            return None
        if choices is not None:
            return self._check(key, v, v in choices, "one of " + ", ".join(map(repr, choices)))
        return self._check(key, v, isinstance(v, str) and v != "", "a non-empty string")

    def name(self, key: str, default: Any = _MISSING) -> Any:
        v = self.raw(key, default)
        ok = isinstance(v, str) and bool(_NAME_RE.match(v))
        return self._check(key, v, ok, "a name of 1-64 letters, digits, '_' or '-'")

    def bool(self, key: str, default: Any = _MISSING) -> Any:
        v = self.raw(key, default)
        return self._check(key, v, isinstance(v, bool), "true or false")

    def strlist(self, key: str, default: Any = _MISSING) -> tuple[str, ...]:
        v = self.raw(key, default)
        ok = isinstance(v, list | tuple) and all(isinstance(s, str) and s for s in v)
        return tuple(self._check(key, v, ok, "a list of strings"))

    def table(self, key: str, default: Any = _MISSING) -> _Table:
        return _Table(self.raw(key, default), self.where(key))

    def path_(self, key: str, base: Path, default: Any = _MISSING) -> Path | None:
        v = self.str(key, default)
        if v is None:
            return None
        p = Path(v).expanduser()
        return p if p.is_absolute() else base / p

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(f"{self.where(unknown[0])}: unknown key")


def _positive(x: float) -> bool:
    return x > 0


_POS = {"check": _positive, "what": "number > 0"}

# --------------------------------------------------------------------------- sections
def _vehicle(t: _Table) -> VehicleConfig:
    v = VehicleConfig(t.name("id"), t.str("role", "agent", choices=ROLES))
    t.done()
    return v


def _mavlink(t: _Table, base: Path) -> MavlinkConfig:
    m = MavlinkConfig(
        endpoint=t.str("endpoint"),
        signing_key_file=t.path_("signing_key_file", base, None),
        stale_after_s=t.float("stale_after_s", 2.0, **_POS),
        sysid=_sysid(t),
    )
    t.done()
    return m


def _sysid(t: _Table) -> int | None:
    v = t.int("sysid", None, min=1, what="int in [1, 255]")
    if v is not None and v > 255:
        raise ConfigError(f"{t.where('sysid')}: expected int in [1, 255], got {v}")
    return v


def _zenoh(t: _Table, base: Path) -> ZenohConfig:
    config_file = t.path_("config_file", base, None)
    if config_file is not None:
        others = sorted(k for k in ("mode", "connect", "multicast_scouting") if t.has(k))
        if others:
            raise ConfigError(f"{t.where(others[0])}: cannot be combined with zenoh.config_file")
        # listen may: one shared zenoh.json5, each host listening on its own address
        z = ZenohConfig(config_file=config_file, listen=t.strlist("listen", ()))
        t.done()
        return z
    z = ZenohConfig(
        mode=t.str("mode", "peer", choices=ZENOH_MODES),
        listen=t.strlist("listen", ()),
        connect=t.strlist("connect", ()),
        multicast_scouting=t.bool("multicast_scouting", True),
    )
    t.done()
    return z


def _security(t: _Table, base: Path) -> SecurityConfig:
    s = SecurityConfig(keys_dir=t.path_("keys_dir", base, None),
                       state_dir=t.path_("state_dir", base, None),
                       insecure=t.bool("insecure", False))
    t.done()
    return s


def _sensor(t: _Table, notes: list[str]) -> SensorConfig:
    kind = t.str("kind", "simulated", choices=SENSOR_KINDS)
    for old, new in MOVED_SENSOR_KEYS.items():
        if t.has(old) and (old != "sigma_deg" or kind == "simulated"):
            t.used.add(old)
            notes.append(f"{t.where(old)}: ignored, the mission sets it ({new})")
    s = SensorConfig(
        kind=kind,
        sigma_deg=t.float("sigma_deg", 2.0, **_POS),
        bias_deg=t.float("bias_deg", 0.0),
        seed=t.int("seed", None, min=0, what="int >= 0"),
        relative=t.bool("relative", False),
        max_truth_age_s=t.float("max_truth_age_s", 1.0, **_POS),
        driver=t.str("driver", None),
        driver_params=dict(t.table("driver_params", {}).data),
    )
    if kind in ("krakensdr", "net"):
        from agent.doa_config import parse as parse_real

        s = replace(s, real=parse_real(t, kind))
    if kind == "driver" and (s.driver is None or ":" not in s.driver):
        raise ConfigError(f"{t.where('driver')}: kind 'driver' needs driver = 'module:Class'")
    t.done()
    return s


# --------------------------------------------------------------------------- entry points
def parse_config(data: Mapping[str, Any], base_dir: Path | str = ".") -> AgentConfig:
    """Validate a parsed TOML mapping into an :class:`AgentConfig` (raises ConfigError)."""
    base = Path(base_dir)
    top = _Table(data, "")
    notes: list[str] = []
    for old, new in MOVED_TO_MISSION.items():
        if top.has(old):
            top.used.add(old)
            notes.append(f"{old}: ignored, the mission sets it ({new})")
    cache = top.path_("mission_cache", base, None)
    cfg = AgentConfig(
        vehicle=_vehicle(top.table("vehicle")),
        mavlink=_mavlink(top.table("mavlink"), base),
        zenoh=_zenoh(top.table("zenoh", {}), base),
        security=_security(top.table("security", {}), base),
        prefix=_prefix(top, notes),
        sensor=_sensor(top.table("sensor", {}), notes),
        run_dir=top.path_("run_dir", base, "runs/latest"),
        mission_cache=cache,
        seed=top.int("seed", 0, min=0, what="int >= 0"),
        deprecations=tuple(notes),
    )
    top.done()
    return cfg


def _prefix(top: _Table, notes: list[str]) -> str:
    if top.has("fleet"):
        if top.has("mesh"):
            raise ConfigError("fleet: the old spelling of [mesh]; give only [mesh]")
        notes.append("fleet.prefix: deprecated spelling, use [mesh] prefix")
        section = top.table("fleet")
        top.used.add("mesh")
    else:
        section = top.table("mesh", {})
    prefix = section.str("prefix", "pfleet")
    parts = prefix.split("/")
    if not all(_NAME_RE.match(p) for p in parts):
        raise ConfigError(
            f"{section.where('prefix')}: expected '/'-separated segments of letters, digits, "
            f"'_', '-', got {prefix!r}"
        )
    section.done()
    return prefix


def core_document(cfg: AgentConfig) -> dict[str, Any]:
    """The part of ``cfg`` the core runs with, as a config document (plain types).

    The agent records it at start (``local/{id}/config``) so that its log can be
    replayed without the file: ``parse_config({**doc, "mavlink": {...}})`` gives a
    config whose core behaves the same.
    """
    s = cfg.sensor
    sensor: dict[str, Any] = {"kind": s.kind, "bias_deg": s.bias_deg, "relative": s.relative,
                              "max_truth_age_s": s.max_truth_age_s}
    if s.seed is not None:
        sensor["seed"] = s.seed
    return {"seed": cfg.seed, "vehicle": {"id": cfg.vehicle.id, "role": cfg.vehicle.role},
            "mesh": {"prefix": cfg.prefix}, "sensor": sensor}


def load_config(path: Path | str) -> AgentConfig:
    """Read and validate a TOML config file (raises ConfigError, naming file and key)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {e}") from None
    return parse_config(data, p.parent)
