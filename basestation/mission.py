"""Moved: the mission schema lives in :mod:`agent.mission` (re-exported here for old imports)."""

from agent.mission import *  # noqa: F403
from agent.mission import (  # noqa: F401  (names star-import leaves out)
    MAX_AGENTS,
    ROLES,
    STEP_KINDS,
    AgentParams,
    FilterSpec,
    Mission,
    MissionError,
    PlanStep,
    Point,
    Vehicle,
    from_dict,
    link_spec,
    load,
    parse,
    parse_links,
    point,
    to_document,
    waypoint_count,
)
