"""Metrics of a closed-loop run, from any :class:`~bipcons.results.SimResult`.

Keys of :func:`compute` (and of ``metrics.json``):

``t_settle_0.05``, ``t_settle_0.01``
    First sample time after which ``max_i ||delta_i||`` stays below the threshold (``null`` if it
    never settles within the run). ``delta_i = x_i - d_i x_0`` (SPEC section 5).
``delta_max_last20s``
    ``max_i ||delta_i||`` over the last 20 s of the run.
``mae_f``
    Per follower, the mean of ``|f_i - fh_i|`` (over time and components) from that follower's
    fault onset (``fault_onset``: the last sample at which ``f_i`` is still zero before it first
    becomes non-zero; 0 when it is non-zero from the start; ``null`` with the MAE over the whole
    run when the fault stays zero).
``ex0_max_last20s``
    ``max_i ||x_0 - xh0_i||`` over the last 20 s.
``theta_hat_final``, ``c_final``, ``x0_final``
    Final estimates per follower (``theta_hat_i`` flattened row-major, shape r x m).
``diverged``, ``status``, ``message``, ``t_end``
    Whether the run stopped on divergence, and the last time reached.

Every number is finite; anything that cannot be computed is ``null``, never NaN.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["compute", "write", "settling_time"]

WINDOW = 20.0


def settling_time(t: np.ndarray, v: np.ndarray, threshold: float) -> float | None:
    """First ``t[k]`` with ``v[j] < threshold`` for all ``j >= k``; ``None`` if ``v[-1] >= threshold``."""
    above = np.flatnonzero(~(v < threshold))  # NaN counts as above
    if len(above) == 0:
        return float(t[0])
    k = above[-1] + 1
    return float(t[k]) if k < len(t) else None


def _onset(f: np.ndarray, tol: float = 1e-12) -> int | None:
    nz = np.flatnonzero(np.abs(f).max(axis=1) > tol)
    if len(nz) == 0:
        return None
    return max(int(nz[0]) - 1, 0)


def compute(result) -> dict:
    """The metrics dict of a result (see the module docstring)."""
    t = result.t
    out: dict = {}
    if len(t) == 0:
        raise ValueError("result has no samples")
    dn = np.linalg.norm(result.delta, axis=2).max(axis=1)
    out["t_settle_0.05"] = settling_time(t, dn, 0.05)
    out["t_settle_0.01"] = settling_time(t, dn, 0.01)
    last = t >= t[-1] - WINDOW
    out["delta_max_last20s"] = float(dn[last].max())
    ex0 = np.linalg.norm(result.e_x0, axis=2).max(axis=1)
    out["ex0_max_last20s"] = float(ex0[last].max())
    mae, onset = [], []
    for i in range(result.n_followers):
        k = _onset(result.f[:, i])
        e = np.abs(result.e_f[:, i])
        mae.append(float(e[(k or 0):].mean()))
        onset.append(None if k is None else float(t[k]))
    out["mae_f"] = mae
    out["fault_onset"] = onset
    out["theta_hat_final"] = [[float(v) for v in th.ravel()] for th in result.theta_hat[-1]]
    out["c_final"] = [float(v) for v in result.c[-1]]
    out["x0_final"] = [float(v) for v in result.x0[-1]]
    out["diverged"] = result.status == "diverged"
    out["status"] = result.status
    out["message"] = result.message
    out["t_end"] = float(t[-1])
    return _finite(out)


def _finite(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v


def write(result, out_dir, *, name: str = "metrics.json") -> dict:
    """Compute the metrics and write them as JSON (never NaN) into ``out_dir``; return them."""
    m = compute(result)
    path = Path(out_dir) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(m, indent=2, allow_nan=False) + "\n")
    return m
