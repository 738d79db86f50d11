"""Gain design of bipcons: assumption checks, Theorem 1 (observer) and Theorem 2 (P1, P2) LMIs.

Everything here follows ``SPEC.md`` sections 2 and 6 (the authority on signs), not the printed paper
(Liu et al., Sensors 2025, 25, 1556), whose extracted text lost every minus sign. The LMIs are posed
with cvxpy and solved with CLARABEL; every solution is re-checked in numpy and reported with its
margins, so a returned design is a *certificate*, not just a set of gains.

Conventions
-----------
Shapes, in the project's letters (:class:`bipcons.signals.Dims`): n states, m inputs, p outputs,
q faults; ``A`` is n x n, ``B`` n x m, ``C`` p x n, ``E`` n x q, so ``Lbar`` and ``S`` are n x p,
``W1`` m x m, ``Ebar`` m x q. A strict inequality ``X < 0`` is imposed as ``X <= -eps I``
(``eps`` ~ 1e-3) and re-checked as ``lambda_max(X) <= -eps/2``. ``Q = P^-1`` throughout Theorem 2.
Malformed arguments raise the typed errors of :mod:`bipcons.checks` (``ValueError`` subclasses
that name the argument).

Public API
----------
:func:`check_assumptions`, :func:`design_observer`, :func:`design_controller`,
:func:`check_matrices`, and the frozen result classes :class:`ObserverDesign`,
:class:`LMIReport`, :class:`ControllerDesign`, :class:`CheckResult` (each with ``to_dict()``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np
import scipy.linalg

from .checks import matrix as _matrix
from .checks import positive as _positive
from .checks import spd as _spd
from .errors import AssumptionError, DimensionError, InfeasibleError, InputError

__all__ = [
    "check_assumptions",
    "design_observer",
    "design_controller",
    "check_matrices",
    "observer_error_matrix",
    "ObserverDesign",
    "LMIReport",
    "ControllerDesign",
    "CheckResult",
]

_SOLVER = "CLARABEL"


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------


def _system(A, B, C, E) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    A = _matrix("A", A)
    n = A.shape[0]
    if A.shape[1] != n:
        raise DimensionError(f"A has shape {A.shape[0]} x {A.shape[1]}, expected n x n (square)",
                             argument="A")
    B = _matrix("B", B, rows=n) if B is not None else None
    C = _matrix("C", C, cols=n) if C is not None else None
    E = _matrix("E", E, rows=n) if E is not None else None
    return A, B, C, E


def _sym(X: np.ndarray) -> np.ndarray:
    return 0.5 * (X + X.T)


def _max_eig(X: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(_sym(X))[-1])


def _min_eig(X: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(_sym(X))[0])


def _weight(W1: Any, m: int) -> np.ndarray:
    """The m x m weight of Theorem 2: identity for ``None``, ``W1 * I`` for a scalar."""
    if W1 is None:
        return np.eye(m)
    W = np.atleast_2d(np.array(W1, dtype=float))
    if W.shape == (1, 1) and m != 1:
        W = W[0, 0] * np.eye(m)
    return _spd("W1", W, m)


def _fmt(x: complex | float) -> str:
    """Format a (possibly complex) number compactly: ``1``, ``-0.5``, ``1+2j``."""
    z = complex(x)
    if abs(z.imag) <= 1e-9 * max(1.0, abs(z)):
        return f"{z.real:.6g}"
    return f"{z.real:.6g}{z.imag:+.6g}j"


def _rank(X: np.ndarray, rank_tol: float) -> int:
    s = np.linalg.svd(X, compute_uv=False)
    if s.size == 0:
        return 0
    return int(np.sum(s > rank_tol * max(1.0, s[0])))


def _jsonable(x: Any) -> Any:
    """Turn numpy values into JSON-serialisable Python (complex -> [re, im], nan -> None)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (complex, np.complexfloating)):
        return [_jsonable(float(np.real(x))), _jsonable(float(np.imag(x)))]
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else None
    if x is None or isinstance(x, str):
        return x
    if hasattr(x, "to_dict"):
        return x.to_dict()
    return str(x)


def _versions() -> dict[str, str]:
    import cvxpy as cp

    out = {"cvxpy": cp.__version__, "numpy": np.__version__}
    try:
        import clarabel

        out["clarabel"] = getattr(clarabel, "__version__", "unknown")
    except ImportError:  # pragma: no cover - cvxpy would not offer CLARABEL either
        out["clarabel"] = "missing"
    return out


def _solve(problem) -> tuple[str, float]:
    """Solve with CLARABEL; return (status, wall time). Solver failures become a status string."""
    import cvxpy as cp

    t0 = time.perf_counter()
    try:
        problem.solve(solver=cp.CLARABEL)
        status = str(problem.status)
    except cp.error.SolverError as exc:
        status = f"solver_error: {exc}"
    return status, time.perf_counter() - t0


def _status_ok(status: str) -> tuple[bool, bool]:
    """Return (usable, inaccurate) for a cvxpy status string."""
    import cvxpy as cp

    if status == cp.OPTIMAL:
        return True, False
    if status == cp.OPTIMAL_INACCURATE:
        return True, True
    return False, False


def _scalars_text(scalars: dict) -> str:
    return ", ".join(f"{k} = {_fmt(v) if isinstance(v, (int, float)) else v}" for k, v in scalars.items())


# ----------------------------------------------------------------------------------------------
# SPEC section 2: assumptions
# ----------------------------------------------------------------------------------------------


def _modes(points) -> str:
    """``"the mode s = 1 (Re >= 0) is"`` / ``"the modes s = 1, s = 2 (Re >= 0) are"``."""
    pts = ", ".join(f"s = {_fmt(s)}" for s in points)
    return f"the mode {pts} (Re >= 0) is" if len(points) == 1 else f"the modes {pts} (Re >= 0) are"


