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


def freshest(delays, lost, K, gated, closed=None):
    """The arrival rule by brute force: the mode at each step k from the delays, the lost samples
    (the loss draw of the step a sample is sent) and the closed (scheduled-out) steps (the
    contract: the freshest sample arrived; -1 when nothing newer on a gated link)."""
    out, held = [], -1
    for k in range(K):
        arrived = [j for j in range(k + 1) if j + delays[j] <= k and not lost[j]
                   and not (closed is not None and closed[j + delays[j]])]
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


def test_the_freshest_sample_rule_with_loss_and_a_schedule_against_brute_force():
    """Loss drops samples when they are sent, a schedule drops those arriving at its closed steps."""
    pmf = DelayPMF(((0, 0.4), (1, 0.1), (2, 0.2), (5, 0.3)))
    sc = Schedule(3, (0, 1))
    fx = effects(LinkEntry("d.u", "src->d", delay_pmf=pmf, loss=0.3, schedule=sc), seed=12)
    K = 600
    got = drawn(fx, K)[:, 0]
    rd = np.random.default_rng(np.random.SeedSequence(12, spawn_key=(0, 1)))
    delays = pmf.draw(rd, LinkEffects.BLOCK)
    lost = np.random.default_rng(np.random.SeedSequence(12, spawn_key=(0,))).random(LinkEffects.BLOCK) < 0.3
    closed = ~sc.open(np.arange(LinkEffects.BLOCK))
    np.testing.assert_array_equal(got, freshest(delays, lost, K, gated=True, closed=closed))
    assert (got == -1).mean() > (got[~closed[:K]] == -1).mean()     # closed steps do hold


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


# --------------------------------------------------------------------------- scenario keys
from test_scenario import error_of, paper_text  # noqa: E402

from bipcons.scenario import Communication, loads  # noqa: E402

GE = '{model = "gilbert-elliott", p_gb = 0.1, p_bg = 0.4}'


def with_comm(lines: str) -> str:
    """paper.toml with ``lines`` in [communication]; a sub-table from its header on at the end."""
    top, head, tables = lines.partition("\n[")
    if lines.startswith("["):
        top, head, tables = "", "\n", lines
    return paper_text("h = 1e-3", "h = 1e-3\n" + top) + (head + tables + "\n" if head else "")


def test_the_keys_load_as_models():
    s = loads(with_comm(f'delay = {{0 = 0.7, 1 = 0.2, 3 = 0.1}}\nloss = {GE}\n'
                        'schedule = {period = 4, deliver = [1, 0]}\n'
                        'quantizer = {kind = "log", density = 0.9, u0 = 1e-3}\n'
                        'periods = {follower2 = 2}\noffsets = {follower2 = 1}\n'
                        '[communication.links."follower2->follower1"]\ndelay = 2\nloss = 0.1\n'
                        'quantizer = {kind = "uniform", step = 0.01}'))
    c = s.communication
    assert c.delay == 0 and c.delay_pmf == DelayPMF(((0, 0.7), (1, 0.2), (3, 0.1)))
    assert c.loss == 0.0 and c.burst == GilbertElliott(0.1, 0.4, 0.0, 1.0)
    assert c.schedule == Schedule(4, (0, 1), 0) and c.offsets == {"follower2": 1}
    assert c.quantizer == Quantizer("log", density=0.9, u0=1e-3)
    own = c.link("follower2->follower1", agent=True)     # a link's table replaces the defaults
    assert (own.delay, own.loss, own.delay_pmf, own.burst, own.schedule) == (2, 0.1, None, None, None)
    assert own.quantizer == Quantizer("uniform", step=0.01)
    assert c.link("follower3->follower2", agent=True).burst == c.burst
    assert not c.link("plant1->follower1", agent=False).active
    # the file form round-trips (Scenario.to_data -> from_data) and Python builds the same
    assert Communication(**{k: getattr(c, k) for k in ("delay_pmf", "burst", "schedule",
                                                       "quantizer", "periods", "offsets")}) \
        .to_dict() == {**c.to_dict(), "links": {}}
    assert s.replace(t_end=1.0).communication.to_dict() == c.to_dict()
    # replace: a number replaces a model of the same key and back
    assert c.replace(delay=2).delay_pmf is None and c.replace(delay=2).delay == 2
    assert c.replace(loss={"model": "gilbert-elliott", "p_gb": 0.2, "p_bg": 0.2}).burst.p_gb == 0.2


