"""The link models of issue 23 (bipcons.linkmodels) in the master: the modes they draw against
their closed forms, the freshest-sample arrival rule, forced modes, quantizers, and each model
through the scenario file, ``bipcons run`` and ``bipcons.cosimulate``."""

from __future__ import annotations

import numpy as np
import pytest
from test_links import Timed, pair

from bipcons.linkmodels import DelayPMF
from bipcons.orchestrator.execution import Connection, Execution
from bipcons.orchestrator.manipulators import LinkEffects, LinkEntry
from bipcons.orchestrator.observers import Recorder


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
    return np.array([fx.modes(k).copy() for k in range(K)])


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
