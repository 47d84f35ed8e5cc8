"""Moved: the default fleet layout lives in :mod:`agent.layout` (re-exported for old imports)."""

from agent.layout import DEFAULT_HOLD_RADIUS, default_agents, with_agents  # noqa: F401
