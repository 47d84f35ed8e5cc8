"""One-pass consensus fusion (issue 15): every message of a step fused at once.

Pure estimator tests: the particle filter's one resample of the union with the
generalised M/M_j weights, the Bayes grid's sparse product, the one-by-one default for
kinds without a batch entry point, and the agent core calling it once per step.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from agent.config import parse_config
from agent.core import AgentCore
from agent.estimators import Area, EstimatorInputError, make_estimator
from agent.estimators.api import apply_one_by_one, fuse_consensus
from agent.estimators.dispersion import dispersion_fast, dispersion_mixture, lambda_max
from agent.estimators.resample import resample

AREA = Area(-100.0, -100.0, 100.0, 100.0)


def _cluster(centre, n, rng, spread=0.5):
    return (np.asarray(centre) + rng.normal(0.0, spread, (n, 2))).astype(np.float32)


# --------------------------------------------------------------------------- particle filter
def test_pf_one_message_is_the_papers_rule_draw_for_draw():
    """n = 1: own weight 1/(2M), received 1/(2 M_j), one resample (the rule of issue 2),
    with the same generator state: identical particles, so replays stay bit for bit."""
    rng = np.random.default_rng(0)
    f = make_estimator("pf", {"M": 500, "M_j": 50}, AREA, np.random.default_rng(1))
    ref_rng = copy.deepcopy(f.rng)
    own = f.particles
    q = _cluster([10, 10], 50, rng)
    assert f.apply_consensus_batch([("a2", q)]) == [None]
    w = np.r_[np.full(500, 0.5 / 500), np.full(50, 0.5 / 50)]
    expected = resample(np.concatenate((own, q)), w, 500, ref_rng, "multinomial")
    np.testing.assert_array_equal(f.particles, expected)
    assert f.estimate().lambda_max == lambda_max(dispersion_fast(own, q))


@pytest.mark.parametrize("n", [1, 3, 7])
def test_pf_batch_is_the_equal_mixture(n):
    """Own cloud and n received clouds in separate places: after one fused step each
    holds 1/(n+1) of the particles in expectation. M = 20,000: the share's binomial std
    is at most sqrt(0.25/20000) = 0.0035; tolerance 0.018 is 5 std."""
    rng = np.random.default_rng(n)
    f = make_estimator("pf", {"M": 20_000, "M_j": 100}, AREA, np.random.default_rng(7))
    f._p = _cluster([0, 0], 20_000, rng)
    centres = [(30.0 * np.cos(a), 30.0 * np.sin(a)) for a in np.arange(n) * 2 * np.pi / n]
    sizes = [100, 40, 250, 100, 10, 100, 77][:n]  # M_j may differ per sender
    msgs = [(f"a{j}", _cluster(c, s, rng)) for j, (c, s) in enumerate(zip(centres, sizes,
                                                                          strict=True))]
    assert f.apply_consensus_batch(msgs) == [None] * n
    p = f.particles
    assert p.shape == (20_000, 2)
    near_own = np.mean(np.hypot(p[:, 0], p[:, 1]) < 10)
    assert abs(near_own - 1 / (n + 1)) < 0.018
    for c in centres:
        share = np.mean(np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) < 10)
        assert abs(share - 1 / (n + 1)) < 0.018


def test_pf_batch_refuses_bad_messages_and_fuses_the_rest():
    rng = np.random.default_rng(3)
    f = make_estimator("pf", {"M": 1000}, AREA, np.random.default_rng(4))
    f._p = _cluster([0, 0], 1000, rng)
    good = _cluster([40, 0], 100, rng)
    out = f.apply_consensus_batch([("a2", np.full((5, 2), np.nan)), ("a3", good),
                                   ("", good), ("a4", np.full((5, 2), 1e6))])
    assert out[1] is None
    assert all(isinstance(out[i], EstimatorInputError) for i in (0, 2, 3))
    share = np.mean(f.particles[:, 0] > 20)  # one good message: half, std 0.016
    assert abs(share - 0.5) < 0.08
    before = f.particles
    assert isinstance(f.apply_consensus_batch([("a2", None)])[0], EstimatorInputError)
    np.testing.assert_array_equal(f.particles, before)  # nothing valid: untouched


def test_dispersion_of_a_mixture_matches_the_pooled_definition():
    """Equal-size clouds: the equal mixture is the pooled set, E by its definition."""
    rng = np.random.default_rng(9)
    p = _cluster([0, 0], 300, rng, 2.0)
    qs = [_cluster(c, 200, rng, 1.0) for c in ([5, 0], [0, 8], [-3, -3])]
    pooled = np.concatenate(qs)
    np.testing.assert_allclose(dispersion_mixture(p, qs), dispersion_fast(p, pooled),
                               rtol=1e-9)
    np.testing.assert_array_equal(dispersion_mixture(p, qs[:1]), dispersion_fast(p, qs[0]))


# --------------------------------------------------------------------------- Bayes grid
def _bayes_fleet(n):
    area = Area(-60.0, -20.0, 60.0, 100.0)
    fs = [make_estimator("bayes", {}, area, np.random.default_rng(i)) for i in range(n)]
    target = np.array([10.0, 50.0])
    for k, f in enumerate(fs):
        a = np.array([-50.0 + 100.0 * k / max(1, n - 1), 0.0])
        for _ in range(5):
            f.predict(a)
            f.update_bearing(a, float(np.arctan2(*(target - a)[::-1])))
    return fs


def _dense_product(f, payloads, n=None):
    """The reference: own x the geometric mean of the densified messages (each raised to
    1 / n, default their count), normalised, floored (for one message the paper's own x
    message)."""
    logp = np.log(f.probabilities)
    for idx, probs in payloads:
        m = f.densify(np.asarray(idx, np.int64), np.asarray(probs, np.float64))
        logp += np.log(m.ravel()) / (n or len(payloads))
    w = np.exp(logp - logp.max())
    return np.maximum(w / w.sum(), f.floor)


@pytest.mark.parametrize("n", [1, 4])
def test_bayes_batch_equals_the_dense_product(n):
    """The sparse pass gives the dense own x geometric mean of the messages (float64
    rounding: rtol 1e-9 on every tile with probability above 1e-12)."""
    fs = _bayes_fleet(n + 1)
    payloads = [g.consensus_payload() for g in fs[1:]]
    f = fs[0]
    expected = _dense_product(f, payloads)
    old = f.probabilities
    assert f.apply_consensus_batch([(f"a{j}", pl) for j, pl in enumerate(payloads)]) == \
        [None] * n
    got = f.probabilities
    big = expected > 1e-12
    np.testing.assert_allclose(got[big], expected[big], rtol=1e-9)
    assert abs(got.sum() - 1.0) < 1e-12
    listed = np.zeros(got.size, bool)
    for idx, _ in payloads:
        listed[idx] = True
    # the tiles no message lists keep their relative values (one common scale)
    ratio = got[~listed & (old > 1e-200)] / old[~listed & (old > 1e-200)]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)


def test_bayes_staggered_messages_fuse_like_simultaneous_ones():
    """Live, the peers' 2 Hz messages land in different steps: each must count 1 / n of
    a product (n = the peers heard within ``peer_window_steps``), as when all n land in
    one step, or the grid takes n products per gossip period (measured: the K = 16
    loopback's grid collapsed onto one tile, 12-28 m, against 4.3 m replayed)."""
    fs = _bayes_fleet(4)
    f, payloads = fs[0], [g.consensus_payload() for g in fs[1:]]
    for j, pl in enumerate(payloads):  # one a step: a steady fleet of 3 peers
        f.predict(np.zeros(2))
        f.apply_consensus_batch([(f"a{j}", pl)])
    f.predict(np.zeros(2))
    expected = _dense_product(f, payloads[:1], n=3)
    assert f.apply_consensus_batch([("a0", payloads[0])]) == [None]
    big = expected > 1e-12
    np.testing.assert_allclose(f.probabilities[big], expected[big], rtol=1e-9)
    # a peer not heard for the window no longer counts: alone again, a full product
    for _ in range(f.peer_window_steps):
        f.predict(np.zeros(2))
    expected = _dense_product(f, payloads[:1])
    f.apply_consensus_batch([("a0", payloads[0])])
    big = expected > 1e-12
    np.testing.assert_allclose(f.probabilities[big], expected[big], rtol=1e-9)


def test_bayes_the_same_message_n_times_counts_once():
    """Geometric mean: n copies of one message fuse like that message alone (plain
    multiplication would raise it to the n-th power)."""
    fs = _bayes_fleet(2)
    pl = fs[1].consensus_payload()
    f, g = fs[0], copy.deepcopy(fs[0])
    f.apply_consensus_batch([("a2", pl)])
    g.apply_consensus_batch([("a2", pl), ("a3", pl), ("a4", pl)])
    np.testing.assert_allclose(g.probabilities, f.probabilities, rtol=1e-9, atol=1e-300)


def test_bayes_a_message_listing_every_tile():
    """The uniform prior's message lists every tile (no unlisted mass): fusing it leaves
    the posterior as it was (a uniform factor), to rounding."""
    fs = _bayes_fleet(1)
    f = fs[0]
    g = make_estimator("bayes", {}, f.area, np.random.default_rng(9))
    idx, probs = g.consensus_payload()
    assert idx.size == f.grid.n
    before = f.probabilities
    assert f.apply_consensus_batch([("a2", (idx, probs)), ("a3", (idx, probs))]) == [None] * 2
    np.testing.assert_allclose(f.probabilities, before, rtol=1e-10, atol=1e-300)


def test_bayes_one_message_matches_apply_consensus_and_refuses_bad_ones():
    fs = _bayes_fleet(3)
    pl = fs[1].consensus_payload()
    f, g = fs[0], copy.deepcopy(fs[0])
    f.apply_consensus("a2", pl)
    out = g.apply_consensus_batch([("a3", (np.array([0, 0]), np.array([0.1, 0.1]))),
                                   ("a2", pl)])
    assert isinstance(out[0], EstimatorInputError) and out[1] is None
    np.testing.assert_array_equal(f.probabilities, g.probabilities)
    assert f.estimate().lambda_max == g.estimate().lambda_max


def test_bayes_channel_fusion_applies_one_by_one():
    fs = _bayes_fleet(3)
    f = make_estimator("bayes", {"fusion": "channel"}, fs[0].area, np.random.default_rng(0))
    g = copy.deepcopy(f)
    msgs = [("a2", fs[1].consensus_payload()), ("a3", fs[2].consensus_payload())]
    assert f.apply_consensus_batch(msgs) == [None, None]
    for s, pl in msgs:
        g.apply_consensus(s, pl)
    np.testing.assert_array_equal(f.probabilities, g.probabilities)


# --------------------------------------------------------------------------- the contract
class _OneByOne:
    """A kind without a batch entry point (like any kind written before issue 15)."""

    kind = "pf"

    def __init__(self) -> None:
        self.applied: list[str] = []

    def apply_consensus(self, sender, payload) -> None:
        if payload is None:
            raise EstimatorInputError("bad")
        self.applied.append(sender)


def test_fuse_consensus_falls_back_to_one_by_one():
    e = _OneByOne()
    out = fuse_consensus(e, [("a2", 1), ("a3", None), ("a4", 2)])
    assert e.applied == ["a2", "a4"]
    assert out[0] is None and isinstance(out[1], EstimatorInputError) and out[2] is None
    assert fuse_consensus(e, []) == []
    assert apply_one_by_one(e, [("a5", 3)]) == [None] and e.applied[-1] == "a5"


def test_core_fuses_a_steps_messages_in_one_call():
    """Three senders' messages arrive before a step: one batch call with all three, in
    arrival order; a refused one is reported as a rejection, the others as applied."""
    calls: list[list[str]] = []

    class Spy:
        kind = "pf"

        def __init__(self, inner) -> None:
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def apply_consensus_batch(self, messages):
            calls.append([s for s, _ in messages])
            return self.inner.apply_consensus_batch(messages)

    def factory(kind, params, area, rng):
        return Spy(make_estimator(kind, params, area, rng))

    from tests.fleetdoc import mission, running

    cfg, ap = running("a1", 1, mission(filters=[
        {"name": "pf", "kind": "pf", "params": {"num_particles": 500}}]))
    core = AgentCore(cfg, ap, estimator_factory=factory)
    core.on_own_state(0.0, np.array([0.0, 0.0]), 0.0)
    core.step(0.0)
    rng = np.random.default_rng(2)
    for s in ("a2", "a3", "a4"):
        assert core.on_consensus(0.05, s, "pf", _cluster([10, 50], 100, rng)).accepted
    core.on_consensus(0.06, "a5", "pf", np.full((3, 2), np.nan))
    out = core.step(0.1)
    assert calls[-1] == ["a2", "a3", "a4", "a5"]
    assert out.filters[0].consensus_applied == ("a2", "a3", "a4")
    assert [(r.sender, r.filter) for r in out.rejected] == [("a5", "pf")]


def test_sixteen_agents_track_with_pure_cores():
    """K = 16 on mission 1's layout, the 16 pure agent cores gossiping every message to
    every peer (no network, no CPU contention): every filter of every agent tracks a
    1 m/s target within the K = 2 loopback bound (6 m RMSE after a 10 s warm-up).
    Measured: worst agent and filter 3.7 m (a16, bayes); 500 particles keep it short."""
    import sim.missions
    from agent.applied import applied
    from agent.layout import with_agents
    from sim.missions import vehicle_config, with_particles

    m = with_particles(with_agents(sim.missions.load(1), 16), 500)
    ids = [v.id for v in m.agents]
    cores = []
    for i, v in enumerate(m.agents):
        d = vehicle_config(m, v.id, 1 + 10 * i)
        d["mavlink"] = {"endpoint": "udpin:127.0.0.1:1"}
        cfg = parse_config(d)
        c = AgentCore(cfg, applied(cfg, m))
        c.on_own_state(0.0, np.array(v.start), 0.0)
        cores.append(c)
    err: dict[str, list[float]] = {}
    for k in range(250):
        t = 0.1 * k
        target = np.array([25.0 + 30.0 * np.sin(t / 30.0), 45.0])
        outs = []
        for i, c in enumerate(cores):
            c.on_target_truth(t, target)
            outs.append(c.step(t + 0.001 * i))
        for i, o in enumerate(outs):
            for f in o.filters:
                if t >= 10.0:
                    err.setdefault(f"{ids[i]}/{f.name}", []).append(
                        float(np.hypot(*(f.estimate.mean - target))))
                if f.gossip is not None:
                    for j, c in enumerate(cores):
                        if j != i:
                            c.on_consensus(t + 0.05, ids[i], f.key, f.gossip)
    rmse = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    assert len(rmse) == 16 * len(m.agent.filters)  # every agent, every mission filter
    worst = max(rmse, key=rmse.get)
    assert rmse[worst] < 6.0, (worst, rmse[worst])
