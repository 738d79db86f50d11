"""Time grids: the grid tolerance, the one test of "an integer multiple of" used by scenarios,
the reference and the master (integer step counters, never ``t += h``), and the step limits.

Standard library only: the FMUs bundle this module (:data:`bipcons.fmus.build.BUNDLED_MODULES`),
so they and the master compare times with the same :data:`GRID_RTOL`."""

from __future__ import annotations

import math

__all__ = ["integer_ratio", "too_many_steps", "MAX_REFERENCE_DT", "GRID_RTOL", "MAX_STEPS"]

MAX_REFERENCE_DT = 2e-3  # SPEC 7: fixed-step RK4 diverges for dt >= 5e-3 with the paper's gains
GRID_RTOL = 1e-9         # times closer than this (relative) are one point of the grid
MAX_STEPS = 10**9        # more steps than this is a typo (1e9 co-simulation steps take ~14 h)


def integer_ratio(a: float, b: float) -> int | None:
    """``k`` with ``a = k b`` (``k >= 0``, within ``GRID_RTOL``), or ``None`` when there is none
    (including non-finite input or ``b <= 0``)."""
    if not (math.isfinite(a) and math.isfinite(b) and b > 0):
        return None
    ratio = a / b
    if not math.isfinite(ratio):  # a denormal b or a huge a: no integer (round(inf) raises)
        return None
    k = round(ratio)
    if k < 0 or abs(k * b - a) > GRID_RTOL * max(abs(a), b):
        return None
    return int(k)


def too_many_steps(duration: float, h: float, *, what: str, step: str) -> str | None:
    """Why ``duration / h`` steps are refused (more than :data:`MAX_STEPS`, or an overflowing
    ratio such as ``1e308 / 1e-3`` or ``100 / 1e-320``), or ``None``. ``what`` and ``step``
    name the two settings in the message."""
    ratio = duration / h if h > 0 else math.inf
    if ratio <= MAX_STEPS:
        return None
    count = f"{ratio:.3g}" if math.isfinite(ratio) else "more than 1e308"
    return (f"{what} = {duration:g} s with {step} = {h:g} s is {count} steps; at most "
            f"{MAX_STEPS:.0e} are allowed: use a larger {step.split()[-1]} or a shorter horizon")
