"""The link models of issue 23 (bipcons.linkmodels) in the master: the modes they draw against
their closed forms, the freshest-sample arrival rule, forced modes, quantizers, and each model
through the scenario file, ``bipcons run`` and ``bipcons.cosimulate``."""

from __future__ import annotations

import numpy as np
import pytest
from test_links import Timed, pair

from bipcons.errors import SimulationError
from bipcons.linkmodels import DelayPMF, GilbertElliott, Quantizer, Schedule
from bipcons.orchestrator.execution import Connection, Execution
from bipcons.orchestrator.manipulators import LinkEffects, LinkEntry
from bipcons.orchestrator.observers import Recorder
from bipcons.plan import Plan


def effects(entry, *, seed=0):
    """LinkEffects of one entry set up on the mock pair (for drawing modes)."""
    _, _, fx = pair([entry], seed=seed, k=1)
    return fx


def pair_with(fx, k):
    """The mock pair src -> d under the (possibly forced) LinkEffects ``fx``, k steps."""
    log: list = []
    a, d = Timed("src", "source", log), Timed("d", "delay", log)
    rec = Recorder(["src.y", "d.y"], every=1, capacity=k + 2)
    with Execution([a, d], [Connection("src.y", "d.u")], h=0.1, observers=[rec], links=fx) as ex:
        ex.run_until(k)
    return rec.data[:rec.n]


