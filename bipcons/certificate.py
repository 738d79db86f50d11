"""The sampled-loop certificate: adaptive gains certified for the co-simulation at a step ``h``.

SPEC section 9 freezes the adaptive gains: one communication step of the master is
``z_{k+1} = M(h, c) z_k`` (:func:`bipcons.stability.step_map`). In a run the gains move, but the
follower computes ``u_i(t_k) = -c_i(t_k) K1 phi_i - ...`` once per step and latches it, so the
homogeneous loop is ``z_{k+1} = M(h, c(t_k)) z_k``: a linear system switched by the gains.

**Why a box of gains can be certified at once.** ``c_i`` enters a step once, through ``u_i``
(linearly), so ``M`` is *multi-affine* in ``c``: affine in each ``c_i`` (Jacobi: jointly affine;
Gauss-Seidel: products ``c_i c_j``, a follower later in the order reads the ``xh`` of one that
stepped with ``u_j``). On a box ``B = prod_i [lo_i, hi_i]`` a multi-affine map is the multilinear
interpolation of its ``2^N`` vertex values, ``M(c) = sum_v w_v(c) M_v``, ``w_v >= 0``,
``sum_v w_v = 1``: every ``M(c)``, ``c`` in ``B``, lies in the convex hull of the vertex maps. A
common quadratic Lyapunov function of the vertices holds on the hull (``M -> (M - aI)^T P
(M - aI)`` is matrix-convex), so it certifies the loop for *every* gain sequence in ``B``, hence
for the adaptive law while it stays in ``B`` (with ``gains.c_max``, :func:`bipcons.dynamics.
cap_gain`, it stays in ``[c_i(0), c_max]`` by construction). Multi-rate periods apply ``c_i``
more than once per lifted step: such maps fail the numerical test of multi-affinity and are not
certified.

**The region.** ``(M_v - a I)^T P (M_v - a I) < r^2 P`` at every vertex (an LMI region of
Chilali and Gahinet: the disk of centre ``a``, radius ``r``) with the disk spanning
``[-beta, gamma]`` on the real axis: ``||M||_P < max(gamma, beta)`` for every ``M`` of the hull,
so ``||z_k||_P <= max(gamma, beta)^k ||z_0||_P``. ``gamma = exp(-sigma h)`` bounds the slow
(consensus) modes, ``beta = exp(-sigma_alt h)`` the alternating modes near ``-1`` (the mode by
which the sampled high-gain loop goes unstable at ``c*(h)``; while it rings it amplifies the
sampled signals). ``gamma = beta = 1``: plain stability.

**How it is solved (scale).** The map's state carries copies (held inputs, bus values, delay
registers) and fast observer modes beside the slow consensus modes, so the LMI is posed on the
part of the state that matters, in well-conditioned coordinates:

1. ``V = sum_v range(M_v)`` (orthonormal ``U``) is invariant and holds the state after one step;
   on it ``R_v = U^T M_v U``. The common kernel ``K = cap_v ker R_v`` is killed in one step, so
   the essential coordinates ``e = Y^T U^T z`` (``Y`` spans ``sum_v range(R_v^T)``) follow
   ``e_{k+1} = A_v e_k``, ``A_v = Y^T R_v Y`` (the paper loop: 84 -> 20 states).
2. ``P0`` solves the discrete Lyapunov equation of the disk-mapped centre map
   ``(mean_v A_v - a I) / r`` (for a multi-affine map, the map at the box centre); in
   ``b = T e``, ``T = chol(P0)^T``, that map is a contraction.
3. CLARABEL: maximise ``t`` s.t. ``I <= X <= KAPPA I``, ``Ab_v^T X Ab_v - X <= -t I`` at every
   vertex, ``Ab_v = T (A_v - a I) T^-1 / r`` (first ``X = I`` is tried in numpy: no solve when the
   centre's Lyapunov function already works). ``optimal_inaccurate`` is accepted only through
   the numpy re-check ``max_v lambda_max(Ab_v^T X Ab_v - X) <= -RECHECK_RTOL KAPPA``.
4. The certificate on ``V`` (:func:`_lift`): ``P = U W S^T diag(X, I) S W^T U^T``, and the numpy
   re-check of ``M_v^T P M_v - g^2 P < 0`` on ``V`` at every vertex (``g = max(gamma, beta)``),
   in coordinates that keep it accurate, plus the check that no vertex map leaves ``V``.

``2^N`` vertices: measured solve times decide :data:`MAX_VERTEX_GAINS`; beyond it a box is
reported "not certified" with the uniform bound (``docs/stability.md``).

The functions take the step map as a callable ``step(c) -> (M, base_steps)`` (for a scenario:
:func:`bipcons.stability.gain_stepper`), so this module needs no master of its own.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np
import scipy.linalg
from scipy.optimize import minimize as _minimize

__all__ = ["BoxCertificate", "CapDesign", "certify_box", "certify_box_small_gain", "design_cap", "vertex_maps",
           "multiaffine_error", "uniform_limit", "disk", "MAX_VERTEX_GAINS", "SIGMA_ALT"]

StepFn = Callable[[np.ndarray], "tuple[np.ndarray, int]"]

#: at most this many followers with a free gain (2^N vertex maps): measured, one box of 2^8
#: vertices takes about 2 min (bench/certificate.py, docs/stability.md), a design several boxes
MAX_VERTEX_GAINS = 8
#: ``I <= X <= KAPPA I`` in the conditioned coordinates (bounds the certificate's condition)
KAPPA = 1e3
#: certified when ``max_v lambda_max(Ab_v^T X Ab_v - X) <= -RECHECK_RTOL * KAPPA`` in numpy
RECHECK_RTOL = 1e-6
#: relative singular-value threshold of the subspace reductions
RANK_RTOL = 1e-10
#: tolerance of the numerical multi-affinity test (relative to max |M_v|)
AFFINE_RTOL = 1e-9
#: CLARABEL's tolerances for the vertex LMI: the numpy re-check decides, and 1e-6 saves about a
#: third of the iterations of the default 1e-8 (measured on the paper's 16 vertices)
_SETTINGS = {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-6}
#: default decay rate [1/s] the design asks of the alternating modes (docs/stability.md)
SIGMA_ALT = 10.0


def disk(gamma: float, beta: float) -> tuple[float, float]:
    """Centre ``a`` and radius ``r`` of the disk spanning ``[-beta, gamma]`` on the real axis."""
    return 0.5 * (gamma - beta), 0.5 * (gamma + beta)


@dataclass(frozen=True, eq=False)
class BoxCertificate:
    """Outcome of :func:`certify_box` for ``c_i in [lo_i, hi_i]``.

    ``certified``: a common quadratic Lyapunov function of the vertex maps for the disk
    ``[-beta, gamma]`` exists and passed the numpy re-checks, so ``||z_k||_P <= g^k ||z_0||_P``
    (``g = max(gamma, beta)`` per base step, from the first step on) for every gain sequence in
    the box. ``P``: the certificate (rank ``dim(V)``, ``None`` if not certified); ``margin``:
    ``max_v lambda_max(M_v^T P M_v - g^2 P) / lambda_max(P)`` on ``V`` (< 0 when certified);
    ``reduced_margin``: that of the disk LMI in the conditioned coordinates, over ``KAPPA``;
    ``reason``: why not, when not.
    """

    lo: np.ndarray
    hi: np.ndarray
    gamma: float
    beta: float
    certified: bool
    reason: str
    n_vertices: int
    vertex_rho: float                 # max over the vertices of the spectral radius per base step
    dim: int                          # state of the step map
    reduced_dim: int = 0              # essential coordinates
    P: np.ndarray | None = None
    margin: float = math.nan
    reduced_margin: float = math.nan
    status: str = ""
    solve_time: float = 0.0
    affine_error: float = math.nan
    h: float | None = None
    settings: dict = field(default_factory=dict)

    def to_dict(self, *, matrices: bool = False) -> dict:
        """JSON-serialisable dict (``P`` only with ``matrices=True``)."""
        from .lmi._common import _jsonable
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "P"}
        if matrices:
            d["P"] = self.P
        return _jsonable(d)


def multiplier_words(ct: BoxCertificate) -> str:
    """The small-gain certificate's multiplier class in words (for the console and the written
    scenario's header): what :func:`certify_box_small_gain` certified with, from its reason."""
    reason = ct.reason or ""
    if "pairwise multipliers" in reason:
        return "full-block multipliers on every pair of followers"
    if "triples multipliers" in reason:
        return "full-block multipliers on every triple of followers"
    return "one multiplier per follower"


