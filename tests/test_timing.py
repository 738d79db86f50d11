"""The one "integer multiple of" test shared by scenarios, the reference and the master."""

import math

import pytest

from bipcons.timing import integer_ratio


@pytest.mark.parametrize("a, b, k", [
    (100.0, 1e-3, 100000), (0.01, 1e-3, 10), (0.3, 0.1, 3), (0.0, 1e-3, 0),
    (1.0005, 1e-3, None), (0.0155, 1e-3, None), (-1.0, 0.5, None),
    (math.inf, 1e-3, None), (math.nan, 1e-3, None), (1.0, 0.0, None), (1.0, -0.5, None),
])
def test_integer_ratio(a, b, k):
    assert integer_ratio(a, b) == k