@pytest.mark.parametrize("lines, message", [
    ("delay = {0 = 0.7, 1 = 0.2}", "communication.delay: the probabilities sum to 0.9, expected 1 "
     "(within 1e-9)"),
    ("delay = {0 = 1.2, 1 = -0.2}", "communication.delay.0: must be in [0, 1], got 1.2"),
    ('delay = {"-1" = 1.0}', "communication.delay.-1: a delay must be >= 0 (whole base steps), "
     "got -1"),
    ('delay = {a = 1.0}', 'communication.delay."a": expected a delay in whole base steps (0, 1, '
     '2, ...) as the key, got "a"'),
    ("delay = {}", "communication.delay: expected at least one delay = probability entry, got an "
     "empty table"),
    ("delay = -1", "communication.delay: must be >= 0, got -1"),
    ('delay = "3"', 'communication.delay: expected an integer or a pmf table {d = p_d, ...}, got '
     'string "3"'),
    ("loss = 1.5", "communication.loss: must be < 1, got 1.5"),
    ('loss = {model = "gilbert-elliott", p_gb = 1.1, p_bg = 0.4}',
     "communication.loss.p_gb: must be <= 1, got 1.1"),
    ('loss = {model = "gilbert-elliott", p_gb = 0.1, p_bg = 0.4, loss_bad = -0.5}',
     "communication.loss.loss_bad: must be >= 0, got -0.5"),
    ('loss = {model = "gilbert-elliott", p_gb = 0.1}', "communication.loss.p_bg: missing (required)"),
    ('loss = {model = "gilbert", p_gb = 0.1, p_bg = 0.4}',
     'communication.loss.model: expected "gilbert-elliott", got string "gilbert"'),
    ('loss = {model = "gilbert-elliott", p_gb = 0.1, p_bg = 0.4, loss_bd = 1.0}',
     "communication.loss.loss_bd: unknown key; did you mean loss_bad? (allowed: model, p_gb, p_bg, "
     "loss_good, loss_bad)"),
    ('loss = {model = "gilbert-elliott", p_gb = 0.0, p_bg = 0.0}',
     "communication.loss: p_gb + p_bg must be > 0 (a chain that never moves has no stationary law)"),
    ('loss = {model = "gilbert-elliott", p_gb = 0.1, p_bg = 0.0}',
     "communication.loss: loses every delivery in the long run (its loss rate is 1)"),
    ("schedule = {period = 4, deliver = [0, 4]}",
     "communication.schedule.deliver[1]: must be < period = 4, got 4"),
    ("schedule = {period = 0, deliver = [0]}", "communication.schedule.period: must be >= 1, got 0"),
    ("schedule = {period = 4, deliver = []}", "communication.schedule.deliver: expected at least "
     "one step of the period (the link would never deliver)"),
    ("schedule = {period = 4, deliver = [0], offset = -1}",
     "communication.schedule.offset: must be >= 0, got -1"),
    ("schedule = 4", "communication.schedule: expected a table {period = T, deliver = [s, ...]}, got 4"),
    ('quantizer = {kind = "uniform"}', 'communication.quantizer.step: missing (required by kind = '
     '"uniform")'),
    ('quantizer = {kind = "uniform", step = 0.0}', "communication.quantizer.step: must be > 0, got 0.0"),
    ('quantizer = {kind = "log", density = 1.0, u0 = 1e-3}',
     "communication.quantizer.density: must be < 1, got 1.0"),
    ('quantizer = {kind = "log", density = 0.9}',
     'communication.quantizer.u0: missing (required by kind = "log")'),
    ('quantizer = {kind = "log", density = 0.9, u0 = 1e-3, step = 0.1}',
     'communication.quantizer.step: not a key of kind = "log" (it takes density and u0)'),
    ('quantizer = {kind = "round", step = 0.1}',
     'communication.quantizer.kind: expected "uniform" or "log", got string "round"'),
    ("offsets = {follower2 = 1}", "communication.offsets.follower2: an offset needs a period: set "
     "communication.periods.follower2 (an offset is < the period), got 1"),
    ("periods = {follower2 = 2}\noffsets = {follower2 = 2}",
     "communication.offsets.follower2: must be < the instance's period communication.periods."
     "follower2 = 2, got 2"),
    ("periods = {follower9 = 2}\noffsets = {follower9 = 1}", "communication.periods.follower9: not "
     "an instance; expected one of leader, plant1, follower1, plant2, follower2, plant3, follower3, "
     "plant4, follower4"),
    ('[communication.links."follower2->follower1"]\ndelay = {0 = 0.5, 2 = 0.4}',
     "communication.links.follower2->follower1.delay: the probabilities sum to 0.9, expected 1 "
     "(within 1e-9)"),
    ('[communication.links."follower9->follower1"]\nschedule = {period = 2, deliver = [0]}',
     "communication.links.follower9->follower1: no link 'follower9->follower1' in this scenario "
     "(did you mean 'follower2->follower1'?); links are 'SRC->DST' between instances, e.g. "
     "'follower2->follower1'"),
])
def test_every_malformed_key_is_one_line_naming_the_field(lines, message):
    assert error_of(with_comm(lines)) == f"<string>: {message}"


