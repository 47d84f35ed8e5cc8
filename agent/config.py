"""The agent's TOML config, validated into frozen dataclasses.

``load_config(path)`` reads a file with :mod:`tomllib`; ``parse_config(data, base_dir)``
validates an already-parsed mapping. Every error is a :class:`ConfigError` whose
message starts with the dotted key at fault, e.g.
``filters.pf-spread.num_particles: expected int > 0, got -3``. Unknown keys are
errors too (a typo must not silently become a default). Relative paths are resolved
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

from agent.estimators.api import FILTER_KINDS, Area
from agent.linkemu import LinkSpec, LinkSpecError, parse_link_spec

ROLES = ("agent", "target")
ZENOH_MODES = ("peer", "client", "router")
SENSOR_KINDS = ("simulated", "driver", "krakensdr", "net", "none")
#: ids, filter names / keys and prefix segments become Zenoh key chunks (protocol/keys.py: <= 64)
_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_MISSING = object()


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
class Datum:
    """``[datum]``: origin of the local east/north frame."""

    lat: float
    lon: float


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
    receiver, a driver class, or none)."""

    kind: str = "simulated"
    sigma_deg: float = 5.0
    rate_hz: float = 10.0
    bias_deg: float = 0.0
    seed: int | None = None
    relative: bool = False
    max_truth_age_s: float = 1.0
    driver: str | None = None
    driver_params: Mapping[str, Any] = field(default_factory=dict)
    real: Any = None  # agent.doa_config.RealSensorConfig for kind krakensdr / net

    @property
    def sigma(self) -> float:
        """Bearing noise standard deviation in radians."""
        return math.radians(self.sigma_deg)

    @property
    def bias(self) -> float:
        """Bearing bias in radians."""
        return math.radians(self.bias_deg)


@dataclass(frozen=True)
class FilterConfig:
    """``[filters.NAME]``: one named filter; ``params`` is what ``make_estimator`` gets."""

    name: str
    kind: str
    key: str
    subset_size: int
    gossip_rate_hz: float
    params: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AgentConfig:
    """A validated agent/target config."""

    vehicle: VehicleConfig
    mavlink: MavlinkConfig
    datum: Datum
    area: Area
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    prefix: str = "pfleet"
    sensor: SensorConfig = field(default_factory=SensorConfig)
    filters: tuple[FilterConfig, ...] = ()
    links: tuple[LinkSpec, ...] = ()
    step_rate_hz: float = 10.0
    gossip_rate_hz: float = 2.0
    subset_size: int = 100
    state_rate_hz: float = 5.0
    health_rate_hz: float = 1.0
    starved_after_s: float = 2.0
    run_dir: Path = Path("runs/latest")
    seed: int = 0

    @property
    def is_agent(self) -> bool:
        return self.vehicle.role == "agent"

    def filter(self, name: str) -> FilterConfig:
        """The filter called ``name`` (KeyError if none)."""
        for f in self.filters:
            if f.name == name:
                return f
        raise KeyError(name)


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

#: Config names of the estimator params the agent sets itself (factory names in brackets).
_OWN_PARAMS = {"num_particles": "M", "subset_size": "M_j"}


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


def _datum(t: _Table) -> Datum:
    lat = t.float("lat", check=lambda x: -90 < x < 90, what="latitude in (-90, 90)")
    lon = t.float("lon", check=lambda x: -180 <= x <= 180, what="longitude in [-180, 180]")
    t.done()
    return Datum(lat, lon)


def _area(t: _Table) -> Area:
    xmin, ymin = t.float("xmin"), t.float("ymin")
    xmax = t.float("xmax", check=lambda x: x > xmin, what=f"number > xmin ({xmin})")
    ymax = t.float("ymax", check=lambda y: y > ymin, what=f"number > ymin ({ymin})")
    t.done()
    return Area(xmin, ymin, xmax, ymax)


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


