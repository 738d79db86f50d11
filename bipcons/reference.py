"""The reference simulator: the whole closed loop as one ODE, fixed-step RK4 (the oracle).

State: the leader ``x_0`` and, for every follower, ``x_i, xh_i, zh_i, xh0_i, th_i, c_i``. The
right-hand side composes the functions of :mod:`bipcons.dynamics` (SPEC sections 2-5) for all
followers at once; numba compiles it (via :mod:`bipcons._jit`). Inputs that depend on time only
(``u_0(t)``, ``phi_0(t)``, the faults) are evaluated in numpy on the RK4 half-step grid, a chunk
at a time, so the jitted loop never calls back into Python.

``dt <= 2e-3`` is enforced: the consensus loop of the paper's example is about 475 rad/s and a
literal RK4 diverges for ``dt >= 5e-3`` (SPEC section 7).
"""

from __future__ import annotations

import time as _time

import numpy as np
from numba import njit

from . import _jit  # noqa: F401  (registers the dynamics functions with numba)
from .dynamics import (adaptive_gain_rhs, control_law, fault_estimate, leader_error_central,
                       leader_error_distributed, leader_observer_rhs, leader_rhs, local_error,
                       observer_rhs, output, plant_rhs)
from .errors import DivergenceError, SimulationError
from .results import SimResult, versions

__all__ = ["simulate", "closed_loop_rhs", "MAX_DT"]

MAX_DT = 2e-3


@njit(cache=True)
def closed_loop_rhs(p, ptr, idx, w, g, d, central, x0, x, xh, zh, xh0, th, c, u0, phi0, f):
    """Time derivatives of the closed loop and the control ``u`` (SPEC sections 2-5)."""
    fh = fault_estimate(p, xh, zh)
    phi = local_error(ptr, idx, w, g, d, xh, xh, xh0)
    u = control_law(p, c, phi, fh, d, th, phi0)
    dx0 = leader_rhs(p, x0, u0)
    dx = plant_rhs(p, x, u, f)
    dxh, dzh = observer_rhs(p, xh, zh, u, output(p, x))
    if central:
        eps = leader_error_central(x0, xh0)
    else:
        eps = leader_error_distributed(ptr, idx, w, g, x0, xh0, xh0)
    dxh0, dth = leader_observer_rhs(p, xh0, th, phi0, eps)
    dc = adaptive_gain_rhs(p, phi)
    return dx0, dx, dxh, dzh, dxh0, dth, dc, u


@njit(cache=True)
def _rk4_chunk(p, ptr, idx, w, g, d, central, dt, n_steps, every, bound,
               x0, x, xh, zh, xh0, th, c, U0, PHI0, F, rec_x0, rec_x, rec_xh, rec_fh, rec_xh0,
               rec_th, rec_c, rec_u, rec_f, rec_start):
    """Advance ``n_steps`` RK4 steps in place; ``U0, PHI0, F`` hold the inputs at the half steps
    ``t_k + j dt / 2`` (j = 0 .. 2 n_steps). Records every ``every`` steps (the state *after* the
    step) into ``rec_*[rec_start + ...]``. Returns the number of steps done (< n_steps when a state
    left ``bound`` or became non-finite)."""
    h2 = 0.5 * dt
    for k in range(n_steps):
        a = 2 * k
        k1 = closed_loop_rhs(p, ptr, idx, w, g, d, central, x0, x, xh, zh, xh0, th, c,
                             U0[a], PHI0[a], F[a])
        k2 = closed_loop_rhs(p, ptr, idx, w, g, d, central, x0 + h2 * k1[0], x + h2 * k1[1],
                             xh + h2 * k1[2], zh + h2 * k1[3], xh0 + h2 * k1[4], th + h2 * k1[5],
                             c + h2 * k1[6], U0[a + 1], PHI0[a + 1], F[a + 1])
        k3 = closed_loop_rhs(p, ptr, idx, w, g, d, central, x0 + h2 * k2[0], x + h2 * k2[1],
                             xh + h2 * k2[2], zh + h2 * k2[3], xh0 + h2 * k2[4], th + h2 * k2[5],
                             c + h2 * k2[6], U0[a + 1], PHI0[a + 1], F[a + 1])
        k4 = closed_loop_rhs(p, ptr, idx, w, g, d, central, x0 + dt * k3[0], x + dt * k3[1],
                             xh + dt * k3[2], zh + dt * k3[3], xh0 + dt * k3[4], th + dt * k3[5],
                             c + dt * k3[6], U0[a + 2], PHI0[a + 2], F[a + 2])
        s = dt / 6.0
        x0 += s * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        x += s * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        xh += s * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        zh += s * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
        xh0 += s * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
        th += s * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
        c += s * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])
        big = max(np.abs(x).max(), np.abs(xh).max(), np.abs(x0).max(), np.abs(c).max())
        if not (big <= bound):  # also catches NaN
            return k
        if (k + 1) % every == 0:
            j = rec_start + (k + 1) // every
            _record(p, ptr, idx, w, g, d, x0, x, xh, zh, xh0, th, c, PHI0[a + 2], F[a + 2], j,
                    rec_x0, rec_x, rec_xh, rec_fh, rec_xh0, rec_th, rec_c, rec_u, rec_f)
    return n_steps


