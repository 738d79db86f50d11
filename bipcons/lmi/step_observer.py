"""An observer gain ``Lbar`` chosen for a communication step ``h`` (docs/stability.md).

Why the observer gain. In the co-simulation the follower's observer is driven by ``y(t_k)``
held over the step (SPEC 8): it sees ``y`` about ``h/2`` late while it gets the ``u`` the plant
gets, and puts the mismatch on the fault estimate, ``e_f ~ (h/2) (u + f)' ~ (h/2) d_i u_0'`` to
first order, a sinusoid at the leader's frequency. That part hardly depends on ``Lbar`` for any
gain that estimates the faults at that frequency at all (measured on the paper: amplitude
0.47 h with its ``Lbar`` at 8 ms, 0.41 h with the gain chosen here), so the observer gain
cannot remove it; what it can buy is a smaller error on the faults themselves, to make room for
it. The fault-estimation error does not depend on ``u`` (SPEC 3:
``e_x' = (A - Lbar C) e_x + E e_f``, ``e_f' = f' - iota E^T Lbar C e_x``), so for a scenario's
own fault profiles and initial states it is a linear response, computed exactly
(:func:`fault_error_response`) in milliseconds. But ``Lbar`` also sits in the sampled consensus
loop (through ``fh`` in ``u``), whose stability at ``h`` is very sensitive to it: scaling the
paper's ``Lbar`` by 0.9 or 1.5 makes the loop at ``c = 1`` unstable at 8 ms. That constraint is
the spectrum of the step map (SPEC 9), not convex in ``Lbar``; :func:`design_step_observer`
therefore searches (Nelder-Mead from the scenario's ``Lbar``) for the gain with the smallest
worst fault MAE relative to the scenario's ``Lbar``, subject to the step map at ``c_i(0)`` and at
``(1 + margin) c_i(0)`` having its spectrum inside the disk of the cap design. The cap is then
designed and certified for the gain found (:func:`bipcons.certificate.design_cap`): the
certificate, not this search, is what guarantees the loop.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.linalg

from .observer import observer_error_matrix

__all__ = ["StepObserverDesign", "fault_error_response", "design_step_observer"]

#: sample spacing [s] of the predicted error response (exact discretisation, first-order hold
#: of the fault profiles between the samples)
DT = 0.01


def _discrete(F: np.ndarray, n: int, q: int, dt: float):
    """``z = [e_x; fh]`` over one sample with ``f`` linear between samples: ``z+ = Ad z +
    G0 f_k + G1 (f_{k+1} - f_k)``, from the error matrix ``F`` of ``[e_x; e_f]``."""
    J = np.diag(np.r_[np.ones(n), -np.ones(q)])
    M = J @ F @ J                        # z' = M z + G f, with e_f = f - fh
    G = np.vstack([F[:n, n:], np.zeros((q, q))])
    k = n + q
    big = np.zeros((k + 2 * q, k + 2 * q))
    big[:k, :k] = M * dt
    big[:k, k:k + q] = G * dt
    big[k:k + q, k + q:] = np.eye(q)
    Ph = scipy.linalg.expm(big)
    return Ph[:k, :k], Ph[:k, k:k + q], Ph[:k, k + q:]


def _modal_response(Ad, G0, G1, f, z0, n, *, states: bool = True):
    """The recursion of :func:`fault_error_response` in the modal coordinates of ``Ad``, each
    mode a first-order filter (``scipy.signal.lfilter``, a C loop): ``(e_f, e_x)`` equal to the
    loop's to rounding, or None when ``Ad``'s eigenvectors are ill-conditioned. ``states=False``:
    ``e_x`` is not formed (None), only the fault rows are taken back from the modes."""
    lam, V = np.linalg.eig(Ad)
    if not np.linalg.cond(V) < 1e8:
        return None
    Vi = np.linalg.inv(V)
    # linear in (z0, f): the forced responses of the distinct fault rows and the free responses
    # of the unit initial states, combined per follower (a network cycles a few fault profiles)
    Nf, K, q = f.shape
    k0 = z0.shape[1]
    first: dict = {}
    back = np.array([first.setdefault(f[i].tobytes(), len(first)) for i in range(Nf)], dtype=int)
    uniq = f[[int(np.flatnonzero(back == j)[0]) for j in range(len(first))]]
    fu = np.concatenate([uniq, np.zeros((k0, K, q))])
    zu = np.concatenate([np.zeros((len(uniq), k0)), np.eye(k0)])
    rows = None if states else np.arange(n, len(lam))
    zz = _modal_rows(lam, V, Vi, G0, G1, fu, zu, rows=rows)
    zz = zz[back] + np.einsum("ij,jkl->ikl", z0, zz[len(uniq):])
    if not states:
        return f - zz, None
    ef = f - zz[:, :, n:]
    return ef, zz[:, :, :n].copy()


def _modal_rows(lam, V, Vi, G0, G1, f, z0, *, rows=None):
    """The states ``z_k`` (``(N, K, k)``) of the recursion for each row of ``f``, ``z0`` (only the
    components ``rows`` of ``z``, when given)."""
    import scipy.signal
    N, K, q = f.shape
    k = len(lam)
    f2 = f[:, :-1].reshape(-1, q)
    df = np.diff(f, axis=1).reshape(-1, q)
    # z_{k+1} = Ad z_k + u_k, u_k = G0 f_k + G1 (f_{k+1} - f_k); in modal coordinates (2-D products)
    uw = ((f2 @ G0.T + df @ G1.T) @ Vi.T).reshape(N, K - 1, k)
    w0 = z0 @ Vi.T                                             # (N, k)
    w = np.empty((N, K, k), dtype=complex)
    w[:, 0] = w0
    for j, lj in enumerate(lam):
        # w_{k+1} = lam w_k + uw_k from w_0: filter the inputs with the initial state
        zi = (lj * w0[:, j])[:, None]
        out, _ = scipy.signal.lfilter([1.0], [1.0, -lj], np.ascontiguousarray(uw[:, :, j]),
                                      axis=1, zi=zi)
        w[:, 1:, j] = out
    Vo = V if rows is None else V[rows]
    return (w.reshape(-1, k) @ Vo.T).real.reshape(N, K, len(Vo))


def fault_error_response(A, C, E, Lbar, iota: float, f: np.ndarray, ex0: np.ndarray, *,
                         dt: float = DT, modal: bool = False, states: bool = True):
    """The observer's errors of the continuous-time loop, per follower: ``(e_f, e_x)`` at the
    samples ``k dt`` of ``f`` (shape ``(N, K, q)``), from ``e_x(0) = ex0`` (``(N, n)``; the
    observer starts at ``xh = 0``, ``fh = 0``). Exact for faults linear between the samples;
    ``u`` does not enter (SPEC 3), so this is what the reference computes for ``e_f``.
    ``modal``: the same recursion by :func:`_modal_response` (one C loop per mode; used for large
    networks, where the Python loop over the samples costs 0.3 s per call at N = 50); with it,
    ``states=False`` takes only the fault rows back from the modes and returns ``(e_f, None)``."""
    F = observer_error_matrix(A, C, E, Lbar, iota)
    n, q = np.shape(E)
    Ad, G0, G1 = _discrete(F, n, q, dt)
    N, K, _ = f.shape
    z = np.hstack([np.asarray(ex0, float), np.zeros((N, q))])
    if modal:
        got = _modal_response(Ad, G0, G1, f, z, n, states=states)
        if got is not None:
            return got
    ef = np.empty((N, K, q))
    ex = np.empty((N, K, n))
    for k in range(K):
        ef[:, k] = f[:, k] - z[:, n:]
        ex[:, k] = z[:, :n]
        if k + 1 < K:
            z = z @ Ad.T + f[:, k] @ G0.T + (f[:, k + 1] - f[:, k]) @ G1.T
    return ef, ex


def fault_mae(ef: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Per follower the MAE of ``e_f`` from the fault's onset, as :func:`bipcons.metrics.compute`
    takes it (NaN for a follower whose fault stays zero)."""
    out = np.full(f.shape[0], math.nan)
    for i in range(f.shape[0]):
        nz = np.flatnonzero(np.abs(f[i]).max(axis=1) > 1e-12)
        if len(nz):
            out[i] = float(np.abs(ef[i, max(int(nz[0]) - 1, 0):]).mean())
    return out


