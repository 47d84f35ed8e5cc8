"""The paper's four missions as mission files (``missionN.toml``); ``load(n)`` parses one.

:func:`agent_config` is what a mission says about one vehicle's ``pfleet agent`` config
(shared by ``pfleet loopback``, which writes it, and ``pfleet replay``, which runs it).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agent.mission import FilterSpec, Mission
from agent.mission import load as _load_file

HERE = Path(__file__).resolve().parent
NUMBERS = (1, 2, 3, 4)


def path(n: int) -> Path:
    """The mission file of mission ``n`` (1..4)."""
    if n not in NUMBERS:
        raise ValueError(f"mission must be one of {NUMBERS}, got {n}")
    return HERE / f"mission{n}.toml"


def load(n: int) -> Mission:
    """Mission ``n`` of the paper, validated."""
    return _load_file(path(n))


def agent_config(m: Mission, vid: str, seed: int, particles: int | None = None,
                 filters: Sequence[FilterSpec] | None = None) -> dict[str, Any]:
    """The mission's part of vehicle ``vid``'s agent config (``agent/config.py`` schema):
    seed, rates, identity, datum, area, prefix and, for an agent, the DoA noise and rate
    (``sensor``, kind left to the caller) and ``filters`` (default the mission's;
    ``particles`` overrides every particle filter's count). The caller adds how the
    process runs: ``mavlink``, ``zenoh``, ``run_dir``, ``sensor.kind``."""
    v = m.vehicle(vid)
    a = m.agent
    cfg: dict[str, Any] = {
        "seed": seed,
        "step_rate_hz": a.step_hz,
        "gossip_rate_hz": a.gossip_hz,
        "subset_size": a.subset_size,
        "state_rate_hz": a.state_hz,
        "health_rate_hz": a.health_hz,
        "starved_after_s": a.starved_after_s,
        "vehicle": {"id": vid, "role": v.role},
        "datum": {"lat": m.datum[0], "lon": m.datum[1]},
        "area": {"xmin": m.area.xmin, "ymin": m.area.ymin, "xmax": m.area.xmax,
                 "ymax": m.area.ymax},
        "fleet": {"prefix": m.prefix},
    }
    if v.role == "agent":
        cfg["sensor"] = {"sigma_deg": a.sigma_deg, "rate_hz": a.bearing_hz}
        ftab: dict[str, Any] = {}
        for f in a.filters if filters is None else filters:
            params = dict(f.params)
            if particles is not None and f.kind != "bayes":
                params["num_particles"] = int(particles)
            ftab[f.name] = {"kind": f.kind, **params}
        cfg["filters"] = ftab
    return cfg