@dataclass(frozen=True, eq=False)
class CapDesign:
    """The designed cap (:func:`design_cap`): the largest ``c_max`` whose box
    ``[c_i(0), c_max]`` is certified for the disk ``[-beta, gamma]``, beside the uniform bounds."""

    h: float
    c_max: float | None               # None: not even the box at c_i(0) is certified
    c_star: float | None              # uniform critical gain (rho = 1): necessary for any cap
    c_region: float | None            # uniform gain where the spectrum leaves the disk
    sigma: float                      # decay rate asked of the slow modes [1/s]
    sigma_alt: float                  # decay rate asked of the alternating modes [1/s]
    sigma0: float                     # decay rate of the loop at c_i(0) [1/s]
    gamma: float
    beta: float
    certificate: BoxCertificate | None
    tried: list = field(default_factory=list)   # (c_max, certified, reason) per box tried
    wall: float = 0.0

    @property
    def certified(self) -> bool:
        return self.c_max is not None

    def to_dict(self) -> dict:
        from .lmi._common import _jsonable
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "certificate"}
        d["certificate"] = None if self.certificate is None else self.certificate.to_dict()
        return _jsonable(d)


# =========================================================================== vertices
def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo = np.atleast_1d(np.asarray(lo, dtype=float))
    hi = np.broadcast_to(np.asarray(hi, dtype=float), lo.shape).copy()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo > 0)
            and np.all(hi >= lo)):
        raise ValueError(f"the gain box needs 0 < lo_i <= hi_i (finite), got lo = {lo.tolist()}, "
                         f"hi = {hi.tolist()}")
    return lo.copy(), hi


def _free(lo, hi) -> np.ndarray:
    return np.flatnonzero(hi > lo * (1 + 1e-12))


def _corners(lo, hi, free):
    for bits in itertools.product((False, True), repeat=len(free)):
        c = lo.copy()
        c[free] = np.where(bits, hi[free], lo[free])
        yield bits, c


def vertex_maps(step: StepFn, lo, hi):
    """``(vertices, maps, steps)``: the gain vectors at the corners of the box (only the free
    coordinates vary) and the step maps there."""
    lo, hi = _box(lo, hi)
    verts, maps, steps = [], [], 1
    for _bits, c in _corners(lo, hi, _free(lo, hi)):
        M, steps = step(c)
        verts.append(c)
        maps.append(M)
    return verts, maps, steps


def multiaffine_error(step: StepFn, lo, hi, *, maps=None, points: int = 2, seed: int = 0) -> float:
    """Largest ``|M(c) - sum_v w_v(c) M_v| / max_v |M_v|`` at ``points`` random gains in the box
    (``w_v``: multilinear weights): ~1e-16 for a multi-affine map, O(1) otherwise."""
    lo, hi = _box(lo, hi)
    free = _free(lo, hi)
    if maps is None:
        maps = vertex_maps(step, lo, hi)[1]
    if not len(free):
        return 0.0
    scale = max(float(np.abs(M).max()) for M in maps) or 1.0
    rng = np.random.default_rng(seed)
    err = 0.0
    for _ in range(points):
        c = lo.copy()
        c[free] = rng.uniform(lo[free], hi[free])
        lam = (c[free] - lo[free]) / (hi[free] - lo[free])
        interp = sum(float(np.prod(np.where(bits, lam, 1.0 - lam))) * Mv
                     for (bits, _), Mv in zip(_corners(lo, hi, free), maps))
        err = max(err, float(np.abs(step(c)[0] - interp).max()) / scale)
    return err


# =========================================================================== reduction
def _basis(X: np.ndarray) -> np.ndarray:
    U, s, _ = np.linalg.svd(X, full_matrices=False)
    if not s.size or s[0] == 0:
        return U[:, :0]
    return U[:, :int(np.sum(s > RANK_RTOL * s[0]))]


def _complement(Q: np.ndarray, n: int) -> np.ndarray:
    """An orthonormal basis of the orthogonal complement of the columns of ``Q`` (n rows)."""
    if Q.shape[1] == 0:
        return np.eye(n)
    U, _, _ = np.linalg.svd(Q, full_matrices=True)
    return U[:, Q.shape[1]:]


def _reduce(maps):
    """``(U, Y, A)``: ``V = range U`` (the vertex maps' ranges), ``Y`` (in ``V``'s coordinates)
    spanning the rows that are read, and the essential vertex maps ``A_v``."""
    U = _basis(np.hstack(maps))
    R = [U.T @ M @ U for M in maps]
    Y = _basis(np.hstack([r.T for r in R]))
    return U, Y, [Y.T @ r @ Y for r in R]


def _leak(maps, U) -> float:
    """``max_v ||(I - U U^T) M_v|| / ||M_v||``: how far the vertex maps leave ``V`` (~1e-15)."""
    return max(float(np.linalg.norm(M - U @ (U.T @ M), 2)) / max(float(np.linalg.norm(M, 2)), 1e-300)
               for M in maps)


def _max_eig(X: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(0.5 * (X + X.T))[-1])


def _lift(maps, U, Y, T, X, g):
    """The certificate on ``V`` and its numpy re-check (module docstring, step 4).

    In ``V``'s basis ``W = [Y, K]`` (``K``: the common kernel, killed in one step) every vertex
    map is ``[[A, 0], [C, 0]]``. In the coordinates ``S W^T U^T z``, ``S = diag(T, sqrt(mu) I)``,
    the candidate is ``D = diag(X, I)``; with ``Ae^T X Ae - g^2 X <= -t I`` (``Ae = T A T^-1``),
    ``mu = t / (2 max ||C T^-1||^2)`` gives ``Rb^T D Rb - g^2 D < 0`` for ``Rb = S W^T R W S^-1``.
    These coordinates keep the check accurate (``||D|| <= KAPPA``, ``||Rb||`` ~ 1); by congruence
    it is that of ``M_v^T P M_v - g^2 P`` on ``V`` for ``P = U W S^T D S W^T U^T``.

    Returns ``(P, margin)`` with ``margin = max_v lambda_max(Rb_v^T D Rb_v - g^2 D) / ||D||``.
    """
    K = _complement(Y, U.shape[1])
    W = np.hstack([Y, K])
    Ti = np.linalg.inv(T)
    R = [W.T @ (U.T @ M @ U) @ W for M in maps]
    r = Y.shape[1]
    t = -max(_max_eig((T @ Rv[:r, :r] @ Ti).T @ X @ (T @ Rv[:r, :r] @ Ti) - g**2 * X) for Rv in R)
    if not t > 0:
        return None, math.nan
    cn = max((float(np.linalg.norm(Rv[r:, :r] @ Ti, 2)) ** 2 if K.shape[1] else 0.0) for Rv in R)
    mu = t / (2 * cn) if cn > 0 else 1.0
    S = np.zeros((W.shape[1], W.shape[1]))
    S[:r, :r] = T
    S[r:, r:] = math.sqrt(mu) * np.eye(W.shape[1] - r)
    Si = np.linalg.inv(S)
    D = np.eye(W.shape[1])
    D[:r, :r] = X
    top = float(np.linalg.eigvalsh(D)[-1])
    worst = max(_max_eig((S @ Rv @ Si).T @ D @ (S @ Rv @ Si) - g**2 * D) for Rv in R)
    G = U @ W @ S.T
    P = G @ D @ G.T
    return 0.5 * (P + P.T), worst / top


# =========================================================================== the LMI
def _lmi(Ab, *, kappa: float):
    """max t s.t. I <= X <= kappa I, Ab_v^T X Ab_v - X <= -t I (CLARABEL): (X, status, time);
    X is None when the optimal t is below the re-check's margin (then no X can pass it)."""
    import cvxpy as cp

    from .lmi import _common
    r = Ab[0].shape[0]
    X = cp.Variable((r, r), symmetric=True)
    t = cp.Variable()
    Ir = np.eye(r)
    cons = [X >> Ir, X << kappa * Ir]
    for A in Ab:
        F = A.T @ X @ A - X
        cons.append((F + F.T) / 2 << -t * Ir)
    prob = cp.Problem(cp.Maximize(t), cons)
    status, dt = _common._solve(prob, **_SETTINGS)
    usable, _ = _common._status_ok(status)
    if not usable or X.value is None or t.value is None:
        return None, status, dt
    if not float(t.value) >= RECHECK_RTOL * kappa:   # not even these vertices: stop
        return None, f"{status}, best margin {float(t.value):.3g}", dt
    return 0.5 * (X.value + X.value.T), status, dt