@dataclass(frozen=True, eq=False)
class StepObserverDesign:
    """The observer gain chosen for the step ``h`` (:func:`design_step_observer`).

    ``Lbar``: the gain; ``Lbar0``: the scenario's, the start; ``mae`` / ``mae0``: the fault MAE
    per follower predicted for the continuous-time loop (:func:`fault_error_response`) with
    ``Lbar`` / ``Lbar0`` (NaN: no fault); ``ratio``: ``max_i mae_i / mae0_i``, the objective;
    ``outside``: ``max |lambda - a| / r`` of the step map at ``c_i(0)`` and at ``(1 + margin)
    c_i(0)`` for ``Lbar`` (< 1: inside the disk); ``error_eigs``: the observer's error
    eigenvalues (SPEC 3)."""

    h: float
    Lbar: np.ndarray
    Lbar0: np.ndarray
    mae: np.ndarray
    mae0: np.ndarray
    ratio: float
    outside: tuple
    margin: float
    error_eigs: np.ndarray
    evaluations: int
    wall: float
    starts: list = field(default_factory=list)   # (start, objective reached) per start

    @property
    def changed(self) -> bool:
        return not np.array_equal(self.Lbar, self.Lbar0)

    def to_dict(self) -> dict:
        from ._common import fields_jsonable
        return fields_jsonable(self)


