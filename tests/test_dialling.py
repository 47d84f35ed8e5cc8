"""One dialler per pair of fleet hosts (protocol/dialling.py), in the one config builder
(protocol/mesh.py make_config) and the shipped deploy configs.

The reconnection itself, with this rule, is measured in tests/test_netns_outage.py and
the whole deploy fleet in tests/test_deploy_netns.py.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
import zenoh

from protocol.dialling import dial_plan, dial_targets, endpoint_key
from protocol.mesh import make_config

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = {"base": "tls/192.168.50.10:7447", "a1": "tls/192.168.50.11:7447",
             "a2": "tls/192.168.50.12:7447", "t": "tls/192.168.50.13:7447"}


def test_endpoint_order_is_by_address_then_port() -> None:
    keys = [endpoint_key(e) for e in ("tcp/10.0.0.9:7447", "tls/10.0.0.10:7447",
                                      "tcp/10.0.0.10:7448", "tcp/[::1]:7447",
                                      "tcp/boat-a:7447")]
    assert keys == sorted(keys)  # numeric, not text: .9 before .10; v4, v6, names
    assert endpoint_key("tls/10.0.0.10:7447") == endpoint_key("tcp/10.0.0.10:7447")
    assert endpoint_key("tcp/10.0.0.1:7447#iface=wlan0") == endpoint_key("tcp/10.0.0.1:7447")
    assert endpoint_key("tcp/10.0.0.1") is None and endpoint_key("nonsense") is None


def test_every_pair_of_the_reference_fleet_has_exactly_one_dialler() -> None:
    plan = dial_plan(REFERENCE)
    assert plan == {"base": ["a1", "a2", "t"], "a1": ["a2", "t"], "a2": ["t"], "t": []}
    for x, y in itertools.combinations(REFERENCE, 2):
        assert (y in plan[x]) != (x in plan[y]), (x, y)


def test_loopback_ports_on_one_address() -> None:
    eps = {f"p{i}": f"tcp/127.0.0.1:{port}" for i, port in enumerate((7999, 7450, 18000))}
    plan = dial_plan(eps)
    assert plan == {"p0": ["p2"], "p1": ["p0", "p2"], "p2": []}


def test_who_does_not_list_itself_or_listen_dials_everything() -> None:
    fleet = list(REFERENCE.values())
    assert dial_targets([], fleet) == fleet  # pfleet dropout --no-listen, preflight
    others = [e for e in fleet if e != REFERENCE["a2"]]
    assert dial_targets([REFERENCE["a2"]], others) == others  # a list without itself
    assert dial_targets(["tcp/127.0.0.1:9000"], ["tcp/127.0.0.1:8000"]) == \
        ["tcp/127.0.0.1:8000"]
    # an endpoint without host:port is left alone
    assert dial_targets([REFERENCE["t"]], [*fleet, "udp/weird"]) == ["udp/weird"]


@pytest.mark.parametrize("host", sorted(REFERENCE))
def test_make_config_dials_by_the_rule_with_the_shipped_file(host: str) -> None:
    conf = make_config({"config_file": str(ROOT / "deploy" / "zenoh" / "peer-wifi.json5"),
                        "listen": [REFERENCE[host]]})
    dialled = json.loads(conf.get_json("connect/endpoints"))
    assert dialled == [REFERENCE[h] for h in dial_plan(REFERENCE)[host]]
    assert json.loads(conf.get_json("listen/endpoints")) == [REFERENCE[host]]
    # the same file without this host's own listen endpoint (a tool) dials every host
    tool = make_config(ROOT / "deploy" / "zenoh" / "peer-wifi.json5")
    assert json.loads(tool.get_json("connect/endpoints")) == list(REFERENCE.values())


def test_shipped_scouting_does_not_add_a_second_dialler() -> None:
    wifi = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / "peer-wifi.json5"))
    # gossip stays on (others learn where the hosts are), the hosts dial no gossiped peer
    assert json.loads(wifi.get_json("scouting/gossip/enabled")) is True
    assert json.loads(wifi.get_json("scouting/gossip/autoconnect")) == {"peer": ["router"]}
    multi = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / "peer-multicast.json5"))
    for how in ("multicast", "gossip"):
        assert json.loads(multi.get_json(f"scouting/{how}/autoconnect_strategy")) == \
            {"peer": {"to_router": "always", "to_peer": "greater-zid"}}
    # the optional router sorts first: it dials every vehicle, as the rule expects
    router = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / "router-base.json5"))
    assert json.loads(router.get_json("connect/endpoints")) == \
        [REFERENCE[h] for h in dial_plan(REFERENCE)["base"]]
