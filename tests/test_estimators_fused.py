"""pf-fused (agent/estimators/fused.py): bearing exchange, each bearing applied once.

Unit tests on the pure estimator, driven like AgentCore drives it (predict, own bearing,
then the neighbour's payload of the previous step), in mission-1 geometry: agents at
(0, 0) and (50, 0), target 45 m in front of their baseline, sigma 1.5 deg, 10 Hz steps,
gossip every 5 steps (2 Hz).
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimators import Area, EstimatorInputError, make_estimator
from agent.estimators.api import BearingBatch

AREA = Area(-35.0, 10.0, 85.0, 90.0)
AGENTS = (np.array([0.0, 0.0]), np.array([50.0, 0.0]))
SIGMA = np.radians(1.5)


def _pair(seed: int = 0, kind: str = "pf-fused", **params):
    return [make_estimator(kind, {"sigma_deg": 1.5, **params}, AREA,
                           np.random.default_rng([seed, i])) for i in range(2)]


def _run(filters, steps, target, rng, sensors=True, link=lambda k: True, gossip_every=5,
         start=0):
    """Drive two filters ``steps`` steps; ``target(k)`` the truth, ``link(k)`` whether
    messages sent at step k arrive (at step k + 1). Returns the last payloads."""
    inbox: list[tuple[int, object]] = []
    for k in range(start, start + steps):
        for i, f in enumerate(filters):
            f.predict(AGENTS[i])
            if sensors:
                d = target(k) - AGENTS[i]
                f.update_bearing(AGENTS[i], np.arctan2(d[1], d[0]) + SIGMA * rng.standard_normal())
            for j, payload in inbox:
                if j != i:
                    f.apply_consensus(f"a{j}", payload)
        inbox = []
        if k % gossip_every == 0 and link(k):
            inbox = [(i, f.consensus_payload()) for i, f in enumerate(filters)]
        elif k % gossip_every == 0:
            for f in filters:
                f.consensus_payload()  # sent, lost on the way
    return inbox


def _static(k):
    return np.array([25.0, 45.0])


def _trace(f) -> float:
    return float(np.trace(f.estimate().cov))


#: growth of trace(cov) per step without information: eq. (2) adds r_max^2 / 6 per axis
DIFFUSION = 2 * 0.8**2 / 6


def test_sensors_off_exchanging_for_minutes_never_shrinks_the_covariance():
    """The double-counting test: 2 minutes of gossip without a bearing must not make
    either agent more certain. pf-fused only exchanges bearings, and every resend of an
    old bearing is a duplicate, so the clouds only diffuse: every 10 s the trace must
    grow by at least half of what eq. (2) adds (100 x 0.213 m^2; the rest is slack for
    the resampling noise of M = 500 particles, a few %; pf-fused's damped
    constant-velocity model spreads faster than that once its velocities have spread).
    The Bayes grid's product fails this (next test), so the test can fail."""
    rng = np.random.default_rng(1)
    fs = _pair(M=500)
    _run(fs, 100, _static, rng)  # 10 s with sensors: converged
    traces = [[_trace(f)] for f in fs]
    for block in range(12):  # 12 x 10 s = 2 min, sensors off
        _run(fs, 100, _static, rng, sensors=False, start=100 + 100 * block)
        for i, f in enumerate(fs):
            traces[i].append(_trace(f))
    for tr in traces:
        assert all(b - a > 0.5 * 100 * DIFFUSION for a, b in zip(tr, tr[1:], strict=False)), tr


def test_bayes_product_gains_certainty_from_nothing():
    """Counter-example: the grid's product counts the shared information again at every
    exchange; with sensors off its covariance settles where the product's shrinking
    balances the diffusion (~0.7 m^2 here) instead of growing by 21 m^2 per 10 s."""
    rng = np.random.default_rng(1)
    area = Area(0.0, 20.0, 50.0, 70.0)
    fs = [make_estimator("bayes", {"sigma_deg": 1.5}, area, np.random.default_rng(i))
          for i in range(2)]
    _run(fs, 30, _static, rng)
    before = [_trace(f) for f in fs]
    _run(fs, 100, _static, rng, sensors=False, start=30)
    assert all(_trace(f) - b < 0.5 * 100 * DIFFUSION for f, b in zip(fs, before, strict=True))


