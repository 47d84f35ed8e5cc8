"""Zenoh ``access_control`` generated from the fleet roster (pure; deny by default).

Every process runs with the same document; Zenoh applies it to what each remote peer,
identified by its TLS certificate's common name (``cert_common_names``), may put into
this process (ingress). What a process sends (egress) is not restricted here: the
receiver decides. Per role, a peer ``X`` may put / declare liveliness tokens on:

* ``agent``:  ``P/X/state``, ``P/X/bearing``, ``P/X/filter/**``, ``P/X/ack``, ``P/X/health``
* ``target``: ``P/X/state``, ``P/X/ack``, ``P/X/health``
* ``base``:   ``P/X/**`` and ``P/*/cmd/**`` (the only role that commands vehicles)
* ``tool``:   ``P/X/health`` and ``P/*/cmd/link`` (``pfleet dropout``: link commands only)

plus its liveliness token ``P/X/alive/**``; an ``observer`` nothing at all. Every fleet
member may subscribe to ``P/**`` and query liveliness. A peer whose certificate CN is
not in the roster (or that has no certificate) matches no subject and gets the default:
deny.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ._check import choice, ident
from .errors import MessageError

ROLES = ("agent", "target", "base", "tool", "observer")

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def own_keys(prefix: str, id_: str, role: str) -> list[str]:
    """Key expressions a process ``id_`` of ``role`` may put on."""
    p = f"{prefix}/{id_}"
    if role == "agent":
        return [f"{p}/state", f"{p}/bearing", f"{p}/filter/**", f"{p}/ack", f"{p}/health"]
    if role == "target":
        return [f"{p}/state", f"{p}/ack", f"{p}/health"]
    if role == "base":
        return [f"{p}/**", f"{prefix}/*/cmd/**"]
    if role == "tool":
        return [f"{p}/health", f"{prefix}/*/cmd/link"]
    if role == "observer":
        return []
    raise ValueError(f"unknown role {role!r}")


def access_control(prefix: str, roster: Mapping[str, str]) -> dict[str, Any]:
    """The ``access_control`` table for a fleet ``{id: role}`` under key prefix ``prefix``."""
    ids = sorted(roster)
    rules: list[dict[str, Any]] = [
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": ALL_MESSAGES,
         "key_exprs": [f"{prefix}/**"]},
        {"id": "listen", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                      "liveliness_query"],
         "key_exprs": [f"{prefix}/**"]},
        {"id": "alive-replies", "permission": "allow", "flows": ["ingress"],
         "messages": ["reply"], "key_exprs": [f"{prefix}/*/alive/**"]},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = [
        {"id": "fleet", "rules": ["send", "listen", "alive-replies"],
         "subjects": [f"id:{i}" for i in ids]},
    ]
    for i in ids:
        subjects.append({"id": f"id:{i}", "cert_common_names": [i]})
        if not own_keys(prefix, i, roster[i]):
            continue  # an observer: it may listen (policy "fleet"), never put
        rules.append({"id": f"put:{i}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete"],
                      "key_exprs": own_keys(prefix, i, roster[i])})
        rules.append({"id": f"alive:{i}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [f"{prefix}/{i}/alive/**"]})
        policies.append({"id": f"own:{i}", "rules": [f"put:{i}", f"alive:{i}"],
                         "subjects": [f"id:{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def load_roster(path: Path | str) -> dict[str, str]:
    """``{id: role}`` from a ``roster.json`` (``pfleet keys`` writes it); ValueError if bad."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
        if not isinstance(data, dict):
            raise ValueError("expected a JSON object {id: role}")
        return {ident("id", k): choice("role", v, ROLES) for k, v in data.items()}
    except (OSError, ValueError, MessageError) as e:
        raise ValueError(f"{p}: bad fleet roster: {e}") from None
