"""Communication effects in the master, with mock slaves: delays, loss, multi-rate periods,
weight events, the feedthrough switch and any step size."""

from __future__ import annotations

import numpy as np
import pytest
from test_master import Mock

from bipcons.errors import InputError, ScenarioError, SimulationError
from bipcons.orchestrator.algorithm import GaussSeidel, Jacobi
from bipcons.orchestrator.execution import Connection, Execution
from bipcons.orchestrator.manipulators import LinkEffects, LinkEntry
from bipcons.orchestrator.network import event_gains
from bipcons.orchestrator.observers import Recorder
from bipcons.plan import Plan
from bipcons.scenario import Communication, Link, LinkEvent


class Timed(Mock):
    """A mock that also records the step lengths it was given."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.lengths = []

    def do_step(self, t, h, flag):
        self.lengths.append(h)
        return super().do_step(t, h, flag)


def pair(entries=(), *, algorithm=None, seed=0, periods=None, step=0.1, k=40):
    """src -> d (d holds src's value over each step) with link effects on d.u; runs k steps."""
    log = []
    src, d = Timed("src", "source", log), Timed("d", "delay", log)
    rec = Recorder(["src.y", "d.y"], every=1, capacity=k + 2)
    links = LinkEffects(list(entries), seed=seed) if entries else None
    ex = Execution([src, d], [Connection("src.y", "d.u")], h=step, algorithm=algorithm,
                   observers=[rec], links=links, periods=periods)
    with ex:
        ex.run_until(k)
    return rec.data[:rec.n], (src, d), links


@pytest.mark.parametrize("algorithm", [Jacobi, GaussSeidel])
@pytest.mark.parametrize("delay", [1, 3, 7])
def test_a_delay_of_k_steps_shifts_the_received_signal_by_exactly_k_steps(algorithm, delay):
    plain, *_ = pair(algorithm=algorithm())
    late, *_ = pair([LinkEntry("d.u", "src->d", delay=delay)], algorithm=algorithm())
    np.testing.assert_array_equal(late[delay:, 1], plain[:-delay, 1])
    # before the first delayed sample arrives the receiver holds the initial value
    np.testing.assert_array_equal(late[:delay + 1, 1], plain[0, 1])


def test_seeded_loss_is_reproducible_and_holds_the_last_value():
    e = [LinkEntry("d.u", "src->d", loss=0.3)]
    a, _, la = pair(e, seed=1, k=400)
    b, _, _ = pair(e, seed=1, k=400)
    c, _, _ = pair(e, seed=2, k=400)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[:, 1], c[:, 1])
    # received = src value of the step it was sent, or the last one that got through
    src, got = a[:-1, 0], a[1:, 1]          # d.y(k+1) = what d held over step k
    lost = got != src
    assert np.all(np.diff(got) >= 0)        # a lost sample never makes the value go back
    assert np.all(got[lost] == np.maximum.accumulate(np.where(lost, 0, src))[lost])
    assert la.n_lost == lost.sum()
    assert 0.2 < lost.mean() < 0.4          # 400 Bernoulli(0.3) draws


def test_loss_and_delay_do_not_change_an_unaffected_link():
    a, *_ = pair([LinkEntry("d.u", "src->d", loss=0.0, delay=0)])
    b, *_ = pair()
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("algorithm", [Jacobi, GaussSeidel])
def test_multi_rate_periods_hold_values_for_the_right_number_of_base_steps(algorithm):
    y, (src, d), _ = pair(algorithm=algorithm(), periods={"d": 3}, k=12)
    assert d.times == pytest.approx([0.0, 0.3, 0.6, 0.9])       # steps at k % 3 == 0 ...
    assert d.lengths == pytest.approx([0.3] * 4)                 # ... over 3 base steps
    assert src.lengths == pytest.approx([0.1] * 12)
    # its output is published at the end of its step (libcosim) and held for 3 base steps;
    # it holds what src showed when d set its inputs (Gauss-Seidel: src has stepped already)
    off = 0 if algorithm is Jacobi else 1
    dy = y[:, 1]
    np.testing.assert_array_equal(dy[0:3], 0)
    np.testing.assert_array_equal(dy[3:6], y[0 + off, 0])
    np.testing.assert_array_equal(dy[6:9], y[3 + off, 0])
    assert y[1 + off, 0] != y[0 + off, 0]