def _disk_margin(Ab, X) -> float:
    return max(_vertex_margins(Ab, X))


def _vertex_margins(Ab, X) -> list[float]:
    return [_max_eig(A.T @ X @ A - X) for A in Ab]


def _common_lyapunov(Ab, *, kappa: float, add: int = 4):
    """A common ``X`` for every map of ``Ab``, by constraint generation: ``X = I`` (the centre
    map's Lyapunov function) is checked in numpy first; then the LMI is solved over an active
    set of vertices (the last two, which include the top corner, and the worst under ``X``),
    every vertex re-checked in numpy, the ``add`` worst violators joined to the set, until all
    pass or all are in it. Returns ``(X or None, status, solve time)``."""
    tol = -RECHECK_RTOL * kappa
    X = np.eye(Ab[0].shape[0])
    margins = _vertex_margins(Ab, X)
    if max(margins) <= tol:
        return X, "numpy: X = I (the centre map's Lyapunov function)", 0.0
    active: list[int] = []
    total, rounds, status = 0.0, 0, ""
    while True:
        worst = [k for k in np.argsort(margins)[::-1] if k not in active and margins[k] > tol]
        new = ([len(Ab) - 1, 0] if not active else []) + worst[:add]
        active += [k for k in dict.fromkeys(new) if k not in active]
        from . import budget
        budget.guard_sdp([Ab[0].shape[0]] * (len(active) + 2), what="the vertex certificate's LMI",
                         advice="a smaller network (the vertex LMI is posed on every essential state) "
                                "or design_cap(..., method='small-gain')")
        X_new, status, dt = _lmi([Ab[k] for k in active], kappa=kappa)
        total += dt
        rounds += 1
        if X_new is None:
            return None, f"{status} ({len(active)} of {len(Ab)} vertices)", total
        X = X_new
        margins = _vertex_margins(Ab, X)
        if max(margins) <= tol or len(active) == len(Ab):
            return X, f"{status} ({rounds} solves, {len(active)} of {len(Ab)} vertices active)", total


def _record(lo, hi, gamma: float, beta: float | None, *, h: float | None,
            settings: dict) -> tuple[BoxCertificate, np.ndarray]:
    """The disk ``[-beta, gamma]`` (``beta`` default ``gamma``) and the box checked, and the
    record of a certificate so far (not certified, completed with ``dataclasses.replace``, so
    that each field is checked by name), with the box's free gains."""
    beta = gamma if beta is None else beta
    if not (0 < gamma <= 1 and 0 < beta <= 1):
        raise ValueError(f"the disk [-beta, gamma] needs 0 < gamma, beta <= 1, got gamma = {gamma}, "
                         f"beta = {beta}")
    lo, hi = _box(lo, hi)
    base = BoxCertificate(lo=lo, hi=hi, gamma=float(gamma), beta=float(beta), certified=False,
                          reason="", n_vertices=0, vertex_rho=math.nan, dim=0, h=h, settings=settings)
    return base, _free(lo, hi)


def certify_box(step: StepFn, lo, hi, *, gamma: float = 1.0, beta: float | None = None,
                kappa: float = KAPPA, max_gains: int = MAX_VERTEX_GAINS, h: float | None = None,
                settings: dict | None = None, method: str = "vertex", multipliers: str = "auto") -> BoxCertificate:
    """Certify the sampled loop for every gain sequence in ``prod_i [lo_i, hi_i]``.

    ``step(c) -> (M, base_steps)``: the step map at the gains ``c``. The region is the disk
    ``[-beta, gamma]`` per base step (``beta`` default ``gamma``: every mode decays at least by
    ``gamma`` per step; ``gamma = beta = 1``: plain stability). ``h`` and ``settings`` are recorded
    only. ``method``: ``"vertex"`` (the common Lyapunov function of the ``2^N`` vertex maps, at
    most ``max_gains`` free gains) or ``"small-gain"`` (:func:`certify_box_small_gain`: any N, more
    conservative; ``multipliers``: its multiplier class). Never raises for a box that cannot be
    certified: the result says why (``reason``).
    """
    if method == "small-gain":
        return certify_box_small_gain(step, lo, hi, gamma=gamma, beta=beta, h=h, settings=settings,
                                      multipliers=multipliers)
    if method != "vertex":
        raise ValueError(f"method must be 'vertex' or 'small-gain', got {method!r}")
    base, free = _record(lo, hi, gamma, beta, h=h, settings=settings or {})
    lo, hi, beta = base.lo, base.hi, base.beta
    if len(free) > max_gains:
        return replace(base, n_vertices=2 ** len(free),
                       reason=f"not certified: {len(free)} free gains give 2^{len(free)} "
                              f"vertex LMIs (more than 2^{max_gains}); the uniform bound "
                              "c*(h) is necessary only", dim=step(hi)[0].shape[0])
    verts, maps, steps = vertex_maps(step, lo, hi)
    a, r = disk(gamma ** steps, beta ** steps)       # the lifted map spans `steps` base steps
    g = max(gamma, beta) ** steps
    eigs = [np.linalg.eigvals(M) for M in maps]
    rhos = [float(np.abs(e).max()) ** (1.0 / steps) for e in eigs]
    outside = [float(np.abs(e - a).max()) / r for e in eigs]
    k = int(np.argmax(outside))
    common = replace(base, n_vertices=len(maps), vertex_rho=max(rhos), dim=maps[0].shape[0])
    if outside[k] >= 1.0:
        return replace(common,
                       reason=f"not certified: at the vertex c = {np.round(verts[k], 6).tolist()} "
                              f"the spectrum leaves the disk [-{beta:.6g}, {gamma:.6g}] "
                              f"(rho = {rhos[k]:.6f}, min Re = {float(eigs[k].real.min()):.4f})")
    aff = multiaffine_error(step, lo, hi, maps=maps)
    common = replace(common, affine_error=aff)
    if aff > AFFINE_RTOL:
        return replace(common,
                       reason=f"not certified: the step map is not multi-affine in c "
                              f"(interpolation error {aff:.2g}; multi-rate periods apply "
                              "c_i more than once per lifted step)")
    return _common_certificate(common, maps, a=a, r=r, g=g, kappa=kappa)


def _common_certificate(common: BoxCertificate, maps, *, a: float, r: float, g: float,
                        kappa: float) -> BoxCertificate:
    """The last stage of :func:`certify_box`: the vertex maps reduced to their essential
    states, mapped onto the unit disk (centre ``a``, radius ``r``), a common quadratic Lyapunov
    function solved for and re-checked in numpy, then lifted back to the whole state."""
    U, Y, A = _reduce(maps)
    n_e = len(A[0])
    common = replace(common, reduced_dim=n_e)
    if n_e == 0:
        return replace(common, certified=True, reason="certified (nilpotent in one step)",
                       P=np.zeros_like(maps[0]), margin=-g**2, reduced_margin=-1.0)
    Ad = [(Av - a * np.eye(n_e)) / r for Av in A]
    centre = np.asarray(sum(Ad)) / len(Ad)
    if float(np.abs(np.linalg.eigvals(centre)).max()) >= 1.0:   # the centre is in the box
        return replace(common,
                       reason="not certified: at the box centre the spectrum leaves the disk")
    P0 = scipy.linalg.solve_discrete_lyapunov(centre.T, np.eye(n_e))
    T = np.linalg.cholesky(0.5 * (P0 + P0.T)).T
    Ti = np.linalg.inv(T)
    Ab = [T @ Av @ Ti for Av in Ad]
    X, status, dt = _common_lyapunov(Ab, kappa=kappa)
    common = replace(common, status=status, solve_time=dt)
    if X is None:
        return replace(common,
                       reason=f"not certified: no common Lyapunov function (solver: {status})")
    red = _disk_margin(Ab, X)
    common = replace(common, reduced_margin=red / kappa)
    if not red <= -RECHECK_RTOL * kappa:
        return replace(common,
                       reason=f"not certified: the numpy re-check of the vertex LMIs gives "
                              f"lambda_max = {red:.3g} > -{RECHECK_RTOL * kappa:g} "
                              f"(solver: {status})")
    P, margin = _lift(maps, U, Y, T, X, g)
    leak = _leak(maps, U)
    if not (margin < 0 and leak <= 1e-9):
        return replace(common, margin=margin,
                       reason=f"not certified: the re-check on the invariant subspace gives "
                              f"lambda_max(M^T P M - g^2 P) / lambda_max(P) = {margin:.3g} "
                              f"(leak out of it {leak:.2g})")
    return replace(common, certified=True, reason="certified", P=P, margin=margin)