def test_chernoff_grid_does_not_gain_certainty_from_nothing():
    """The grid's ``fusion = "chernoff"`` (geometric mean, w = 1/2) passes the same test:
    with sensors off the exchanged distributions are (nearly) the same, so their
    geometric mean is too and only the diffusion acts (same bound as above)."""
    rng = np.random.default_rng(1)
    area = Area(0.0, 20.0, 50.0, 70.0)
    fs = [make_estimator("bayes", {"sigma_deg": 1.5, "fusion": "chernoff"}, area,
                         np.random.default_rng(i)) for i in range(2)]
    _run(fs, 30, _static, rng)
    before = [_trace(f) for f in fs]
    _run(fs, 100, _static, rng, sensors=False, start=30)
    assert all(_trace(f) - b > 0.5 * 100 * DIFFUSION for f, b in zip(fs, before, strict=True))


def test_a_duplicate_batch_changes_nothing():
    rng = np.random.default_rng(2)
    a, b = _pair(2)
    _run([a, b], 20, _static, rng)
    payload = a.consensus_payload()
    b.predict(AGENTS[1])
    b.apply_consensus("a0", payload)
    snap = b.particles
    b.apply_consensus("a0", payload)  # the same bearings again: no-op, no randomness used
    np.testing.assert_array_equal(b.particles, snap)


def _exchange_and_centralised(seed: int):
    """Two agents exchanging for 151 steps, and one filter given both agents' bearings
    at their steps (a pf-fused that exchanges nothing: the same motion model); returns
    ``(pair estimates, centralised estimate)``."""
    rng = np.random.default_rng([seed, 7])
    fs = _pair(seed)
    cent = make_estimator("pf-fused", {"sigma_deg": 1.5}, AREA, np.random.default_rng([seed, 99]))
    inbox = []
    for k in range(151):
        zs = []
        for i, f in enumerate(fs):
            f.predict(AGENTS[i])
            d = _static(k) - AGENTS[i]
            z = np.arctan2(d[1], d[0]) + SIGMA * rng.standard_normal()
            zs.append(z)
            f.update_bearing(AGENTS[i], z)
            for j, payload in inbox:
                if j != i:
                    f.apply_consensus(f"a{j}", payload)
        cent.predict(AGENTS[0])
        for i, z in enumerate(zs):
            cent.update_bearing(AGENTS[i], z)
        inbox = [(i, f.consensus_payload()) for i, f in enumerate(fs)] if k % 5 == 0 else []
    for i, f in enumerate(fs):  # one more step, no bearings: the last gossip arrives
        f.predict(AGENTS[i])
        for j, payload in inbox:
            if j != i:
                f.apply_consensus(f"a{j}", payload)
    cent.predict(AGENTS[0])
    return [f.estimate() for f in fs], cent.estimate()


def test_equals_the_centralised_filter_when_nothing_is_lost():
    """Two agents exchanging vs one filter given both agents' bearings at their steps:
    the same posterior up to Monte-Carlo noise, averaged over four seeds.

    One seed is one draw of that noise, and which draw a seed gives can depend on the
    host: the seed this test once used gave a covariance ratio of 1.65 on an AVX2-only
    host (numpy 2.3 and 2.4 alike, every commit back to when it passed in CI), most
    likely because numpy's SIMD paths for arctan2/sin differ in the last bits between
    CPUs and a particle filter amplifies them. Over
    seeds 1-12 on one host the per-agent ratio trace(cov) / trace(cov of the
    centralised filter) was 0.66-1.26 (mean 0.98, std 0.17) and the distance between
    the means 0.02-0.51 m (mean 0.16 m). The mean of four seeds' ratios (eight
    agents, two per seed correlated, so ~4 independent draws) has a std of ~0.09:
    within 0.3 of 1 is more than 3 sigma, and still rejects double counting: the
    peer's bearings counted twice make the information 3/2 of the centralised one (a
    ratio of ~2/3), and every further exchange shrinks it more. The mean distance is
    bounded at 0.4 m (2.5x what was seen; a biased fusion would move the means by
    metres)."""
    ratios, dists = [], []
    for seed in (1, 2, 3, 4):
        pair, c = _exchange_and_centralised(seed)
        for e in pair:
            ratios.append(np.trace(e.cov) / np.trace(c.cov))
            dists.append(np.linalg.norm(e.mean - c.mean))
    assert abs(np.mean(ratios) - 1) < 0.3, ratios
    assert np.mean(dists) < 0.4, dists

