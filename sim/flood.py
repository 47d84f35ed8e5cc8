"""``python -m sim.flood``: flood one vehicle process with bad and oversized payloads.

What ``pfleet loopback --faults T:flood:P:S`` runs as its own process (loopback itself
never opens a Zenoh session: it forks children). For S seconds it connects to P's Zenoh
endpoint and publishes, at ``--rate`` per second, on the keys P subscribes to
(another agent's gossip and state, P's command keys): payloads of ``--size`` bytes that
are not msgpack, msgpack maps of a wrong version, and particle subsets claiming more
particles than the protocol allows. P must reject every one (counted in Health
``inbox.rejected.*``) and keep tracking.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import msgpack


def payloads(size: int) -> list[bytes]:
    """The bad payloads, each about ``size`` bytes."""
    junk = os.urandom(size)
    wrong_version = msgpack.packb({"v": 99, "t": "particles", "pad": b"x" * size})
    too_many = msgpack.packb({"v": 1, "t": "particles", "sender": "a2", "filter": "pf",
                              "time": 1.0, "total": 1,
                              "particles": {"dtype": "<f4", "shape": [10**7, 2],
                                            "data": b"\0" * size}})
    return [junk, wrong_version, too_many]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.flood", description=__doc__.split("\n")[0])
    p.add_argument("--connect", required=True, metavar="ENDPOINT")
    p.add_argument("--prefix", default="pfleet")
    p.add_argument("--target", required=True, help="the vehicle process flooded")
    p.add_argument("--sender", default="a2", help="the id the junk pretends to come from")
    p.add_argument("--for", dest="for_s", type=float, default=5.0, metavar="S")
    p.add_argument("--rate", type=float, default=20.0, metavar="N")
    p.add_argument("--size", type=int, default=1 << 20, metavar="BYTES")
    args = p.parse_args(argv)
    import zenoh

    from protocol.mesh import make_config

    conf = make_config({"mode": "peer", "connect": [args.connect], "listen": [],
                        "multicast_scouting": False})
    keys = [f"{args.prefix}/{args.sender}/filter/pf/particles",
            f"{args.prefix}/{args.sender}/state",
            f"{args.prefix}/{args.target}/cmd/vehicle"]
    data = payloads(args.size)
    sent = 0
    with zenoh.open(conf) as s:
        pubs = [s.declare_publisher(k, congestion_control=zenoh.CongestionControl.DROP)
                for k in keys]
        time.sleep(0.5)
        end = time.monotonic() + args.for_s
        while time.monotonic() < end:
            for i, pub in enumerate(pubs):
                pub.put(data[(sent + i) % len(data)])
                sent += 1
            time.sleep(1.0 / args.rate)
    print(f"flood: {sent} bad payloads to {args.target}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
