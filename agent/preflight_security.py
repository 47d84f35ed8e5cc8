"""The ``security`` check of ``pfleet preflight`` (pure but for reading files).

PASS when the vehicle runs secure: fleet keys present and valid for its id
(``[security] keys_dir``), MAVLink 2 signing configured (``[mavlink] signing_key_file``,
a readable key) and the autopilot's sysid pinned (``[mavlink] sysid``). FAIL when any is
missing, unless ``[security] insecure = true`` (then WARN: bench mode).
"""

from __future__ import annotations

from typing import Any


def check_security(cfg: Any, check_cls: Any, passed: str, warn: str, fail: str) -> Any:
    """One Check (``check_cls(name, status, detail, fix)``) for a vehicle config."""
    from agent.mavlink.common import SigningKeyError, load_signing_key
    from protocol.fleet_security import FleetSecurity, SecurityError

    if cfg.security.insecure:
        return check_cls("security", warn, "INSECURE bench mode: plain TCP, unsigned "
                         "commands (security.insecure = true)",
                         "never on the water: docs/security.md")
    problems = []
    try:
        FleetSecurity(cfg.vehicle.id, cfg.prefix, cfg.security.keys_dir, None)
    except SecurityError as e:
        problems.append(str(e))
    m = cfg.mavlink
    if m.signing_key_file is None:
        problems.append("MAVLink 2 signing is off ([mavlink] signing_key_file)")
    else:
        try:
            load_signing_key(m.signing_key_file)
        except SigningKeyError as e:
            problems.append(str(e))
    if m.sysid is None:
        problems.append("the autopilot's sysid is not pinned ([mavlink] sysid)")
    if problems:
        return check_cls("security", fail, "; ".join(problems),
                         "pfleet keys issue ID --role agent|target; install the keys "
                         "(deploy/README.md); set the same signing key on the autopilot; "
                         "or security.insecure = true on a bench")
    return check_cls("security", passed, f"fleet identity {cfg.vehicle.id}, MAVLink signing, "
                     f"sysid {m.sysid}")
