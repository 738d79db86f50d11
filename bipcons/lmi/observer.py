"""SPEC section 6, Theorem 1: the intermediate-observer gain ``Lbar`` (and the augmented error
matrix of SPEC section 3).

The LMI that :func:`design_observer` solves is ``V' <= -2 alpha V - eps |e|^2 + beta gamma^2 |f'|^2``
for ``V = e_x^T M e_x + gamma e_zeta^T e_zeta``, so the augmented error matrix
``[[A - Lbar C, E], [-iota E^T Lbar C, 0]]`` has all eigenvalues with real part ``< -alpha``
(``< 0`` without alpha); the bound actually certified is ``ObserverDesign.decay_bound``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from ..checks import matrix as _matrix
from ..checks import one_of
from ..checks import positive as _positive
from ..errors import InfeasibleError
from . import _common
from ._common import _SOLVER, _fmt, _max_eig, _min_eig, _status_ok, _sym, _system, _versions, fields_jsonable

__all__ = ["observer_error_matrix", "ObserverDesign", "design_observer"]


def observer_error_matrix(A, C, E, Lbar, iota: float) -> np.ndarray:
    """Augmented error matrix of the intermediate observer (SPEC section 3).

    ``d/dt [e_x; e_f] = [[A - Lbar C, E], [-iota E^T Lbar C, 0]] [e_x; e_f]`` when ``f' = 0``
    (``e_x = x - xh``, ``e_f = f - fh``). It is similar (``e_f = e_zeta + iota E^T e_x``) to the
    matrix of ``(e_x, e_zeta)`` used in the proof of Theorem 1, so it has the same eigenvalues.
    """
    A, _, C, E = _system(A, None, C, E)
    Lbar = _matrix("Lbar", Lbar, rows=A.shape[0], cols=C.shape[0])
    q = E.shape[1]
    return np.block([[A - Lbar @ C, E], [-iota * E.T @ Lbar @ C, np.zeros((q, q))]])


def _theorem1_blocks(A, C, E, M, S, *, iota, gamma, beta, alpha):
    """Blocks of Theorem 1's Omega (SPEC section 6); works for numpy arrays and cvxpy expressions."""
    q = E.shape[1]
    EEt = E @ E.T
    O11 = A.T @ M - C.T @ S.T + M @ A - S @ C + iota * (M @ EEt + EEt @ M)
    O12 = M @ E - iota * gamma * A.T @ E - iota**2 * gamma * EEt @ E
    O22 = -2.0 * iota * gamma * E.T @ E + (1.0 / beta) * np.eye(q)
    if alpha is not None:
        O11 = O11 + 2.0 * alpha * M
        O22 = O22 + 2.0 * alpha * gamma * np.eye(q)
    return O11, O12, O22


def _theorem1_numeric(A, C, E, M, S, **kw) -> np.ndarray:
    O11, O12, O22 = _theorem1_blocks(A, C, E, M, S, **kw)
    return _sym(np.block([[O11, O12], [O12.T, O22]]))