def _unstable_pbh(A: np.ndarray, X: np.ndarray, *, side: str, tol: float, rank_tol: float):
    """Eigenvalues s of A with Re(s) >= -tol at which the PBH rank test fails.

    ``side="B"`` tests ``rank [A - sI, X] = n`` (stabilisability), ``side="C"`` tests
    ``rank [A - sI; X] = n`` (detectability).
    """
    n = A.shape[0]
    bad = []
    for s in np.linalg.eigvals(A):
        if s.real < -tol:
            continue
        if any(abs(s - b) <= 1e-8 * max(1.0, abs(s)) for b in bad):
            continue
        pencil = A - s * np.eye(n)
        M = np.hstack([pencil, X]) if side == "B" else np.vstack([pencil, X])
        if _rank(M, rank_tol) < n:
            bad.append(s)
    return bad


def _assumption1_violations(A, C, E, *, tol: float, rank_tol: float, seed: int = 0):
    """Points s with Re(s) >= -tol where rank [[A - sI, E], [C, 0]] < n + q.

    Returns ``(kind, points, rank)`` where ``kind`` is ``None`` (condition holds),
    ``"dimension"`` (p < q), ``"normal"`` (rank deficient for every s) or ``"zeros"``.
    """
    n, q = E.shape
    p = C.shape[0]
    target = n + q
    Z = np.zeros((p, q))

    def full(s):
        return np.block([[A - s * np.eye(n), E], [C, Z]])

    if p < q:
        return "dimension", [], n + p
    # normal rank: test at a generic complex point scaled to the data
    scale = 1.0 + np.abs(A).max()
    generic = scale * (0.6180339887 + 1.3247179572j)
    r_generic = _rank(full(generic), rank_tol)
    if r_generic < target:
        return "normal", [], r_generic
    # candidate invariant zeros: generalised eigenvalues of a randomly squared-down pencil.
    # Every zero of the tall pencil is a zero of [[A - sI, E], [R C, 0]] for any R, so the
    # candidates are complete; each is then confirmed on the full pencil.
    rng = np.random.default_rng(seed)
    Bq = np.zeros((n + q, n + q))
    Bq[:n, :n] = np.eye(n)
    for _attempt in range(4):
        R = np.eye(q) if p == q else rng.standard_normal((q, p))
        Aq = np.block([[A, E], [R @ C, np.zeros((q, q))]])
        w = scipy.linalg.eig(Aq, Bq, right=False, homogeneous_eigvals=True)
        alpha, beta = w[0], w[1]
        if np.any((np.abs(alpha) < 1e-12 * scale) & (np.abs(beta) < 1e-12)):
            if p == q:  # square pencil singular although the full one is regular: impossible
                break
            continue  # unlucky R made the squared-down pencil singular: draw again
        finite = np.abs(beta) > 1e-10 * np.abs(alpha)
        cand = alpha[finite] / beta[finite]
        bad = []
        for s in cand:
            if s.real < -tol:
                continue
            r = _rank(full(s), max(rank_tol, 1e-7))
            if r < target and not any(abs(s - b) <= 1e-7 * max(1.0, abs(s)) for b in bad):
                bad.append(complex(s))
        return ("zeros" if bad else None), bad, target
    # fall back: test at the closed-right-half-plane eigenvalues of A only
    bad = []
    for s in np.linalg.eigvals(A):
        if s.real >= -tol and _rank(full(s), rank_tol) < target:
            bad.append(complex(s))
    return ("zeros" if bad else None), bad, target