# =========================================================================== any N
#: frequencies of the grid on which the D-scaling of :func:`certify_box_small_gain` is chosen
SMALL_GAIN_FREQUENCIES = 160
#: at most this many essential states, :func:`certify_box_small_gain` tries scipy's DARE for P
#: before the Riccati iteration; above, only the iteration (the DARE's QZ of the 2 (k + m) pencil
#: took 3 s per call at N = 50, 250 states, and failed on every box measured there, "eigenvalues
#: too close to the unit circle", while the iteration certified)
DARE_MAX_STATES = 120
#: the last D-scaling chosen (log d per free gain), by step function and free set: the boxes
#: of one bisection start from it (it only chooses D; the re-check is the proof)
_WARM: dict = {}


#: above this many followers the derivatives ``dM/dc_i`` of a step function are kept from one
#: box to the next (:func:`_affine_parts`): the map is affine in ``c``, so they are the same for
#: every box, and at N = 50 they are 50 step maps of the whole master per box; smaller networks
#: recompute them per box (their certificates unchanged to the last bit)
REUSE_DERIVATIVES_ABOVE = MAX_VERTEX_GAINS
#: the derivatives of the last step function: (step, {i: (rows, dM/dc_i on those rows)})
_DERIVATIVES: dict = {}


def _derivative(step: StepFn, centre, hi, i: int, r_i: float, M0) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, G)``: the rows of ``dM/dc_i`` that are not zero (``c_i`` moves a few rows only)
    and those rows, by the difference quotient over the half-width ``r_i`` at the box centre, or
    as already computed for this step function above :data:`REUSE_DERIVATIVES_ABOVE` followers
    (the map is affine: the same; :func:`certify_box_small_gain` checks the map at a random gain
    vector against ``M0 + B Delta F``, so the reused factors are tested as the new ones are)."""
    reuse = len(centre) > REUSE_DERIVATIVES_ABOVE
    got = _DERIVATIVES.get("step")
    if reuse and got is not None and got[0] is step and i in got[1]:
        return got[1][i]
    c = centre.copy()
    c[i] = hi[i]
    G = (step(c)[0] - M0) / r_i
    rows = np.flatnonzero(np.abs(G).max(axis=1) > 0)
    out = (rows, G[rows])
    if reuse:
        if got is None or got[0] is not step:
            table: dict = {}
            got = (step, table)
            _DERIVATIVES.clear()
            _DERIVATIVES["step"] = got
        got[1][i] = out
    return out


def _affine_parts(step: StepFn, lo, hi, free):
    """``(M0, steps, B, F, rad, blocks)``: the map at the box centre and the rank factors of
    ``M(c) - M0 = sum_i (c_i - centre_i) B_i F_i`` (one block per free gain; jointly affine)."""
    centre = 0.5 * (lo + hi)
    M0, steps = step(centre)
    Bs, Fs, rad, blocks = [], [], [], []
    for j, i in enumerate(free):
        r_i = 0.5 * (hi[i] - lo[i])
        rows, Gr = _derivative(step, centre, hi, int(i), r_i, M0)
        Ur, sv, Vt = np.linalg.svd(Gr, full_matrices=False)
        k = int(np.sum(sv > RANK_RTOL * max(float(sv[0]) if sv.size else 0.0, 1e-300)))
        U = np.zeros((M0.shape[0], k))
        U[rows] = Ur[:, :k]
        Bs.append(U * np.sqrt(sv[:k]))
        Fs.append(np.sqrt(sv[:k])[:, None] * Vt[:k])
        rad += [r_i] * k
        blocks += [j] * k
    n = M0.shape[0]
    B = np.hstack(Bs) if Bs else np.zeros((n, 0))
    F = np.vstack(Fs) if Fs else np.zeros((0, n))
    return centre, M0, steps, B, F, np.asarray(rad, dtype=float), np.asarray(blocks, dtype=int)


def _scaled_peak(H, rad, blocks, x):
    """``max_theta sigma_max(diag(rad) D^1/2 H(theta) D^-1/2)`` with ``D = diag(exp(x))`` per
    block, a soft-max of it and the soft-max's gradient in ``x``."""
    d = np.exp(x)[blocks]
    S = (rad * np.sqrt(d))[None, :, None] * H / np.sqrt(d)[None, None, :]
    u, sig, vh = np.linalg.svd(S)
    top = sig[:, 0]
    peak = float(top.max())
    beta = 40.0 / max(peak, 1e-300)
    w = np.exp(beta * (top - peak))
    w /= w.sum()
    soft = peak + float(np.log(np.sum(np.exp(beta * (top - peak))))) / beta
    du = np.abs(u[:, :, 0]) ** 2
    dv = np.abs(vh[:, 0, :]) ** 2
    g_col = 0.5 * (top[:, None] * (du - dv))            # d sigma / d log d per column
    grad_col = (w[:, None] * g_col).sum(axis=0)
    grad = np.zeros(len(x))
    np.add.at(grad, blocks, grad_col)
    return peak, soft, grad


class _Lyapunov:
    """``solve(Q)``: the ``P`` of ``a P a^T - P + Q = 0`` as ``scipy.linalg.solve_discrete_lyapunov(a,
    Q)`` computes it (the same operations, so the same bits), with the part that depends on ``a``
    alone (the bilinear transform and its real Schur form) computed once for every ``Q``: the
    Riccati iteration of :func:`certify_box_small_gain` solves tens of equations with one ``a``
    (at N = 50 the Schur form was most of a box's time)."""

    def __init__(self, a: np.ndarray):
        self.a = np.asarray(a)
        k = self.a.shape[0]
        self.direct = k < 10            # scipy's choice: its 'direct' method below 10
        if self.direct or k == 0:
            self.direct = True
            return
        eye = np.eye(k)
        aH = self.a.conj().transpose()
        self.aHI_inv = np.linalg.inv(aH + eye)      # numpy's inv, as scipy's solver
        self.aI_inv = np.linalg.inv(self.a + eye)
        b = np.dot(aH - eye, self.aHI_inv)
        self.r, self.u = scipy.linalg.schur(b.conj().transpose(), output="real")

    def solve(self, q: np.ndarray) -> np.ndarray:
        if self.direct:
            return scipy.linalg.solve_discrete_lyapunov(self.a, q)
        c = 2 * np.dot(np.dot(self.aI_inv, q), self.aHI_inv)
        r, u = self.r, self.u
        f = u.conj().T.dot((-c).dot(u))
        trsyl = scipy.linalg.get_lapack_funcs("trsyl", (r, f))
        y, scale, info = trsyl(r, r, f, tranb="T")
        if info < 0:
            raise ValueError(f"?TRSYL: illegal value in argument number {-info}")
        y *= scale
        return u.dot(y).dot(u.conj().T)


def _bounded_real(A, B, Q):
    """The stabilising ``P = A^T P A + Q + A^T P B (I - B^T P B)^-1 B^T P A`` (scipy's DARE with
    ``R = -I``; without balancing when the balanced pencil fails its symmetry check)."""
    R = -np.eye(B.shape[1])
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
        np.linalg.cholesky(0.5 * (P + P.T))
        return P
    except (np.linalg.LinAlgError, ValueError):
        return scipy.linalg.solve_discrete_are(A, B, Q, R, balanced=False)


