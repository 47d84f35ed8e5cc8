"""protocol.ports.free_port: ports for processes started later, outside the kernel's
ephemeral range (where outgoing connections take theirs), never twice, bindable."""

from __future__ import annotations

import socket

from protocol.ports import ephemeral_start, free_port


def test_ports_are_below_the_ephemeral_range_distinct_and_bindable():
    tcp = [free_port() for _ in range(50)]
    udp = [free_port(socket.SOCK_DGRAM) for _ in range(5)]
    assert len(set(tcp)) == len(tcp) and len(set(udp)) == len(udp)
    assert all(1024 <= p < ephemeral_start() for p in tcp + udp)
    for p in tcp[:5]:
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))


def test_a_port_in_use_is_skipped():
    from protocol import ports

    free_port()  # the sequence has started
    nxt = ports.LOWEST + ports._next[0] % (ephemeral_start() - ports.LOWEST)
    with socket.socket() as s:
        s.bind(("127.0.0.1", nxt))  # someone else holds the port next in line
        s.listen()
        got = free_port()
    assert got != nxt  # without the bind check it would be handed out
