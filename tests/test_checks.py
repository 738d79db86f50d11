"""Tests of bipcons.checks, the input checks shared by bipcons.lmi and the scenario loader."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from bipcons.checks import matrix, positive, spd, spd_problem
from bipcons.errors import BipconsError, DimensionError, InputError


def test_matrix_normalises_and_names_the_argument():
    X = matrix("B", [[1, 2]], rows=1, cols=2)
    assert X.dtype == float and X.shape == (1, 2)
    for bad, cls, msg in (
        ([1.0, 2.0], DimensionError, "B must be a 2-D matrix, got an array with 1 dimension(s)"),
        ([[1.0, 2.0]], DimensionError, "B has shape 1 x 2, expected 2 x ?"),
        (np.zeros((2, 0)), DimensionError, "B is empty (shape 2 x 0)"),
        ([[1.0], [np.inf]], InputError, "B has non-finite entries"),
    ):
        with pytest.raises(cls) as exc:
            matrix("B", bad, rows=2)
        assert str(exc.value) == msg and exc.value.argument == "B"
    with pytest.raises(InputError, match=r"^B must be a real matrix: "):
        matrix("B", [["a"]])


def test_spd_reasons():
    assert spd_problem(np.eye(2)) is None
    assert spd_problem(np.array([[1.0, 0.3662], [0.3663, 1.0]])) == (
        "must be symmetric, but [0][1] = 0.3662 and [1][0] = 0.3663")
    assert spd_problem(np.array([[1.0, 2.0], [2.0, 1.0]])) == (
        "must be positive definite, but its smallest eigenvalue is -1")
    assert spd_problem(np.zeros((1, 1))) == "must be positive definite, but its smallest eigenvalue is 0"
    assert spd_problem(np.array([[np.nan]])) == "must have finite entries"
    # asymmetry below 1e-9 * max(1, max |X|) is rounding, and the result is the symmetric part
    X = np.array([[2.0, 1.0], [1.0 + 1e-12, 2.0]])
    assert spd_problem(X) is None
    np.testing.assert_array_equal(spd("W1", X, 2), 0.5 * (X + X.T))
    with pytest.raises(InputError) as exc:
        spd("W1", [[-1.0]], 1)
    assert str(exc.value) == "W1 must be positive definite, but its smallest eigenvalue is -1"


def test_positive():
    assert positive("rho", 2) == 2.0 and positive("alpha", 0, allow_zero=True) == 0.0
    for value, kw, msg in ((0, {}, "rho must be > 0, got 0"),
                           (-1.0, {"allow_zero": True}, "rho must be >= 0, got -1.0"),
                           (float("nan"), {}, "rho must be > 0, got nan"),
                           (None, {}, "rho must be a real number, got None")):
        with pytest.raises(InputError) as exc:
            positive("rho", value, **kw)
        assert str(exc.value) == msg


def test_errors_pickle_with_their_argument():
    e = pickle.loads(pickle.dumps(DimensionError("C has shape 2 x 3, expected ? x 2", argument="C")))
    assert isinstance(e, DimensionError) and isinstance(e, InputError) and isinstance(e, ValueError)
    assert isinstance(e, BipconsError) and e.argument == "C" and str(e) == "C has shape 2 x 3, expected ? x 2"
