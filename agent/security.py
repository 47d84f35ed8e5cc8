"""The agent's security hooks: its :class:`protocol.fleet_security.FleetSecurity` and the
refusal path for commands that fail authentication or the mission's safety bounds.

Refusals are acknowledged (signed, ``ok = false``, ``reason`` = the code), counted as
``auth.refused.<code>`` (or ``bounds.refused``) in Health and recorded under
``local/<id>/refused``.
"""

from __future__ import annotations

from pathlib import Path

from agent.config import AgentConfig
from protocol.fleet_security import FleetSecurity
from protocol.messages import Message, Mission

#: Local log topic of refused commands.
LOCAL_REFUSED = "refused"


def agent_security(cfg: AgentConfig) -> FleetSecurity:
    """The FleetSecurity of a vehicle process (raises SecurityError when misconfigured)."""
    s = cfg.security
    state = s.state_dir if s.state_dir is not None else Path(cfg.run_dir).parent / "state"
    return FleetSecurity(cfg.vehicle.id, cfg.prefix, s.keys_dir, state, s.insecure)


def command_id(msg: Message) -> str:
    """The id an ack of ``msg`` carries (a Mission is acknowledged by its mission_id)."""
    return msg.mission_id if isinstance(msg, Mission) else msg.command_id  # type: ignore