def certify_box_small_gain(step: StepFn, lo, hi, *, gamma: float = 1.0, beta: float | None = None,
                           h: float | None = None, settings: dict | None = None,
                           n_freq: int = SMALL_GAIN_FREQUENCIES, multipliers: str = "auto") -> BoxCertificate:
    """The box certified by a structured small-gain condition whose cost grows like ``N^3``
    (not ``2^N``): docs/stability.md, "Any number of followers".

    For a jointly affine map (Jacobi), ``M(c) = M0 + B Delta F`` with ``M0`` the map at the box
    centre, ``Delta = diag(delta_i I)``, ``|delta_i| <= r_i`` (the half-widths) and ``B_i F_i``
    the rank factors of ``dM/dc_i``. With one multiplier ``d_i > 0`` per follower (the
    S-procedure on ``|w_i|^2 <= r_i^2 |F_i z|^2``), the disk condition holds for every gain
    sequence in the box if the D-scaled system ``(Ad, B D^-1/2, diag(r) D^1/2 F)``, ``Ad = (M0 -
    aI)/r``, has ``H_inf`` norm < 1 (the bounded-real lemma): ``D`` is chosen on a frequency grid,
    then ``P`` is the solution of the bounded-real Riccati equation (on the invariant subspace
    ``V = range[M0, B]``) and the LMI ``[[Ad^T P Ad - P + C^T C, Ad^T P B], [B^T P Ad, B^T P B -
    I]] < 0`` is re-checked in numpy (that, not the grid, is the proof). The map at a random gain
    vector is checked against ``M0 + B Delta F`` (jointly affine: Gauss-Seidel maps are not and
    are not certified). ``P`` is returned on the whole state (``U P_V U^T``).

    ``multipliers``: where the grid route does not certify the box, the LMI is solved jointly in
    ``P`` and the multipliers by CLARABEL (:func:`_multiplier_sdp`): ``"diagonal"`` (one ``d_i`` per
    channel: exact for the grid route's class), ``"pairwise"`` (full-block multipliers on every
    pair of channels, which contain the diagonal ones) or ``"triples"`` (on every three channels);
    ``"grid"``: the grid route only; ``"auto"``
    (default): ``"pairwise"`` where CLARABEL's estimated time is at most
    :data:`SMALL_GAIN_SDP_SECONDS`, else ``"grid"``. A box the grid route certifies is certified
    by it (the same bits whatever ``multipliers`` says)."""
    from . import budget
    if multipliers not in MULTIPLIERS:
        raise ValueError(f"multipliers must be one of {', '.join(map(repr, MULTIPLIERS))}, got {multipliers!r}")
    t0 = time.perf_counter()
    base, free = _record(lo, hi, gamma, beta, h=h, settings=dict(settings or {}, method="small-gain"))
    lo, hi, beta = base.lo, base.hi, base.beta
    base = replace(base, n_vertices=2 ** len(free))
    probe, _ = step(lo)
    n = probe.shape[0]
    budget.guard_dense(n, what="the small-gain certificate's step maps", copies=8 + 2 * len(free) / max(n, 1),
                       advice="a smaller network, or another machine")
    centre, M0, steps, B, F, rad, blocks = _affine_parts(step, lo, hi, free)
    common = replace(base, dim=n)
    if steps != 1:
        return replace(common, reason="not certified: multi-rate periods apply c_i more than once per "
                                      "lifted step (the map is not affine in c)")
    a, r = disk(gamma, beta)
    ev0 = np.linalg.eigvals(M0)
    common = replace(common, vertex_rho=float(np.abs(ev0).max()))
    if float(np.abs(ev0 - a).max()) / r >= 1.0:
        return replace(common, reason=f"not certified: at the box centre the spectrum leaves the disk "
                                      f"[-{beta:.6g}, {gamma:.6g}]")
    rng = np.random.default_rng(0)
    c = lo + rng.uniform(size=len(lo)) * (hi - lo)
    delta = (c - centre)[blocks]
    scale = max(float(np.abs(M0).max()), 1e-300)
    aff = float(np.abs(step(c)[0] - (M0 + (B * delta) @ F)).max()) / scale if len(free) else 0.0
    common = replace(common, affine_error=aff)
    if aff > AFFINE_RTOL:
        return replace(common, reason=f"not certified: the step map is not jointly affine in c "
                                      f"(error {aff:.2g}; Gauss-Seidel maps multiply gains): the "
                                      "small-gain certificate needs the Jacobi master")
    # V = range[M0, B] holds the state after one step; inside it the common kernel of the rows
    # read (of M0 and F) is killed in one step: the essential coordinates e = Y^T U^T z
    U = _basis(np.hstack([M0, B]))
    R0 = U.T @ M0 @ U
    Y = _basis(np.hstack([R0.T, (F @ U).T]))
    U = U @ Y
    k = U.shape[1]
    common = replace(common, reduced_dim=k)
    A = (U.T @ M0 @ U - a * np.eye(k)) / r
    Bu = U.T @ B / r
    Fu = F @ U
    m_ch = B.shape[1]
    if multipliers == "auto":
        est = budget.SDP_S_PER_DIM4 * sum(float(c) ** 4 for c in _sdp_cones(k, m_ch, 2))
        multipliers = "pairwise" if m_ch and est <= SMALL_GAIN_SDP_SECONDS else "grid"

    def by_sdp(failed: BoxCertificate) -> BoxCertificate:
        """The joint SDP where the grid route failed (``failed``: its record), re-checked in numpy."""
        if multipliers == "grid" or not m_ch:
            return failed
        if _outside(step, hi, gamma, beta) >= 1.0:     # the top corner (a vertex): necessary
            return replace(failed, reason=failed.reason + "; the top corner's spectrum leaves the disk")
        group = _GROUP[multipliers]
        budget.guard_sdp(_sdp_cones(k, m_ch, group), what="the small-gain certificate's multiplier LMI",
                         advice="multipliers='grid' (the frequency-grid route) or a smaller network")
        P, mult, red, status, dt, detail = _multiplier_sdp(A, Bu, Fu, rad, group=group)
        wall = time.perf_counter() - t0
        if P is None or mult is None:
            return replace(failed, solve_time=wall,
                           reason=failed.reason + f"; the {multipliers} multiplier SDP: {status}")
        worst = _multiplier_lmi_margin(A, Bu, Fu, P, *mult)
        head = failed.status + f"; {detail} by SDP ({status}, {dt:.1f} s)"
        if not (red <= -RECHECK_RTOL and worst < 0):
            return replace(failed, solve_time=wall, status=head,
                           reason=failed.reason + f"; the {multipliers} multiplier SDP's numpy re-check "
                                                  f"gives lambda_max / kappa = {red:.3g} (> -{RECHECK_RTOL:g})")
        Pfull = U @ P @ U.T
        Pfull = 0.5 * (Pfull + Pfull.T)
        extra = ""
        if len(free) <= MAX_VERTEX_GAINS:      # few vertices: P at every vertex map too
            at = _vertex_recheck(step, Pfull, lo, hi, a, r)
            if not at < 0:
                return replace(failed, solve_time=wall, status=head,
                               reason=failed.reason + f"; the {multipliers} multiplier SDP's P fails at a vertex "
                                                      f"map (lambda_max {at:.3g})")
            extra = f", at all {2 ** len(free)} vertex maps {at:.3g}"
        return replace(failed, certified=True, reason=f"certified (small-gain, {multipliers} multipliers)",
                       P=Pfull, margin=worst, reduced_margin=red, solve_time=time.perf_counter() - t0,
                       status=head + f", cond(P) {float(np.linalg.cond(P)):.3g}{extra}")

    warm = _WARM.get((id(step), tuple(free.tolist())))
    x = warm.copy() if warm is not None else np.zeros(len(free))
    peak = 0.0
    if len(free):
        # H(z) = Fu (zI - A)^-1 Bu from one eigen-decomposition of A (it only chooses D: the
        # Riccati solution and the numpy re-check below are the proof)
        lam, V = np.linalg.eig(A)
        thetas = np.unique(np.r_[np.linspace(0.0, math.pi, n_freq), np.abs(np.angle(lam))])
        z = np.exp(1j * thetas)
        if np.linalg.cond(V) < 1e6:
            FV, VB = Fu @ V, np.linalg.solve(V, Bu)
            H = np.einsum("ik,fk,kj->fij", FV, 1.0 / (z[:, None] - lam[None, :]), VB, optimize=True)
        else:      # a defective A (the master's copies): one solve per frequency
            H = np.stack([Fu @ np.linalg.solve(zz * np.eye(k) - A, Bu) for zz in z])

        # D is chosen on the worst frequencies (the peaks), then the whole grid is evaluated
        top = np.linalg.svd(rad[None, :, None] * H, compute_uv=False)[:, 0]
        active = set(np.argsort(top)[::-1][:48].tolist())
        for _ in range(3):
            Ha = H[sorted(active)]

            def obj(xx, Ha=Ha):
                _, soft, grad = _scaled_peak(Ha, rad, blocks, xx)
                return soft, grad
            res = _minimize(obj, x, jac=True, method="L-BFGS-B",
                            options={"maxiter": 100 if warm is None else 40})
            x = res.x - res.x.mean()
            d_ = np.exp(x)[blocks]
            allt = np.linalg.svd((rad * np.sqrt(d_))[None, :, None] * H / np.sqrt(d_)[None, None, :],
                                 compute_uv=False)[:, 0]
            worst = set(np.argsort(allt)[::-1][:16].tolist())
            if worst <= active:
                break
            active |= worst
        peak = float(allt.max())
        _WARM.clear()
        _WARM[(id(step), tuple(free.tolist()))] = x      # the next box of a bisection starts here
        if not peak < 1.0:
            return by_sdp(replace(common, status=f"D-scaled gain {peak:.4g} on the grid",
                                  solve_time=time.perf_counter() - t0,
                                  reason=f"not certified: the D-scaled small-gain bound is {peak:.4g} >= 1 "
                                         f"(a box of this width is beyond what the small-gain certificate "
                                         "proves; the vertex certificate is less conservative)"))
    def attempt(x, peak):
        """The candidates for P with the scaling ``x`` (the first that passes is kept)."""
        d = np.exp(x)[blocks]
        Bt = Bu / np.sqrt(d)[None, :]
        Ct = (rad * np.sqrt(d))[:, None] * Fu
        Q = Ct.T @ Ct
        eps = 1e-6 * max(1.0, float(np.linalg.norm(Q, 2)))
        m = Bt.shape[1]

        def recheck(P):
            """``lambda_max`` of the small-gain LMI in the coordinates of ``P = T^T T``, cond(P)."""
            P = 0.5 * (P + P.T)
            T = np.linalg.cholesky(P).T
            Ti = np.linalg.inv(T)
            Ab, Bb, Ci = T @ A @ Ti, T @ Bt, Ct @ Ti
            Om = np.block([[Ab.T @ Ab - np.eye(k) + Ci.T @ Ci, Ab.T @ Bb], [Bb.T @ Ab, Bb.T @ Bb - np.eye(m)]])
            return _max_eig(Om), float(np.linalg.cond(P)), P

        # candidates: the bounded-real Riccati solution, then Lyapunov functions of A with a weight
        # alpha on C^T C (the small-gain route); the first that passes the numpy re-check is kept.
        # Every Lyapunov equation here has A^T: its Schur form is computed once (_Lyapunov)
        lyap: list = []

        def dlyap(q):
            if not lyap:
                lyap.append(_Lyapunov(A.T))
            return lyap[0].solve(q)
        candidates = []
        rels: tuple = (1e-6, 1e-2) if m else (1e-6,)
        if m and k > DARE_MAX_STATES:
            rels = ()
        for rel in rels:
            e_ = rel * max(1.0, float(np.linalg.norm(Q, 2)))
            candidates.append((f"Riccati, eps {rel:g}",
                               lambda e_=e_: _bounded_real(A, Bt, Q + e_ * np.eye(k)) if m else
                               dlyap(Q + e_ * np.eye(k))))
        def iterated(steps: int = 40):
            """The Riccati equation by fixed-point iteration of Lyapunov equations (monotone, from
            the Lyapunov function of A; converges like the squared D-scaled gain)."""
            # the regularisation eps I (P > 0) kept small against the margin 1 - gain^2 of B^T P B < I:
            # eps lambda_max(B^T W B) <= (1 - gain^2) / 10, W = sum_k A^kT A^k (large when A is
            # far from normal: the master's copies, the graph's non-normal part)
            W = dlyap(np.eye(k))
            e_ = 0.1 * max(1.0 - peak ** 2, 1e-6) / max(_max_eig(Bt.T @ W @ Bt), 1e-300)
            Qe = Q + e_ * np.eye(k)
            P = dlyap(Qe)
            for j in range(steps):
                S_ = np.eye(m) - Bt.T @ P @ Bt
                if not np.all(np.linalg.eigvalsh(0.5 * (S_ + S_.T)) > 0):
                    raise ValueError("I - B^T P B is not positive definite")
                G_ = A.T @ P @ Bt
                P = dlyap(Qe + G_ @ np.linalg.solve(S_, G_.T))
                if j % 4 == 3 and recheck(P)[0] <= -1e-9:
                    break
            return P
        if m:
            candidates.append(("Riccati iteration", iterated))
        for alpha in (4.0,):
            candidates.append((f"Lyapunov, alpha {alpha:g}",
                               lambda alpha=alpha: dlyap(alpha * Q + eps * np.eye(k))))
        got, tries = None, []
        for name, make in candidates:
            try:
                worst, cond, P = recheck(make())
            except (np.linalg.LinAlgError, ValueError) as e:
                tries.append(f"{name}: {str(e)[:60]}")
                continue
            tries.append(f"{name}: {worst:.3g}")
            if worst <= -1e-9 and math.isfinite(cond):
                got = (name, worst, cond, P)
                break
        return got, tries

    got, tries = attempt(x, peak)
    if got is None and len(free) and np.any(x != 0):   # the optimised D failed: D = I
        peak0 = _scaled_peak(H, rad, blocks, np.zeros(len(free)))[0]
        if peak0 < 1.0:
            got, more = attempt(np.zeros(len(free)), peak0)
            got = None if got is None else (f"{got[0]} (D = I)",) + got[1:]
            tries += [f"D = I: {t}" for t in more]
    common = replace(common, solve_time=time.perf_counter() - t0,
                     status=f"small-gain: D-scaled gain {peak:.4g} on {n_freq} frequencies, "
                            f"{len(free)} multipliers")
    if got is None:
        return by_sdp(replace(common, reason="not certified: no quadratic function passed the numpy re-check "
                                             f"of the small-gain LMI ({'; '.join(tries)})"))
    name, worst, cond, P = got
    common = replace(common, reduced_margin=worst,
                     status=common.status + f", P by {name}, cond(P) {cond:.3g}")
    Pfull = U @ P @ U.T
    return replace(common, certified=True, reason="certified (small-gain, D-scaled)",
                   P=0.5 * (Pfull + Pfull.T), margin=worst)