@njit(cache=True)
def _record(p, ptr, idx, w, g, d, x0, x, xh, zh, xh0, th, c, phi0, f, j,
            rec_x0, rec_x, rec_xh, rec_fh, rec_xh0, rec_th, rec_c, rec_u, rec_f):
    fh = fault_estimate(p, xh, zh)
    rec_x0[j] = x0
    rec_x[j] = x
    rec_xh[j] = xh
    rec_fh[j] = fh
    rec_xh0[j] = xh0
    rec_th[j] = th
    rec_c[j] = c
    rec_u[j] = control_law(p, c, local_error(ptr, idx, w, g, d, xh, xh, xh0), fh, d, th, phi0)
    rec_f[j] = f


def simulate(scenario, *, t_end: float | None = None, dt: float | None = None,
             output_interval: float | None = None, progress: bool = False,
             chunk_steps: int = 20000) -> SimResult:
    """Simulate the scenario's closed loop with fixed-step RK4 and return a :class:`SimResult`.

    Parameters
    ----------
    scenario : bipcons.scenario.Scenario
    t_end, dt, output_interval : float, optional
        Override the scenario's horizon, RK4 step (``<= 2e-3``) and recording interval (an
        integer multiple of ``dt``; default: the scenario's communication output interval).
    progress : bool
        Show a progress bar (tqdm).

    Raises
    ------
    SimulationError
        Bad step settings.
    DivergenceError
        A state left ``communication.divergence_bound`` or became non-finite; ``.result``
        holds the samples up to the last good one.
    """
    t_end = float(scenario.t_end if t_end is None else t_end)
    dt = float(scenario.dt if dt is None else dt)
    every_t = float(scenario.communication.output_interval if output_interval is None
                    else output_interval)
    if not (0 < dt <= MAX_DT):
        raise SimulationError(
            f"reference dt = {dt:g} is too large: fixed-step RK4 needs dt <= {MAX_DT:g} "
            "(the consensus loop is about 475 rad/s)" if dt > 0 else f"reference dt = {dt:g} must be > 0")
    n_steps = _ratio(t_end, dt, "t_end", "dt")
    every = _ratio(every_t, dt, "output_interval", "dt")
    if n_steps % every:
        raise SimulationError(f"t_end = {t_end:g} is not a multiple of output_interval = {every_t:g}")

    p = scenario.params()
    ptr, idx, w = scenario.graph.csr()
    g = np.ascontiguousarray(scenario.graph.g, dtype=float)
    d = np.ascontiguousarray(scenario.d, dtype=float)
    central = scenario.gains.leader_observer == "central"
    ini = scenario.initial
    x0 = np.array(scenario.leader.x0, dtype=float)
    x, xh, zh, xh0, th, c = (np.array(v, dtype=float) for v in
                             (ini.x, ini.xh, ini.zh, ini.xh0, ini.th, ini.c))
    N, n = x.shape
    q, (r, m) = zh.shape[1], th.shape[1:]
    K = n_steps // every + 1
    rec = dict(x0=np.empty((K, n)), x=np.empty((K, N, n)), xh=np.empty((K, N, n)),
               fh=np.empty((K, N, q)), xh0=np.empty((K, N, n)), th=np.empty((K, N, r, m)),
               c=np.empty((K, N)), u=np.empty((K, N, m)), f=np.empty((K, N, q)))
    bound = float(scenario.communication.divergence_bound)

    phi_init = scenario.leader.phi0(np.array([0.0]))[0]
    _record(p, ptr, idx, w, g, d, x0, x, xh, zh, xh0, th, c, phi_init,
            scenario.fault_values(np.array([0.0]))[0], 0, rec["x0"], rec["x"], rec["xh"],
            rec["fh"], rec["xh0"], rec["th"], rec["c"], rec["u"], rec["f"])

    chunk = max(every, (chunk_steps // every) * every)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_steps, unit="step", desc="reference", unit_scale=True, leave=False)
    wall = _time.perf_counter()
    done = 0
    try:
        while done < n_steps:
            todo = min(chunk, n_steps - done)
            tt = (2 * done + np.arange(2 * todo + 1)) * (0.5 * dt)
            PHI0 = np.ascontiguousarray(scenario.leader.phi0(tt))
            U0 = np.ascontiguousarray(PHI0 @ scenario.leader.theta0)
            F = np.ascontiguousarray(scenario.fault_values(tt))
            got = _rk4_chunk(p, ptr, idx, w, g, d, central, dt, todo, every, bound,
                             x0, x, xh, zh, xh0, th, c, U0, PHI0, F,
                             rec["x0"], rec["x"], rec["xh"], rec["fh"], rec["xh0"], rec["th"],
                             rec["c"], rec["u"], rec["f"], done // every)
            if got < todo:
                k_bad = done + got + 1
                kept = (done + got) // every + 1
                meta = _meta(scenario, dt, t_end, every_t, _time.perf_counter() - wall)
                res = SimResult(t=np.arange(K) * every_t, d=scenario.d, meta=meta, **rec)
                msg = (f"t = {k_bad * dt:.3f} s: the reference diverged (a state exceeds the "
                       f"divergence bound {bound:g} or is not finite); results up to "
                       f"t = {(kept - 1) * every_t:.3f} s kept")
                err = DivergenceError(msg)
                err.result = res.truncated(kept, message=msg)
                raise err
            done += todo
            if bar is not None:
                bar.update(todo)
    finally:
        if bar is not None:
            bar.close()
    meta = _meta(scenario, dt, t_end, every_t, _time.perf_counter() - wall)
    return SimResult(t=np.arange(K) * every_t, d=np.asarray(scenario.d), meta=meta, **rec)


def _ratio(a: float, b: float, na: str, nb: str) -> int:
    k = round(a / b)
    if k < 1 or abs(k * b - a) > 1e-9 * max(abs(a), 1.0):
        raise SimulationError(f"{na} = {a:g} is not a positive integer multiple of {nb} = {b:g}")
    return int(k)


def _meta(scenario, dt, t_end, every_t, wall) -> dict:
    return {"engine": "reference", "integrator": "rk4", "dt": dt, "t_end": t_end,
            "output_interval": every_t, "scenario": scenario.name, "scenario_path": scenario.path,
            "leader_observer": scenario.gains.leader_observer,
            "observer_sign": scenario.gains.observer_sign, "wall_s": wall, "versions": versions()}