def test_bearings_missed_in_a_dropout_are_replayed_once_each():
    """After a 10 s dropout the sender's resend cycle delivers every bearing of its
    window (20 s): within history / (30 - 5) = 8 messages, 4 s at 2 Hz."""
    rng = np.random.default_rng(4)
    fs = _pair(4)
    _run(fs, 50, _static, rng)
    _run(fs, 100, _static, rng, link=lambda k: False, start=50)  # dropout 5..15 s
    _run(fs, 60, _static, rng, start=150)  # 6 s of gossip again
    a, b = fs
    got = set(b._seen["a0"])
    sent = {s for s, *_ in a._own if s <= a._last_sent}  # a0's window, but the 4 newest
    assert sent <= got  # every bearing of a0's window sent so far reached a1
    assert got == set(range(a._last_sent + 1))  # and every older one, before the dropout
    assert b.stale_bearings == 0 and b.replayed_steps > 100
    assert np.linalg.norm(b.estimate().mean - _static(0)) < 1.5


def _bearing_steps(f, steps: int, gossip_every: int = 5) -> None:
    """``steps`` steps of own bearings, a message every ``gossip_every`` (sent, lost)."""
    for k in range(steps):
        f.predict(AGENTS[0])
        f.update_bearing(AGENTS[0], 1.0)
        if k % gossip_every == 0:
            f.consensus_payload()


def test_after_a_dropout_a_catch_up_resends_the_window_within_a_second():
    """Leaving dropout mode, ``gossip_now`` asks for a message at every step (catch_up_hz
    10 = the step rate) until the resend cycle has covered the window once: 20 s of
    bearings at 30 - 1 new = 29 old ones a message is 7 messages; then nothing but the
    2 Hz schedule. Every message keeps the budget."""
    (a,) = _pair(6)[:1]
    _bearing_steps(a, 100)
    a.set_dropout(True)
    _bearing_steps(a, 150)  # a 15 s dropout: its messages are lost
    assert not a.gossip_now()  # in dropout: the schedule only
    a.set_dropout(False)
    sent, messages = set(), 0
    for _ in range(30):
        a.predict(AGENTS[0])
        a.update_bearing(AGENTS[0], 1.0)
        if a.gossip_now():
            p = a.consensus_payload()
            assert p.seq.size <= a.bearings_per_msg
            sent |= set(p.seq.tolist())
            messages += 1
            k_end = a._k
    window = {s for s, k, *_ in a._own if k_end - a.history < k <= k_end}
    assert window <= sent  # the whole window as it was at the last catch-up message
    assert messages == 7, messages
    assert not a.gossip_now()


def test_a_catch_up_ends_when_the_window_fits_in_one_message():
    """A short window (a slow sensor, or soon after the start): the first message after
    the dropout holds all of it, and the catch-up ends there."""
    (a,) = _pair(8)[:1]
    _bearing_steps(a, 12)
    a.set_dropout(True)
    _bearing_steps(a, 12)
    a.set_dropout(False)
    a.predict(AGENTS[0])
    assert a.gossip_now()
    assert a.consensus_payload().seq.size == 24  # every bearing it has
    a.predict(AGENTS[0])
    assert not a.gossip_now()


