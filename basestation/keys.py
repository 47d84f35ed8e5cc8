"""`pfleet keys`: the fleet CA and its identities (deploy/README.md, docs/security.md).

``pfleet keys init`` makes the fleet CA, ``pfleet keys issue ID --role ROLE`` one identity
(certificate with CN = ID and the role, Ed25519 key 0600, and for a vehicle its MAVLink 2
signing key), ``pfleet keys list`` shows them, ``pfleet keys acl`` prints the Zenoh
``access_control`` table of the roster (JSON) to paste into every host's zenoh.json5.
Exit status 0, or 2 with a message on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys

from protocol.acl import access_control
from protocol.pki import ROLES, PkiError, init_ca, issue, list_identities, roster

DEFAULT_DIR = "fleet-keys"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="pfleet keys",
        description="Make and list the fleet's identities: a fleet CA, one certificate per "
                    "process id (CN = id, role recorded), Ed25519 keys written 0600, and each "
                    "vehicle's MAVLink 2 signing key. Keep ca.key on the base station only.")
    p.add_argument("--dir", default=DEFAULT_DIR, metavar="DIR",
                   help=f"key directory (default {DEFAULT_DIR}; installed: /etc/pfleet/keys)")
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    i = sub.add_parser("init", help="create the fleet CA (ca.pem, ca.key)")
    i.add_argument("--name", default="pfleet fleet CA", help="the CA's common name")
    s = sub.add_parser("issue", help="issue one identity: ID.pem, ID.key [, ID.mavlink.key]")
    s.add_argument("id", metavar="ID", help="process id: vehicle id, 'base', a tool name")
    s.add_argument("--role", required=True, choices=ROLES, help="what the process may do")
    sub.add_parser("list", help="list the identities (id, role, expiry, fingerprint)")
    a = sub.add_parser("acl", help="print the roster's Zenoh access_control table (JSON)")
    a.add_argument("--prefix", default="pfleet", help="fleet key prefix (default pfleet)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet keys``."""
    args = parse_args(argv)
    try:
        if args.action == "init":
            print(f"fleet CA: {init_ca(args.dir, args.name)}")
        elif args.action == "issue":
            for path in issue(args.dir, args.id, args.role):
                print(path)
        elif args.action == "list":
            for ident in list_identities(args.dir):
                print(f"{ident.id:<16} {ident.role:<7} until {ident.not_after:%Y-%m-%d}  "
                      f"sha256:{ident.fingerprint[:16]}")
        else:
            print(json.dumps(access_control(args.prefix, roster(args.dir)), indent=2))
    except PkiError as e:
        print(f"pfleet keys: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