@dataclass(frozen=True, eq=False)
class ObserverDesign:
    """Certified Theorem 1 design (SPEC section 6).

    Attributes
    ----------
    Lbar : ndarray (n x p)
        Observer gain ``Lbar = M^-1 S``.
    M : ndarray (n x n)
        Lyapunov matrix of ``e_x`` (``M >= I``).
    S : ndarray (n x p)
        LMI variable ``S = M Lbar`` (a general matrix).
    K : ndarray (q x n)
        Transition gain ``K = iota E^T``.
    status, solver : str
        cvxpy status of the accepted solve and the solver name.
    scalars : dict
        ``iota, gamma, beta, alpha, eps`` of the accepted solve.
    lmi_max_eig : float
        ``lambda_max(Omega)`` recomputed in numpy (with the alpha terms when alpha is given).
    M_min_eig : float
        ``lambda_min(M - I)`` recomputed in numpy.
    error_eigs : ndarray (complex, n + q)
        Eigenvalues of :func:`observer_error_matrix`.
    decay_bound : float
        Guaranteed upper bound on ``max Re(error_eigs)``:
        ``-(alpha or 0) - (eps/2) / (2 lambda_max(diag(M, gamma I)))`` (from ``V' <= -2 alpha V - ...``
        with ``V = e_x^T M e_x + gamma e_zeta^T e_zeta``; the ``1/beta`` term only helps).
    inaccurate : bool
        The solver said OPTIMAL_INACCURATE and the numpy re-check accepted it.
    certified : bool
        The numpy re-check passed: ``lmi_max_eig <= -eps/2``, ``M_min_eig >= -tol`` and
        ``max Re(error_eigs) <= decay_bound``.
    solve_time : float
        Wall time of the accepted solve in seconds.
    provenance : dict
        Objective, versions, every (gamma, beta) attempt with its status.
    """

    Lbar: np.ndarray
    M: np.ndarray
    S: np.ndarray
    K: np.ndarray
    status: str
    solver: str
    scalars: dict
    lmi_max_eig: float
    M_min_eig: float
    error_eigs: np.ndarray
    decay_bound: float
    inaccurate: bool
    certified: bool
    solve_time: float
    provenance: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-serialisable dict (arrays as lists, complex as ``[re, im]``)."""
        return fields_jsonable(self)


def _observer_candidates(gamma, beta, grid) -> list[tuple[float, float]]:
    """``(gamma, beta)`` first, then the further pairs of ``grid`` (duplicates dropped)."""
    candidates = [(_positive("gamma", gamma), _positive("beta", beta))]
    for g, b in grid or ():
        pair = (_positive("gamma (grid)", g), _positive("beta (grid)", b))
        if pair not in candidates:
            candidates.append(pair)
    return candidates


def _observer_problem(A, C, E, *, iota, gamma, beta, alpha, eps, objective):
    """Theorem 1 as a cvxpy problem in ``M = M^T`` (n x n) and ``S`` (n x p); returns (problem, M, S)."""
    import cvxpy as cp

    n, q = E.shape
    p = C.shape[0]
    Mv = cp.Variable((n, n), symmetric=True)
    Sv = cp.Variable((n, p))
    O11, O12, O22 = _theorem1_blocks(A, C, E, Mv, Sv, iota=iota, gamma=gamma, beta=beta, alpha=alpha)
    Om = cp.bmat([[O11, O12], [O12.T, cp.Constant(O22)]])
    cons = [(Om + Om.T) / 2 << -eps * np.eye(n + q), Mv >> np.eye(n)]
    obj = cp.Minimize(0) if objective == "feasibility" else cp.Minimize(cp.norm(Sv, "fro"))
    return cp.Problem(obj, cons), Mv, Sv


def _observer_certificate(A, C, E, M, S, *, iota, gamma, beta, alpha, eps, tol) -> dict:
    """Re-check a Theorem 1 solution in numpy: ``Lbar``, the margins, the error eigenvalues, and
    whether they certify it (``lambda_max(Omega) <= -eps/2``, ``M >= I - tol``, eigenvalues within
    the decay bound). ``Lbar`` is ``None`` when ``M`` is not invertible."""
    n = M.shape[0]
    M_min = _min_eig(M - np.eye(n))
    if not np.all(np.isfinite(M)) or M_min + 1.0 <= 0:  # M not invertible: no gain at all
        return {"Lbar": None, "lmi_max_eig": math.nan, "M_min_eig": M_min, "certified": False}
    Lbar = np.linalg.solve(M, S)
    Om_num = _theorem1_numeric(A, C, E, M, S, iota=iota, gamma=gamma, beta=beta, alpha=alpha)
    lmi_max = _max_eig(Om_num)
    eigs = np.linalg.eigvals(observer_error_matrix(A, C, E, Lbar, iota))
    lam_P = max(float(np.linalg.eigvalsh(M)[-1]), gamma)
    decay = -(alpha or 0.0) - (eps / 2) / (2 * lam_P)
    slack = 1e-9 * max(1.0, float(np.abs(eigs).max()))
    certified = bool(lmi_max <= -eps / 2 and M_min >= -tol and float(np.max(eigs.real)) <= decay + slack)
    return {"Lbar": Lbar, "lmi_max_eig": lmi_max, "M_min_eig": M_min, "certified": certified,
            "error_eigs": eigs, "decay_bound": decay}


def _observer_attempt(A, C, E, *, iota, gamma, beta, alpha, eps, objective, tol, require_certificate):
    """Solve Theorem 1 for one ``(gamma, beta)``; return (attempt record, accepted fields or None)."""
    prob, Mv, Sv = _observer_problem(A, C, E, iota=iota, gamma=gamma, beta=beta, alpha=alpha, eps=eps,
                                     objective=objective)
    status, dt = _common._solve(prob)
    usable, inaccurate = _status_ok(status)
    attempt = {"gamma": gamma, "beta": beta, "status": status, "solve_time": dt}
    if not usable or Mv.value is None or Sv.value is None:
        return attempt, None
    M = _sym(np.asarray(Mv.value))
    S = np.asarray(Sv.value)
    cert = _observer_certificate(A, C, E, M, S, iota=iota, gamma=gamma, beta=beta, alpha=alpha, eps=eps,
                                 tol=tol)
    attempt.update(lmi_max_eig=cert["lmi_max_eig"], M_min_eig=cert["M_min_eig"], certified=cert["certified"])
    if cert["Lbar"] is None or (not cert["certified"] and (inaccurate or require_certificate)):
        return attempt, None
    return attempt, dict(cert, M=M, S=S, status=status, inaccurate=inaccurate, solve_time=dt)


def _observer_infeasible(attempts, candidates, *, iota, alpha, eps) -> InfeasibleError:
    """The error naming Theorem 1, its scalars and every (gamma, beta) tried with its outcome."""
    tried = "; ".join(
        f"(gamma = {_fmt(a['gamma'])}, beta = {_fmt(a['beta'])}): {a['status']}"
        + ("" if a.get("certified", True) else f", numpy re-check failed (lambda_max = {a['lmi_max_eig']:.3g})")
        for a in attempts
    )
    first = {"iota": iota, "gamma": candidates[0][0], "beta": candidates[0][1], "alpha": alpha, "eps": eps}
    if len(candidates) > 1:
        first["grid"] = [list(c) for c in candidates]
    return InfeasibleError(
        f"Theorem 1 (observer LMI) has no certified solution for iota = {_fmt(iota)}, "
        f"alpha = {alpha}, eps = {_fmt(eps)}; tried {tried}",
        inequality="Theorem 1 (observer LMI)",
        scalars=first,
        status=attempts[-1]["status"],
    )


def design_observer(A, C, E, iota: float, *, gamma: float = 1.0, beta: float = 1.0,
                    alpha: float | None = None, eps: float = 1e-3,
                    grid: Iterable[tuple[float, float]] | None = None, objective: str = "feasibility",
                    tol: float = 1e-7, require_certificate: bool = True) -> ObserverDesign:
    r"""Design the intermediate-observer gain ``Lbar`` by Theorem 1 (SPEC section 6; the module
    docstring says what it guarantees): for ``M = M^T`` (n x n) and a general ``S`` (n x p), with
    fixed ``iota, gamma, beta``::

        O11 = A^T M - C^T S^T + M A - S C + iota (M E E^T + E E^T M)   (+ 2 alpha M)
        O12 = M E - iota gamma A^T E - iota^2 gamma E E^T E
        O22 = -2 iota gamma E^T E + (1/beta) I_q                          (+ 2 alpha gamma I_q)
        [[O11, O12], [O12^T, O22]] <= -eps I,     M >= I,     Lbar = M^-1 S.

    Parameters
    ----------
    A, C, E : array_like
        n x n, p x n, n x q.
    iota : float
        ``K = iota E^T`` (> 0; the paper's omega = 6).
    gamma, beta : float, optional
        Fixed positive scalars of Theorem 1 (``Gamma_1 = gamma I`` and the Young constant).
    alpha : float or None, optional
        Decay rate (>= 0). Without it the design only guarantees a Hurwitz error matrix and the
        solver may return slow poles.
    eps : float, optional
        Margin of the strict inequality.
    grid : iterable of (gamma, beta), optional
        Further pairs tried in order after ``(gamma, beta)`` until one is feasible.
    objective : {"feasibility", "min_gain"}, optional
        ``"feasibility"`` (default): CLARABEL returns a well centred interior point, which gave
        the smallest gains in our tests (||Lbar|| ~ 7 for the paper's example). ``"min_gain"``:
        minimise ``||S||_F >= ||Lbar||_F`` (as ``M >= I``); it pins ``M`` to its bound and, as
        ``O12`` has a constant part, gives *larger* gains (~110 for the paper's) and a slow pole.
    tol : float, optional
        Tolerance of the re-check of ``M >= I``.
    require_certificate : bool, optional
        Raise when the numpy re-check fails (default) instead of returning ``certified=False``.

    Returns
    -------
    ObserverDesign

    Raises
    ------
    InfeasibleError
        No (gamma, beta) gave an accepted solution; names "Theorem 1 (observer LMI)", the scalars.
    ValueError
        Malformed inputs, naming the argument (:class:`~bipcons.errors.InputError`, or its
        subclass :class:`~bipcons.errors.DimensionError`).
    """
    A, C, E, iota, eps, alpha = _theorem1_inputs(A, C, E, iota=iota, eps=eps, alpha=alpha,
                                                 objective=objective)
    accepted, (g, b), attempts = _first_accepted(A, C, E, _observer_candidates(gamma, beta, grid),
                                                 iota=iota, alpha=alpha, eps=eps, objective=objective,
                                                 tol=tol, require_certificate=require_certificate)
    return _observer_design(accepted, K=iota * E.T, attempts=attempts, objective=objective,
                            scalars={"iota": iota, "gamma": g, "beta": b, "alpha": alpha, "eps": eps})


def _first_accepted(A, C, E, candidates, *, iota, alpha, eps, objective, tol, require_certificate):
    """Theorem 1 for each ``(gamma, beta)`` of ``candidates`` in turn: the first accepted
    solution's fields, its pair and the record of every attempt so far (else the
    :class:`InfeasibleError` naming them all)."""
    attempts = []
    for g, b in candidates:
        attempt, accepted = _observer_attempt(A, C, E, iota=iota, gamma=g, beta=b, alpha=alpha, eps=eps,
                                              objective=objective, tol=tol,
                                              require_certificate=require_certificate)
        attempts.append(attempt)
        if accepted is not None:
            return accepted, (g, b), attempts
    raise _observer_infeasible(attempts, candidates, iota=iota, alpha=alpha, eps=eps)


def _theorem1_inputs(A, C, E, *, iota, eps, alpha, objective):
    """Checked ``A, C, E``, ``iota > 0``, ``eps > 0`` and ``alpha`` (``>= 0`` or None);
    ``objective`` must be "feasibility" or "min_gain"."""
    A, _, C, E = _system(A, None, C, E)
    iota = _positive("iota", iota)
    eps = _positive("eps", eps)
    if alpha is not None:
        alpha = _positive("alpha", alpha, allow_zero=True)
    one_of("objective", objective, ("feasibility", "min_gain"))
    return A, C, E, iota, eps, alpha


def _observer_design(accepted: dict, *, K, scalars: dict, attempts: list, objective: str) -> ObserverDesign:
    """The :class:`ObserverDesign` of an accepted attempt (:func:`_observer_attempt`) with the
    scalars it used and the record of every attempt."""
    return ObserverDesign(
        Lbar=accepted["Lbar"],
        M=accepted["M"],
        S=accepted["S"],
        K=K,
        status=accepted["status"],
        solver=_SOLVER,
        scalars=scalars,
        lmi_max_eig=accepted["lmi_max_eig"],
        M_min_eig=accepted["M_min_eig"],
        error_eigs=accepted["error_eigs"],
        decay_bound=accepted["decay_bound"],
        inaccurate=accepted["inaccurate"],
        certified=accepted["certified"],
        solve_time=accepted["solve_time"],
        provenance={
            "inequality": "Theorem 1 (observer LMI), SPEC section 6",
            "objective": objective,
            "accepted_inaccurate": accepted["inaccurate"],
            "attempts": attempts,
            "versions": _versions(),
        },
    )
