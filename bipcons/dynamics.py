"""The equations of SPEC sections 2-5 as pure functions: the one place the math lives.

Every function works on *stacks* of agents: arrays whose first axis is the follower (a single
follower is a stack of one). The FMUs call them with stacks of one, the reference simulator with
all N followers at once (JIT-compiled by numba: see :mod:`bipcons._jit`), the tests with both.
Functions take a :class:`Params` tuple first, then states; they never mutate their inputs.

Shapes: ``n`` states, ``m`` inputs, ``p_y`` outputs, ``q`` faults, ``r`` regressors.

    x   (N, n)  plant states            xh  (N, n)  observer state estimates
    zh  (N, q)  intermediate variable   fh  (N, q)  fault estimates
    xh0 (N, n)  leader-state estimates  th  (N, r, m)  leader-input parameter estimates
    c   (N,)    adaptive coupling gains phi0 (r,)   the regressor phi_0(t), known to all
    x0  (n,)    leader state            d   (N,)    partition gauge, +1 on V_p, -1 on V_q

Graph terms take the in-edges as CSR arrays ``(ptr, idx, w)`` (:meth:`SignedDigraph.csr`):
row i lists the j with ``a_ij != 0`` at ``idx[ptr[i]:ptr[i+1]]`` with weights ``w = a_ij``; the
indices point into a *source* stack, which is the whole stack in the reference and the neighbour
input slots inside a follower FMU.

This module needs numpy only: it is bundled into the FMUs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "Params", "make_params", "apply", "regress", "outer", "neighbour_sum",
    "plant_rhs", "leader_rhs", "output",
    "fault_estimate", "observer_rhs", "observer_pi_rhs",
    "leader_error_central", "leader_error_distributed", "leader_observer_rhs",
    "in_degree", "local_error", "control_law", "adaptive_gain_rhs", "cap_gain",
    "consensus_error", "reference_error", "fault_gain",
]


class Params(NamedTuple):
    """Everything the equations need, fixed over a run (numba-compatible named tuple)."""

    A: np.ndarray        # (n, n)
    B: np.ndarray        # (n, m)
    C: np.ndarray        # (p_y, n)
    E: np.ndarray        # (n, q)
    Ebar: np.ndarray     # (m, q), B Ebar = E
    K: np.ndarray        # (q, n), K = iota E^T
    Lbar: np.ndarray     # (n, p_y), observer gain (Theorem 1)
    K1: np.ndarray       # (m, n), K1 = varrho B^T P1
    BtP1: np.ndarray     # (m, n), B^T P1 (adaptive law)
    BtP2: np.ndarray     # (m, n), B^T P2 (leader observer)
    rho: float
    tau1: float
    alpha1: float
    tau2: float
    sign: float          # +1: the stabilising '+ rho B B^T P2 eps'; -1: the paper's printed sign
    c_max: float = math.inf  # cap of the adaptive gains (gains.c_max; inf: the paper's law)


def fault_gain(iota: float, E: np.ndarray) -> np.ndarray:
    """``K = iota E^T`` (SPEC section 3)."""
    return iota * np.asarray(E, dtype=float).T


def make_params(A, B, C, E, Lbar, P1, P2, *, iota: float, varrho: float, rho: float,
                tau1: float, alpha1: float, tau2: float, observer_sign: str = "stable",
                c_max: float | None = None) -> Params:
    """Assemble :class:`Params`; ``Ebar = pinv(B) E``, ``K = iota E^T``, ``K1 = varrho B^T P1``.

    ``observer_sign`` is ``"stable"`` (SPEC default, ``+ rho B B^T P2 eps``) or ``"paper"``
    (the printed, destabilising ``- rho B B^T P2 eps``). ``c_max``: the cap of the adaptive
    gains (:func:`cap_gain`); ``None`` is the paper's law (no cap).
    """
    f = lambda M: np.ascontiguousarray(np.asarray(M, dtype=float))  # noqa: E731
    A, B, C, E, Lbar, P1, P2 = map(f, (A, B, C, E, Lbar, P1, P2))
    if observer_sign not in ("stable", "paper"):
        raise ValueError(f"observer_sign must be 'stable' or 'paper', got {observer_sign!r}")
    return Params(
        A=A, B=B, C=C, E=E, Ebar=f(np.linalg.pinv(B) @ E), K=f(fault_gain(iota, E)), Lbar=Lbar,
        K1=f(varrho * B.T @ P1), BtP1=f(B.T @ P1), BtP2=f(B.T @ P2),
        rho=float(rho), tau1=float(tau1), alpha1=float(alpha1), tau2=float(tau2),
        sign=1.0 if observer_sign == "stable" else -1.0,
        c_max=math.inf if c_max is None else float(c_max))


# --------------------------------------------------------------------------- small kernels
# numba replaces these four with allocation-light loops (bipcons/_jit.py); the numpy forms here
# are the definitions and what the FMUs run.
def apply(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``M x_i`` for every row ``x_i`` of the stack ``X``: ``X @ M.T``."""
    return X @ M.T


