"""Round trips and rejection of bad payloads by protocol.encode/decode."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from protocol import (
    MESSAGE_TYPES,
    Bearing,
    Estimate,
    LinkCommand,
    MessageError,
    ParticleSubset,
    TileMessage,
    VehicleCommand,
    VehicleState,
    decode,
    encode,
)
from protocol.codec import to_wire
from protocol.limits import MAX_PAYLOAD_BYTES
from protocol.samples import examples, particle_subset, tile_message


def _wire(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.TYPE)
def test_round_trip_every_type(msg):
    data = encode(msg)
    out = decode(data)
    assert type(out) is type(msg)
    assert out == msg
    assert decode(data, expected_type=type(msg)) == msg
    assert decode(bytearray(data)) == msg and decode(memoryview(data)) == msg


def test_examples_cover_every_type():
    assert {m.TYPE for m in examples()} == set(MESSAGE_TYPES)


def test_particles_are_little_endian_float32_with_shape():
    msg = particle_subset(7)
    w = _wire(msg)
    assert w["v"] == 2 and w["t"] == "particle_subset"
    arr = w["particles"]
    assert arr["dtype"] == "<f4" and arr["shape"] == [7, 2] and len(arr["data"]) == 7 * 2 * 4
    plain = np.frombuffer(arr["data"], dtype="<f4").reshape(7, 2)
    np.testing.assert_array_equal(plain, msg.particles)
    np.testing.assert_allclose(plain, particle_subset(7).particles, rtol=1e-6)


def test_tiles_round_trip_values():
    msg = tile_message(50)
    out = decode(encode(msg))
    assert out.indices.dtype == np.uint32 and out.probs.dtype == np.float32
    np.testing.assert_array_equal(out.indices, msg.indices)
    assert out.shape == (200, 230) and out.origin == (-100.0, -100.0)


def test_decoded_arrays_are_read_only():
    out = decode(encode(particle_subset(5)))
    with pytest.raises(ValueError):
        out.particles[0, 0] = 1.0


def test_float64_input_is_converted_and_ints_accepted_for_floats():
    m = ParticleSubset("a1", "pf", 1, np.zeros((3, 2), dtype=np.float64), 10)
    assert m.particles.dtype == np.float32 and m.time == 1.0 and isinstance(m.time, float)


def test_unknown_fields_are_ignored():
    w = to_wire(examples()[0])
    w["future_field"] = {"x": [1, 2, 3]}
    assert decode(_pack(w)) == examples()[0]


def test_missing_optional_field_takes_default():
    w = to_wire(examples()[1])
    del w["relative"]
    assert decode(_pack(w)).relative is None


def test_missing_required_field_rejected():
    w = to_wire(examples()[1])
    del w["sigma"]
    with pytest.raises(MessageError, match="sigma"):
        decode(_pack(w))


@pytest.mark.parametrize("version", [0, 3, 99, -1, "1", None, True, 1.0])
def test_wrong_version_rejected(version):
    w = to_wire(examples()[0])
    w["v"] = version
    with pytest.raises(MessageError):
        decode(_pack(w))


def test_unknown_type_and_expected_type_mismatch_rejected():
    w = to_wire(examples()[0])
    w["t"] = "teleport"
    with pytest.raises(MessageError, match="unknown"):
        decode(_pack(w))
    with pytest.raises(MessageError, match="expected"):
        decode(encode(examples()[0]), expected_type=ParticleSubset)
    assert decode(encode(particle_subset()), expected_type=(ParticleSubset, TileMessage))


def _nan_particles() -> bytes:
    w = to_wire(particle_subset(4))
    a = np.zeros((4, 2), dtype="<f4")
    a[2, 1] = np.nan
    w["particles"]["data"] = a.tobytes()
    return _pack(w)


def _deep(n: int) -> list:
    x: list = [1]
    for _ in range(n):
        x = [x]
    return x


def _mutate(field: str, value, msg=None) -> bytes:
    w = to_wire(msg if msg is not None else examples()[0])
    w[field] = value
    return _pack(w)


BAD = {
    "mode not text": _mutate("mode", 15, examples()[0]),
    "mode too long": _mutate("mode", "G" * 33, examples()[0]),
    "nan particles": _nan_particles(),
    "inf particle": _pack({**to_wire(particle_subset(1)), "particles": {
        "dtype": "<f4", "shape": [1, 2], "data": np.array([np.inf, 0], "<f4").tobytes()}}),
    "wrong shape (N,3)": _pack({**to_wire(particle_subset(1)), "particles": {
        "dtype": "<f4", "shape": [2, 3], "data": bytes(24)}}),
    "shape/data mismatch": _pack({**to_wire(particle_subset(1)), "particles": {
        "dtype": "<f4", "shape": [5, 2], "data": bytes(8)}}),
    "float64 dtype": _pack({**to_wire(particle_subset(1)), "particles": {
        "dtype": "<f8", "shape": [1, 2], "data": bytes(16)}}),
    "big-endian dtype": _pack({**to_wire(particle_subset(1)), "particles": {
        "dtype": ">f4", "shape": [1, 2], "data": bytes(8)}}),
    "empty particles": _pack({**to_wire(particle_subset(1)), "particles": {
        "dtype": "<f4", "shape": [0, 2], "data": b""}}),
    "too many particles": _pack({**to_wire(particle_subset(1)), "particles": {
        "dtype": "<f4", "shape": [300_000, 2], "data": bytes(2_400_000)}}),
    "total < subset": _mutate("total", 2, particle_subset(5)),
    "nan time": _mutate("time", math.nan),
    "inf east": _mutate("east", math.inf),
    "string east": _mutate("east", "10"),
    "bool as number": _mutate("north", True),
    "lat out of range": _mutate("lat", 91.0),
    "bad role": _mutate("role", "pirate"),
    "id with slash": _mutate("vehicle", "a1/x"),
    "id wildcard": _mutate("vehicle", "*"),
    "empty id": _mutate("vehicle", ""),
    "sigma zero": _mutate("sigma", 0.0, examples()[1]),
    "cov wrong shape": _mutate("cov", [1.0, 2.0], examples()[4]),
    "mean nan": _mutate("mean", [math.nan, 0.0], examples()[4]),
    "mean strings": _mutate("mean", ["1.5", "2"], examples()[4]),
    "cov bool": _mutate("cov", [[True, 0.0], [0.0, 1.0]], examples()[4]),
    "cov inf": _mutate("cov", [[math.inf, 0.0], [0.0, 1.0]], examples()[4]),  # float fast path
    "cov ragged": _mutate("cov", [[1.0, 0.0], [1.0]], examples()[4]),
    "mean three": _mutate("mean", [1.0, 2.0, 3.0], examples()[4]),
    "tiled_mean bin": _mutate("tiled_mean", [b"1", 2.0], examples()[4]),
    "waypoint strings": _mutate("params", {"points": [["1", "2"]]},
                                VehicleCommand("c", "a1", "waypoints", {"points": [[1, 2]]})),
    "tile index outside grid": _pack({**to_wire(tile_message(3)), "indices": {
        "dtype": "<u4", "shape": [3], "data": np.array([0, 1, 10**9], "<u4").tobytes()}}),
    "duplicate tile": _pack({**to_wire(tile_message(3)), "indices": {
        "dtype": "<u4", "shape": [3], "data": np.array([4, 4, 5], "<u4").tobytes()}}),
    "duplicate tile, unsorted": _pack({**to_wire(tile_message(3)), "indices": {
        "dtype": "<u4", "shape": [3], "data": np.array([5, 4, 5], "<u4").tobytes()}}),
    "negative prob": _pack({**to_wire(tile_message(2)), "probs": {
        "dtype": "<f4", "shape": [2], "data": np.array([0.5, -0.1], "<f4").tobytes()}}),
    "probs/indices length": _pack({**to_wire(tile_message(3)), "probs": {
        "dtype": "<f4", "shape": [2], "data": bytes(8)}}),
    "command kind": _mutate("kind", "selfdestruct", examples()[6]),
    "goto no position": _mutate("params", {"speed": 1.0}, examples()[6]),
    "link model": _mutate("spec", {"links": ["a1>a2"], "model": "magic"}, examples()[7]),
    "link p > 1": _mutate("spec", {"links": ["*"], "model": "bernoulli", "params": {"p": 2}},
                          examples()[7]),
    "link bad pair": _mutate("spec", {"links": ["a1-a2"], "model": "dropout"}, examples()[7]),
    "negative counter": _mutate("counters", {"rx": -1}, examples()[9]),
    "mission non-str key": _pack({**to_wire(examples()[5]), "document": {1: "x"}}),
    "mission nan": _mutate("document", {"x": [1.0, math.nan]}, examples()[5]),
    "mission too deep": _mutate("document", {"a": _deep(20)}, examples()[5]),
    "top level list": msgpack.packb([1, "particle_subset"]),
    "not msgpack": b"\xc1\xc1\xc1",
    "empty": b"",
    "trailing bytes": encode(examples()[0]) + b"\x00",
    "truncated": encode(particle_subset(10))[:-7],
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_payload_rejected_with_message_error(name):
    with pytest.raises(MessageError):
        decode(BAD[name])


def test_oversized_payload_rejected_before_parsing():
    with pytest.raises(MessageError, match="bytes"):
        decode(b"\x00" * (MAX_PAYLOAD_BYTES + 1))


def test_non_bytes_rejected():
    with pytest.raises(MessageError):
        decode("hello")  # type: ignore[arg-type]


def test_invalid_objects_cannot_be_built_or_encoded():
    with pytest.raises(MessageError):
        ParticleSubset("a1", "pf", 0.0, np.full((2, 2), np.nan), 10)
    with pytest.raises(MessageError):
        ParticleSubset("a1", "pf", 0.0, np.full((2, 2), 1e39), 10)  # float32 overflow
    with pytest.raises(MessageError):
        Bearing("a1", 0.0, 0.1, -1.0, 0.0, 0.0)
    with pytest.raises(MessageError):
        VehicleCommand("c", "a1", "waypoints", {"points": []})
    with pytest.raises(MessageError):
        encode({"v": 1})  # type: ignore[arg-type]


def test_link_command_normalises_defaults_and_clear():
    spec = {"links": ["*"], "model": "gilbert", "params": {"p_gb": 0.1, "p_bg": 0.3}}
    m = LinkCommand("c9", spec)
    assert m.spec["params"] == {"p_gb": 0.1, "p_bg": 0.3, "loss_good": 0.0, "loss_bad": 1.0}
    assert m.spec["start"] == 0.0 and m.spec["duration"] is None
    clear = decode(encode(LinkCommand("c10", {"links": ["a1>a2"]}, action="clear")))
    assert clear.action == "clear" and clear.spec["links"] == ["a1>a2"]


def test_estimate_from_estimator_duck_type():
    from agent.estimators.api import Estimate as ApiEstimate

    est = ApiEstimate(np.array([1.0, 2.0]), np.eye(2), np.array([1.0, 2.5]), None, 0.0, True)
    m = decode(encode(Estimate.from_estimator("a2", "bayes", 3.0, est)))
    assert m.lambda_max is None and m.dropout is True
    np.testing.assert_array_equal(m.tiled_mean, [1.0, 2.5])


def test_vehicle_state_equality_detects_difference():
    a = examples()[0]
    b = VehicleState(**{**a.__dict__, "east": a.east + 1.0})
    assert a != b


def test_fuzz_random_bytes_only_message_error():
    rng = np.random.default_rng(1234)
    rejected = 0
    for _ in range(3000):
        data = rng.integers(0, 256, size=int(rng.integers(0, 200)), dtype=np.uint8).tobytes()
        try:
            decode(data)
        except MessageError:
            rejected += 1
    assert rejected == 3000  # random bytes are never a valid message


def test_fuzz_mutated_valid_messages_only_message_error():
    rng = np.random.default_rng(99)
    seeds = [encode(m) for m in examples()]
    accepted = 0
    for i in range(6000):
        buf = bytearray(seeds[i % len(seeds)])
        for _ in range(int(rng.integers(1, 4))):
            op = rng.integers(0, 3)
            pos = int(rng.integers(0, len(buf)))
            if op == 0:
                buf[pos] = int(rng.integers(0, 256))
            elif op == 1:
                del buf[pos:pos + int(rng.integers(1, 8))]
            else:
                buf[pos:pos] = rng.integers(0, 256, size=int(rng.integers(1, 6))).astype(
                    np.uint8).tobytes()
        try:
            decode(bytes(buf))
            accepted += 1
        except MessageError:
            pass
    assert accepted < 6000  # the mutations really produce bad payloads


def test_fuzz_structured_garbage_values_only_message_error():
    rejected = 0
    garbage = [None, True, -1, 2**63, 1e308, math.nan, "", "x" * 5000, b"\x00", [], {}, [1, 2],
               {"dtype": "<f4", "shape": [1, 2], "data": b"\x00" * 8}, {"a": {"b": None}}]
    for msg in examples():
        w = to_wire(msg)
        for name in [k for k in w if k not in ("v", "t")]:
            for g in garbage:
                try:
                    decode(_pack({**w, name: g}), expected_type=type(msg))
                except MessageError:
                    rejected += 1
    assert rejected > 300


def test_arrays_are_read_only_and_a_callers_array_is_copied_but_wire_bytes_are_not():
    """Messages are immutable: an array passed in by code is copied (the caller may change
    it later); an array decoded from the wire views immutable bytes, so decode skips the
    copy (the hot receive path) and the result still cannot be written."""
    p = np.zeros((3, 2), dtype="<f4")
    m = ParticleSubset("a1", "pf", 1.0, p, 3)
    p[0, 0] = 9.0
    assert m.particles[0, 0] == 0.0 and not m.particles.flags.writeable
    got = decode(encode(m))
    assert not got.particles.flags.writeable
    with pytest.raises(ValueError):
        got.particles[0, 0] = 1.0
    assert got == m


def test_tile_indices_in_any_order_are_valid_only_duplicates_are_not():
    """Validation takes an O(n) path for sorted indices (what our grid sends) and sorts
    only otherwise; the rule is the same either way."""
    d = {**to_wire(tile_message(3)), "indices": {
        "dtype": "<u4", "shape": [3], "data": np.array([5, 1, 3], "<u4").tobytes()}}
    assert decode(_pack(d)).indices.tolist() == [5, 1, 3]


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [np.inf, 0.0], [-np.inf, 0.0],
                                 [np.inf, -np.inf]], ids=["nan", "inf", "-inf", "inf-inf"])
def test_an_array_already_of_its_dtype_is_still_checked_for_finite_values(bad):
    """A float32 array of the right shape (what gossip builds and what decode yields:
    no cast is needed) is still checked for its values: NaN, either infinity and both
    together must all be refused, built in code or decoded from the wire."""
    p = np.array([bad, [1.0, 2.0]], dtype="<f4")
    with pytest.raises(MessageError, match="not finite"):
        ParticleSubset("a1", "pf", 1.0, p, 2)
    wire = {**to_wire(particle_subset(1)), "particles": {
        "dtype": "<f4", "shape": [2, 2], "data": p.tobytes()}}
    with pytest.raises(MessageError, match="not finite"):
        decode(_pack(wire))


def test_a_non_contiguous_array_of_its_dtype_is_made_contiguous():
    """encode writes a bulk array's bytes as they are (no re-cast): what makes that right
    is that a message only ever holds C-contiguous arrays of their dtype."""
    p = np.zeros((4, 2), dtype="<f4")[::2]
    m = ParticleSubset("a1", "pf", 1.0, p, 2)
    assert m.particles.flags.c_contiguous and not m.particles.flags.writeable
    assert decode(encode(m)) == m

