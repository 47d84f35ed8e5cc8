"""The paper's four missions as mission files (``missionN.toml``); ``load(n)`` parses one.

:func:`vehicle_config` is one vehicle's ``pfleet agent`` config in the field form (the
vehicle only: ``pfleet loopback`` writes it, ``pfleet replay`` runs a core with it);
:func:`with_particles` / :func:`with_filters` derive the mission a run uses.
"""

from __future__ import annotations

import dataclasses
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


def with_particles(m: Mission, particles: int | None) -> Mission:
    """``m`` with every particle filter at ``particles`` (None: unchanged)."""
    if particles is None:
        return m
    fs = tuple(f if f.kind == "bayes" else
               dataclasses.replace(f, params={**f.params, "num_particles": int(particles)})
               for f in m.agent.filters)
    return dataclasses.replace(m, agent=dataclasses.replace(m.agent, filters=fs))


def with_filters(m: Mission, filters: Sequence[FilterSpec] | None) -> Mission:
    """``m`` running only ``filters`` (None: unchanged)."""
    if filters is None:
        return m
    return dataclasses.replace(m, agent=dataclasses.replace(m.agent, filters=tuple(filters)))


def vehicle_config(m: Mission, vid: str, seed: int, sensor: str = "simulated",
                   sensor_seed: int | None = None) -> dict[str, Any]:
    """Vehicle ``vid``'s config in the field form (``agent/config.py``): identity, seed,
    mesh prefix and, for an agent, the sensor kind. Everything else comes from the
    mission. The caller adds how the process runs: ``mavlink``, ``zenoh``, ``run_dir``."""
    v = m.vehicle(vid)
    cfg: dict[str, Any] = {"seed": seed, "vehicle": {"id": vid, "role": v.role},
                           "mesh": {"prefix": m.prefix}}
    if v.role == "agent":
        cfg["sensor"] = {"kind": sensor}
        if sensor_seed is not None:
            cfg["sensor"]["seed"] = sensor_seed
    return cfg