def test_a_period_that_does_not_divide_the_horizon_ends_at_the_horizon():
    log = []
    src, d = Timed("src", "source", log), Timed("d", "delay", log)
    ex = Execution([src, d], [Connection("src.y", "d.u")], plan=Plan.grid(0.1, 1.0),
                   periods={"d": 4})
    with ex:
        ex.run_until(ex.plan.k_end)
    assert d.times == pytest.approx([0.0, 0.4, 0.8])
    assert d.lengths == pytest.approx([0.4, 0.4, 0.2])


@pytest.mark.parametrize("algorithm", [Jacobi, GaussSeidel])
def test_a_scheduled_sign_flip_takes_effect_at_its_step(algorithm):
    flip = [LinkEntry("d.u", "src->d", events=((0.5, -1.0, 0.0),))]
    y, *_ = pair(flip, algorithm=algorithm(), k=10)
    plain, *_ = pair(algorithm=algorithm(), k=10)
    # d.y(k+1) is what d held over step k: flipped from step k = 5 (t_5 = 0.5) on
    np.testing.assert_array_equal(y[:6, 1], plain[:6, 1])
    np.testing.assert_array_equal(y[6:, 1], -plain[6:, 1])


def test_an_event_between_points_applies_from_the_next_point():
    ev = [LinkEntry("d.u", "src->d", events=((0.45, -1.0, 0.0),))]
    y, *_ = pair(ev, k=10)
    plain, *_ = pair(k=10)
    np.testing.assert_array_equal(y[6:, 1], -plain[6:, 1])
    np.testing.assert_array_equal(y[:6, 1], plain[:6, 1])


@pytest.mark.parametrize("a, a_new", [(2.0, -2.0), (-1.0, 3.0), (3.0, 0.0), (-1.5, -0.5)])
def test_weight_events_in_the_connection_equal_a_new_weight_exactly(a, a_new):
    """The follower computes |a| xh_i - a v; the connection delivers v so that this is
    |a_new| xh_i - a_new xh_j (and likewise |a| (v - xh0_i) for the distributed observer)."""
    rng = np.random.default_rng(0)
    xi, xj = rng.standard_normal(2), rng.standard_normal(2)
    g, b = event_gains(a, a_new, "xh")
    v = g * xj + b * xi
    np.testing.assert_allclose(abs(a) * xi - a * v, abs(a_new) * xi - a_new * xj, atol=1e-14)
    g, b = event_gains(a, a_new, "xh0")
    v = g * xj + b * xi
    np.testing.assert_allclose(abs(a) * (v - xi), abs(a_new) * (xj - xi), atol=1e-14)


@pytest.mark.parametrize("algorithm", [Jacobi, GaussSeidel])
def test_feedthrough_false_is_the_plain_ordering(algorithm):
    """src -> ft -> d1: honouring feedthrough, d1 holds src(t_k) over step k; without it the
    feedthrough output is read after the step, one more step late."""
    def run(feedthrough):
        log = []
        slaves = [Mock("src", "source", log), Mock("ft", "ft", log), Mock("d1", "delay", log)]
        conns = [Connection("src.y", "ft.u"), Connection("ft.y", "d1.u")]
        rec = Recorder(["src.y", "d1.y"], every=1, capacity=10)
        ex = Execution(slaves, conns, h=1.0, observers=[rec],
                       algorithm=algorithm(feedthrough=feedthrough))
        with ex:
            ex.run_until(6)
        return rec.data[:rec.n]
    if algorithm is Jacobi:
        y = run(True)
        np.testing.assert_array_equal(y[1:, 1], y[:-1, 0])
        y = run(False)
        np.testing.assert_array_equal(y[2:, 1], y[:-2, 0])
    else:   # in the slaves' order, reading ft's output after its step is just as fresh
        y = run(False)
        np.testing.assert_array_equal(y[1:, 1], y[1:, 0])
        np.testing.assert_array_equal(run(True), y)