def _sensor(t: _Table, base_rate: float) -> SensorConfig:
    kind = t.str("kind", "simulated", choices=SENSOR_KINDS)
    s = SensorConfig(
        kind=kind,
        sigma_deg=t.float("sigma_deg", 5.0, **_POS),
        rate_hz=t.float("rate_hz", base_rate, **_POS),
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


def _filter(
    name: str, t: _Table, subset_size: int, gossip_rate: float, sigma_deg: float, dt: float
) -> FilterConfig:
    """One ``[filters.NAME]`` table; ``params`` become exactly what ``make_estimator`` gets.

    ``num_particles`` and ``subset_size`` map to the factory's ``M`` and ``M_j``;
    ``sigma_deg`` defaults to the sensor's and ``dt`` to ``1 / step_rate_hz``; every
    other key is an estimator parameter (``agent/estimators/factory.py``), validated by
    :func:`agent.estimators.resolve_params`.
    """
    from agent.estimators.factory import EstimatorConfigError, defaults, resolve_params

    if not _NAME_RE.match(name):
        raise ConfigError(f"{t.path}: filter names are 1-64 letters, digits, '_' or '-'")
    default_kind = name if name in FILTER_KINDS else _MISSING
    kind = t.str("kind", default_kind, choices=FILTER_KINDS)
    key = t.name("key", name)
    rate = t.float("gossip_rate_hz", gossip_rate, **_POS)
    for factory_name in ("M", "M_j"):
        if t.has(factory_name):
            own = next(k for k, v in _OWN_PARAMS.items() if v == factory_name)
            raise ConfigError(f"{t.where(factory_name)}: unknown key (use {own})")
    is_pf = kind != "bayes"
    params: dict[str, Any] = {"sigma_deg": sigma_deg, "dt": dt}
    m_j = t.int("subset_size", subset_size, min=1, what="int > 0")
    if is_pf:
        params["M"] = t.int("num_particles", 2000, min=1, what="int > 0")
        params["M_j"] = m_j
        if m_j > params["M"]:
            where, n = t.where("subset_size"), params["M"]
            raise ConfigError(f"{where}: expected <= num_particles ({n}), got {m_j}")
    elif t.has("num_particles"):
        raise ConfigError(f"{t.where('num_particles')}: not a parameter of a 'bayes' filter")
    valid = set(defaults(kind)) - {"M", "M_j"}
    for k, v in t.data.items():
        if k not in t.used:
            if k not in valid:
                known = ", ".join(sorted(valid | {"kind", "key", "gossip_rate_hz", "subset_size"}
                                         | ({"num_particles"} if is_pf else set())))
                raise ConfigError(f"{t.where(k)}: unknown key (valid: {known})")
            t.used.add(k)
            params[k] = v
    try:
        resolve_params(kind, params)
    except EstimatorConfigError as e:
        msg = str(e)
        bad = next((k for k in t.data if msg.startswith(f"{k}:")), None)
        if bad is not None:
            raise ConfigError(f"{t.where(bad)}{msg[len(bad):]}") from None
        raise ConfigError(f"{t.path}: {msg}") from None
    return FilterConfig(name, kind, key, m_j, rate, params)


# --------------------------------------------------------------------------- entry points
def parse_config(data: Mapping[str, Any], base_dir: Path | str = ".") -> AgentConfig:
    """Validate a parsed TOML mapping into an :class:`AgentConfig` (raises ConfigError)."""
    base = Path(base_dir)
    top = _Table(data, "")
    step_rate = top.float("step_rate_hz", 10.0, **_POS)
    gossip_rate = top.float("gossip_rate_hz", 2.0, **_POS)
    subset_size = top.int("subset_size", 100, min=1, what="int > 0")
    vehicle = _vehicle(top.table("vehicle"))
    sensor = _sensor(top.table("sensor", {}), step_rate)
    filters_t = top.table("filters", {})
    filters = tuple(
        _filter(name, filters_t.table(name), subset_size, gossip_rate, sensor.sigma_deg,
                1.0 / step_rate)
        for name in filters_t.data
    )
    filters_t.used.update(filters_t.data)
    keys = [f.key for f in filters]
    dup = next((k for k in keys if keys.count(k) > 1), None)
    if dup is not None:
        raise ConfigError(f"filters: two filters share the gossip key {dup!r}")
    if vehicle.role == "agent" and not filters:
        raise ConfigError("filters: an agent needs at least one filter ([filters.NAME])")
    links_raw = top.raw("links", [])
    if not isinstance(links_raw, list):
        raise ConfigError("links: expected an array of tables ([[links]])")
    links = []
    for i, spec in enumerate(links_raw):
        try:
            links.append(parse_link_spec(spec, f"links[{i}]"))
        except LinkSpecError as e:
            raise ConfigError(str(e)) from None
    cfg = AgentConfig(
        vehicle=vehicle,
        mavlink=_mavlink(top.table("mavlink"), base),
        datum=_datum(top.table("datum")),
        area=_area(top.table("area")),
        zenoh=_zenoh(top.table("zenoh", {}), base),
        security=_security(top.table("security", {}), base),
        prefix=_prefix(top),
        sensor=sensor,
        filters=filters,
        links=tuple(links),
        step_rate_hz=step_rate,
        gossip_rate_hz=gossip_rate,
        subset_size=subset_size,
        state_rate_hz=top.float("state_rate_hz", 5.0, **_POS),
        health_rate_hz=top.float("health_rate_hz", 1.0, **_POS),
        starved_after_s=top.float("starved_after_s", 2.0, **_POS),
        run_dir=top.path_("run_dir", base, "runs/latest"),
        seed=top.int("seed", 0, min=0, what="int >= 0"),
    )
    top.done()
    return cfg


def _prefix(top: _Table) -> str:
    fleet = top.table("fleet", {})
    prefix = fleet.str("prefix", "pfleet")
    parts = prefix.split("/")
    if not all(_NAME_RE.match(p) for p in parts):
        raise ConfigError(
            f"fleet.prefix: expected '/'-separated segments of letters, digits, '_', '-', "
            f"got {prefix!r}"
        )
    fleet.done()
    return prefix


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
