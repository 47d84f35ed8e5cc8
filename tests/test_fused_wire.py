"""pf-fused on the wire: its BearingBatch travels in a ParticleSubset's optional fields
(protocol/README.md), within pf's per-message byte budget, and round-trips through
agent/publish.py and agent/feed.py unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimators import Area, make_estimator
from agent.feed import consensus_payload
from agent.publish import gossip_message
from protocol import MessageError, decode, encode
from protocol.messages import ParticleSubset

AREA = Area(-35.0, 10.0, 85.0, 90.0)


def _fused_after(n_bearings: int, **params):
    f = make_estimator("pf-fused", params, AREA, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(n_bearings):
        f.predict(np.zeros(2))
        f.update_bearing(np.array([0.5, -0.25]), 1.0 + 0.01 * rng.standard_normal())
    return f


@pytest.mark.parametrize("m_j", [20, 100, 400])
def test_a_full_pf_fused_message_is_no_larger_than_pfs(m_j):
    """Same filter key length, same sender: a full batch (bearings_per_msg of them) must
    not exceed a ParticleSubset of M_j particles. Measured at M_j = 100, key "f":
    pf 902 B, pf-fused 896 B (30 bearings)."""
    pf = make_estimator("pf", {"M_j": m_j}, AREA, np.random.default_rng(0))
    fu = _fused_after(600, M_j=m_j)
    a = encode(gossip_message(pf, "a1", "f", 1.7e9, pf.consensus_payload()))
    payload = fu.consensus_payload()
    assert payload.seq.size == fu.bearings_per_msg
    b = encode(gossip_message(fu, "a1", "f", 1.7e9, payload))
    assert len(b) <= len(a), (len(b), len(a))
    assert len(a) - len(b) < 24 + 8  # and the budget is used (less than a bearing left)


def test_batch_round_trips_through_publish_and_feed():
    fu = _fused_after(40)
    sent = fu.consensus_payload()
    msg = decode(encode(gossip_message(fu, "a1", "pf-fused", 12.5, sent)), ParticleSubset)
    assert msg.particles.shape == (0, 2) and msg.total == fu.M
    got = consensus_payload(msg)
    np.testing.assert_array_equal(got.seq, sent.seq)
    np.testing.assert_allclose(got.age, sent.age, rtol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(got.obs, sent.obs, rtol=1e-6, atol=1e-6)
    other = make_estimator("pf-fused", {}, AREA, np.random.default_rng(3))
    other.predict(np.array([50.0, 0.0]))
    other.apply_consensus("a1", got)
    assert len(other._seen["a1"]) == 30


def test_pf_messages_are_unchanged_and_bearing_fields_are_validated():
    pf = make_estimator("pf", {}, AREA, np.random.default_rng(0))
    wire = encode(gossip_message(pf, "a1", "pf", 1.0, pf.consensus_payload()))
    assert b"bearing" not in wire  # optional fields absent: pf's bytes as before
    assert decode(wire).bearings is None
    ok = dict(sender="a1", filter="f", time=1.0, total=5)
    with pytest.raises(MessageError):  # no particles and no bearings
        ParticleSubset(particles=np.zeros((0, 2)), **ok)
    with pytest.raises(MessageError):  # only one of the two fields
        ParticleSubset(particles=np.zeros((0, 2)), bearings=np.ones((1, 5)), **ok)
    with pytest.raises(MessageError):  # duplicate sequence numbers
        ParticleSubset(particles=np.zeros((0, 2)), bearing_seq=np.array([3, 3]),
                       bearings=np.ones((2, 5)), **ok)
    with pytest.raises(MessageError):  # sigma 0
        ParticleSubset(particles=np.zeros((0, 2)), bearing_seq=np.array([3]),
                       bearings=np.array([[0.0, 1.0, 2.0, 0.5, 0.0]]), **ok)
