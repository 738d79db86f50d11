"""The slave base class reads and writes a contiguous range of value references as one list slice
(what a master asks for every step) and any other list value by value: both must store and
return exactly the same, keep every defence, and never trust a list the caller changes later."""

from __future__ import annotations

import math
import random

import pytest


def _plant():
    from bipcons.fmus.runtime.slaves import Plant

    class P(Plant):
        CONFIG = dict(n=2, m=1, p=2, q=1)
    s = P(instance_name="plant1", resources="", visible=False, logging_on=False)
    s.setup_experiment(0.0)
    s.enter_initialization_mode()
    s.exit_initialization_mode()
    return s


def _pair():
    """Two identical initialised slaves: ``a`` driven with contiguous lists, ``b`` value by value."""
    return _plant(), _plant()


def _one_by_one(s, vrs):
    return [s.get_real([i])[0] for i in vrs]


def test_contiguous_and_scattered_lists_read_and_write_the_same():
    a, b = _pair()
    rng = random.Random(4)
    n = len(a._v)
    reals = [i for i in range(n) if a._v[i] is not None]
    lo = a._n_param
    for _ in range(200):
        start = rng.randrange(lo, n)
        k = rng.randrange(1, n - start + 1)
        vrs = list(range(start, start + k))
        if any(a._v[i] is None for i in vrs):
            continue
        values = [rng.uniform(-5, 5) for _ in vrs]
        a.set_real(vrs, values)
        for i, x in zip(vrs, values):
            b.set_real([i], [x])
        assert a.get_real(vrs) == _one_by_one(b, vrs) == values
    assert a._v == b._v
    shuffled = rng.sample(reals, len(reals))
    assert a.get_real(shuffled) == [b._v[i] for i in shuffled]


def test_a_list_changed_by_its_caller_is_read_as_it_is_now():
    a, _ = _pair()
    lo = a._n_param
    a.set_real([lo, lo + 1, lo + 2], [1.0, 2.0, 3.0])
    vrs = [lo, lo + 1]
    assert a.get_real(vrs) == [1.0, 2.0]
    vrs[1] = lo + 2                       # no longer contiguous: value by value
    assert a.get_real(vrs) == [1.0, 3.0]
    vals = [7.0, 8.0]
    a.set_real(vrs, vals)
    assert a._v[lo:lo + 3] == [7.0, 2.0, 8.0]


def test_ranges_past_the_store_are_not_sliced():
    a, _ = _pair()
    n = len(a._v)
    with pytest.raises(IndexError):
        a.get_real([n - 1, n])            # a slice would silently return one value
    with pytest.raises(IndexError):
        a.set_real([n - 1, n], [1.0, 2.0])


def test_contiguous_set_keeps_the_defences():
    a, _ = _pair()
    lo = a._n_param
    before = list(a._v)
    with pytest.raises(ValueError, match="not finite"):
        a.set_real([lo, lo + 1], [1.0, math.nan])
    with pytest.raises(ValueError, match="is fixed"):
        a.set_real([lo - 1, lo], [1.0, 2.0])   # a parameter at the start of the range
    assert a._v == before                        # nothing was set