def check_assumptions(A, B, C, E, *, tol: float = 1e-9, rank_tol: float = 1e-8) -> np.ndarray:
    """Check the assumptions of SPEC section 2 and return ``Ebar`` with ``B Ebar = E``.

    The checks, in order (the first failing one raises :class:`~bipcons.errors.AssumptionError`
    whose message names it and the offending numbers):

    1. Shapes: ``A`` n x n, ``B`` n x m, ``C`` p x n, ``E`` n x q (n states, m inputs, p outputs,
       q faults; :class:`~bipcons.errors.DimensionError`, a ``ValueError``, otherwise).
    2. ``E`` has full column rank q (Assumption 1, first part).
    3. Actuator faults (Assumption 2): ``B Ebar = E`` is solvable; ``Ebar = pinv(B) @ E`` and the
       residual ``||B Ebar - E||_F <= tol * max(1, ||E||_F)`` is required.
    4. ``(A, B)`` stabilisable: PBH ``rank [A - sI, B] = n`` at each eigenvalue s of A with
       ``Re(s) >= -tol``.
    5. ``(A, C)`` detectable: PBH ``rank [A - sI; C] = n`` at each such eigenvalue. (Assumption 1
       implies detectability -- an unobservable mode is an invariant zero -- so this is checked
       first to give the more specific message.)
    6. Rank condition of Assumption 1: ``rank [[A - sI, E], [C, 0]] = n + q`` for every complex s
       with ``Re(s) >= 0``, i.e. the system (A, E, C) has no invariant zero in the closed right
       half-plane (and p >= q, and the pencil has full normal column rank). The paper's printed
       matrix lost its minus signs; the sign of ``E`` or of ``A - sI`` does not change the rank, so
       this is the condition whatever the signs were. It is checked at *all* candidate points, not
       only at eigenvalues of A (invariant zeros need not be eigenvalues of A). The observer
       matching condition ``rank(C E) = q`` is deliberately **not** required: the paper's
       intermediate observer is designed to avoid it.

    Parameters
    ----------
    A, B, C, E : array_like
        System matrices of SPEC section 2.
    tol : float, optional
        Residual tolerance of ``B Ebar = E`` and the real-part margin: eigenvalues/zeros with
        ``Re(s) >= -tol`` count as "Re >= 0".
    rank_tol : float, optional
        Relative singular-value threshold of the rank tests (``sigma > rank_tol * max(1, sigma_max)``).

    Returns
    -------
    numpy.ndarray
        ``Ebar = pinv(B) @ E`` (m x q).

    Raises
    ------
    DimensionError
        On malformed shapes (a ``ValueError``; the message names the matrix and the expected shape).
    AssumptionError
        When an assumption fails.
    """
    A, B, C, E = _system(A, B, C, E)
    n = A.shape[0]
    q = E.shape[1]
    rE = _rank(E, rank_tol)
    if rE < q:
        raise AssumptionError(
            f"Assumption 1: E (n x q = {n} x {q}) is not of full column rank: rank(E) = {rE} < q = {q}"
        )
    Ebar = np.linalg.pinv(B) @ E
    res = float(np.linalg.norm(B @ Ebar - E))
    if res > tol * max(1.0, float(np.linalg.norm(E))):
        raise AssumptionError(
            "Assumption 2 (actuator faults): B Ebar = E has no solution; with Ebar = pinv(B) E the "
            f"residual is ||B Ebar - E|| = {res:.6g} (E must lie in the range of B)"
        )
    bad = _unstable_pbh(A, B, side="B", tol=tol, rank_tol=rank_tol)
    if bad:
        raise AssumptionError(
            f"(A, B) is not stabilisable: {_modes(bad)} uncontrollable (rank [A - sI, B] < n)"
        )
    bad = _unstable_pbh(A, C, side="C", tol=tol, rank_tol=rank_tol)
    if bad:
        raise AssumptionError(
            f"(A, C) is not detectable: {_modes(bad)} unobservable (rank [A - sI; C] < n)"
        )
    kind, points, r = _assumption1_violations(A, C, E, tol=tol, rank_tol=rank_tol)
    if kind == "dimension":
        raise AssumptionError(
            f"Assumption 1 (rank condition): [[A - sI, E], [C, 0]] has only n + p = {r} rows < "
            f"n + q = {n + q}: it needs at least as many outputs (p = {C.shape[0]}) as faults (q = {q})"
        )
    if kind == "normal":
        raise AssumptionError(
            f"Assumption 1 (rank condition): rank [[A - sI, E], [C, 0]] = {r} < n + q = {n + q} "
            "for every s (the pencil is rank deficient everywhere)"
        )
    if kind == "zeros":
        pts = ", ".join(f"s = {_fmt(s)}" for s in points)
        raise AssumptionError(
            f"Assumption 1 (rank condition): rank [[A - sI, E], [C, 0]] < n + q = {n + q} at {pts} "
            "(Re >= 0): (A, E, C) has an invariant zero in the closed right half-plane"
        )
    return Ebar


# ----------------------------------------------------------------------------------------------
# SPEC section 6, Theorem 1: observer gain
# ----------------------------------------------------------------------------------------------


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
        return _jsonable({k: getattr(self, k) for k in self.__dataclass_fields__})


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
    status, dt = _solve(prob)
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


