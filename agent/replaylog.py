"""Drive an :class:`~agent.core.AgentCore` from an agent's recorded log (pure but for reading).

The live agent records every core input, in call order, with the exact time it
passed (:mod:`agent.feed` has the table). :func:`core_inputs` yields those records;
:func:`replay` feeds them to a fresh core built from the same config (optionally with
extra link specs, e.g. an injected dropout) and yields each step's output. With no
injection the outputs equal the recorded ones bit for bit (``tests/test_agent_live``).

Only records of this vehicle's inputs are fed: ``local/{id}/{own_state,bearing,
dropout,mission,pose,step}``, other vehicles' ``state`` and gossip, and link commands addressed to
this vehicle or ``all``. The agent's own publications and ``local/{id}/drop`` etc. are
outputs and are skipped.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import replace

from agent.config import AgentConfig
from agent.core import AgentCore, StepOutput
from agent.feed import (
    LOCAL_BEARING,
    LOCAL_DROPOUT,
    LOCAL_MISSION,
    LOCAL_OWN_STATE,
    LOCAL_POSE,
    LOCAL_STEP,
    feed,
    feed_local,
    local_topic,
)
from agent.linkemu import LinkSpec
from protocol.keys import Keys
from protocol.log import LogRecord, read_log
from protocol.topics import LOCAL_CONFIG

_LOCAL_INPUTS = (LOCAL_OWN_STATE, LOCAL_BEARING, LOCAL_DROPOUT, LOCAL_MISSION, LOCAL_POSE,
                 LOCAL_STEP)
_MESH_INPUTS = ("state", "particles", "tiles", "cmd/link")


def is_core_input(keys: Keys, vehicle: str, topic: str) -> bool:
    """Whether a log topic is one of ``vehicle``'s core inputs."""
    local = local_topic(vehicle, "")
    if topic.startswith(local):
        return topic[len(local):] in _LOCAL_INPUTS
    info = keys.parse(topic)
    if info is None or info.kind not in _MESH_INPUTS:
        return False
    if info.kind == "cmd/link":
        return info.owner in (vehicle, "all")
    return info.owner != vehicle


def core_inputs(path: str | os.PathLike, keys: Keys, vehicle: str) -> Iterator[LogRecord]:
    """The core-input records of ``vehicle``'s log, in recorded (call) order."""
    for rec in read_log(path):
        if is_core_input(keys, vehicle, rec.topic):
            yield rec


def replay(
    path: str | os.PathLike,
    cfg: AgentConfig,
    extra_links: Iterable[tuple[float, LinkSpec]] = (),
    seed: int | None = None,
) -> Iterator[StepOutput]:
    """Re-run ``cfg``'s core on its log; ``extra_links``: ``(t, spec)`` added at time t."""
    keys = Keys(cfg.prefix)
    core = AgentCore(replace(cfg), seed=seed)  # its missions come from the log
    pending = sorted(extra_links, key=lambda x: x[0])
    local = local_topic(cfg.vehicle.id, "")
    for rec in core_inputs(path, keys, cfg.vehicle.id):
        t = rec.log_time_ns / 1e9
        while pending and pending[0][0] <= t:
            t_spec, spec = pending.pop(0)
            core.on_link_spec(t_spec, spec)
        if rec.topic.startswith(local):
            name = rec.topic[len(local):]
            value = rec.message if rec.message is not None else rec.data
            out = feed_local(core, name, value, t)
            if name == LOCAL_STEP and out is not None:
                yield out
        elif rec.message is not None:
            feed(core, keys, rec.topic, rec.message, t)


def recorded_config(path: str | os.PathLike) -> AgentConfig | None:
    """The vehicle config a log's core ran with (its ``local/{id}/config`` record), or
    None for logs without one (older runs, ``pfleet generate``)."""
    from agent.config import DRIVER_SENSOR_KINDS, parse_config

    for rec in read_log(path):
        parts = rec.topic.split("/")
        if len(parts) == 3 and parts[0] == "local" and parts[2] == LOCAL_CONFIG:
            if isinstance(rec.data, dict):
                doc = {**rec.data, "mavlink": {"endpoint": "replay"}}
                sensor = doc.get("sensor")
                if isinstance(sensor, dict) and sensor.get("kind") in DRIVER_SENSOR_KINDS:
                    # the core only simulates bearings or takes the shell's; a real
                    # driver's settings are not recorded (nor needed: its readings are)
                    doc["sensor"] = {**sensor, "kind": "none"}
                return parse_config(doc)
            return None
    return None