def test_a_pmf_sums_to_one_within_1e_9():
    ok = loads(with_comm("delay = {0 = 0.3333333333, 1 = 0.6666666667}")).communication
    assert ok.delay_pmf.max == 1
    with pytest.raises(Exception, match="sum to 0.999999998"):
        loads(with_comm("delay = {0 = 0.333333333, 1 = 0.666666665}"))


# --------------------------------------------------------------------------- co-simulations
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import bipcons  # noqa: E402
from bipcons.fmus.build import default_cache_dir  # noqa: E402
from bipcons.results import SimResult  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PMF = {"0": 0.6, "1": 0.3, "3": 0.1}
BURST = {"model": "gilbert-elliott", "p_gb": 0.2, "p_bg": 0.3}


@pytest.fixture(scope="module")
def paper():
    return bipcons.load(ROOT / "scenarios" / "paper.toml")


def test_every_model_in_one_cosimulation(paper):
    """One model per link (and clock offsets): the run completes and the rules are in meta.json
    (the same seed gives the same run: the next test)."""
    links = {"follower2->follower1": {"delay": PMF},
             "follower3->follower2": {"loss": BURST},
             "follower4->follower3": {"schedule": {"period": 3, "deliver": [0]}, "delay": 1},
             "follower1->follower4": {"quantizer": {"kind": "log", "density": 0.8, "u0": 1e-3}},
             "leader->follower1": {"quantizer": {"kind": "uniform", "step": 0.05}}}
    kw = dict(t_end=0.1, links=links, seed=4, periods={"follower2": 2}, offsets={"follower2": 1})
    a = bipcons.cosimulate(paper, **kw)
    assert a.status == "complete" and all(np.isfinite(v).all() for v in a.columns().values())
    m = a.meta
    assert m["links"]["follower2->follower1"] == {"delay": 0, "loss": 0.0, "delay_pmf": PMF}
    assert m["links"]["follower3->follower2"]["burst"] == {**BURST, "loss_good": 0.0, "loss_bad": 1.0}
    assert m["links"]["follower4->follower3"]["schedule"] == {"period": 3, "deliver": [0], "offset": 0}
    assert set(m["link_rules"]) == {"mode", "streams", "delay", "delay_pmf", "burst", "schedule",
                                    "quantizer", "offsets"}
    assert m["offsets"] == {"follower2": 1} and m["link_numbers"] == sorted(m["link_numbers"])
    assert m["samples_lost"] > 0                       # the bursts' losses (40 % of the steps)