def test_any_step_ends_with_one_shorter_step_at_the_horizon():
    log = []
    src = Timed("src", "source", log)
    rec = Recorder(["src.y"], every=3, capacity=10)
    ex = Execution([src], [], plan=Plan.grid(0.1, 0.75), observers=[rec])
    k = ex.plan.k_end
    assert k == 8
    with ex:
        ex.run_until(k)
    assert src.times == pytest.approx([0.1 * i for i in range(8)])
    assert src.lengths == pytest.approx([0.1] * 7 + [0.05])
    assert rec.t[:rec.n] == pytest.approx([0.0, 0.3, 0.6, 0.75])   # every 3 steps + the end


# --------------------------------------------------------------------------- the settings
@pytest.mark.parametrize("kw, message", [
    (dict(h=-1e-3), "communication.h: must be > 0, got -0.001"),
    (dict(h=float("nan")), "communication.h: expected a finite number, got nan"),
    (dict(loss=1.0), "communication.loss: must be < 1, got 1.0"),
    (dict(delay=1.5), "communication.delay: expected an integer, got 1.5"),
    (dict(feedthrough="no"), 'communication.feedthrough: expected true or false, got string "no"'),
    (dict(links={"follower1->plant1": {"dely": 2}}),
     "communication.links.follower1->plant1.dely: unknown key; did you mean delay? (allowed: "
     "delay, loss, schedule, quantizer)"),
    (dict(periods={"plant1": 0}), "communication.periods.plant1: must be >= 1, got 0"),
    (dict(events=[{"t": 1.0, "link": "follower2->follower1"}]),
     "communication.events[0].weight: missing (required)"),
])
def test_communication_is_validated_when_built(kw, message):
    """Built in Python, a Communication is checked by the validator of the file's
    [communication] table, with the same field paths and one error type."""
    with pytest.raises(ScenarioError) as e:
        Communication(**kw)
    assert str(e.value) == message
    with pytest.raises(ScenarioError) as e:
        Communication().replace(**kw)
    assert str(e.value) == message


def test_communication_tables_become_links_and_sorted_events():
    c = Communication(links={"follower1->plant1": {"delay": 2}},
                      events=[{"t": 2.0, "link": "follower2->follower1", "weight": 1},
                              LinkEvent(1.0, "follower2->follower1", -1.0)], seed=np.int64(3))
    assert c.links == {"follower1->plant1": Link(2, 0.0)} and c.seed == 3
    assert [e.t for e in c.events] == [1.0, 2.0] and all(isinstance(e, LinkEvent) for e in c.events)
    assert c.replace(h=None, delay=1).h == c.h      # None: unchanged


def test_a_run_names_an_unknown_setting_and_checks_names(paper_scenario):
    import bipcons
    with pytest.raises(InputError, match=r"unknown communication setting 'sed' \(did you mean "
                                         r"'seed'\?\); the settings are h, scheme, "):
        bipcons.cosimulate(paper_scenario, sed=1)
    with pytest.raises(InputError, match=r"'t_ned' \(did you mean 't_end'\?\)"):
        bipcons.cosimulate(paper_scenario, t_ned=1.0)
    with pytest.raises(ScenarioError, match="communication.events.0..link: no graph edge "
                                            "'plant1->follower1' in this scenario"):
        bipcons.cosimulate(paper_scenario, events=[{"t": 0.0, "link": "plant1->follower1",
                                                    "weight": 1.0}])
    with pytest.raises(InputError, match="expected a bipcons.scenario.Communication, got dict"):
        bipcons.cosimulate(paper_scenario, {"h": 1e-3})


def test_a_delay_too_long_for_memory_is_refused_before_the_run(paper_scenario):
    import bipcons
    with pytest.raises(SimulationError) as e:
        bipcons.cosimulate(paper_scenario, t_end=0.01, delay=2**63 - 1)
    assert e.value.result is None
    assert str(e.value).startswith(f"communication.delay = {2**63 - 1} steps: the delayed links "
                                   "would need about ")
