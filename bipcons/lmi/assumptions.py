"""SPEC section 2: the assumptions on the agent ``(A, B, C, E)``, checked with a message that names
the one that fails."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..errors import AssumptionError
from ._common import _fmt, _rank, _system

__all__ = ["check_assumptions"]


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
    bad: list = []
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
        bad: list = []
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
    Ebar = _fault_input_matrix(B, E, tol=tol, rank_tol=rank_tol)
    _check_stabilisable_detectable(A, B, C, tol=tol, rank_tol=rank_tol)
    _check_rank_condition(A, C, E, tol=tol, rank_tol=rank_tol)
    return Ebar


def _fault_input_matrix(B, E, *, tol: float, rank_tol: float) -> np.ndarray:
    """``Ebar = pinv(B) E`` after checking that ``E`` has full column rank (Assumption 1, first
    part) and that ``B Ebar = E`` holds (Assumption 2: the faults act through the actuators)."""
    n, q = E.shape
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
    return Ebar


def _check_stabilisable_detectable(A, B, C, *, tol: float, rank_tol: float) -> None:
    """PBH tests at the eigenvalues of A with ``Re >= -tol``: ``(A, B)`` stabilisable, then
    ``(A, C)`` detectable."""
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


def _check_rank_condition(A, C, E, *, tol: float, rank_tol: float) -> None:
    """The rank condition of Assumption 1 (:func:`_assumption1_violations`), with a message for
    each way it fails: too few outputs, a pencil rank deficient everywhere, or invariant zeros in
    the closed right half-plane."""
    n, q = E.shape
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