def test_the_run_options_are_the_same_run_as_the_api(paper, tmp_path):
    """``bipcons run --delay-pmf --burst --schedule --quantizer`` = ``cosimulate`` with those
    tables on every agent link; ``bipcons validate`` prints them; a bad value is one line."""
    out = tmp_path / "run"
    args = ["--delay-pmf", "0:0.6,1:0.3,3:0.1", "--burst", "0.2,0.3", "--schedule", "2:0,1@1",
            "--quantizer", "uniform:0.01", "--seed", "9"]
    p = subprocess.run([sys.executable, "-m", "bipcons.cli", "run", "scenarios/paper.toml", "--out",
                        str(out), "--t-end", "0.1", "--no-plots", "--no-progress", "--format", "csv",
                        "--fmu-dir", str(default_cache_dir()), *args], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    got = SimResult.read(out / "timeseries.csv")
    api = bipcons.cosimulate(paper, t_end=0.1, delay=PMF, loss={"model": "gilbert-elliott",
                             "p_gb": 0.2, "p_bg": 0.3}, schedule={"period": 2, "deliver": [0, 1],
                             "offset": 1}, quantizer={"kind": "uniform", "step": 0.01}, seed=9)
    np.testing.assert_allclose(got.x, api.x, rtol=1e-12, atol=0)   # csv: 17 significant digits
    meta = json.loads((out / "meta.json").read_text())
    assert meta["links"]["follower2->follower1"]["delay_pmf"] == PMF
    assert meta["samples_lost"] == api.meta["samples_lost"] > 0
    assert meta["communication"]["quantizer"] == {"kind": "uniform", "step": 0.01}


def test_validate_prints_the_models(capsys, monkeypatch, tmp_path):
    import bipcons.cli as cli_module
    monkeypatch.setattr(cli_module, "leave", lambda code, **_: sys.exit(code))
    path = tmp_path / "s.toml"
    path.write_text(with_comm(f"delay = {{0 = 0.7, 1 = 0.3}}\nperiods = {{follower2 = 2}}\n"
                              f"offsets = {{follower2 = 1}}\n"
                              f'[communication.links."follower2->follower1"]\nloss = {GE}\n'
                              "schedule = {period = 4, deliver = [0, 1]}\n"
                              'quantizer = {kind = "uniform", step = 0.01}'))
    with pytest.raises(SystemExit) as info:
        cli_module.main(["validate", str(path)])
    out = capsys.readouterr().out
    assert info.value.code in (0, None), out
    assert ("follower2->follower1 delay 0 steps, Gilbert-Elliott loss (p_gb 0.1, p_bg 0.4, "
            "loss_good 0, loss_bad 1: loss rate 0.2, mean bad stay 2.5 steps), schedule: delivers "
            "at k mod 4 in [0, 1], uniform quantizer step 0.01") in out
    assert "leader->follower1 delay pmf {0: 0.7, 1: 0.3} steps (mean 0.3, at most 1)" in out
    assert "periods: follower2 every 2 steps (0.002 s), offset 1 steps" in out


@pytest.mark.parametrize("args, message", [
    (["--delay-pmf", "0:0.7"], "--delay-pmf: '0:0.7': the probabilities sum "
     "to 0.7, expected 1 (within 1e-9)"),
    (["--delay-pmf", "0:1.5,1:-0.5"], "--delay-pmf: '0:1.5,1:-0.5': delay 0: "
     "must be in [0, 1], got 1.5"),
    (["--delay-pmf", "0.5"], "--delay-pmf: '0.5': expected DELAY:PROBABILITY "
     "pairs separated by commas, e.g. 0:0.7,1:0.2,3:0.1"),
    (["--burst", "0.1,1.5"], "--burst: '0.1,1.5': p_bg: must be <= 1, got 1.5"),
    (["--burst", "0.1"], "--burst: '0.1': expected 2 or 4 numbers (P_GB,P_BG"
     "[,LOSS_GOOD,LOSS_BAD]), got 1"),
    (["--schedule", "4:0,5"], "--schedule: '4:0,5': deliver[1]: must be < "
     "period = 4, got 5"),
    (["--quantizer", "log:0.9"], "--quantizer: 'log:0.9': expected "
     "uniform:STEP or log:DENSITY,U0, e.g. uniform:0.01 or log:0.9,1e-3"),
    (["--delay", "1", "--delay-pmf", "0:1"], "bipcons: error: --delay and --delay-pmf both set the "
     "agent links' delay: give one"),
])
def test_a_bad_run_option_is_one_line_naming_it(cli_inprocess, tmp_path, args, message):
    code, err = cli_inprocess("run", str(ROOT / "scenarios" / "paper.toml"), "--out",
                              str(tmp_path / "o"), *args)
    assert code == 2 and len(err) == 1 and message in err[-1]    # one line (issue 26)
    assert not (tmp_path / "o").exists()


def test_sweep_settings_take_tables_and_seeds(tmp_path):
    """A link key's table is one sweep value (set whole), and seeds are a grid axis."""
    from bipcons.sweep import spec
    (tmp_path / "paper.toml").write_text(with_comm("delay = 2"))
    text = ('scenario = "paper.toml"\n[set]\n"run.t_end" = 0.1\n'
            'communication.delay = {0 = 0.5, 3 = 0.5}\n'
            '[[sweep]]\ngrid = { "communication.seed" = [0, 1, 2], "communication.loss" = '
            f'[0.1, {GE}] }}\n'
            '[[sweep]]\nset = { "communication.links.\\"follower2->follower1\\".schedule" = '
            '{period = 2, deliver = [1]} }\n')
    sw = spec.loads(text, path=str(tmp_path / "sweep.toml"))
    assert len(sw.points) == 7
    comms = [s.communication for s in sw.scenarios]
    assert [c.seed for c in comms[:6]] == [0, 0, 1, 1, 2, 2]
    assert all(c.delay_pmf == DelayPMF(((0, 0.5), (3, 0.5))) and c.delay == 0 for c in comms)
    assert comms[0].loss == 0.1 and comms[1].burst == GilbertElliott(0.1, 0.4)
    assert comms[6].links["follower2->follower1"].schedule == Schedule(2, (1,))
    with pytest.raises(spec.SweepError, match=r"communication.delay: the probabilities sum to 0.5"):
        spec.loads(text.replace("{0 = 0.5, 3 = 0.5}", "{0 = 0.5}"), path=str(tmp_path / "s.toml"))


def test_stability_steps_the_offsets(paper):
    """rho over the hyper-period with clock offsets: shifting every multi-rate instance by the
    same offset only rotates the product of the steps (the same eigenvalues), a relative offset
    changes the loop (stability.py was blind to offsets before)."""
    from bipcons.stability import LoopSettings, spectral_radius
    per = {"follower2": 4, "plant2": 4}
    rho = {tuple(o.items()): spectral_radius(paper, 3e-3, 3.0, LoopSettings(periods=per, offsets=o))
           for o in ({}, {"follower2": 1, "plant2": 1}, {"follower2": 2})}
    assert rho[()] == pytest.approx(rho[(("follower2", 1), ("plant2", 1))], rel=1e-12)
    assert abs(rho[(("follower2", 2),)] - rho[()]) > 1e-6 * rho[()]
    assert LoopSettings.of(paper.replace(communication=paper.communication.replace(
        periods=per, offsets={"follower2": 2}))).offsets == {"follower2": 2}


def test_fast_and_modes_paths_mixed_in_one_delivery():
    """Jacobi delivers every entry at once: a fast-path link (fixed delay, i.i.d. loss) and a
    modes-path link in one call each give what they give alone."""
    def run(entries):
        log: list = []
        src, d1, d2 = Timed("src", "source", log), Timed("d1", "delay", log), Timed("d2", "delay", log)
        rec = Recorder(["d1.y", "d2.y"], every=1, capacity=202)
        fx = LinkEffects(entries, seed=3)
        with Execution([src, d1, d2], [Connection("src.y", "d1.u"), Connection("src.y", "d2.u")],
                       h=0.1, observers=[rec], links=fx) as ex:
            ex.run_until(200)
        return rec.data[:rec.n], fx
    fast = LinkEntry("d1.u", "src->d1", delay=2, loss=0.3)
    gen = LinkEntry("d2.u", "src->d2", delay_pmf=DelayPMF(((0, 0.5), (2, 0.5))), loss=0.2)
    both, fx = run([fast, gen])
    np.testing.assert_array_equal(both[:, 0], run([fast, LinkEntry("d2.u", "src->d2")])[0][:, 0])
    np.testing.assert_array_equal(both[:, 1], run([LinkEntry("d1.u", "src->d1"), gen])[0][:, 1])
    assert len(fx._cache) <= 8                    # per-subset plans, not one per step


def test_a_monte_carlo_sweep_over_seeds(tmp_path, root):
    """Seeds as a grid axis with a link table set for every point: each point's run has its
    own draws (serial engine, two points of 0.05 s)."""
    from bipcons import sweep as W
    path = tmp_path / "mc.toml"
    path.write_text(f'scenario = "{root / "scenarios" / "paper.toml"}"\noutput = {{ stability = false }}\n'
                    '[set]\n"reference.t_end" = 0.05\n'
                    f'communication.loss = {GE}\n'
                    '[[sweep]]\ngrid = { "communication.seed" = [1, 2] }\n')
    W.run_sweep(path, tmp_path / "out", workers=0, progress=False, figures=False)
    with open(tmp_path / "out" / "sweep.csv", newline="") as fh:
        import csv
        rows = list(csv.DictReader(fh))
    assert [r["communication.seed"] for r in rows] == ["1", "2"]
    assert all(r["status"] == "complete" for r in rows)
    metas = [json.loads(next((tmp_path / "out" / "points").glob(f"p00{i}-*")).joinpath("meta.json")
                        .read_text()) for i in range(2)]
    assert [m["loss_seed"] for m in metas] == [1, 2]
    assert all(m["links"]["follower2->follower1"]["burst"]["p_gb"] == 0.1 for m in metas)
    assert metas[0]["samples_lost"] != metas[1]["samples_lost"]
