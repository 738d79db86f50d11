"""Check mode (SPEC section 6): given matrices (e.g. the paper's) tested against each printed and
corrected inequality, with the largest eigenvalue of each.

:func:`check_matrices` returns, for every matrix given, these results in this order
(``satisfied`` means ``max_eig < 0``):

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..checks import matrix as _matrix
from ..checks import positive as _positive
from ..checks import spd as _spd
from . import _common
from ._common import _fmt, _max_eig, _min_eig, _status_ok, _sym, _system, _weight, fields_jsonable
from .controller import _q39, _q40
from .observer import _theorem1_blocks, _theorem1_numeric, observer_error_matrix

__all__ = ["CheckResult", "check_matrices"]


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
        return fields_jsonable(self)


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
    status, dt = _common._solve(prob)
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


def check_matrices(A, B, C, E, *, iota: float, Lbar=None, P1=None, P2=None, c_n: float = 1.0,
                   beta1: float = 1.0, W1=None, rho: float = 0.1, gamma: float = 1.0,
                   beta: float = 1.0, M_bound: float = 1e4) -> list[CheckResult]:
    r"""Test given matrices (e.g. the paper's) against each printed and corrected inequality.

    The results, per matrix given, are those listed in the module docstring, in that order:
    for ``Lbar`` Theorem 1 printed (only when ``p == n``) and corrected and the observer error
    matrix; for ``P1`` (39) printed and corrected; for ``P2`` (40) printed and corrected and the
    leader-observer error matrix with the printed and the corrected sign.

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
