"""Key expressions: builders, wildcards, parsing and key/message consistency checks."""

from __future__ import annotations

import pytest

from protocol import Keys, MessageError, ParticleSubset, TileMessage, VehicleCommand
from protocol.keys import KIND_TYPES
from protocol.samples import examples, particle_subset


def test_concrete_keys():
    k = Keys()
    assert k.state("a1") == "pfleet/a1/state"
    assert k.bearing("a1") == "pfleet/a1/bearing"
    assert k.particles("a1", "pf-spread") == "pfleet/a1/filter/pf-spread/particles"
    assert k.tiles("a2", "bayes") == "pfleet/a2/filter/bayes/tiles"
    assert k.estimate("a1", "pf") == "pfleet/a1/filter/pf/estimate"
    assert k.vehicle_command("t") == "pfleet/t/cmd/vehicle"
    assert k.link_command("all") == "pfleet/all/cmd/link"
    assert k.mission("all") == "pfleet/all/cmd/mission"
    assert k.ack("a1") == "pfleet/a1/ack"
    assert k.health("base") == "pfleet/base/health"
    assert k.liveliness("a1", "agent") == "pfleet/a1/alive/agent"


def test_wildcards_and_prefix():
    k = Keys("lake2/pfleet")
    assert k.state() == "lake2/pfleet/*/state"
    assert k.particles(filter="pf") == "lake2/pfleet/*/filter/pf/particles"
    assert k.liveliness() == "lake2/pfleet/*/alive/*"
    assert k.everything() == "lake2/pfleet/**"
    assert k.commands_for("a1") == ["lake2/pfleet/a1/cmd/*", "lake2/pfleet/all/cmd/*"]


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a b", "x" * 65, "#"])
def test_bad_ids_rejected(bad):
    with pytest.raises(ValueError):
        Keys().state(bad)


@pytest.mark.parametrize("bad", ["", "/pfleet", "pf/*", "a//b", "p f"])
def test_bad_prefix_rejected(bad):
    with pytest.raises(ValueError):
        Keys(bad)


def test_parse_round_trip_every_kind():
    k = Keys("x/y")
    assert k.parse(k.particles("a1", "pf")).filter == "pf"
    assert k.parse(k.liveliness("a3", "target")).role == "target"
    for key, kind in [(k.state("a1"), "state"), (k.ack("b"), "ack"),
                      (k.mission("all"), "cmd/mission"), (k.tiles("a", "bayes"), "tiles")]:
        info = k.parse(key)
        assert info is not None and info.kind == kind
    assert k.parse("x/y/a1/unknown") is None
    assert k.parse("other/a1/state") is None
    assert k.parse("x/y/*/state") is None
    assert Keys().message_type("pfleet/a1/filter/pf/particles") is ParticleSubset
    assert Keys().message_type("pfleet/a1/alive/agent") is None


def test_every_example_belongs_on_its_key():
    k = Keys()
    owner = {"vehicle_state": k.state("a1"), "bearing": k.bearing("a1"),
             "particle_subset": k.particles("a1", "pf-spread"), "tiles": k.tiles("a2", "bayes"),
             "estimate": k.estimate("a1", "pf"), "mission": k.mission("all"),
             "vehicle_command": k.vehicle_command("a1"), "link_command": k.link_command("all"),
             "command_ack": k.ack("a1"), "health": k.health("a1")}
    assert set(owner) == {cls.TYPE for cls, _ in KIND_TYPES.values()}
    for msg in examples():
        k.check(owner[msg.TYPE], msg)


def test_check_rejects_spoofed_sender_wrong_filter_and_type():
    k = Keys()
    msg = particle_subset()  # sender a1, filter pf-spread
    with pytest.raises(MessageError, match="sender"):
        k.check(k.particles("a2", "pf-spread"), msg)
    with pytest.raises(MessageError, match="filter"):
        k.check(k.particles("a1", "pf"), msg)
    with pytest.raises(MessageError, match="expected"):
        k.check(k.tiles("a1", "pf-spread"), msg)
    assert TileMessage.TYPE == "tiles"
    cmd = VehicleCommand("c1", "a1", "stop")
    k.check(k.vehicle_command("all"), cmd)
    with pytest.raises(MessageError):
        k.check(k.vehicle_command("a2"), cmd)


def test_parse_remembers_keys_but_hostile_keys_cannot_grow_its_memory():
    """parse() is memoised for the hot receive path (three parses per sample); a flood of
    distinct keys must neither grow the memo without bound nor change any answer."""
    from protocol import keys as keys_mod

    k = Keys("pfleet")
    good = k.particles("a1", "pf")
    first = k.parse(good)
    assert k.parse(good) is first  # remembered
    for i in range(3 * keys_mod._PARSE_CACHE):
        assert k.parse(f"pfleet/x{i}/filter/pf/particles").owner == f"x{i}"
    assert len(k._parsed) <= keys_mod._PARSE_CACHE
    long_key = "pfleet/" + "a" * 300 + "/state"
    assert k.parse(long_key) is None and long_key not in k._parsed
    assert k.parse(good) == first
