"""Unit tests of agent config validation (agent/config.py)."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest

from agent.config import ConfigError, load_config, parse_config

BASE = {
    "vehicle": {"id": "a1", "role": "agent"},
    "mavlink": {"endpoint": "udpin:127.0.0.1:14550"},
}


def _with(path: str, value) -> dict:
    d = copy.deepcopy(BASE)
    *head, last = path.split(".")
    node = d
    for k in head:
        node = node.setdefault(k, {})
    node[last] = value
    return d


def test_minimal_config_defaults():
    cfg = parse_config(BASE, "/cfg")
    assert cfg.vehicle.id == "a1" and cfg.is_agent
    assert cfg.zenoh.mode == "peer" and cfg.zenoh.multicast_scouting
    assert cfg.seed == 0 and cfg.prefix == "pfleet" and cfg.deprecations == ()
    assert cfg.sensor.kind == "simulated" and cfg.sensor.bias_deg == 0.0
    assert cfg.run_dir == Path("/cfg/runs/latest")
    assert cfg.mission_cache_path == Path("/cfg/runs/a1.mission")
    cfg = parse_config(_with("mission_cache", "cache/a1.bin"), "/cfg")
    assert cfg.mission_cache_path == Path("/cfg/cache/a1.bin")


def test_mission_settings_of_the_old_form_are_ignored_with_a_warning():
    """An old combined config still loads; what the mission sets now is listed, unused."""
    d = copy.deepcopy(BASE)
    d.update({"step_rate_hz": 5.0, "gossip_rate_hz": 1.0, "datum": {"lat": 1.0, "lon": 2.0},
              "area": {"xmin": 0}, "filters": {"pf": {"num_particles": -1}},
              "links": [], "sensor": {"sigma_deg": 5.0, "rate_hz": 10.0, "seed": 4},
              "fleet": {"prefix": "team/a"}})
    cfg = parse_config(d)
    assert cfg.prefix == "team/a" and cfg.sensor.seed == 4
    assert cfg.deprecations == (
        "step_rate_hz: ignored, the mission sets it (agents.step_hz)",
        "gossip_rate_hz: ignored, the mission sets it (agents.gossip_hz)",
        "datum: ignored, the mission sets it ([datum])",
        "area: ignored, the mission sets it ([area])",
        "filters: ignored, the mission sets it ([[agents.filters]])",
        "links: ignored, the mission sets it ([[dropout]] / pfleet dropout)",
        "fleet.prefix: deprecated spelling, use [mesh] prefix",
        "sensor.sigma_deg: ignored, the mission sets it (agents.sigma_deg)",
        "sensor.rate_hz: ignored, the mission sets it (agents.bearing_hz)",
    )
    with pytest.raises(ConfigError, match=r"^fleet: the old spelling of \[mesh\]"):
        parse_config({**d, "mesh": {"prefix": "x"}})


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("vehicle.role", "boss", "vehicle.role: expected one of 'agent', 'target'"),
        ("vehicle.id", "a 1", "vehicle.id: expected a name"),
        ("vehicle.id", "a" * 65, "vehicle.id: expected a name"),  # a key chunk is <= 64
        ("vehicle.colour", "red", "vehicle.colour: unknown key"),
        ("mavlink.stale_after_s", -3, "mavlink.stale_after_s: expected number > 0, got -3"),
        ("zenoh.mode", "mesh", "zenoh.mode: expected one of"),
        ("zenoh.listen", "tcp/127.0.0.1:7447", "zenoh.listen: expected a list of strings"),
        ("zenoh.multicast_scouting", "no", "zenoh.multicast_scouting: expected true or false"),
        ("sensor.kind", "driver", "sensor.driver: kind 'driver' needs"),
        ("sensor.max_truth_age_s", 0, "sensor.max_truth_age_s: expected number > 0"),
        ("seed", True, "seed: expected int >= 0"),
        ("mesh.prefix", "a b", "mesh.prefix: expected"),
        ("fleet.prefix", "a b", "fleet.prefix: expected"),
        ("mesh.name", "x", "mesh.name: unknown key"),
        ("typo_key", 1, "typo_key: unknown key"),
    ],
)
def test_errors_name_the_bad_key(path, value, message):
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        parse_config(_with(path, value))


def test_missing_sections():
    d = copy.deepcopy(BASE)
    del d["mavlink"]
    with pytest.raises(ConfigError, match="^mavlink: required key missing"):
        parse_config(d)
    del d["vehicle"]
    with pytest.raises(ConfigError, match="^vehicle: required key missing"):
        parse_config(d)


def test_zenoh_file_is_exclusive(tmp_path):
    ok = parse_config(_with("zenoh", {"config_file": "z.json5"}), tmp_path)
    assert ok.zenoh.config_file == tmp_path / "z.json5"
    # listen may join the file: one shared zenoh.json5, each host on its own address
    own = parse_config(_with("zenoh", {"config_file": "z.json5",
                                       "listen": ["tls/10.0.0.1:7447"]}), tmp_path)
    assert own.zenoh.listen == ("tls/10.0.0.1:7447",)
    bad = _with("zenoh", {"config_file": "z.json5", "connect": ["tcp/127.0.0.1:1"]})
    with pytest.raises(ConfigError, match="^zenoh.connect: cannot be combined"):
        parse_config(bad)


def test_load_file_and_examples(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[vehicle\nid=1")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    examples = sorted((Path(__file__).parent.parent / "agent" / "examples").glob("*.toml"))
    assert examples, "agent/examples/*.toml must exist"
    for ex in examples:
        cfg = load_config(ex)
        assert cfg.vehicle.id and cfg.deprecations == ()  # shipped in the field form