# --------------------------------------------------------------------------- the multiplier SDP
#: the small-gain certificate solves its LMI jointly in ``P`` and the multipliers (CLARABEL) when the
#: grid route fails and CLARABEL's estimated time (:data:`bipcons.budget.SDP_S_PER_DIM4` ``sum n^4``)
#: is at most this [s]: the paper (one inequality of 24 and two of 20: about 7 s) and n6 (36 and 30:
#: about 36 s) qualify, N = 12 (72 and 60: about 10 min) and above keep the grid route only
SMALL_GAIN_SDP_SECONDS = 60.0
#: ``I <= X <= SDP_KAPPA I`` in the multiplier SDP's coordinates (the re-check asks the same relative
#: margin as the vertex certificate's): at n6 and 2 ms the pairwise multipliers certify the box
#: [1, 7.57] with 1e4 ([1, 7.4]: relative margin 2.9e-6), with the vertex certificate's 1e3 [1, 7.0]
#: and not [1, 7.6] (there -4.8e-6 with 1e3, 9.4e-7 with 1e4, 8.5e-7 with 1e5: the class's limit)
SDP_KAPPA = 1e4
#: ``multipliers`` of :func:`certify_box_small_gain`; the SDP's classes: 0 the diagonal one, g > 0
#: full-block terms on every set of g channels
MULTIPLIERS = ("auto", "grid", "diagonal", "pairwise", "triples")
_GROUP = {"diagonal": 0, "pairwise": 2, "triples": 3}


def _groups(m: int, group: int) -> list[tuple[int, ...]]:
    return list(itertools.combinations(range(m), min(group, m))) if group else []


def _sdp_cones(k: int, m: int, group: int) -> list[int]:
    """The PSD cones of :func:`_multiplier_sdp`: the LMI, ``I <= X <= kappa I`` and the
    ``g x g`` vertex conditions (``2^g`` per group) of the group multipliers."""
    g = min(group, m)
    return [k + m, k, k] + [g] * (len(_groups(m, group)) * 2 ** g if g > 1 else 0)