def design_step_observer(A, C, E, Lbar0, iota: float, f: np.ndarray, ex0: np.ndarray, *,
                         h: float, outside: Callable[[np.ndarray, float], float],
                         margin: float = 0.1, starts: int = 1, seed: int = 0,
                         max_evaluations: int = 300, digits: int = 4,
                         dt: float = DT, modal: bool = False) -> StepObserverDesign:
    """The ``Lbar`` with the smallest worst predicted fault MAE relative to ``Lbar0``
    (``max_i mae_i(Lbar) / mae_i(Lbar0)``), subject to ``outside(Lbar, s) < 1`` for ``s = 1`` and
    ``s = 1 + margin``: the step map at ``s c_i(0)`` has its spectrum inside the disk of the cap
    design, so the box of the cap can start at ``c_i(0)`` and reach ``(1 + margin) c_i(0)``.

    ``f``: the fault profiles sampled every ``dt`` (``(N, K, q)``), ``ex0``: ``x_i(0) - xh_i(0)``.
    Nelder-Mead from ``Lbar0`` (and ``starts - 1`` seeded perturbations of it, entries scaled by
    factors in [0.7, 1.5]; on the paper at 8 ms three starts reached 0.428, 0.436 and 0.934, the
    first from ``Lbar0``), at most ``max_evaluations`` evaluations per start; the result is
    rounded to ``digits`` significant digits and re-evaluated. ``Lbar0`` itself is returned when nothing feasible is better."""
    t0 = time.perf_counter()
    Lbar0 = np.asarray(Lbar0, dtype=float)
    count = [0]

    def mae(L):
        ef, _ = fault_error_response(A, C, E, L, iota, f, ex0, dt=dt, modal=modal, states=False)
        return fault_mae(ef, f)

    mae0 = mae(Lbar0)
    has = np.isfinite(mae0) & (mae0 > 0)
    if not has.any():
        raise ValueError("no follower has a fault: the observer gain has nothing to estimate")

    def evaluate(L):
        count[0] += 1
        eig = np.linalg.eigvals(observer_error_matrix(A, C, E, L, iota))
        if not float(eig.real.max()) < 0:
            return math.inf, (math.inf, math.inf), None
        out = (outside(L, 1.0), outside(L, 1.0 + margin))
        if not max(out) < 1.0:
            return 2.0 + max(out), out, None
        m = mae(L)
        return float(np.max(m[has] / mae0[has])), out, m

    best_L, record = _multistart(lambda L: evaluate(L)[0], Lbar0, starts=starts, seed=seed,
                                 max_evaluations=max_evaluations)
    L = np.array([[float(f"{v:.{digits}g}") for v in row] for row in best_L])
    v, out, m = evaluate(L)
    v0, out0, _ = evaluate(Lbar0)
    if m is None or not (v < 1.0 or max(out0) >= 1.0):   # nothing feasible beats Lbar0
        L, v, out, m = Lbar0, v0, out0, mae0
    return StepObserverDesign(
        h=float(h), Lbar=L, Lbar0=Lbar0, mae=m if m is not None else np.full(len(mae0), math.nan),
        mae0=mae0, ratio=float(v), outside=tuple(float(o) for o in out), margin=float(margin),
        error_eigs=np.linalg.eigvals(observer_error_matrix(A, C, E, L, iota)),
        evaluations=count[0], wall=time.perf_counter() - t0, starts=record)


def _multistart(value: Callable[[np.ndarray], float], Lbar0: np.ndarray, *, starts: int, seed: int,
                max_evaluations: int) -> tuple[np.ndarray, list]:
    """Nelder-Mead on ``value`` from ``Lbar0`` and ``starts - 1`` seeded perturbations of it
    (entries scaled by factors in [0.7, 1.5]), at most ``max_evaluations`` evaluations each: the
    best point (``Lbar0`` if none is finite) and ``(start, value reached)`` per start."""
    import scipy.optimize

    shape = Lbar0.shape

    def objective(p):
        return value(p.reshape(shape))

    rng = np.random.default_rng(seed)
    points = [Lbar0] + [Lbar0 * rng.uniform(0.7, 1.5, shape) for _ in range(max(starts, 1) - 1)]
    best_v, best_L = math.inf, Lbar0
    record = []
    for x0 in points:
        res = scipy.optimize.minimize(objective, x0.ravel(), method="Nelder-Mead",
                                      options={"maxfev": max_evaluations, "xatol": 1e-3,
                                               "fatol": 1e-5})
        record.append((x0.tolist(), float(res.fun)))
        if res.fun < best_v:
            best_v, best_L = float(res.fun), res.x.reshape(shape)
    return best_L, record


def sample_faults(profiles: Sequence, t_end: float, *, dt: float = DT, q: int = 1) -> np.ndarray:
    """``(N, K, q)`` fault samples at ``k dt``, ``k = 0..t_end/dt``, from per-follower profile
    tuples (``()``: no fault)."""
    from .. import profiles as pf
    t = np.arange(int(round(t_end / dt)) + 1) * dt
    out = np.zeros((len(profiles), len(t), q))
    for i, prof in enumerate(profiles):
        if prof:
            out[i] = pf.evaluate_vector(prof, t).reshape(len(t), q)
    return out