def drawn(fx, K):
    """The modes of steps 0 .. K - 1, ``(K, links)``: ``modes(k)`` for the first steps, then
    whole blocks at once (the same draws, faster than K calls)."""
    head = min(K, 50)
    first = np.array([fx.modes(k).copy() for k in range(head)]).reshape(head, -1)
    blocks = [fx._block(b)[1] for b in range(-(-K // fx.BLOCK))]
    allm = np.concatenate(blocks, axis=1).T[:K]
    np.testing.assert_array_equal(allm[:head], first)
    return allm


# --------------------------------------------------------------------------- the contract
def test_old_models_as_modes_fixed_delay_and_iid_loss():
    fx = effects(LinkEntry("d.u", "src->d", delay=3, loss=0.25), seed=4)
    m = drawn(fx, 20000)[:, 0]
    assert set(np.unique(m)) == {-1, 3}
    assert abs((m == -1).mean() - 0.25) < 4 * np.sqrt(0.25 * 0.75 / 20000)
    # the modes are the loss draws of the original path: mode -1 exactly where lost(k)
    fx2 = effects(LinkEntry("d.u", "src->d", delay=3, loss=0.25), seed=4)
    np.testing.assert_array_equal(m == -1, [bool(fx2.lost(k)[0]) for k in range(20000)])


@pytest.mark.parametrize("entry", [
    LinkEntry("d.u", "src->d", delay=2, loss=0.3),
    LinkEntry("d.u", "src->d", loss=0.5),
    LinkEntry("d.u", "src->d", delay=4)])
def test_forcing_the_drawn_modes_gives_the_fast_path_bit_for_bit(entry):
    """The modes' path (every model) against the original fast path of a fixed delay and
    i.i.d. loss: the same values, the same samples_lost count aside (forced runs count none)."""
    fast, _, _ = pair([entry], seed=7, k=300)
    ref = effects(entry, seed=7)
    modes = drawn(ref, 301)
    fx = LinkEffects([entry], seed=7)
    fx.force_modes(lambda k: modes[k])
    np.testing.assert_array_equal(pair_with(fx, 300), fast)


def test_held_names_every_cell_and_the_hold():
    fx = effects(LinkEntry("d.u", "src->d", delay=2, loss=0.1))
    names = [n for n, _, _ in fx.held(5)]
    assert names == ["fifo:d.u[0]", "fifo:d.u[1]", "last:d.u"]
    slots = [s for _, _, s in fx.held(5)]
    assert slots[:2] == [1, 0] and slots[2] == fx._hold_slot
    # a delay alone cannot hold: no "last" cell (the stability analysis' cells unchanged)
    assert [n for n, _, _ in effects(LinkEntry("d.u", "src->d", delay=2)).held(0)] == \
        ["fifo:d.u[0]", "fifo:d.u[1]"]


def test_forced_modes_out_of_range_are_refused():
    fx = LinkEffects([LinkEntry("d.u", "src->d", delay=2)])
    fx.force_modes(lambda k: np.array([3]))
    with pytest.raises(ValueError, match=r"forced mode 3 at step 0 on link src->d: expected -1 \.\. 2 without -1"):
        pair_with(fx, 3)


def test_forced_modes_deliver_the_sample_of_that_age():
    """src's output at step k is k: the value delivered at step k under mode a is k - a (0
    before step 0: the t0 value), and the held one under -1."""
    fx = LinkEffects([LinkEntry("d.u", "src->d", delay_pmf=DelayPMF(((0, 0.5), (3, 0.5))))])
    seq = np.array([0, 3, 1, -1, -1, 2, 0, 3, -1, 1, 0, 2])
    fx.force_modes(lambda k: seq[k:k + 1])
    got = pair_with(fx, len(seq))[1:, 1]       # d.y(k+1): what d held over step k
    want, last = [], 0.0
    for k, a in enumerate(seq):
        last = last if a < 0 else max(k - a, 0)
        want.append(last)
    np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------- each model's law
class Given(DelayPMF):
    """A delay pmf whose draws are a given sequence (then 0): a hand-built arrival pattern."""

    def __init__(self, delays, D):
        object.__setattr__(self, "pmf", ((0, 0.5), (D, 0.5)))
        object.__setattr__(self, "_seq", np.asarray(delays, dtype=np.intp))

    def draw(self, rng, n):
        out = np.zeros(n, dtype=np.intp)
        out[:len(self._seq)] = self._seq[:n]
        return out


def freshest(delays, closed, K, gated):
    """The arrival rule by brute force: the mode at each step k from the delays and the closed
    steps (the contract: the freshest sample arrived; -1 when nothing newer on a gated link)."""
    out, held = [], -1
    for k in range(K):
        arrived = [j for j in range(k + 1) if j + delays[j] <= k and not closed[j + delays[j]]]
        j = max(arrived, default=-1)
        if j > held:
            out.append(k - j)
            held = j
        else:
            out.append(-1 if gated or held < 0 else k - held)
    return np.array(out)


def test_the_freshest_sample_rule_on_a_hand_built_sequence():
    # sample j arrives at j + d_j: j0 at 2 (after j1: discarded), j2 at 5 with j4 and j5
    fx = effects(LinkEntry("d.u", "src->d", delay_pmf=Given([2, 0, 3, 0, 1, 0, 0, 0], 3)))
    np.testing.assert_array_equal(drawn(fx, 8)[:, 0], [-1, 0, 1, 0, 1, 0, 0, 0])
    # the values delivered: src shows k at step k; held 0 (t0) before the first arrival
    fx = LinkEffects([LinkEntry("d.u", "src->d", delay_pmf=Given([2, 0, 3, 0, 1, 0, 0, 0], 3))])
    np.testing.assert_array_equal(pair_with(fx, 8)[1:, 1], [0, 1, 1, 3, 3, 5, 6, 7])


@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_the_freshest_sample_rule_against_brute_force(loss):
    pmf = DelayPMF(((0, 0.4), (1, 0.1), (2, 0.2), (5, 0.3)))
    entry = LinkEntry("d.u", "src->d", delay_pmf=pmf, loss=loss)
    K = 600
    fx = effects(entry, seed=11)
    got = drawn(fx, K)[:, 0]
    # the same draws, by hand: the delay stream (i, 1) and the loss stream (i,)
    rd = np.random.default_rng(np.random.SeedSequence(11, spawn_key=(0, 1)))
    delays = pmf.draw(rd, LinkEffects.BLOCK)
    lost = np.random.default_rng(np.random.SeedSequence(11, spawn_key=(0,))).random(LinkEffects.BLOCK) < loss
    np.testing.assert_array_equal(got, freshest(delays, lost, K, gated=loss > 0))


def test_delay_pmf_age_law():
    """Without loss, P(a_k > a) = prod_{i <= a} P(d > i): the stationary law of the age."""
    pmf = DelayPMF(((0, 0.7), (1, 0.2), (3, 0.1)))
    fx = effects(LinkEntry("d.u", "src->d", delay_pmf=pmf), seed=2)
    K = 120_000
    m = drawn(fx, K)[10:, 0]
    surv = np.cumprod([1 - pmf.probabilities[pmf.support <= i].sum() for i in range(4)])
    law = -np.diff(np.concatenate(([1.0], surv)))          # P(a = 0), ..., P(a = 3)
    emp = np.array([(m == a).mean() for a in range(4)])
    np.testing.assert_allclose(law.sum(), 1.0)
    np.testing.assert_allclose(emp, law, atol=0.006)
    assert m.min() >= 0 and m.max() <= 3


def test_gilbert_elliott_states_vectorised_equal_the_chain_step_by_step():
    ge = GilbertElliott(0.2, 0.35)
    u = np.random.default_rng(0).random(5000)
    for start in (False, True):
        s, want = start, []
        for x in u:
            s = (x < ge.p_gb) if not s else not (x < ge.p_bg)
            want.append(s)
        np.testing.assert_array_equal(ge.states(u, start), want)


def test_gilbert_elliott_loss_rate_and_mean_burst():
    ge = GilbertElliott(0.05, 0.25)               # stationary bad 1/6, bursts of mean 4
    fx = effects(LinkEntry("d.u", "src->d", burst=ge), seed=5)
    K = 200_000
    m = drawn(fx, K)[:, 0]
    lost = m == -1
    assert set(np.unique(m)) == {-1, 0}
    assert abs(lost.mean() - ge.loss_rate) < 0.006 and ge.loss_rate == pytest.approx(1 / 6)
    edges = np.diff(np.concatenate(([0], lost.astype(int), [0])))
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    n = len(bursts)                              # geometric lengths: variance (1 - p) / p^2
    assert abs(bursts.mean() - ge.mean_burst) < 4 * np.sqrt((1 - ge.p_bg) / ge.p_bg ** 2 / n)
    assert ge.mean_burst == 4.0
    assert abs((bursts == 1).mean() - ge.p_bg) < 4 * np.sqrt(ge.p_bg * (1 - ge.p_bg) / n)
    # loss in the good state too: the rate is the mixture
    ge2 = GilbertElliott(0.05, 0.25, loss_good=0.1, loss_bad=0.8)
    m2 = drawn(effects(LinkEntry("d.u", "src->d", burst=ge2), seed=5), K)[:, 0]
    assert abs((m2 == -1).mean() - ge2.loss_rate) < 0.01


def test_schedule_exactly_and_with_a_delay():
    sch = Schedule(5, (0, 3), offset=2)
    m = drawn(effects(LinkEntry("d.u", "src->d", schedule=sch)), 50)[:, 0]
    k = np.arange(50)
    np.testing.assert_array_equal(m, np.where(np.isin((k - 2) % 5, [0, 3]), 0, -1))
    m = drawn(effects(LinkEntry("d.u", "src->d", schedule=sch, delay=2)), 50)[:, 0]
    np.testing.assert_array_equal(m, np.where(np.isin((k - 2) % 5, [0, 3]), 2, -1))
    y = pair([LinkEntry("d.u", "src->d", schedule=sch, delay=2)], k=20)[0]
    want, last = [], 0
    for kk in range(20):
        last = max(kk - 2, 0) if m[kk] >= 0 else last
        want.append(last)
    np.testing.assert_array_equal(y[1:, 1], want)


def test_modes_are_reproducible_from_the_seed_and_per_link():
    pmf, ge = DelayPMF(((0, 0.5), (2, 0.5))), GilbertElliott(0.1, 0.3)
    e = LinkEntry("d.u", "src->d", delay_pmf=pmf, burst=ge)
    a, b, c = (drawn(effects(e, seed=s), 5000) for s in (1, 1, 2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # a link's draws do not depend on another link's models (streams per link number)
    log: list = []
    src, d1, d2 = Timed("src", "source", log), Timed("d1", "delay", log), Timed("d2", "delay", log)
    fx = LinkEffects([LinkEntry("d1.u", "src->d", delay_pmf=pmf, burst=ge),
                      LinkEntry("d2.u", "src->e", loss=0.4, schedule=Schedule(3, (1,)))], seed=1)
    with Execution([src, d1, d2], [Connection("src.y", "d1.u"), Connection("src.y", "d2.u")],
                   h=0.1, links=fx) as ex:
        ex.run_until(1)
    np.testing.assert_array_equal(drawn(fx, 5000)[:, 0], a[:, 0])


def test_uniform_quantizer_exactly():
    q = Quantizer("uniform", step=0.25)
    v = np.random.default_rng(0).normal(scale=3, size=10_000)
    out = q(v)
    np.testing.assert_array_equal(out, 0.25 * np.round(v / 0.25))
    assert np.abs(out - v).max() <= 0.125
    np.testing.assert_array_equal(out / 0.25, np.round(out / 0.25))
    # in the master: the value sent is quantized (src shows k at step k)
    y = pair([LinkEntry("d.u", "src->d", quantizer=Quantizer("uniform", step=3.0))], k=12)[0]
    np.testing.assert_array_equal(y[1:, 1], 3.0 * np.round(np.arange(12) / 3.0))


def test_log_quantizer_levels_intervals_and_sector_bound():
    rho, u0 = 0.8, 1e-2
    q = Quantizer("log", density=rho, u0=u0)
    d = q.delta
    assert d == pytest.approx((1 - rho) / (1 + rho))
    rng = np.random.default_rng(1)
    v = rng.choice([-1, 1], 20_000) * 10 ** rng.uniform(-6, 3, 20_000)
    out = q(v)
    a, qa = np.abs(v), np.abs(out)
    i = np.log(qa / u0) / np.log(rho)
    np.testing.assert_allclose(i, np.round(i), atol=1e-9)          # a level u0 rho^i
    assert np.all(np.sign(out) == np.sign(v))                          # odd
    assert np.all(qa / (1 + d) < a * (1 + 1e-12)) and np.all(a <= qa / (1 - d) * (1 + 1e-12))
    assert np.all(np.abs(out - v) <= d * a * (1 + 1e-12))              # the sector bound
    assert q(np.array([0.0]))[0] == 0.0
    # a level maps to itself, and each interval's end to its level
    lev = u0 * rho ** np.arange(-5, 20)
    np.testing.assert_allclose(q(lev), lev, rtol=1e-12)


def test_clock_offsets_shift_an_instance_s_steps():
    log: list = []
    src, d = Timed("src", "source", log), Timed("d", "delay", log)
    ex = Execution([src, d], [Connection("src.y", "d.u")], plan=Plan.grid(0.1, 1.2),
                   periods={"d": 3}, offsets={"d": 1})
    with ex:
        ex.run_until(ex.plan.k_end)
    assert d.times == pytest.approx([0.0, 0.1, 0.4, 0.7, 1.0])      # k = 0, then k = 1 + 3 n
    assert d.lengths == pytest.approx([0.1, 0.3, 0.3, 0.3, 0.2])
    with pytest.raises(SimulationError, match="offset of d = 3 must be an integer in 0 .. 2"):
        Execution([src, d], [Connection("src.y", "d.u")], h=0.1, periods={"d": 3}, offsets={"d": 3})
