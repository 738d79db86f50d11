"""Time grids: the one test of "an integer multiple of" used by scenarios, the reference and the
master (integer step counters, never ``t += h``), and the reference's step limit."""

from __future__ import annotations

import math

__all__ = ["integer_ratio", "MAX_REFERENCE_DT", "RTOL"]

MAX_REFERENCE_DT = 2e-3  # SPEC 7: fixed-step RK4 diverges for dt >= 5e-3 with the paper's gains
RTOL = 1e-9              # relative tolerance of "an integer multiple of"


def integer_ratio(a: float, b: float) -> int | None:
    """``k`` with ``a = k b`` (``k >= 0``, within ``RTOL``), or ``None`` when there is none
    (including non-finite input or ``b <= 0``)."""
    if not (math.isfinite(a) and math.isfinite(b) and b > 0):
        return None
    k = round(a / b)
    if k < 0 or abs(k * b - a) > RTOL * max(abs(a), b):
        return None
    return int(k)
