"""Mission documents and vehicle configs for tests (the field form: vehicle + mission)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from agent.applied import Applied, applied
from agent.config import AgentConfig, parse_config
from agent.mission import Mission, from_dict
from protocol.pki import init_ca, issue

ROOT = Path(__file__).resolve().parents[1]

#: Three filters side by side, small enough for fast tests.
FILTERS = [
    {"name": "pf-spread", "kind": "pf-spread", "params": {"num_particles": 600}},
    {"name": "pf", "kind": "pf", "params": {"num_particles": 600}},
    {"name": "bayes", "kind": "bayes", "gossip_hz": 1.0, "params": {"tile_side": 2.0}},
]


def mission_doc(datum: tuple[float, float] = (41.7, -71.3),
                starts: dict[str, tuple[float, float]] | None = None,
                filters: list[dict] | None = None, name: str = "test",
                area: tuple[float, float, float, float] = (-100.0, -20.0, 100.0, 120.0),
                **agents: Any) -> dict[str, Any]:
    """A mission document: agents a1, a2 and target t (unless ``starts`` says otherwise)."""
    starts = starts or {"a1": (-40.0, 0.0), "a2": (40.0, 0.0), "t": (10.0, 60.0)}
    return {
        "mission": {"name": name},
        "datum": {"lat": datum[0], "lon": datum[1]},
        "area": dict(zip(("xmin", "ymin", "xmax", "ymax"), area, strict=True)),
        "agents": {"sigma_deg": 2.0, **agents, "filters": copy.deepcopy(filters or FILTERS)},
        "vehicles": {vid: {"role": "target" if vid == "t" else "agent", "start": list(p)}
                     for vid, p in starts.items()},
    }


def mission(**kw: Any) -> Mission:
    return from_dict(mission_doc(**kw))


def vehicle(vid: str = "a1", seed: int = 5, **top: Any) -> AgentConfig:
    """A vehicle config (simulated sensor, seed 3) for ``vid``."""
    d: dict[str, Any] = {"seed": seed, "vehicle": {"id": vid, "role": "target" if vid == "t"
                                                   else "agent"},
                         "mavlink": {"endpoint": "udpin:127.0.0.1:1"},
                         "sensor": {"seed": 3}, **top}
    return parse_config(d)


def running(vid: str = "a1", seed: int = 5, m: Mission | None = None,
            **top: Any) -> tuple[AgentConfig, Applied]:
    cfg = vehicle(vid, seed, **top)
    return cfg, applied(cfg, m or mission())


def shipped_a1_with_keys(keys: Path, config: Path) -> Path:
    """``deploy/config/a1.toml`` written to ``config``, its keys a fresh fleet CA with
    a1's identity in ``keys`` instead of /etc/pfleet/keys; returns ``config``."""
    init_ca(keys)
    issue(keys, "a1", "agent")
    config.write_text((ROOT / "deploy" / "config" / "a1.toml").read_text()
                      .replace("/etc/pfleet/keys", str(keys)))
    return config
