"""SPEC section 6, Theorem 2: ``P1``, ``P2`` from the corrected (39) and (40) in ``Q = P^-1`` form.

:func:`design_controller` solves (39) and (40) in Q-form, where they are linear in ``Q``. By
congruence with ``P = Q^-1`` they are ``P A + A^T P - 2 c_n P B B^T P + (1/beta1) P B W1 B^T P < 0``
and ``P A + A^T P - 2 rho P B B^T P + beta1 rho^2 P B W1^-1 B^T P < 0``. They imply that
``A - c_n B B^T P1`` and ``A - rho B B^T P2`` (the leader-observer error matrix, SPEC section 4)
have all eigenvalues with ``Re < -alpha`` (``< 0`` without alpha). (40) needs
``beta1 rho^2 W1^-1 - 2 rho I`` to be negative on the unstable directions of A, i.e. roughly
``rho < 2 W1 / beta1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..checks import one_of
from ..checks import positive as _positive
from ..errors import InfeasibleError, InputError
from . import _common
from ._common import _SOLVER, _max_eig, _scalars_text, _status_ok, _sym, _system, _versions, _weight, fields_jsonable

__all__ = ["LMIReport", "ControllerDesign", "design_controller"]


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
        return fields_jsonable(self)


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
        return fields_jsonable(self)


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
    status, dt = _common._solve(prob)
    usable, inaccurate = _status_ok(status)
    if usable and Qv.value is not None and t.value is not None:   # t is solved with Q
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


def _solve_theorem2(A, B, W, *, c_n, beta1, rho, alpha, eps, tol, require_certificate, only=None):
    """Solve (39) and (40) in Q-form; return ``((Q1, report39), (Q2, report40))`` (``only = 0`` or
    ``1``: that one alone, a list of one).

    Both problems are always tried, so an :class:`InfeasibleError` names every failing inequality
    (its fields are those of the first)."""
    n = A.shape[0]
    W_out = W.tolist()
    s39 = {"c_n": c_n, "beta1": beta1, "W1": W_out, "alpha": alpha, "eps": eps}
    s40 = {"rho": rho, "beta1": beta1, "W1": W_out, "alpha": alpha, "eps": eps}
    solved, errors = [], []
    for k, (name, build, scalars) in enumerate((
        ("(39)", lambda Q: _q39(A, B, Q, c_n=c_n, beta1=beta1, W1=W, alpha=alpha), s39),
        ("(40) corrected", lambda Q: _q40(A, B, Q, rho=rho, beta1=beta1, W1=W, alpha=alpha), s40),
    )):
        if only is not None and k != only:
            continue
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


def _largest_decay(A, B, W, *, c_n, beta1, rho, eps, tol, require_certificate, rtol):
    """Per inequality, the largest ``alpha`` with a certified solution (bisection on the
    feasibility of the shifted LMI: feasible at ``alpha`` implies feasible below it); returns the
    two ``(Q, report)`` at those rates and ``{"alpha39": .., "alpha40": ..}``.

    ``alpha = 0`` must be feasible (else the :class:`InfeasibleError` of the plain problem)."""
    kw = dict(c_n=c_n, beta1=beta1, rho=rho, eps=eps, tol=tol, require_certificate=require_certificate)
    base = _solve_theorem2(A, B, W, alpha=None, **kw)   # unshifted: its error is the plain one
    out, rates = [], {}
    for k, key in enumerate(("alpha39", "alpha40")):
        def attempt(a, k=k):
            try:
                return _solve_theorem2(A, B, W, alpha=a, only=k, **kw)[0]
            except InfeasibleError:
                return None
        lo, best, hi = 0.0, base[k], 1.0
        while hi < 1e6:
            got = attempt(hi)
            if got is None:
                break
            lo, best, hi = hi, got, 2.0 * hi
        while hi - lo > rtol * hi:
            mid = 0.5 * (lo + hi)
            got = attempt(mid)
            if got is None:
                hi = mid
            else:
                lo, best = mid, got
        out.append(best)
        rates[key] = lo
    return out[0], out[1], rates


def design_controller(A, B, *, c_n: float = 1.0, beta1: float = 1.0, W1=None, rho: float = 0.1,
                      alpha: float | None = None, eps: float = 1e-3, tol: float = 1e-7,
                      require_certificate: bool = True, objective: str = "feasibility",
                      alpha_rtol: float = 1e-3) -> ControllerDesign:
    r"""Design ``P1 = Q1^-1``, ``P2 = Q2^-1`` by the corrected Theorem 2 (SPEC section 6; the
    module docstring gives the P-form and the eigenvalues it places): two independent problems,
    each ``maximise t`` subject to ``eps I <= Q <= I``, ``Q >= t I`` and::

        (39)  A Q1 + Q1 A^T - 2 c_n B B^T + (1/beta1) B W1 B^T            (+ 2 alpha Q1) <= -eps I
        (40)  A Q2 + Q2 A^T + B (beta1 rho^2 W1^-1 - 2 rho I) B^T          (+ 2 alpha Q2) <= -eps I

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
    objective : {"feasibility", "decay"}, optional
        ``"feasibility"`` (default): the problems above at the given ``alpha``; for many agents
        (e.g. ``A + A^T < 0``) the solver then returns ``Q = I``, a weak design. ``"decay"``: for
        each inequality separately the largest ``alpha`` for which it holds (same normalisation,
        so ``lambda(P) <= 1/eps``), by bisection to ``alpha_rtol`` (``alpha`` is ignored), and
        the design at that ``alpha``; reported as ``scalars["alpha39"]``, ``scalars["alpha40"]``.
    alpha_rtol : float, optional
        Relative accuracy of the decay-rate bisection.

    Returns
    -------
    ControllerDesign

    Raises
    ------
    InfeasibleError
        Naming ``"(39)"`` or ``"(40) corrected"`` and the scalars.
    """
    A, B, W, checked, alpha = _theorem2_inputs(A, B, W1, c_n=c_n, beta1=beta1, rho=rho, eps=eps,
                                               alpha=alpha, objective=objective)
    kw = dict(checked, tol=tol, require_certificate=require_certificate)
    rates: dict = {}
    if objective == "decay":
        (Q1, r39), (Q2, r40), rates = _largest_decay(A, B, W, rtol=alpha_rtol, **kw)
    else:
        (Q1, r39), (Q2, r40) = _solve_theorem2(A, B, W, alpha=alpha, **kw)
    return _controller_design(A, B, W, (Q1, r39), (Q2, r40), alpha=alpha, objective=objective,
                              rates=rates, **checked)


def _theorem2_inputs(A, B, W1, *, c_n, beta1, rho, eps, alpha, objective):
    """Checked ``A, B``, the m x m weight, ``{c_n, beta1, rho, eps}`` (each > 0, ``eps < 1``) and
    ``alpha`` (``>= 0`` or None); ``objective`` must be "feasibility" or "decay"."""
    A, B, _, _ = _system(A, B, None, None)
    checked = {"c_n": _positive("c_n", c_n), "beta1": _positive("beta1", beta1),
               "rho": _positive("rho", rho), "eps": _positive("eps", eps)}
    if checked["eps"] >= 1:
        raise InputError(f"eps must be < 1 (normalisation eps I <= Q <= I), got {checked['eps']}",
                         argument="eps")
    if alpha is not None:
        alpha = _positive("alpha", alpha, allow_zero=True)
    W = _weight(W1, B.shape[1])
    one_of("objective", objective, ("feasibility", "decay"))
    return A, B, W, checked, alpha


def _controller_design(A, B, W, solved39, solved40, *, c_n, beta1, rho, eps, alpha, objective,
                       rates) -> ControllerDesign:
    """The :class:`ControllerDesign` of the solved ``(Q1, report39)`` and ``(Q2, report40)``:
    ``P = Q^-1``, the eigenvalues they place, the scalars used and the provenance."""
    (Q1, r39), (Q2, r40) = solved39, solved40
    P1 = _sym(np.linalg.inv(Q1))
    P2 = _sym(np.linalg.inv(Q2))
    return ControllerDesign(
        P1=P1,
        P2=P2,
        Q1=Q1,
        Q2=Q2,
        scalars={"c_n": c_n, "beta1": beta1, "W1": W.tolist(), "rho": rho,
                 "alpha": None if objective == "decay" else alpha, "eps": eps, "objective": objective,
                 **rates},
        lmi39=r39,
        lmi40=r40,
        leader_error_eigs=np.linalg.eigvals(A - rho * B @ B.T @ P2),
        nominal_eigs=np.linalg.eigvals(A - c_n * B @ B.T @ P1),
        certified=bool(r39.certified and r40.certified),
        provenance={
            "inequalities": dict(_THEOREM2_INEQUALITIES),
            "normalisation": "eps I <= Q <= I, maximise lambda_min(Q)"
            + ("; alpha of each inequality the largest feasible (bisection)" if objective == "decay" else ""),
            "solver": _SOLVER,
            "versions": _versions(),
        },
    )
