"""The ``security`` check of ``pfleet preflight`` (pure but for reading files).

PASS when the vehicle runs secure: fleet keys present and valid for its id
(``[security] keys_dir``), MAVLink 2 signing configured (``[mavlink] signing_key_file``,
a readable key) and the autopilot's sysid pinned (``[mavlink] sysid``). FAIL when any is
missing, unless ``[security] insecure = true`` (then WARN: bench mode). On a host with
the services' user (``pfleet``, deploy/systemd), FAIL too when that user cannot read
the keys: keys installed before the services dropped root are root's alone, and the
service would stop at start with a configuration error.
"""

from __future__ import annotations

import grp
import os
import pwd
import stat
from pathlib import Path
from typing import Any

#: the user the systemd units run as (deploy/systemd/*.service ``User=``)
SERVICE_USER = "pfleet"


def readable_by(path: Path, uid: int, gids: set[int]) -> bool:
    """Whether a process of ``uid`` with groups ``gids`` can read ``path``: the file's
    read bit and every parent directory's search bit for owner, group or others."""
    def allows(st: os.stat_result, owner: int, group: int, other: int) -> bool:
        if st.st_uid == uid:
            return bool(st.st_mode & owner)
        if st.st_gid in gids:
            return bool(st.st_mode & group)
        return bool(st.st_mode & other)

    path = Path(os.path.abspath(path))
    try:
        if not allows(os.stat(path), stat.S_IRUSR, stat.S_IRGRP, stat.S_IROTH):
            return False
        return all(allows(os.stat(d), stat.S_IXUSR, stat.S_IXGRP, stat.S_IXOTH)
                   for d in path.parents)
    except OSError:
        return False


def service_user(name: str = SERVICE_USER) -> tuple[int, set[int]] | None:
    """``(uid, gids)`` of the services' user on this host, or None if it has none."""
    try:
        pw = pwd.getpwnam(name)
    except KeyError:
        return None
    gids = {pw.pw_gid} | {g.gr_gid for g in grp.getgrall() if name in g.gr_mem}
    return pw.pw_uid, gids


def key_files(cfg: Any) -> list[Path]:
    """The files a vehicle's service reads to prove who it is."""
    keys, vid = Path(cfg.security.keys_dir), cfg.vehicle.id
    out = [keys / "ca.pem", keys / "roster.json", keys / f"{vid}.pem", keys / f"{vid}.key"]
    if cfg.mavlink.signing_key_file is not None:
        out.append(Path(cfg.mavlink.signing_key_file))
    return out


def check_security(cfg: Any, check_cls: Any, passed: str, warn: str, fail: str,
                   user: tuple[int, set[int]] | None = None) -> Any:
    """One Check (``check_cls(name, status, detail, fix)``) for a vehicle config.

    ``user``: ``(uid, gids)`` of the services' user (:func:`service_user`), who must be
    able to read the keys; None: not checked (a host without that user)."""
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
    if user is not None and not problems:
        hidden = [str(p) for p in key_files(cfg) if not readable_by(p, *user)]
        if hidden:
            problems.append(f"the services' user {SERVICE_USER} cannot read "
                            f"{', '.join(hidden)} (installed for root only: run "
                            f"install.sh --keys DIR --id {cfg.vehicle.id} again)")
    if problems:
        return check_cls("security", fail, "; ".join(problems),
                         "pfleet keys issue ID --role agent|target; install the keys "
                         "(deploy/README.md); set the same signing key on the autopilot; "
                         "or security.insecure = true on a bench")
    return check_cls("security", passed, f"fleet identity {cfg.vehicle.id}, MAVLink signing, "
                     f"sysid {m.sysid}")
