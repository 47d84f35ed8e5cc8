"""Example sender of the net DoA format (docs/agent.md "Net format"): a stand-in for
your receiver's code. It sends a slowly rotating hull bearing at 10 Hz.

    python agent/examples/net_doa_sender.py --udp 127.0.0.1:9300        # protocol = "udp"
    python agent/examples/net_doa_sender.py --tcp-serve 127.0.0.1:9300  # protocol = "tcp"

With ``--udp`` it sends datagrams to the agent's ``listen`` address; with
``--tcp-serve`` it is the line server the agent ``connect``s to (one client at a time).
Standard library only: copy it next to your receiver.
"""

from __future__ import annotations

import argparse
import json
import socket
import time


def line(t: float) -> bytes:
    """One reading: time of measurement, bearing clockwise from the bow, its sigma."""
    reading = {"time": t, "bearing_deg": (10.0 * t) % 360.0, "frame": "hull",
               "sigma_deg": 4.0, "confidence": 12.0}
    return (json.dumps(reading) + "\n").encode()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--udp", metavar="HOST:PORT", help="send datagrams to the agent here")
    g.add_argument("--tcp-serve", metavar="HOST:PORT", help="serve lines on this address")
    p.add_argument("--rate-hz", type=float, default=10.0)
    a = p.parse_args()
    host, _, port = (a.udp or a.tcp_serve).rpartition(":")
    addr = (host, int(port))
    if a.udp:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        while True:
            s.sendto(line(time.time()), addr)
            time.sleep(1.0 / a.rate_hz)
    srv = socket.create_server(addr)
    while True:
        conn, peer = srv.accept()
        print(f"agent connected from {peer}")
        try:
            while True:
                conn.sendall(line(time.time()))
                time.sleep(1.0 / a.rate_hz)
        except OSError:
            print("agent went away; waiting for the next connection")
        finally:
            conn.close()


if __name__ == "__main__":
    main()