def design_observer(
    A,
    C,
    E,
    iota: float,
    *,
    gamma: float = 1.0,
    beta: float = 1.0,
    alpha: float | None = None,
    eps: float = 1e-3,
    grid: Iterable[tuple[float, float]] | None = None,
    objective: str = "feasibility",
    tol: float = 1e-7,
    require_certificate: bool = True,
) -> ObserverDesign:
    r"""Design the intermediate-observer gain ``Lbar`` by Theorem 1 (SPEC section 6).

    Solves, for ``M = M^T`` (n x n) and a general ``S`` (n x p), with fixed ``iota, gamma, beta``::

        O11 = A^T M - C^T S^T + M A - S C + iota (M E E^T + E E^T M)   (+ 2 alpha M)
        O12 = M E - iota gamma A^T E - iota^2 gamma E E^T E
        O22 = -2 iota gamma E^T E + (1/beta) I_q                          (+ 2 alpha gamma I_q)
        [[O11, O12], [O12^T, O22]] <= -eps I,     M >= I,     Lbar = M^-1 S.

    This is ``V' <= -2 alpha V - eps |e|^2 + beta gamma^2 |f'|^2`` for
    ``V = e_x^T M e_x + gamma e_zeta^T e_zeta``, so the augmented error matrix
    ``[[A - Lbar C, E], [-iota E^T Lbar C, 0]]`` has all eigenvalues with real part
    ``< -alpha`` (``< 0`` without alpha); the bound actually certified is ``decay_bound``.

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
        ``"feasibility"`` (default): a pure feasibility problem; CLARABEL then returns a well
        centred interior point, which gave the smallest gains in our tests (||Lbar|| ~ 7 for the
        paper's example). ``"min_gain"``: minimise ``||S||_F`` (this bounds
        ``||Lbar||_F <= ||S||_F`` because ``M >= I``) -- it pins ``M`` to its bound and, because
        ``O12`` has a constant part, ends up with *larger* gains (~110 for the paper's example) and
        a slow pole; offered for comparison.
    tol : float, optional
        Tolerance of the re-check of ``M >= I``.
    require_certificate : bool, optional
        If True (default) a solution whose numpy re-check fails raises instead of being returned
        with ``certified=False``.

    Returns
    -------
    ObserverDesign

    Raises
    ------
    InfeasibleError
        No (gamma, beta) candidate gave an accepted solution; the message names
        "Theorem 1 (observer LMI)" and the scalars.
    ValueError
        Malformed inputs (:class:`~bipcons.errors.InputError` or its subclass
        :class:`~bipcons.errors.DimensionError`, naming the argument).
    """
    A, _, C, E = _system(A, None, C, E)
    iota = _positive("iota", iota)
    eps = _positive("eps", eps)
    if alpha is not None:
        alpha = _positive("alpha", alpha, allow_zero=True)
    if objective not in ("feasibility", "min_gain"):
        raise InputError(f"objective must be 'feasibility' or 'min_gain', got {objective!r}",
                         argument="objective")
    candidates = _observer_candidates(gamma, beta, grid)
    attempts = []
    for g, b in candidates:
        attempt, accepted = _observer_attempt(A, C, E, iota=iota, gamma=g, beta=b, alpha=alpha, eps=eps,
                                              objective=objective, tol=tol,
                                              require_certificate=require_certificate)
        attempts.append(attempt)
        if accepted is None:
            continue
        return ObserverDesign(
            Lbar=accepted["Lbar"],
            M=accepted["M"],
            S=accepted["S"],
            K=iota * E.T,
            status=accepted["status"],
            solver=_SOLVER,
            scalars={"iota": iota, "gamma": g, "beta": b, "alpha": alpha, "eps": eps},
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
    raise _observer_infeasible(attempts, candidates, iota=iota, alpha=alpha, eps=eps)


# ----------------------------------------------------------------------------------------------
# SPEC section 6, Theorem 2: P1, P2
# ----------------------------------------------------------------------------------------------


def _q39(A, B, Q, *, c_n, beta1, W1, alpha):
    """Corrected (39) in Q-form: ``A Q + Q A^T - 2 c_n B B^T + (1/beta1) B W1 B^T (+ 2 alpha Q)``."""
    X = A @ Q + Q @ A.T + B @ ((1.0 / beta1) * W1 - 2.0 * c_n * np.eye(B.shape[1])) @ B.T
    if alpha is not None:
        X = X + 2.0 * alpha * Q
    return X


def _q40(A, B, Q, *, rho, beta1, W1, alpha):
    """Corrected (40) in Q-form: ``A Q + Q A^T + B (beta1 rho^2 W1^-1 - 2 rho I) B^T (+ 2 alpha Q)``."""
    mid = beta1 * rho**2 * np.linalg.inv(W1) - 2.0 * rho * np.eye(B.shape[1])
    X = A @ Q + Q @ A.T + B @ mid @ B.T
    if alpha is not None:
        X = X + 2.0 * alpha * Q
    return X


@dataclass(frozen=True, eq=False)
class LMIReport:
    """One solved Theorem 2 inequality (``Q = P^-1``), re-checked in numpy.

    Attributes
    ----------
    name : str
        ``"(39)"`` or ``"(40) corrected"``.
    status : str
        cvxpy status.
    inaccurate : bool
        OPTIMAL_INACCURATE accepted after the numpy re-check.
    lmi_max_eig : float
        ``lambda_max`` of the Q-form LMI expression (must be ``<= -eps/2``).
    Q_min_eig, Q_max_eig : float
        Extreme eigenvalues of ``Q`` (normalisation ``eps I <= Q <= I``).
    t : float
        Optimal ``t`` of ``max t s.t. Q >= t I`` (the solver's lambda_min(Q)).
    solve_time : float
        Wall time in seconds.
    certified : bool
        Numpy re-check passed.
    """

    name: str
    status: str
    inaccurate: bool
    lmi_max_eig: float
    Q_min_eig: float
    Q_max_eig: float
    t: float
    solve_time: float
    certified: bool

    def to_dict(self) -> dict:
        """JSON-serialisable dict."""
        return _jsonable({k: getattr(self, k) for k in self.__dataclass_fields__})


@dataclass(frozen=True, eq=False)
class ControllerDesign:
    """Certified Theorem 2 design (SPEC section 6): ``P1 = Q1^-1``, ``P2 = Q2^-1``.

    ``K1 = varrho B^T P1`` is **not** computed here (varrho is a graph quantity, see the graph
    module).

    Attributes
    ----------
    P1, P2, Q1, Q2 : ndarray (n x n)
        Lyapunov matrices and their inverses (symmetrised).
    scalars : dict
        ``c_n, beta1, W1, rho, alpha, eps``.
    lmi39, lmi40 : LMIReport
        Per-inequality reports.
    leader_error_eigs : ndarray (complex)
        Eigenvalues of ``A - rho B B^T P2``, the leader-observer error matrix of SPEC section 4
        (stabilising '+' sign in the observer). Guaranteed ``Re < -(alpha or 0)`` by (40).
    nominal_eigs : ndarray (complex)
        Eigenvalues of ``A - c_n B B^T P1`` (for information: the single-agent loop with a unit
        graph factor). Guaranteed ``Re < -(alpha or 0)`` by (39).
    certified : bool
        Both reports certified.
    provenance : dict
        Versions and inequality texts.
    """

    P1: np.ndarray
    P2: np.ndarray
    Q1: np.ndarray
    Q2: np.ndarray
    scalars: dict
    lmi39: LMIReport
    lmi40: LMIReport
    leader_error_eigs: np.ndarray
    nominal_eigs: np.ndarray
    certified: bool
    provenance: dict = field(default_factory=dict)

    @property
    def solve_time(self) -> float:
        """Total solver wall time of both problems in seconds."""
        return self.lmi39.solve_time + self.lmi40.solve_time

    def to_dict(self) -> dict:
        """JSON-serialisable dict (arrays as lists, complex as ``[re, im]``)."""
        return _jsonable({k: getattr(self, k) for k in self.__dataclass_fields__})


def _q_certificate(Q, build, *, eps, tol) -> tuple[float, np.ndarray, bool]:
    """Re-check a Theorem 2 solution in numpy: ``(lambda_max(build(Q)), eig(Q), certified)``,
    certified when ``lambda_max <= -eps/2`` and ``eps I <= Q <= I`` within ``tol``."""
    lmi_max = _max_eig(build(Q))
    qe = np.linalg.eigvalsh(Q)
    certified = bool(lmi_max <= -eps / 2 and qe[0] >= eps - tol and qe[-1] <= 1 + tol and qe[0] > 0)
    return lmi_max, qe, certified


def _solve_q_lmi(name, build, n, *, eps, scalars, tol, require_certificate):
    """max t s.t. build(Q) <= -eps I, eps I <= Q <= I, Q >= t I; return (Q, LMIReport)."""
    import cvxpy as cp

    Qv = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    X = build(Qv)
    I = np.eye(n)
    cons = [(X + X.T) / 2 << -eps * I, Qv >> eps * I, Qv << I, Qv >> t * I]
    prob = cp.Problem(cp.Maximize(t), cons)
    status, dt = _solve(prob)
    usable, inaccurate = _status_ok(status)
    if usable and Qv.value is not None:
        Q = _sym(np.asarray(Qv.value))
        lmi_max, qe, certified = _q_certificate(Q, build, eps=eps, tol=tol)
        if certified or not (inaccurate or require_certificate):
            rep = LMIReport(
                name=name,
                status=status,
                inaccurate=inaccurate,
                lmi_max_eig=lmi_max,
                Q_min_eig=float(qe[0]),
                Q_max_eig=float(qe[-1]),
                t=float(t.value),
                solve_time=dt,
                certified=certified,
            )
            return Q, rep
        status = (
            f"{status} (numpy re-check failed: lambda_max = {lmi_max:.3g}, "
            f"lambda(Q) in [{qe[0]:.3g}, {qe[-1]:.3g}])"
        )
    raise InfeasibleError(
        f"{name} has no certified solution with eps I <= Q <= I for {_scalars_text(scalars)}: "
        f"solver status {status}",
        inequality=name,
        scalars=scalars,
        status=status,
    )


_THEOREM2_INEQUALITIES = {
    "(39)": "A Q1 + Q1 A^T - 2 c_n B B^T + (1/beta1) B W1 B^T (+ 2 alpha Q1) <= -eps I",
    "(40) corrected": "A Q2 + Q2 A^T + B (beta1 rho^2 W1^-1 - 2 rho I) B^T (+ 2 alpha Q2) <= -eps I",
}


def _solve_theorem2(A, B, W, *, c_n, beta1, rho, alpha, eps, tol, require_certificate):
    """Solve (39) and (40) in Q-form; return ``((Q1, report39), (Q2, report40))``.

    Both problems are always tried, so an :class:`InfeasibleError` names every failing inequality
    (its fields are those of the first)."""
    n = A.shape[0]
    W_out = W.tolist()
    s39 = {"c_n": c_n, "beta1": beta1, "W1": W_out, "alpha": alpha, "eps": eps}
    s40 = {"rho": rho, "beta1": beta1, "W1": W_out, "alpha": alpha, "eps": eps}
    solved, errors = [], []
    for name, build, scalars in (
        ("(39)", lambda Q: _q39(A, B, Q, c_n=c_n, beta1=beta1, W1=W, alpha=alpha), s39),
        ("(40) corrected", lambda Q: _q40(A, B, Q, rho=rho, beta1=beta1, W1=W, alpha=alpha), s40),
    ):
        try:
            solved.append(
                _solve_q_lmi(
                    name, build, n, eps=eps, scalars=scalars, tol=tol, require_certificate=require_certificate
                )
            )
        except InfeasibleError as exc:
            errors.append(exc)
    if errors:
        first = errors[0]
        msg = "; ".join(str(e) for e in errors)
        raise InfeasibleError(msg, inequality=first.inequality, scalars=first.scalars, status=first.status)
    return solved


def design_controller(
    A,
    B,
    *,
    c_n: float = 1.0,
    beta1: float = 1.0,
    W1=None,
    rho: float = 0.1,
    alpha: float | None = None,
    eps: float = 1e-3,
    tol: float = 1e-7,
    require_certificate: bool = True,
) -> ControllerDesign:
    r"""Design ``P1, P2`` by the corrected Theorem 2 (SPEC section 6), in ``Q = P^-1`` form.

    Two independent problems, each ``maximise t`` subject to ``eps I <= Q <= I``, ``Q >= t I``::

        (39)  A Q1 + Q1 A^T - 2 c_n B B^T + (1/beta1) B W1 B^T            (+ 2 alpha Q1) <= -eps I
        (40)  A Q2 + Q2 A^T + B (beta1 rho^2 W1^-1 - 2 rho I) B^T          (+ 2 alpha Q2) <= -eps I

    and ``P1 = Q1^-1``, ``P2 = Q2^-1``. By congruence with ``P`` these are
    ``P A + A^T P - 2 c_n P B B^T P + (1/beta1) P B W1 B^T P < 0`` and
    ``P A + A^T P - 2 rho P B B^T P + beta1 rho^2 P B W1^-1 B^T P < 0``. They imply that
    ``A - c_n B B^T P1`` and ``A - rho B B^T P2`` (the leader-observer error matrix, SPEC section 4)
    have all eigenvalues with ``Re < -alpha`` (``< 0`` without alpha). (40) needs
    ``beta1 rho^2 W1^-1 - 2 rho I`` to be negative on the unstable directions of A, i.e. roughly
    ``rho < 2 W1 / beta1``.

    Parameters
    ----------
    A, B : array_like
        n x n and n x m.
    c_n : float, optional
        Lower bound of the adaptive coupling gains ``c_i``.
    beta1 : float, optional
        Young constant of the proof of Theorem 2.
    W1 : array_like or float, optional
        Symmetric positive-definite m x m weight (identity by default; a scalar is ``W1 * I``).
    rho : float, optional
        Leader-observer gain.
    alpha : float or None, optional
        Decay rate (>= 0).
    eps : float, optional
        Margin of the strict inequalities and lower bound of ``Q``.
    tol : float, optional
        Re-check tolerance of the bounds on ``Q``.
    require_certificate : bool, optional
        Raise when the numpy re-check fails (default) instead of returning ``certified=False``.

    Returns
    -------
    ControllerDesign

    Raises
    ------
    InfeasibleError
        Naming ``"(39)"`` or ``"(40) corrected"`` and the scalars.
    """
    A, B, _, _ = _system(A, B, None, None)
    c_n = _positive("c_n", c_n)
    beta1 = _positive("beta1", beta1)
    rho = _positive("rho", rho)
    eps = _positive("eps", eps)
    if eps >= 1:
        raise InputError(f"eps must be < 1 (normalisation eps I <= Q <= I), got {eps}", argument="eps")
    if alpha is not None:
        alpha = _positive("alpha", alpha, allow_zero=True)
    W = _weight(W1, B.shape[1])
    (Q1, r39), (Q2, r40) = _solve_theorem2(
        A, B, W, c_n=c_n, beta1=beta1, rho=rho, alpha=alpha, eps=eps, tol=tol,
        require_certificate=require_certificate,
    )
    P1 = _sym(np.linalg.inv(Q1))
    P2 = _sym(np.linalg.inv(Q2))
    return ControllerDesign(
        P1=P1,
        P2=P2,
        Q1=Q1,
        Q2=Q2,
        scalars={"c_n": c_n, "beta1": beta1, "W1": W.tolist(), "rho": rho, "alpha": alpha, "eps": eps},
        lmi39=r39,
        lmi40=r40,
        leader_error_eigs=np.linalg.eigvals(A - rho * B @ B.T @ P2),
        nominal_eigs=np.linalg.eigvals(A - c_n * B @ B.T @ P1),
        certified=bool(r39.certified and r40.certified),
        provenance={
            "inequalities": dict(_THEOREM2_INEQUALITIES),
            "normalisation": "eps I <= Q <= I, maximise lambda_min(Q)",
            "solver": _SOLVER,
            "versions": _versions(),
        },
    )


# ----------------------------------------------------------------------------------------------
# check mode
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CheckResult:
    """Outcome of testing given matrices against one inequality.

    Attributes
    ----------
    name : str
        Which condition, e.g. ``"(40)"``, ``"Theorem 1"``, ``"observer error matrix"``.
    form : str
        ``"printed"`` (reconstructed from the paper) or ``"corrected"`` (SPEC).
    max_eig : float
        Largest eigenvalue of the (symmetric) inequality expression, or, for the eigenvalue
        conditions, the largest real part. ``nan`` if it could not be evaluated.
    satisfied : bool
        ``max_eig < 0`` (strictly).
    note : str
        One-line explanation.
    formula : str
        The expression tested.
    """

    name: str
    form: str
    max_eig: float
    satisfied: bool
    note: str
    formula: str

    def to_dict(self) -> dict:
        """JSON-serialisable dict."""
        return _jsonable({k: getattr(self, k) for k in self.__dataclass_fields__})


def _result(name: str, form: str, max_eig: float, note: str, formula: str) -> CheckResult:
    """A :class:`CheckResult`; the condition holds when ``max_eig < 0`` (strictly; nan fails)."""
    return CheckResult(name, form, max_eig, bool(max_eig < 0), note, formula)


def _theorem1_best_margin(A, C, E, Lbar, *, iota, gamma, beta, printed: bool, M_bound: float):
    """min t s.t. Omega(M, S = M Lbar) <= t I, I <= M <= M_bound I (and, printed: S = S^T, S >= -t I)."""
    import cvxpy as cp

    n, q = E.shape
    Mv = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    S = Mv @ Lbar
    O11, O12, O22 = _theorem1_blocks(A, C, E, Mv, S, iota=iota, gamma=gamma, beta=beta, alpha=None)
    Om = cp.bmat([[O11, O12], [O12.T, cp.Constant(O22)]])
    cons = [(Om + Om.T) / 2 << t * np.eye(n + q), Mv >> np.eye(n), Mv << M_bound * np.eye(n)]
    if printed:
        cons += [S == S.T, (S + S.T) / 2 >> -t * np.eye(n)]
    prob = cp.Problem(cp.Minimize(t), cons)
    status, dt = _solve(prob)
    usable, _ = _status_ok(status)
    if not usable or Mv.value is None:
        return math.nan, None, status
    M = _sym(np.asarray(Mv.value))
    S_num = M @ Lbar
    val = _max_eig(_theorem1_numeric(A, C, E, M, S_num, iota=iota, gamma=gamma, beta=beta, alpha=None))
    if printed:
        asym = float(np.abs(S_num - S_num.T).max())
        if asym > 1e-6 * max(1.0, float(np.abs(S_num).max())):
            return math.nan, None, f"{status} (M Lbar not symmetric at the solution: {asym:.3g})"
        val = max(val, -_min_eig(S_num))
    return val, M, status


def _theorem1_scalars_text(iota, gamma, beta) -> str:
    return f"iota = {_fmt(iota)}, gamma = {_fmt(gamma)}, beta = {_fmt(beta)}"


def _check_theorem1_printed(A, C, E, Lbar, *, iota, gamma, beta, M_bound) -> CheckResult:
    """Theorem 1 as printed for a given ``Lbar``: ``S = M Lbar`` symmetric positive definite
    (meaningful only when p == n)."""
    val, Mbest, status = _theorem1_best_margin(
        A, C, E, Lbar, iota=iota, gamma=gamma, beta=beta, printed=True, M_bound=M_bound
    )
    note = (
        f"no M in [I, {M_bound:g} I] makes S = M Lbar symmetric (solver: {status})"
        if Mbest is None
        else f"best M over [I, {M_bound:g} I] with S = M Lbar = S^T > 0 "
        f"({_theorem1_scalars_text(iota, gamma, beta)})"
    )
    return _result(
        "Theorem 1",
        "printed",
        val,
        note,
        "exists M >= I: S = M Lbar = S^T > 0 and Omega(M, S) < 0 (paper (12))",
    )


def _check_theorem1_corrected(A, C, E, Lbar, *, iota, gamma, beta, M_bound) -> CheckResult:
    """Theorem 1 of SPEC section 6 for a given ``Lbar`` (``S = M Lbar`` general)."""
    sc = _theorem1_scalars_text(iota, gamma, beta)
    val, Mbest, status = _theorem1_best_margin(
        A, C, E, Lbar, iota=iota, gamma=gamma, beta=beta, printed=False, M_bound=M_bound
    )
    o22 = _max_eig(-2.0 * iota * gamma * E.T @ E + np.eye(E.shape[1]) / beta)
    note = (
        f"solver status {status}"
        if Mbest is None
        else f"best M over [I, {M_bound:g} I] with S = M Lbar ({sc}); lambda(M) in "
        f"[{_min_eig(Mbest):.4g}, {_max_eig(Mbest):.4g}]; the margin cannot go below "
        f"lambda_max(O22) = {o22:.6g}"
    )
    return _result(
        "Theorem 1",
        "corrected",
        val,
        note,
        "min over I <= M <= M_bound I of lambda_max(Omega(M, S = M Lbar)) (SPEC section 6)",
    )


def _check_observer_error_matrix(A, C, E, Lbar, iota) -> CheckResult:
    """Hurwitz test of the augmented observer error matrix (SPEC section 3)."""
    eigs = np.linalg.eigvals(observer_error_matrix(A, C, E, Lbar, iota))
    return _result(
        "observer error matrix",
        "corrected",
        float(np.max(eigs.real)),
        "eigenvalues " + ", ".join(_fmt(s) for s in sorted(eigs, key=lambda z: (z.real, z.imag))),
        "max Re eig [[A - Lbar C, E], [-iota E^T Lbar C, 0]] (SPEC section 3)",
    )


def _check_qform(name, P, qform, pname, formula) -> CheckResult:
    """A corrected (Q-form) inequality ``qform(Q) < 0`` at ``Q = P^-1``; the note gives the
    congruent P-form's largest eigenvalue (same sign)."""
    try:
        P = _spd(pname, P, P.shape[0])
    except ValueError as exc:
        return _result(name, "corrected", math.nan, f"cannot form Q = {pname}^-1: {exc}", formula)
    X = qform(np.linalg.inv(P))
    v = _max_eig(X)
    return _result(
        name,
        "corrected",
        v,
        f"Q-form with Q = {pname}^-1; congruent P-form {pname} (...) {pname} has largest eigenvalue "
        f"{_max_eig(P @ X @ P):.6g} (same sign)",
        formula,
    )


def _check_39(A, B, P1, *, c_n, beta1, W) -> list[CheckResult]:
    """(39) for a given ``P1``: as printed (mixed P/Q-form) and corrected (Q-form)."""
    X = P1 @ A + A.T @ P1 - 2 * c_n * B @ B.T + (1 / beta1) * P1 @ B @ W @ B.T @ P1
    note = f"mixes P-form and Q-form (-2 c_n B B^T has no P1); c_n = {_fmt(c_n)}, beta1 = {_fmt(beta1)}"
    return [
        _result("(39)", "printed", _max_eig(X), note, "P1 A + A^T P1 - 2 c_n B B^T + (1/beta1) P1 B W1 B^T P1 < 0"),
        _check_qform("(39)", P1, lambda Q: _q39(A, B, Q, c_n=c_n, beta1=beta1, W1=W, alpha=None), "P1",
                     "A Q1 + Q1 A^T - 2 c_n B B^T + (1/beta1) B W1 B^T < 0, Q1 = P1^-1"),
    ]


def _check_40(A, B, P2, *, rho, beta1, W) -> list[CheckResult]:
    """(40) for a given ``P2``: as printed (both '+' signs) and corrected (Q-form)."""
    base = P2 @ A + A.T @ P2
    X = base + beta1 * P2 @ B @ np.linalg.inv(W) @ B.T @ P2 + 2 * rho * P2 @ B @ B.T @ P2
    vb = _max_eig(base)
    note = f"rho = {_fmt(rho)}, beta1 = {_fmt(beta1)}"
    if vb >= 0:
        note += (
            f"; P2 A + A^T P2 alone has largest eigenvalue {vb:.6g} >= 0 and the added terms are "
            "PSD, so the printed (40) fails for every beta1, W1 > 0 and rho >= 0"
        )
    return [
        _result("(40)", "printed", _max_eig(X), note, "P2 A + A^T P2 + beta1 P2 B W1^-1 B^T P2 + 2 rho P2 B B^T P2 < 0"),
        _check_qform("(40)", P2, lambda Q: _q40(A, B, Q, rho=rho, beta1=beta1, W1=W, alpha=None), "P2",
                     "A Q2 + Q2 A^T + B (beta1 rho^2 W1^-1 - 2 rho I) B^T < 0, Q2 = P2^-1"),
    ]


def _check_leader_observer(A, B, P2, *, rho) -> list[CheckResult]:
    """Hurwitz test of the leader-observer error matrix with the printed and the corrected sign."""
    out = []
    for form, sign, formula in (
        ("printed", +1.0, "max Re eig(A + rho B B^T P2) (printed sign of (27))"),
        ("corrected", -1.0, "max Re eig(A - rho B B^T P2) (SPEC section 4)"),
    ):
        eigs = np.linalg.eigvals(A + sign * rho * B @ B.T @ P2)
        out.append(
            _result(
                "leader observer error matrix",
                form,
                float(np.max(eigs.real)),
                f"rho = {_fmt(rho)}; eigenvalues " + ", ".join(_fmt(s) for s in eigs),
                formula,
            )
        )
    return out


def check_matrices(
    A,
    B,
    C,
    E,
    *,
    iota: float,
    Lbar=None,
    P1=None,
    P2=None,
    c_n: float = 1.0,
    beta1: float = 1.0,
    W1=None,
    rho: float = 0.1,
    gamma: float = 1.0,
    beta: float = 1.0,
    M_bound: float = 1e4,
) -> list[CheckResult]:
    r"""Test given matrices (e.g. the paper's) against each printed and corrected inequality.

    For every matrix given, the results are, in this order (``satisfied`` means ``max_eig < 0``):

    ``Lbar`` (with ``iota, gamma, beta``):

    * ``"Theorem 1"``, printed: exists ``M`` with ``I <= M <= M_bound I`` such that ``S = M Lbar``
      is symmetric positive definite (the paper's "S > 0") and ``Omega(M, S) < 0`` (the blocks of
      SPEC section 6, which are the paper's (12) with its minus signs restored). ``max_eig`` is
      the smallest achievable ``max(lambda_max(Omega), -lambda_min(S))`` (solved as an SDP;
      +inf-like if ``M Lbar`` cannot be symmetric). Only when ``p == n`` (else ``S > 0`` is
      meaningless and the entry is omitted).
    * ``"Theorem 1"``, corrected: the same without ``S > 0`` (S general); ``max_eig`` is
      ``min_M lambda_max(Omega(M, M Lbar))`` over ``I <= M <= M_bound I``. Since ``Lbar`` is given,
      ``S = M Lbar`` is linear in ``M``, so this is a convex problem.
    * ``"observer error matrix"``, corrected: max real part of the eigenvalues of
      ``[[A - Lbar C, E], [-iota E^T Lbar C, 0]]`` (SPEC section 3).

    ``P1`` (with ``c_n, beta1, W1``):

    * ``"(39)"``, printed: ``P1 A + A^T P1 - 2 c_n B B^T + (1/beta1) P1 B W1 B^T P1`` -- the paper's
      (39) with the lost minus restored before ``2 c_n``; note the middle term is in Q-form
      (``B B^T`` without ``P1``) while the others are in P-form.
    * ``"(39)"``, corrected, Q-form with ``Q1 = P1^-1``:
      ``A Q1 + Q1 A^T - 2 c_n B B^T + (1/beta1) B W1 B^T``. (The congruent P-form
      ``P1 (...) P1`` has the same inertia; its largest eigenvalue is given in the note.)

    ``P2`` (with ``rho, beta1, W1``):

    * ``"(40)"``, printed: ``P2 A + A^T P2 + beta1 P2 B W1^-1 B^T P2 + 2 rho P2 B B^T P2`` -- as
      printed: both ``+`` signs survive in the extracted text. The ``2 rho`` term has the
      destabilising sign of the printed observer (27) and ``rho^2`` is missing from the Young term.
      Both added terms are positive semidefinite, so if ``P2 A + A^T P2`` is not negative definite
      the printed (40) fails for every ``beta1, W1 > 0`` and ``rho >= 0`` (said in the note).
    * ``"(40)"``, corrected, Q-form with ``Q2 = P2^-1``:
      ``A Q2 + Q2 A^T + B (beta1 rho^2 W1^-1 - 2 rho I) B^T`` (P-form in the note).
    * ``"leader observer error matrix"``, printed: max real part of eig(``A + rho B B^T P2``)
      (the printed ``- rho B B^T P2 (x_0 - xh0)`` in (27)); corrected: eig(``A - rho B B^T P2``).

    Parameters
    ----------
    A, B, C, E : array_like
        System matrices.
    iota : float
        ``K = iota E^T``.
    Lbar, P1, P2 : array_like, optional
        The matrices to test; conditions of matrices not given are skipped.
    c_n, beta1, W1, rho, gamma, beta : optional
        Scalars of the inequalities (W1 identity by default).
    M_bound : float, optional
        Upper bound on ``M`` in the Theorem 1 search (the LMI is not homogeneous in ``M``).

    Returns
    -------
    list of CheckResult
    """
    A, B, C, E = _system(A, B, C, E)
    n, m = B.shape
    p = C.shape[0]
    iota = _positive("iota", iota)
    c_n = _positive("c_n", c_n)
    beta1 = _positive("beta1", beta1)
    rho = _positive("rho", rho, allow_zero=True)
    gamma = _positive("gamma", gamma)
    beta = _positive("beta", beta)
    W = _weight(W1, m)
    out: list[CheckResult] = []
    if Lbar is not None:
        Lbar = _matrix("Lbar", Lbar, rows=n, cols=p)
        kw = {"iota": iota, "gamma": gamma, "beta": beta, "M_bound": M_bound}
        if p == n:  # the printed "S > 0" needs a square S = M Lbar
            out.append(_check_theorem1_printed(A, C, E, Lbar, **kw))
        out.append(_check_theorem1_corrected(A, C, E, Lbar, **kw))
        out.append(_check_observer_error_matrix(A, C, E, Lbar, iota))
    if P1 is not None:
        P1 = _matrix("P1", P1, rows=n, cols=n)
        out += _check_39(A, B, P1, c_n=c_n, beta1=beta1, W=W)
    if P2 is not None:
        P2 = _matrix("P2", P2, rows=n, cols=n)
        out += _check_40(A, B, P2, rho=rho, beta1=beta1, W=W)
        out += _check_leader_observer(A, B, P2, rho=rho)
    return out
