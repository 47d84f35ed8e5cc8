"""Hostile-input limits, pure: the msgpack structural scan and the byte-bounded inbox."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from protocol.codec import decode, encode
from protocol.errors import MessageError
from protocol.inbox import Inbox, Received
from protocol.limits import MAX_ARRAY_LEN, MAX_MAP_LEN, MAX_TILES, MAX_WIRE_NODES
from protocol.messages import LinkCommand, ParticleSubset, TileMessage
from protocol.scan import scan


def test_largest_legal_messages_still_decode():
    tiles = TileMessage("a1", "bayes", 1.0, (0.0, 0.0), 1.0, (1000, 1000),
                        np.arange(MAX_TILES, dtype=np.uint32),
                        np.full(MAX_TILES, 1e-6, np.float32))
    assert decode(encode(tiles)) == tiles
    many = {f"c{i}": i for i in range(5000)}
    assert scan(msgpack.packb({"v": 2, "counters": many})) == 2 * 5000 + 5


@pytest.mark.parametrize("payload,why", [
    (b"\xdd" + (4_000_000).to_bytes(4, "big") + b"\x80" * 4_000_000, "array of 4000000"),
    (b"\xdc" + (MAX_ARRAY_LEN).to_bytes(2, "big") + b"\x80" * MAX_ARRAY_LEN, None),
    (b"\xdf" + (MAX_MAP_LEN + 1).to_bytes(4, "big"), "map of"),
    (b"\xc6" + (5 * 2**20).to_bytes(4, "big") + b"\0" * (5 * 2**20), "bin of"),
    (b"\xdb" + (20_000).to_bytes(4, "big") + b"a" * 20_000, "str of"),
    (b"\x91" * 40 + b"\xc0", "deeper"),
    (b"\xd4\x01\x00", "not allowed"),  # ext type
    (b"\x92\x01", "truncated"),
    (b"\x01\x02", "trailing"),
])
def test_scan_rejects_what_would_expand(payload, why):
    if why is None:
        assert scan(payload) == MAX_ARRAY_LEN + 1  # at the limit: fine
        return
    with pytest.raises(MessageError, match=why):
        scan(payload)


def test_node_budget_bounds_work_within_per_container_limits():
    inner = b"\xdc" + (10_000).to_bytes(2, "big") + b"\x80" * 10_000
    bomb = b"\xdd" + (1600).to_bytes(4, "big") + inner * 1600  # 16 M empty maps
    # the scan gives up after MAX_WIRE_NODES objects (not the 16 M announced), before
    # msgpack builds anything (sim.bench_hostile measures the memory this saves)
    with pytest.raises(MessageError, match=f"more than {MAX_WIRE_NODES}"):
        decode(bomb)


def _rx(key: str, msg, payload: bytes) -> Received:
    return Received(key, payload, msg, 0)


def test_inbox_is_bounded_in_bytes_and_gossip_cannot_evict_commands():
    box = Inbox(maxlen=1000, max_bytes=10_000, command_maxlen=10)
    cmd = LinkCommand("c1", {"links": ["*"], "model": "dropout"})
    box.accept("received.cmd/link", _rx("pfleet/a1/cmd/link", cmd, encode(cmd)))
    gossip = ParticleSubset("a2", "pf", 0.0, np.zeros((100, 2), np.float32), 100)
    data = encode(gossip)  # ~910 bytes
    for _ in range(500):  # 450 kB of gossip into a 10 kB budget
        box.accept("received.particles", _rx("pfleet/a2/filter/pf/particles", gossip, data))
    assert box.queued_bytes <= 10_000 + len(encode(cmd))
    assert box.counters()["overflow"] >= 489
    items = box.drain()
    assert items[0].message == cmd  # commands first, and still there
    assert len(items) <= 1 + 10_000 // len(data)


def test_kept_rejected_payloads_are_truncated():
    box = Inbox(keep_rejected=True)
    box.reject("particles", "pfleet/a2/filter/pf/particles", b"\0" * 5_000_000, "bad")
    (item,) = box.drain()
    assert len(item.payload) == 1024 and "5000000 bytes" in item.error