def _group_vertices(rad, idx) -> list[np.ndarray]:
    return [np.diag(np.asarray(signs) * rad[list(idx)]) for signs in itertools.product((-1.0, 1.0), repeat=len(idx))]


def _multiplier_value(q, s, r, Dl) -> np.ndarray:
    """``Q + S Delta + Delta S^T + Delta R Delta`` (symmetrised)."""
    Z = q + s @ Dl + Dl @ s.T + Dl @ r @ Dl
    return 0.5 * (Z + Z.T)


def _multiplier_sdp(A, Bu, Fu, rad, *, group: int, kappa: float = SDP_KAPPA):
    """``e+ = A e + Bu w``, ``q = Fu e``, ``w_c = delta_c q_c``, ``|delta_c| <= rad_c`` (every channel
    its own real scalar: channels of one follower share theirs, so this is a relaxation for ranks above
    one): a ``P > 0`` with ``e+^T P e+ < e^T P e`` for every such ``(e, w)`` by the S-procedure, the LMI

        ``[A Bu]^T P [A Bu] - diag(P, 0) + [[Fu^T Q Fu, Fu^T S], [S^T Fu, R]] < 0``

    with a multiplier ``Pi = [[Q, S], [S^T, R]]`` that is positive on the uncertainty,
    ``Q + S Delta + Delta S^T + Delta R Delta >= 0`` for every ``Delta = diag(delta)`` in the box.
    ``group = 0``: the diagonal class ``Q = diag(rad^2 d)``, ``S = 0``, ``R = -diag(d)``, ``d >= 0``
    (the D-scaling of the grid route, here exact for its class); ``group = g >= 1``: ``Pi`` a sum of
    terms each on one set of ``g`` channels (full ``g x g`` blocks ``Q_G, S_G, R_G`` with ``R_G``'s
    diagonal <= 0), each positive at the ``2^g`` vertices of its channels' box: concave in every
    ``delta_c`` on its own, so positive on the whole box, and so is their sum (``C(m, g) 2^g``
    conditions of ``g x g`` instead of ``2^m`` of ``m x m``; g = 2, the pairs, contains the diagonal
    class, and g + 1 contains g).

    Posed in the coordinates where the Lyapunov function of ``A`` is ``I``, with the channels
    balanced; solved by CLARABEL (maximise ``t``: ``I <= X <= kappa I``, the LMI ``<= -t I``); the
    multipliers are then repaired in numpy (``R``'s diagonal clipped to <= 0, every group's vertex
    conditions shifted by their deficit on ``Q_G``), so that positivity holds exactly, and the LMI is
    re-checked in numpy with them in the solver's coordinates (``lambda_max``, the vertex certificate's
    test: ``<= -RECHECK_RTOL kappa`` certifies). Returns ``(P on e or None, (Q, S, R), lambda_max /
    kappa, status, seconds, detail)``."""
    import cvxpy as cp

    from .lmi import _common
    k, m = A.shape[0], Bu.shape[1]
    P0 = scipy.linalg.solve_discrete_lyapunov(A.T, np.eye(k))
    T = np.linalg.cholesky(0.5 * (P0 + P0.T)).T
    Ti = np.linalg.inv(T)
    Fb0, Bb0 = Fu @ Ti, T @ Bu
    # channel balancing: q_c and w_c scaled alike (delta_c unchanged)
    s = np.sqrt(np.maximum(np.linalg.norm(Fb0, axis=1), 1e-300) / np.maximum(np.linalg.norm(Bb0, axis=0), 1e-300))
    Ab, Bb, Fb = T @ A @ Ti, Bb0 * s[None, :], Fb0 / s[:, None]
    groups = _groups(m, group)
    X = cp.Variable((k, k), symmetric=True)
    t = cp.Variable()
    cons = [X >> np.eye(k), X << kappa * np.eye(k)]
    Qx: Any
    Sx: Any
    Rx: Any
    terms: list = []
    if not group:
        d = cp.Variable(m, nonneg=True)
        Qx, Sx, Rx = cp.diag(cp.multiply(rad ** 2, d)), np.zeros((m, m)), -cp.diag(d)
    else:
        Qx, Sx, Rx = 0, 0, 0
        for idx in groups:
            g = len(idx)
            q = cp.Variable((g, g), symmetric=True)
            sm = cp.Variable((g, g))
            rr = cp.Variable((g, g), symmetric=True)
            cons += [cp.diag(rr) <= 0]
            for Dl in _group_vertices(rad, idx):
                Z = q + sm @ Dl + Dl @ sm.T + Dl @ rr @ Dl
                cons.append(0.5 * (Z + Z.T) >> 0 if g > 1 else Z >= 0)
            E = np.zeros((m, g))
            E[list(idx), range(g)] = 1.0
            Qx, Sx, Rx = Qx + E @ q @ E.T, Sx + E @ sm @ E.T, Rx + E @ rr @ E.T
            terms.append((idx, q, sm, rr))
    AB = np.hstack([Ab, Bb])
    E0 = np.hstack([np.eye(k), np.zeros((k, m))])
    Mq = cp.bmat([[Fb.T @ Qx @ Fb, Fb.T @ Sx], [Sx.T @ Fb, Rx]])
    L = AB.T @ X @ AB - E0.T @ X @ E0 + Mq
    cons.append(0.5 * (L + L.T) << -t * np.eye(k + m))
    prob = cp.Problem(cp.Maximize(t), cons)
    status, dt = _common._solve(prob, **_SETTINGS)
    usable, _ = _common._status_ok(status)
    if not usable or X.value is None or t.value is None:
        return None, None, math.nan, status, dt, ""
    if not float(t.value) >= RECHECK_RTOL * kappa:
        return None, None, math.nan, f"{status}, best margin {float(t.value):.3g}", dt, ""
    # the multipliers' values, repaired so that their positivity on the box holds exactly
    if not group:
        dv = np.maximum(np.asarray(d.value, dtype=float), 0.0)
        Q, S_, R = np.diag(rad ** 2 * dv), np.zeros((m, m)), -np.diag(dv)
    else:
        Q, S_, R = np.zeros((m, m)), np.zeros((m, m)), np.zeros((m, m))
        for idx, q, sm, rr in terms:
            g = len(idx)
            qv = np.atleast_2d(np.asarray(q.value, dtype=float))
            sv = np.atleast_2d(np.asarray(sm.value, dtype=float))
            rv = np.atleast_2d(np.asarray(rr.value, dtype=float))
            qv, rv = 0.5 * (qv + qv.T), 0.5 * (rv + rv.T)
            rv[np.diag_indices(g)] = np.minimum(np.diag(rv), 0.0)
            low = min(float(np.linalg.eigvalsh(_multiplier_value(qv, sv, rv, Dl))[0])
                      for Dl in _group_vertices(rad, idx))
            qv = qv + max(0.0, -low) * (1 + 1e-9) * np.eye(g)
            ix = np.ix_(list(idx), list(idx))
            Q[ix] += qv
            S_[ix] += sv
            R[ix] += rv
    # the numpy re-check in the solver's coordinates (||Ab|| ~ 1, I <= X <= kappa I: accurate), as
    # the vertex certificate's: lambda_max <= -RECHECK_RTOL kappa
    Xv = 0.5 * (X.value + X.value.T)
    Lv = AB.T @ Xv @ AB - E0.T @ Xv @ E0 + np.block([[Fb.T @ Q @ Fb, Fb.T @ S_], [S_.T @ Fb, R]])
    red = _max_eig(Lv) / kappa
    # back to the channels of (A, Bu, Fu): q_c = s_c qb_c, w_c = s_c wb_c
    Q, S_, R = Q / np.outer(s, s), S_ / np.outer(s, s), R / np.outer(s, s)
    P = T.T @ Xv @ T
    detail = "diagonal multipliers" if not group else f"full-block multipliers on {len(groups)} groups of {min(group, m)}"
    return P, (Q, S_, R), red, f"{status}, t {float(t.value):.3g}", dt, detail