def test_no_catch_up_without_a_dropout_or_when_off():
    (a,) = _pair(7)[:1]
    (off,) = _pair(7, catch_up_hz=0.0)[:1]
    for f in (a, off):
        _bearing_steps(f, 50)
        assert not f.gossip_now()  # never in dropout: nothing to catch up
    off.set_dropout(True)
    _bearing_steps(off, 50)
    off.set_dropout(False)
    off.predict(AGENTS[0])
    assert not off.gossip_now()


def test_gossip_carries_the_newest_bearings_first_and_at_most_the_budget():
    rng = np.random.default_rng(5)
    (a,) = _pair(5)[:1]
    for _ in range(60):
        a.predict(AGENTS[0])
        a.update_bearing(AGENTS[0], 1.0 + 0.01 * rng.standard_normal())
    p = a.consensus_payload()
    assert p.seq.size == a.bearings_per_msg == 30
    np.testing.assert_array_equal(p.seq, np.arange(59, 29, -1))
    np.testing.assert_allclose(p.age, np.arange(30) * 0.1, atol=1e-9)
    for _ in range(5):
        a.predict(AGENTS[0])
        a.update_bearing(AGENTS[0], 1.0)
    q = a.consensus_payload()  # 5 new ones, then the resend cycle below the cursor
    np.testing.assert_array_equal(q.seq[:5], np.arange(64, 59, -1))
    assert set(q.seq[5:].tolist()) <= set(range(60))
    assert q.seq[5] < 30  # the cycle continues where the last message stopped


@pytest.mark.parametrize("payload", [
    np.zeros((10, 2)),
    BearingBatch(np.array([0, 0]), np.zeros(2), np.tile([0.0, 0.0, 1.0, 0.02], (2, 1))),
    BearingBatch(np.array([0]), np.array([-1.0]), np.array([[0.0, 0.0, 1.0, 0.02]])),
    BearingBatch(np.array([0]), np.zeros(1), np.array([[0.0, 0.0, np.nan, 0.02]])),
    BearingBatch(np.array([0]), np.zeros(1), np.array([[0.0, 0.0, 1.0, 0.0]])),
    BearingBatch(np.array([0]), np.zeros(1), np.array([[1e6, 0.0, 1.0, 0.02]])),
    BearingBatch(np.array([0.5]), np.zeros(1), np.array([[0.0, 0.0, 1.0, 0.02]])),
    BearingBatch(np.array([0]), np.zeros(2), np.array([[0.0, 0.0, 1.0, 0.02]])),
    BearingBatch(np.arange(9), np.zeros(9), np.tile([0.0, 0.0, 1.0, 0.02], (9, 1))),
])
def test_malformed_payloads_are_refused_untouched(payload):
    (f,) = _pair(6)[:1]
    f.predict(AGENTS[0])
    before = f.particles
    with pytest.raises(EstimatorInputError):
        f.apply_consensus("a1", payload)
    np.testing.assert_array_equal(f.particles, before)
    assert f._seen.get("a1", {}) == {}


def test_pf_refuses_a_bearing_batch():
    pf = make_estimator("pf", {}, AREA, np.random.default_rng(0))
    with pytest.raises(EstimatorInputError):
        pf.apply_consensus("a1", BearingBatch(np.zeros(0, int), np.zeros(0), np.zeros((0, 4))))


def test_too_old_bearings_are_counted_not_applied():
    (f,) = _pair(7, history_s=2.0)[:1]
    for _ in range(50):
        f.predict(AGENTS[0])
    before = f.particles
    f.apply_consensus("a1", BearingBatch(np.array([0]), np.array([3.0]),
                                         np.array([[50.0, 0.0, 2.0, 0.03]])))
    assert f.stale_bearings == 1
    np.testing.assert_array_equal(f.particles, before)


def _old_batch(seq0: int, n: int, age_s: float, x: float) -> BearingBatch:
    """``n`` bearings of one sender, numbered from ``seq0``, ``age_s`` old, taken at
    (x, 0) towards the static target."""
    d = _static(0) - np.array([x, 0.0])
    obs = np.tile([x, 0.0, np.arctan2(d[1], d[0]), SIGMA], (n, 1))
    return BearingBatch(np.arange(seq0, seq0 + n), np.full(n, age_s), obs)


