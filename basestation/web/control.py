"""The page's controls: who may use them, and what a request means (pure).

A control request is a small JSON object (docs/webview.md):

* ``{"action": "dropout", "links": ["a1>a2"] | ["*"], "seconds": 10}`` (optional
  ``"model"`` and ``"params"``: any link model of docs/conventions.md);
* ``{"action": "clear", "links": [...]}``: remove every rule on those links;
* ``{"action": "vehicle", "vehicle": "a1", "kind": "station_keep" | "stop" | "mode" |
  "arm", "params": {...}}``: an operator's command (pauses that vehicle's plan);
* ``{"action": "resume", "vehicle": "a1"}``: back to the mission plan.

:func:`parse` validates one into a :class:`Control` with the same validators as the
wire (:func:`protocol.validate_link_spec`, :class:`protocol.VehicleCommand`), so a
request the page sends can never become a message the agents would refuse as malformed.
"""

from __future__ import annotations

import hmac
import ipaddress
from dataclasses import dataclass, field
from typing import Any

from protocol import MessageError, VehicleCommand, validate_link_spec

#: largest request body accepted (bytes)
MAX_BODY = 4096
#: longest link-loss window the page may set (s); longer ones: ``pfleet dropout``
MAX_SECONDS = 3600.0
#: operator command kinds the page offers (goto/waypoints belong in a mission)
VEHICLE_KINDS = ("station_keep", "stop", "mode", "arm")


class ControlError(ValueError):
    """A control request that is not allowed or not valid (the message says why)."""


@dataclass(frozen=True)
class Control:
    """One validated request: ``action`` plus a link spec or a vehicle command."""

    action: str  # "dropout" | "clear" | "vehicle" | "resume"
    spec: dict[str, Any] = field(default_factory=dict)  # dropout / clear
    vehicle: str = ""  # vehicle / resume
    kind: str = ""
    params: dict[str, Any] = field(default_factory=dict)


def is_loopback(remote: str | None) -> bool:
    """Whether a peer address is this host (127.0.0.0/8, ::1)."""
    if not remote:
        return False
    try:
        return ipaddress.ip_address(remote.split("%")[0]).is_loopback
    except ValueError:
        return False


def allowed(remote: str | None, given: str | None, token: str) -> bool:
    """Controls: from this host, or from any host with the token printed at start."""
    if is_loopback(remote):
        return True
    return bool(given) and bool(token) and hmac.compare_digest(str(given), token)


def _links(req: dict[str, Any], agents: tuple[str, ...]) -> list[str]:
    links = req.get("links", ["*"])
    if not isinstance(links, list) or not links:
        raise ControlError("links: expected a non-empty list of 'sender>receiver' or '*'")
    for x in links:
        if x == "*":
            continue
        s, _, r = str(x).partition(">")
        if s not in agents or r not in agents:
            raise ControlError(f"links: {x!r} is not a link between two agents of the fleet")
    return [str(x) for x in links]


def parse(req: Any, agents: tuple[str, ...], vehicles: tuple[str, ...]) -> Control:
    """Validate a decoded request body (see module docstring); raises ControlError."""
    if not isinstance(req, dict):
        raise ControlError("expected a JSON object")
    action = req.get("action")
    try:
        if action == "dropout":
            secs = req.get("seconds")
            if not isinstance(secs, int | float) or not 0 < secs <= MAX_SECONDS:
                raise ControlError(f"seconds: expected a number in (0, {MAX_SECONDS:g}]")
            spec = validate_link_spec({
                "links": _links(req, agents), "model": req.get("model", "dropout"),
                "params": req.get("params", {}), "start": 0.0, "duration": float(secs)},
                "request")
            return Control("dropout", spec)
        if action == "clear":
            return Control("clear", {"links": _links(req, agents), "model": "dropout"})
        if action in ("vehicle", "resume"):
            vid = req.get("vehicle")
            if vid not in vehicles:
                raise ControlError(f"vehicle: {vid!r} is not in the fleet")
            if action == "resume":
                return Control("resume", vehicle=vid)
            kind = req.get("kind")
            if kind not in VEHICLE_KINDS:
                raise ControlError(f"kind: expected one of {', '.join(VEHICLE_KINDS)}")
            params = req.get("params", {})
            VehicleCommand("check", vid, kind, params)  # validates the params
            return Control("vehicle", vehicle=vid, kind=kind, params=dict(params))
    except MessageError as e:
        raise ControlError(str(e)) from None
    raise ControlError("action: expected dropout, clear, vehicle or resume")