def _vertex_recheck(step: StepFn, P, lo, hi, a: float, r: float) -> float:
    """``max_v lambda_max((M_v - aI)^T P (M_v - aI) - r^2 P)`` over the ``2^N`` vertex maps, on
    ``range(P)`` in the coordinates where ``P = I`` (< 0: the vertex certificate's inequality holds
    with this P at every vertex)."""
    Ub = _basis(P)
    Li = np.linalg.inv(np.linalg.cholesky(Ub.T @ P @ Ub))
    worst = -math.inf
    for _bits, c in _corners(lo, hi, _free(lo, hi)):
        M = step(c)[0] - a * np.eye(P.shape[0])
        W = Ub.T @ (M.T @ P @ M - r ** 2 * P) @ Ub
        worst = max(worst, _max_eig(Li @ W @ Li.T))
    return worst


def _multiplier_lmi_margin(A, Bu, Fu, P, Q, S_, R) -> float:
    """``lambda_max`` of the S-procedure LMI of :func:`_multiplier_sdp` in numpy, in the
    coordinates where ``P = I`` (congruent), over ``max(1, ||.||)``: < 0 certifies."""
    k = A.shape[0]
    P = 0.5 * (P + P.T)
    T = np.linalg.cholesky(P).T
    Ti = np.linalg.inv(T)
    Ab, Bb, Fb = T @ A @ Ti, T @ Bu, Fu @ Ti
    Om = np.block([[Ab.T @ Ab - np.eye(k) + Fb.T @ Q @ Fb, Ab.T @ Bb + Fb.T @ S_],
                   [Bb.T @ Ab + S_.T @ Fb, Bb.T @ Bb + R]])
    return _max_eig(Om) / max(1.0, float(np.linalg.norm(Om, 2)))


# =========================================================================== the cap
def _outside(step: StepFn, c, gamma: float, beta: float) -> float:
    """``max |lambda - a| / r`` of the step map at the gains ``c`` (>= 1: outside the disk)."""
    M, steps = step(c)
    a, r = disk(gamma ** steps, beta ** steps)
    return float(np.abs(np.linalg.eigvals(M) - a).max()) / r


def _outside_of(ev: np.ndarray, gamma: float, beta: float) -> float:
    """:func:`_outside` from the eigenvalues per base step (a zero eigenvalue included)."""
    a, r = disk(gamma, beta)
    return float(max(np.abs(ev - a).max(), abs(a))) / r


def uniform_limit(step: StepFn, n: int, *, gamma: float = 1.0, beta: float | None = None,
                  c_from: float = 1.0, c_hi: float = 20.0, rtol: float = 1e-4,
                  spectrum: Callable[[np.ndarray], np.ndarray] | None = None) -> float | None:
    """The smallest uniform gain ``c >= c_from`` (up to ``c_hi``; ``n`` followers) at which the
    spectrum leaves the disk ``[-beta, gamma]``, or None. Small gains are slow (``rho`` near 1),
    so the scan starts at ``c_from``, the initial gains; ``gamma = beta = 1`` gives ``c*(h)``
    when that crossing is above ``c_from``. ``spectrum``: as :func:`design_cap`'s."""
    beta = gamma if beta is None else beta
    if spectrum is None:
        f = lambda c: _outside(step, np.full(n, c), gamma, beta)  # noqa: E731
    else:
        f = lambda c: _outside_of(spectrum(np.full(n, c)), gamma, beta)  # noqa: E731
    if f(c_from) >= 1.0:
        return float(c_from)
    lo = float(c_from)
    for c in np.geomspace(c_from, c_hi, 48)[1:]:
        if f(c) >= 1.0:
            hi = float(c)
            while hi - lo > rtol * hi:
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if f(mid) >= 1.0 else (mid, hi)
            return 0.5 * (lo + hi)
        lo = float(c)
    return None


def design_cap(step: StepFn, c0, *, h: float, sigma: float | None = None,
               sigma_alt: float = SIGMA_ALT, decay_fraction: float = 0.5,
               c_star: float | None = None, rtol: float = 1e-3, c_limit: float = 20.0,
               kappa: float = KAPPA, settings: dict | None = None, method: str = "auto",
               spectrum: Callable[[np.ndarray], np.ndarray] | None = None,
               multipliers: str = "auto") -> CapDesign:
    """The largest ``c_max`` such that the box ``c_i in [c_i(0), c_max]`` is certified at the
    step ``h`` for the disk ``[-exp(-sigma_alt h), exp(-sigma h)]``.

    ``sigma`` [1/s] default: ``decay_fraction`` of ``sigma0 = -ln rho(h, c(0)) / h``, the decay
    rate of the loop at the initial gains (its slow consensus modes); ``sigma_alt`` [1/s]: the
    decay asked of the alternating modes (0: none). ``c_star``: the uniform critical gain, for the
    record. Bisection between ``max_i c_i(0)`` and ``c_region``, the uniform gain where the
    spectrum leaves the disk (the vertex ``c_max (1, .., 1)`` is in the box, so
    ``c_max < c_region`` is necessary), to ``rtol``; the first box tried after ``c_i(0)`` is
    ``c_region (1 - rtol)``, where the answer often is.

    ``method``: ``"vertex"`` (:func:`certify_box`'s vertex certificate), ``"small-gain"``
    (:func:`certify_box_small_gain`, any N) or ``"auto"``: the vertex certificate up to
    :data:`MAX_VERTEX_GAINS` followers, the small-gain one beyond. ``spectrum(c)``: the
    eigenvalues of the map at ``c`` per base step, where something cheaper than
    ``eigvals(step(c))`` gives them (:mod:`bipcons.agentmap`); default the latter.
    ``multipliers``: the small-gain certificate's class (:func:`certify_box_small_gain`).
    """
    c0 = np.atleast_1d(np.asarray(c0, dtype=float))
    if method == "auto":
        method = "vertex" if len(c0) <= MAX_VERTEX_GAINS else "small-gain"
    # above MAX_VERTEX_GAINS followers the small-gain certificate's dense work runs on one BLAS
    # thread (budget.blas_threads: measured 3-10 times faster on this shared 2-core machine);
    # smaller networks keep the BLAS as it is, their numbers unchanged
    import contextlib

    from . import budget
    one = method == "small-gain" and len(c0) > MAX_VERTEX_GAINS
    with budget.blas_threads(1) if one else contextlib.nullcontext():
        return _design_cap(step, c0, h=h, sigma=sigma, sigma_alt=sigma_alt, decay_fraction=decay_fraction,
                           c_star=c_star, rtol=rtol, c_limit=c_limit, kappa=kappa, settings=settings,
                           method=method, spectrum=spectrum, multipliers=multipliers)


def _design_cap(step: StepFn, c0, *, h, sigma, sigma_alt, decay_fraction, c_star, rtol, c_limit,
                kappa, settings, method, spectrum, multipliers="auto") -> CapDesign:
    t0 = time.perf_counter()
    if spectrum is None:
        M0, steps = step(c0)
        rho0 = float(np.abs(np.linalg.eigvals(M0)).max()) ** (1.0 / steps)
    else:
        steps = 1
        rho0 = float(np.abs(spectrum(c0)).max())
    sigma0 = -math.log(rho0) / h if rho0 > 0 else math.inf
    if sigma is None:
        sigma = max(decay_fraction * sigma0, 0.0)
    gamma, beta = math.exp(-sigma * h), math.exp(-sigma_alt * h)
    c_reg = uniform_limit(step, len(c0), gamma=gamma, beta=beta, c_from=float(c0.max()),
                          c_hi=c_limit, spectrum=spectrum)
    tried: list = []

    def cert(top):
        res = certify_box(step, c0, np.maximum(c0, top), gamma=gamma, beta=beta, kappa=kappa,
                          h=h, settings=settings, method=method, multipliers=multipliers)
        tried.append((float(top), res.certified, res.reason))
        return res

    def done(c_max, res):
        return CapDesign(h=float(h), c_max=c_max, c_star=c_star, c_region=c_reg,
                         sigma=float(sigma), sigma_alt=float(sigma_alt), sigma0=float(sigma0),
                         gamma=gamma, beta=beta, certificate=res, tried=tried,
                         wall=time.perf_counter() - t0)

    low = float(c0.max())
    best = cert(low)
    if not best.certified:
        return done(None, best)
    high = c_limit if c_reg is None else c_reg * (1 - rtol)
    if high <= low:
        return done(low, best)
    first = cert(high)
    if first.certified:
        return done(float(high), first)
    while high - low > rtol * high:
        mid = 0.5 * (low + high)
        res = cert(mid)
        if res.certified:
            low, best = mid, res
        else:
            high = mid
    return done(float(low), best)
