"""Moved: :func:`to_document` lives in :mod:`agent.mission` (re-exported for old imports)."""

from agent.mission import to_document  # noqa: F401