def test_one_steps_messages_from_many_senders_are_reprocessed_once():
    """Issue 15: fifteen senders' late bearings in one step cost one rewind, not fifteen,
    and file exactly the same bearings at the same steps as fifteen separate calls."""
    batch, single = (make_estimator("pf-fused", {"sigma_deg": 1.5}, AREA,
                                    np.random.default_rng(3)) for _ in range(2))
    for f in (batch, single):
        for _ in range(30):
            f.predict(AGENTS[0])
    msgs = [(f"a{j}", _old_batch(0, 3, 0.1 * (1 + j % 5), 10.0 + j)) for j in range(15)]
    errs = batch.apply_consensus_batch(msgs)
    for sender, payload in msgs:
        single.apply_consensus(sender, payload)
    assert errs == [None] * 15
    assert batch._applied == single._applied
    # the oldest bearings are 0.5 s old, of step k - 6 (one step of transit): steps
    # k - 6 .. k reprocessed once; fifteen calls in one step wait for one reprocessing
    # too (at most one per fuse_every_s), at the next predict
    assert batch.replayed_steps == 7
    assert single.replayed_steps == 3  # the first call's (0.1 s old: steps k - 2 .. k)
    for _ in range(3):
        single.predict(AGENTS[0])
    assert single.replayed_steps == 3
    single.predict(AGENTS[0])  # 4 steps after the first: steps k - 6 .. k + 3 at once
    assert single.replayed_steps == 3 + 10


def test_messages_at_every_step_are_reprocessed_once_per_fuse_every():
    """Issue 15: from many senders a message lands at almost every step; reprocessing
    waits so that it runs once per ``fuse_every_s`` (0.4 s: 4 steps), from the oldest
    bearing filed meanwhile, instead of at every step."""
    f = make_estimator("pf-fused", {"sigma_deg": 1.5}, AREA, np.random.default_rng(5))
    for _ in range(30):
        f.predict(AGENTS[0])
    assert f.fuse_every == 4
    done = []
    for step in range(12):  # one sender's 5 new bearings, 0.1-0.5 s old, every step
        f.apply_consensus(f"a{1 + step}", _old_batch(0, 5, 0.1 * (1 + step % 5), 30.0))
        done.append(f.replayed_steps)
        f.predict(AGENTS[0])
    # reprocessed at the first message and then every 4th step only
    assert [j for j in range(1, 12) if done[j] != done[j - 1]] == [4, 8]
    assert sum(len(v) for v in f._applied.values()) == 12 * 5  # nothing lost, all filed
    assert f._due is None  # the 4th step's predict brought the last ones in
    f.apply_consensus("a99", _old_batch(0, 5, 0.3, 30.0))  # right after: it waits ...
    for _ in range(4):
        assert f._due is not None
        f.predict(AGENTS[0])
    assert f._due is None  # ... at most 4 steps (fuse_every_s), whether or not more come


def test_one_sender_at_2_hz_never_waits():
    """A fleet of two (gossip every 5 steps) reprocesses at each message, as before."""
    f = make_estimator("pf-fused", {"sigma_deg": 1.5}, AREA, np.random.default_rng(6))
    for i in range(60):
        if i % 5 == 0 and i > 10:
            before = f.replayed_steps
            f.apply_consensus("a2", _old_batch(i, 5, 0.5, 50.0))
            assert f.replayed_steps > before and f._due is None
        f.predict(AGENTS[0])


def test_a_bad_message_in_a_batch_is_refused_alone():
    f = make_estimator("pf-fused", {"sigma_deg": 1.5}, AREA, np.random.default_rng(4))
    for _ in range(5):
        f.predict(AGENTS[0])
    bad = BearingBatch(np.array([0]), np.array([-1.0]), np.zeros((1, 4)))
    errs = f.apply_consensus_batch([("a1", bad), ("a2", _old_batch(0, 2, 0.1, 20.0))])
    assert isinstance(errs[0], EstimatorInputError) and errs[1] is None
    assert sum(len(v) for v in f._applied.values()) == 2