def regress(th: np.ndarray, phi0: np.ndarray) -> np.ndarray:
    """``th_i^T phi_0`` for every agent: (N, r, m), (r,) -> (N, m)."""
    return phi0 @ th


def outer(phi0: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``phi_0 s_i^T`` for every row ``s_i`` of S: (r,), (N, m) -> (N, r, m)."""
    return phi0[None, :, None] * S[:, None, :]


def neighbour_sum(ptr, idx, w, src: np.ndarray) -> np.ndarray:
    """``sum_j w_ij src_j`` over the in-edges of every row (CSR, see the module docstring)."""
    out = np.zeros((ptr.shape[0] - 1, src.shape[1]))
    for i in range(ptr.shape[0] - 1):
        a, b = ptr[i], ptr[i + 1]
        if b > a:
            out[i] = w[a:b] @ src[idx[a:b]]
    return out


# --------------------------------------------------------------------------- agents (SPEC 2)
def plant_rhs(p: Params, x, u, f):
    """``x_i' = A x_i + B u_i + E f_i``."""
    return apply(p.A, x) + apply(p.B, u) + apply(p.E, f)


def output(p: Params, x):
    """``y_i = C x_i``."""
    return apply(p.C, x)


def leader_rhs(p: Params, x0, u0):
    """``x_0' = A x_0 + B u_0`` with ``u_0 = theta_0^T phi_0(t)`` (x0 (n,), u0 (m,))."""
    return (apply(p.A, x0[None, :]) + apply(p.B, u0[None, :]))[0]


# --------------------------------------------------------------------------- observer (SPEC 3)
def fault_estimate(p: Params, xh, zh):
    """``fh_i = zh_i + K xh_i``."""
    return zh + apply(p.K, xh)


def observer_rhs(p: Params, xh, zh, u, y):
    """Intermediate observer; returns ``(xh', zh')``.

        xh' = A xh + B u + E fh + Lbar (y - C xh)
        zh' = -K E zh - K (A xh + B u + E K xh)
    """
    fh = fault_estimate(p, xh, zh)
    drift = apply(p.A, xh) + apply(p.B, u)
    dxh = drift + apply(p.E, fh) + apply(p.Lbar, y - apply(p.C, xh))
    dzh = -apply(p.K, apply(p.E, zh) + drift + apply(p.E, apply(p.K, xh)))
    return dxh, dzh


def observer_pi_rhs(p: Params, xh, y):
    """The equivalent PI form of the fault estimate: ``fh' = K Lbar (y - C xh)``."""
    return apply(p.K, apply(p.Lbar, y - apply(p.C, xh)))


# --------------------------------------------------------------------------- leader observer (SPEC 4)
def leader_error_central(x0, xh0):
    """Central form: ``eps_i = x_0 - xh0_i`` (every follower reads x_0)."""
    return x0 - xh0


def leader_error_distributed(ptr, idx, w, g, x0, xh0, xh0_src):
    """``eps_i = sum_j |a_ij| (xh0_j - xh0_i) + g_i (x_0 - xh0_i)``; ``w = a_ij`` (signs dropped)."""
    aw = np.abs(w)
    return (neighbour_sum(ptr, idx, aw, xh0_src) - (in_degree(ptr, w) + g)[:, None] * xh0
            + g[:, None] * x0[None, :])


def leader_observer_rhs(p: Params, xh0, th, phi0, eps):
    """Leader observer and adaptive input estimate; returns ``(xh0', th')``.

        xh0' = A xh0 + B th^T phi0 + sign * rho B B^T P2 eps        (sign = +1 stabilising)
        th'  = tau1 (phi0 (B^T P2 eps)^T - alpha1 th)
    """
    s = apply(p.BtP2, eps)
    dxh0 = apply(p.A, xh0) + apply(p.B, regress(th, phi0) + (p.sign * p.rho) * s)
    dth = p.tau1 * (outer(phi0, s) - p.alpha1 * th)
    return dxh0, dth


# --------------------------------------------------------------------------- control law (SPEC 5)
def in_degree(ptr, w):
    """``sum_j |a_ij|`` for every row of the CSR in-edges (the diagonal of L)."""
    deg = np.zeros(ptr.shape[0] - 1)
    for i in range(ptr.shape[0] - 1):
        for e in range(ptr[i], ptr[i + 1]):
            deg[i] += abs(w[e])
    return deg


def local_error(ptr, idx, w, g, d, xh, xh_src, xh0):
    """``phi_i = sum_j |a_ij| (xh_i - sgn(a_ij) xh_j) + g_i (xh_i - d_i xh0_i)``.

    Uses ``|a_ij| sgn(a_ij) = a_ij``: ``phi_i = (sum_j |a_ij| + g_i) xh_i - sum_j a_ij xh_j
    - g_i d_i xh0_i``.
    """
    return ((in_degree(ptr, w) + g)[:, None] * xh - neighbour_sum(ptr, idx, w, xh_src)
            - (g * d)[:, None] * xh0)


def control_law(p: Params, c, phi, fh, d, th, phi0):
    """``u_i = -c_i K1 phi_i - Ebar fh_i + d_i th_i^T phi0``."""
    return (-c[:, None] * apply(p.K1, phi) - apply(p.Ebar, fh)
            + d[:, None] * regress(th, phi0))


def adaptive_gain_rhs(p: Params, phi):
    """``c_i' = tau2 phi_i^T P1 B B^T P1 phi_i = tau2 ||B^T P1 phi_i||^2``."""
    s = apply(p.BtP1, phi)
    return p.tau2 * (s * s).sum(axis=1)


def cap_gain(p: Params, c):
    """The adaptive law with a cap (``gains.c_max``), by projection: ``c_i <- min(c_i, c_max)``.

    The law :func:`adaptive_gain_rhs` only raises ``c_i`` (``c_i' >= 0``), so projecting it onto
    ``c_i <= c_max`` is: ``c_i' = tau2 ||B^T P1 phi_i||^2`` while ``c_i < c_max``, and ``c_i`` stays
    at ``c_max`` while the law would raise it. Every integrator applies it after each of its steps
    (integrate the law over the step, then project): the reference after each RK4 step, the
    follower FMU after each communication step. ``c_max = inf`` leaves ``c`` unchanged.
    """
    return np.minimum(c, p.c_max)


# --------------------------------------------------------------------------- errors (SPEC 5)
def consensus_error(x, d, x0):
    """``delta_i = x_i - d_i x_0`` (bipartite consensus iff delta_i -> 0).

    Leading axes broadcast: x (..., N, n), x0 (..., n), e.g. whole time series (K, N, n), (K, n).
    """
    return x - d[:, None] * x0[..., None, :]


def reference_error(x, d, xh0):
    """``r_i = x_i - d_i xh0_i`` (leading axes broadcast as in :func:`consensus_error`)."""
    return x - d[:, None] * xh0
