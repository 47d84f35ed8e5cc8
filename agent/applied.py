"""What one vehicle runs: its vehicle config + the mission it accepted (pure, no I/O).

:func:`accept` turns a received :class:`protocol.Mission` message into an
:class:`Applied` for this vehicle, or raises :class:`MissionRefused` whose message
starts with the mission key at fault (the ack the agent sends back names it):

* the document must validate (:func:`agent.mission.from_dict`: filters through the
  estimator factory);
* this vehicle must be listed (``vehicles.<id>``) with the role it runs as;
* the mission's mesh prefix must be the one this process is on (``mesh.prefix``).

:class:`Applied` carries every setting the core and the shell use, each from one place:
the filters (name = gossip key, kind, rate, factory parameters), the simulated DoA's
noise and rate, step / state / health rates, the starvation limit, the consensus
neighbours, area and datum.
:func:`describe` is what Health reports about it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from agent.config import AgentConfig
from agent.estimators.api import Area
from agent.geo import LocalFrame
from agent.mission import (
    Mission,
    MissionError,
    consensus_neighbours,
    estimator_params,
    from_dict,
    gossip_hz,
)

#: Factory parameters Health reports per filter (besides ``kind``), wire names.
_REPORTED = ("M", "M_j", "r_max", "sigma_deg", "dt", "tile_side", "resampling", "spread_f",
             "fusion")


class MissionRefused(ValueError):
    """A mission this vehicle cannot run; the message starts with the key at fault."""


@dataclass(frozen=True)
class FilterConfig:
    """One filter as it runs: ``params`` is exactly what ``make_estimator`` gets."""

    name: str
    kind: str
    key: str  # gossip key on the wire (= name)
    subset_size: int
    gossip_rate_hz: float
    params: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Applied:
    """The effective settings of one vehicle under one mission version."""

    mission_id: str
    version: int
    mission: Mission
    filters: tuple[FilterConfig, ...]
    sigma_deg: float  # simulated DoA noise
    bearing_hz: float  # simulated DoA rate
    step_rate_hz: float
    state_rate_hz: float
    health_rate_hz: float
    starved_after_s: float
    #: the only agents whose consensus this one fuses (agent.mission.consensus_neighbours)
    #: when the mission sets ``agents.neighbours``; None: anyone
    neighbours: tuple[str, ...] | None = None

    @property
    def area(self) -> Area:
        return self.mission.area

    @property
    def frame(self) -> LocalFrame:
        return self.mission.frame

    @property
    def name(self) -> str:
        return self.mission.name

    def filter(self, name: str) -> FilterConfig:
        """The filter called ``name`` (KeyError if none)."""
        for f in self.filters:
            if f.name == name:
                return f
        raise KeyError(name)


def accept(cfg: AgentConfig, mission_id: str, version: int,
           document: Mapping[str, Any]) -> Applied:
    """The :class:`Applied` of ``cfg``'s vehicle under this mission (or MissionRefused)."""
    try:
        m = from_dict(dict(document))
    except MissionError as e:
        raise MissionRefused(str(e)) from None
    return applied(cfg, m, mission_id, version)


def applied(cfg: AgentConfig, m: Mission, mission_id: str | None = None,
            version: int = 0) -> Applied:
    """The :class:`Applied` of ``cfg``'s vehicle under an already parsed mission."""
    vid, role = cfg.vehicle.id, cfg.vehicle.role
    try:
        v = m.vehicle(vid)
    except KeyError:
        raise MissionRefused(f"vehicles: {vid!r} is not a vehicle of mission {m.name!r} "
                             f"(has {', '.join(x.id for x in m.vehicles)})") from None
    if v.role != role:
        raise MissionRefused(f"vehicles.{vid}.role: the mission says {v.role!r}, this "
                             f"process runs as {role!r}")
    if m.prefix != cfg.prefix:
        raise MissionRefused(f"mesh.prefix: the mission's {m.prefix!r} is not this "
                             f"vehicle's {cfg.prefix!r}")
    a = m.agent
    filters = () if role != "agent" else tuple(
        FilterConfig(f.name, f.kind, f.name,
                     f.subset_size if f.subset_size is not None else a.subset_size,
                     gossip_hz(a, f), estimator_params(a, f))
        for f in a.filters)
    neighbours = consensus_neighbours(m, vid) \
        if role == "agent" and a.neighbours is not None else None
    return Applied(mission_id or m.name, int(version), m, filters, a.sigma_deg,
                   a.bearing_hz, a.step_hz, a.state_hz, a.health_hz, a.starved_after_s,
                   neighbours)


def describe(ap: Applied | None) -> dict[str, Any]:
    """What Health says about the applied mission (``{}``: none yet)."""
    if ap is None:
        return {}
    return {"name": ap.name, "id": ap.mission_id, "version": ap.version}


def effective_params(f: FilterConfig) -> dict[str, Any]:
    """A filter's effective parameters as Health reports them (defaults resolved)."""
    from agent.estimators.factory import resolve_params

    p = resolve_params(f.kind, dict(f.params))
    out: dict[str, Any] = {"kind": f.kind, "gossip_hz": f.gossip_rate_hz}
    for k in _REPORTED:
        if k in p:
            out[{"M": "num_particles", "M_j": "subset_size"}.get(k, k)] = p[k]
    return out
