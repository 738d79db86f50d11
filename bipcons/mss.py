"""Mean-square stability of the co-simulation under lossy, bursty and scheduled links (issue 23).

The same step map as :mod:`bipcons.stability` (the real :class:`~bipcons.orchestrator.execution.
Execution` stepping linear slaves on row-buses, SPEC 9), now with the per-step *delivery* of
each analysed link forced: ``A(theta)`` is the map of one base step when the links with
``theta_e = 1`` deliver the sample of that step and the others hold their last value (the
master's rule for a lost sample). The held value of every analysed entry joins the state
(``"last:<target>"``).

**Structure of A(theta).** Indicators enter the step where the master delivers the link's
entries (:meth:`~bipcons.orchestrator.manipulators.LinkEffects.deliver`). When every analysed
link is delivered in the same call of a step (Jacobi: all agent links; one Gauss-Seidel slave),
``A(theta) = G1 (L0 + sum_e theta_e L_e) G0`` is *affine*: ``A = A0 + sum_e theta_e B_e`` with
``A0`` the all-lost map and ``B_e = A(1_e) - A0``. Otherwise (Gauss-Seidel over several slaves,
loss on the actuation link beside the agent links under Jacobi with feedthrough) a slave later
in the step reads what an earlier one computed from its own delivered inputs: ``A`` is
multi-affine (products of indicators along the step) and the analysis enumerates the ``2^L``
patterns (at most :data:`MAX_PATTERNS`; beyond, it refuses rather than approximate).

**Exact numbers** (per base step; ``q_e = 1 - p_e`` the delivery probability):

* i.i.d. loss: ``rho_ms = rho(E[A kron A])``, applied matrix-free as
  ``P -> Abar P Abar^T + sum_e q_e (1 - q_e) B_e P B_e^T`` (affine) or
  ``P -> sum_theta pi(theta) A_theta P A_theta^T`` (enumerated), with ARPACK on a
  ``LinearOperator`` (at :data:`STEIN_MIN` essential coordinates and more, affine: by the Stein
  resolvent of ``Abar`` and Woodbury in the links' coordinates, :class:`_Stein`, never a Krylov
  method on the clustered top of the operator); ``E||z_k||^2`` decays like ``rho_ms^k``, so the mean-square decay rate is
  ``-ln(rho_ms) / (2 h)`` [1/s]. ``p = 0`` gives ``rho(A)^2``.
* Gilbert-Elliott loss per link (a two-state chain, first the transition, then the loss drawn
  in the new state): the Markov jump linear system over the joint chain state ``s`` (Costa,
  Fragoso, Marques 2005, Thm 3.9): ``X_s' <- E_s'[A (sum_s P(s, s') X_s) A^T]``; MSS iff its
  spectral radius is < 1 (``2^L`` joint states, at most :data:`MAX_CHAIN_STATES`).
* periodic delivery schedules: exact over the hyper-period ``T``:
  ``rho = rho(A(theta_{T-1}) ... A(theta_0))^(1/T)`` (and the second-moment operators composed
  when random links are present too).
* worst case over arbitrary delivery sequences in the support: a bracket of the joint spectral
  radius, ``lower = max rho(product)^(1/len)`` over products (each one a periodic schedule that
  reproduces it), ``upper = min_X max_theta ||A_theta||_X`` with ``X`` from an SDP (CLARABEL;
  common quadratic Lyapunov function) when it is small enough, else from the second-moment
  eigenvector; every upper bound is the norm evaluated in numpy.

* random delays (a pmf per link, the freshest sample wins; with i.i.d. loss of the link's
  samples folded into each sample's arrival law: a lost sample never arrives): the Markov jump
  system over the freshest-sample chain (:func:`_freshest_chain`), modes forced per chain state.

Not modelled here (refused in one line): multi-rate periods together with forced links, a delay
pmf together with Gilbert-Elliott loss or a schedule on its link or with other random links,
quantizers (the sector bound of a logarithmic quantizer is not implemented).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse.linalg as spla

from . import stability as S
from .linkmodels import GilbertElliott, Schedule

__all__ = ["LinkLaws", "PatternMaps", "MeanSquare", "rho_ms", "critical_loss",
           "critical_gain_ms", "worst_case", "WorstCase", "certify_box_ms", "design_cap_ms", "analyse",
           "critical_loss_of", "design_text",
           "MAX_PATTERNS", "MAX_CHAIN_STATES"]

#: most delivery patterns enumerated for a multi-affine step map (2^12)
MAX_PATTERNS = 4096
#: most joint states of the Gilbert-Elliott chains (2^10)
MAX_CHAIN_STATES = 1024
#: the affine structure is re-checked numerically: |A(1) - A0 - sum B_e| <= this * max|A|
AFFINE_RTOL = 1e-9
#: the loss grid scanned for p_star before bisection (rho_ms need not be monotone in p)
P_SCAN = tuple(np.round(np.linspace(0.0, 0.95, 20), 6)) + (0.98, 0.99, 0.995, 0.999)


# =========================================================================== link laws
def _prob(name: str, v) -> float:
    v = float(v)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
    return v


def _transition(b: GilbertElliott) -> np.ndarray:
    """The chain's transition matrix over (good, bad)."""
    return np.array([[1 - b.p_gb, b.p_gb], [b.p_bg, 1 - b.p_bg]])


def _stationary(b: GilbertElliott) -> np.ndarray:
    return np.array([1 - b.stationary_bad, b.stationary_bad])


def _check_burst(name: str, b: GilbertElliott) -> None:
    for k in ("p_gb", "p_bg", "loss_good", "loss_bad"):
        _prob(f"{name}.{k}", getattr(b, k))
    if b.p_gb + b.p_bg <= 0:
        raise ValueError(f"{name}: p_gb + p_bg must be > 0 (a chain that never moves has no stationary law)")


def _check_schedule(name: str, sc: Schedule) -> None:
    if not (isinstance(sc.period, (int, np.integer)) and sc.period >= 1):
        raise ValueError(f"{name}.period must be an integer >= 1, got {sc.period!r}")
    if any(not 0 <= int(d) < sc.period for d in sc.deliver):
        raise ValueError(f"{name}.deliver must lie in [0, {sc.period - 1}], got {list(sc.deliver)}")


@dataclass(frozen=True)
class LinkLaws:
    """What the analysis assumes of each link: i.i.d. ``loss`` (probability per base step),
    Gilbert-Elliott ``bursts`` or a periodic ``schedule``; links not named deliver every sample.
    Links from the leader are dropped: its outputs are exogenous (zero in the linear map)."""

    loss: dict = field(default_factory=dict)
    bursts: dict = field(default_factory=dict)
    schedules: dict = field(default_factory=dict)
    delays: dict = field(default_factory=dict)      # link -> DelayPMF (freshest sample wins)
    #: links whose models the analysis leaves out (quantizers), named in the results
    unmodelled: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "loss", {k: _prob(f"loss of {k}", v) for k, v in dict(self.loss).items()
                                          if not k.startswith("leader")})
        object.__setattr__(self, "bursts", {k: v for k, v in dict(self.bursts).items()
                                            if not k.startswith("leader")})
        object.__setattr__(self, "schedules", {k: v for k, v in dict(self.schedules).items()
                                               if not k.startswith("leader")})
        object.__setattr__(self, "delays", {k: v for k, v in dict(self.delays).items()
                                            if not k.startswith("leader")})
        for k, v in self.delays.items():
            pr = v.probabilities
            if not (np.all(pr >= 0) and abs(float(pr.sum()) - 1.0) <= 1e-9 and np.all(v.support >= 0)):
                raise ValueError(f"delay pmf of {k}: probabilities >= 0 summing to 1 over delays >= 0 expected")
            if k in self.bursts or k in self.schedules:
                raise ValueError(f"link {k}: a delay pmf together with Gilbert-Elliott loss or a schedule "
                                 "is not analysed (i.i.d. loss is)")
        if self.delays and (any(v > 0 for k, v in self.loss.items() if k not in self.delays) or self.bursts
                            or self.schedules):
            raise ValueError("delay pmfs together with other lossy or scheduled links are not analysed "
                             "(i.i.d. loss on a delay pmf's own link is)")
        for k, v in self.bursts.items():
            _check_burst(f"burst of {k}", v)
        for k, v in self.schedules.items():
            _check_schedule(f"schedule of {k}", v)
        seen: dict = {}
        for kind in ("loss", "bursts", "schedules", "delays"):
            for k in getattr(self, kind):
                if k in seen and {seen[k], kind} != {"loss", "delays"}:
                    raise ValueError(f"link {k}: given both {seen[k]} and {kind}")
                seen[k] = kind

    @property
    def links(self) -> tuple:
        """The analysed links (sorted): those whose delivery is not always 'every sample'."""
        return tuple(sorted({k for k, v in self.loss.items() if v > 0} | set(self.bursts)
                            | set(self.schedules) | set(self.delays)))

    @property
    def empty(self) -> bool:
        return not self.links

    @classmethod
    def of(cls, scenario, *, loss: float | None = None, burst: GilbertElliott | None = None,
           schedule: Schedule | None = None, links=None) -> "LinkLaws":
        """The scenario's link models (``[communication]``: i.i.d. ``loss``, Gilbert-Elliott
        ``burst``, ``schedule`` per link); ``loss``/``burst``/``schedule`` override them on
        ``links`` (default: every agent link, as ``bipcons run --loss`` does). Quantizers are
        left out (named in :attr:`unmodelled`: the sector bound is not implemented)."""
        from .orchestrator.network import link_names
        comm = scenario.communication
        names = link_names(scenario.graph, scenario.gains.leader_observer)
        iid, bursts, scheds, pmfs = {}, {}, {}, {}
        skipped: list = []
        for n, a in names.items():
            lk = comm.link(n, agent=a)
            if getattr(lk, "quantizer", None) is not None and not n.startswith("leader"):
                skipped.append(n)
            if getattr(lk, "delay_pmf", None) is not None:
                pmfs[n] = lk.delay_pmf
            if getattr(lk, "burst", None) is not None:
                bursts[n] = lk.burst
            elif lk.loss:
                iid[n] = lk.loss
            if getattr(lk, "schedule", None) is not None:
                scheds[n] = lk.schedule
        over = links if links is not None else [n for n, a in names.items() if a]
        for n in over:
            if loss is not None or burst is not None:
                iid.pop(n, None)
                bursts.pop(n, None)
            if loss is not None:
                iid[n] = float(loss)
            if burst is not None:
                bursts[n] = burst
            if schedule is not None:
                scheds[n] = schedule
        both = (set(iid) | set(bursts)) & set(scheds)
        if both - {n for n in both if n.startswith("leader")}:
            raise ValueError(f"link {sorted(both)[0]}: a loss model together with a schedule is not analysed")
        return cls(loss={n: p for n, p in iid.items() if p > 0}, bursts=bursts, schedules=scheds,
                   delays=pmfs, unmodelled=tuple(skipped))

    def replace_loss(self, p: float, links) -> "LinkLaws":
        """These laws with i.i.d. loss ``p`` on ``links``."""
        return dataclasses.replace(self, loss={**self.loss, **{n: float(p) for n in links}})

    def to_dict(self) -> dict:
        return {"unmodelled": list(self.unmodelled),
                "delays": {k: v.to_dict() for k, v in self.delays.items()}, "loss": dict(self.loss),
                "bursts": {k: v.to_dict() for k, v in self.bursts.items()},
                "schedules": {k: v.to_dict() for k, v in self.schedules.items()}}


# =========================================================================== the maps
def _bits(L: int) -> np.ndarray:
    """Every delivery pattern of L links, ``(2^L, L)`` booleans (pattern j: bit e of j)."""
    j = np.arange(2 ** L)
    return ((j[:, None] >> np.arange(L)[None, :]) & 1).astype(bool)


@dataclass
class PatternMaps:
    """The step maps of one ``(h, c)`` under every delivery pattern of ``links``.

    ``affine``: ``A(theta) = A0 + sum_e theta_e B_e``; ``B_e = C_e R_e`` is given by its
    factors (``C`` ``(n, W)``, ``R`` ``(W, n)``, ``cols[e]`` the columns of link ``e``: one per
    entry of the link, so ``rank B_e <=`` its width) or stacked dense (``B``, ``(L, n, n)``);
    else ``maps[j]`` is ``A`` at pattern ``bits[j]`` (every pattern enumerated). ``stages``: how
    many deliver calls of a step carry analysed links (1: affine by construction). ``V``
    (orthonormal columns) spans the essential coordinates of the whole family
    (:func:`bipcons.certificate._reduce`: the sum of the maps' ranges, then the rows read
    there); the second moments are computed on ``V^T A V``, which has the same nonzero spectrum
    of ``E[A kron A]``."""

    links: tuple
    A0: np.ndarray
    B: np.ndarray | None
    affine: bool
    stages: int
    maps: np.ndarray | None = None
    affine_error: float = 0.0
    names: list = field(default_factory=list)
    V: np.ndarray | None = None
    C: np.ndarray | None = None
    R: np.ndarray | None = None
    cols: tuple = ()

    def __post_init__(self):
        from .certificate import _basis
        factored = self.B is None
        if factored and (self.C is None or self.R is None):
            raise ValueError("PatternMaps: give B or its factors C and R")
        if self.V is None:
            if self.B is None:   # range(A(theta)) in range(A0) + range(C); rows read: A0's and R's
                assert self.C is not None and self.R is not None
                U = _basis(np.hstack([self.A0, self.C]))
                Y = _basis(np.hstack([(U.T @ self.A0 @ U).T, (self.R @ U).T]))
            else:
                fam = [self.A0] + ([self.A0 + Be for Be in self.B] if self.maps is None else list(self.maps))
                U = _basis(np.hstack(fam))
                Y = _basis(np.hstack([(U.T @ M @ U).T for M in fam]))
            self.V = U @ Y
        V = self.V
        self.rA0 = V.T @ self.A0 @ V
        self._rB: np.ndarray | None = None
        if self.B is None:
            assert self.C is not None and self.R is not None
            VC, RV = V.T @ self.C, self.R @ V
            self.rF = [(VC[:, c], RV[c]) for c in self.cols]     # reduced B_e = F G
            self._rCR = (VC, RV)
        else:
            self._rB = np.stack([V.T @ Be @ V for Be in self.B]) if len(self.B) else \
                np.zeros((0,) + self.rA0.shape)
        self.rmaps = None if self.maps is None else np.stack([V.T @ M @ V for M in self.maps])

    @property
    def n(self) -> int:
        """States of the full map."""
        return self.A0.shape[0]

    @property
    def dim(self) -> int:
        """Essential coordinates (where the second moments are computed)."""
        return self.rA0.shape[0]

    @property
    def Bs(self) -> np.ndarray:
        """``B_e`` stacked dense ``(L, n, n)`` (formed from the factors on first use: small cases,
        the worst case and the certificate enumerate patterns)."""
        if self.B is None:
            assert self.C is not None and self.R is not None
            from . import budget
            budget.guard(2.0 * len(self.cols) * self.n * self.n * 8, what="the mean-square analysis' "
                         "dense pattern maps", size=f"{len(self.cols):,} step maps of {self.n:,} x {self.n:,}",
                         advice="fewer lossy links or fewer followers (rho_ms itself needs only the factors)")
            self.B = np.stack([self.C[:, c] @ self.R[c] for c in self.cols]) if self.cols else \
                np.zeros((0,) + self.A0.shape)
        return self.B

    @property
    def rB(self) -> np.ndarray:
        """``V^T B_e V`` stacked ``(L, dim, dim)``."""
        if self._rB is None:
            self._rB = np.stack([F @ G for F, G in self.rF]) if self.rF else np.zeros((0,) + self.rA0.shape)
        return self._rB

    def at(self, delivered) -> np.ndarray:
        """``A`` (full) at one pattern (booleans per link)."""
        d = np.asarray(delivered, dtype=bool)
        if self.maps is not None:
            return self.maps[int(np.sum(d.astype(np.int64) << np.arange(len(d))))]
        if self.B is None:
            assert self.C is not None and self.R is not None
            on = [c for c, x in zip(self.cols, d) if x]
            c = np.concatenate(on) if on else np.zeros(0, dtype=np.intp)
            return self.A0 + self.C[:, c] @ self.R[c]
        return self.A0 + np.tensordot(d.astype(float), self.B, axes=1)

    def all_maps(self, *, reduced: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(bits, maps)``: every pattern and its map (full, or on the essential coordinates)."""
        bits = _bits(len(self.links))
        if self.maps is not None:
            assert self.rmaps is not None
            return bits, (self.rmaps if reduced else self.maps)
        A0, B = (self.rA0, self.rB) if reduced else (self.A0, self.Bs)
        return bits, A0[None] + np.tensordot(bits.astype(float), B, axes=1)

    # ------------------------------------------------------------ second moments
    def mean(self, q: np.ndarray, *, reduced: bool = True) -> np.ndarray:
        """``Abar = E[A] = A0 + sum_e q_e B_e`` (affine maps)."""
        q = np.asarray(q, dtype=float)
        if self.B is None:
            assert self.C is not None and self.R is not None
            w = np.zeros(self.C.shape[1])
            for qe, c in zip(q, self.cols):
                w[c] = qe
            if reduced:         # one product over the stacked factors (not one per link: 115 at N = 50)
                VC, RV = self._rCR
                return self.rA0 + (VC * w) @ RV
            return self.A0 + (self.C * w) @ self.R
        return (self.rA0 if reduced else self.A0) + np.tensordot(q, self.rB if reduced else self.B, axes=1)

    def terms(self, q: np.ndarray, *, reduced: bool = True) -> list:
        """``[(q_e (1 - q_e), F_e, G_e), ...]`` with ``B_e = F_e G_e^T`` (low rank: a link's
        ``B_e`` has rank at most its width) over the links with ``0 < q_e < 1``."""
        q = np.asarray(q, dtype=float)
        w = q * (1.0 - q)
        if self.B is None:
            if reduced:
                return [(float(w[e]), F, G.T) for e, (F, G) in enumerate(self.rF) if w[e] > 0]
            assert self.C is not None and self.R is not None
            return [(float(w[e]), self.C[:, c], self.R[c].T) for e, c in enumerate(self.cols) if w[e] > 0]
        B = self.rB if reduced else self.B
        return [(float(w[e]), *_lowrank(B[e])) for e in range(len(q)) if w[e] > 0]

    def operator(self, q: np.ndarray, *, reduced: bool = True):
        """``P -> E[A P A^T]`` for independent deliveries with probabilities ``q`` (per link),
        on the essential coordinates (``reduced``) or the full state."""
        q = np.asarray(q, dtype=float)
        maps = self.rmaps if reduced else self.maps
        if maps is None:
            live = self.terms(q, reduced=reduced)
            mean: list = []       # Abar, formed at the first application (the Stein route may not apply it)

            def apply(P):
                if not mean:
                    mean.append(self.mean(q, reduced=reduced))
                Abar = mean[0]
                out = Abar @ P @ Abar.T
                for we, F, G in live:
                    out += we * (F @ (G.T @ P @ G) @ F.T)
                return out
            return apply
        Ms, ws = self._weighted(q, maps)

        def apply_enum(P):
            AP = np.matmul(Ms, P)
            return np.einsum("k,kij,klj->il", ws, AP, Ms, optimize=True)
        return apply_enum

    @staticmethod
    def _weighted(q, maps):
        bits = _bits(len(q))
        pi = np.prod(np.where(bits, q, 1.0 - q), axis=1)
        keep = pi > 0
        return maps[keep], pi[keep]

    def kron(self, q: np.ndarray) -> np.ndarray:
        """``E[A kron A]`` on the essential coordinates, formed (small cases and tests)."""
        q = np.asarray(q, dtype=float)
        if self.rmaps is None:
            Abar = self.rA0 + np.tensordot(q, self.rB, axes=1)
            K = np.kron(Abar, Abar)
            for e in range(len(q)):
                K += q[e] * (1 - q[e]) * np.kron(self.rB[e], self.rB[e])
            return K
        Ms, ws = self._weighted(q, self.rmaps)
        return np.sum([w * np.kron(M, M) for w, M in zip(ws, Ms)], axis=0)


def _lowrank(B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``B = F G^T`` with the rank of ``B`` (``B_e`` touches the receiver's cells only)."""
    U, s, Vt = np.linalg.svd(B)
    r = int(np.sum(s > 1e-14 * max(float(s[0]) if s.size else 0.0, 1e-300)))
    return U[:, :r] * s[:r], Vt[:r].T


#: below this many unknowns (blocks x n (n + 1) / 2) the second-moment operator is formed and
#: its eigenvalues computed densely; above, ARPACK on the matrix-free operator
DENSE_MAX = 1200


def _unvech(v: np.ndarray, blocks: int, n: int, iu) -> np.ndarray:
    """``blocks`` symmetric ``n x n`` matrices from their upper triangles ``iu`` packed in ``v``
    (the iterative solvers' vectors)."""
    X = np.zeros((blocks, n, n))
    X[:, iu[0], iu[1]] = v.reshape(blocks, len(iu[0]))
    X = X + np.swapaxes(X, 1, 2)
    X[:, np.arange(n), np.arange(n)] *= 0.5
    return X


def _radius(apply, n: int, *, blocks: int = 1, dense=None) -> float:
    """Spectral radius of a positive linear map on ``blocks`` stacked symmetric ``n x n``
    matrices (``P -> sum A P A^T`` maps the PSD cone into itself; its radius is an eigenvalue
    with a PSD eigenvector (Krein-Rutman), so the symmetric matrices suffice: ``n (n + 1) / 2``
    unknowns per block). ``dense``: a callable forming the matrix on ``vec``, used when small."""
    iu = np.tril_indices(n)
    m = len(iu[0])
    dim = blocks * m
    if dim == 0:
        return 0.0
    if dense is not None and dim <= DENSE_MAX and blocks == 1:
        Ks, _ = _vech(dense(), n)
        return float(np.abs(np.linalg.eigvals(Ks)).max())

    def unpack(v):
        return _unvech(v, blocks, n, iu)

    def mv(v):
        v = np.asarray(v)
        if np.iscomplexobj(v):
            return mv(v.real) + 1j * mv(v.imag)
        X = unpack(v)
        Y = np.asarray(apply(X if blocks > 1 else X[0])).reshape(blocks, n, n)
        return Y[:, iu[0], iu[1]].reshape(-1)
    op = spla.LinearOperator((dim, dim), matvec=mv, dtype=float)
    k = min(6, dim - 2)
    v0 = np.tile(np.eye(n)[iu], blocks)
    try:
        ev = spla.eigs(op, k=k, which="LM", tol=1e-9, ncv=min(dim - 1, 64), maxiter=50 * dim, v0=v0,
                       return_eigenvectors=False)
        top = float(np.abs(ev).max())
    except spla.ArpackNoConvergence as e:
        top = float(np.abs(e.eigenvalues).max()) if len(e.eigenvalues) else math.nan
    # Collatz-Wielandt on the PSD cone from a power iterate X > 0: lo X <= L(X) <= up X gives
    # lo <= rho <= up; a clustered top of the spectrum (many near-equal local modes) is where
    # Krylov methods converge slowly, so the radius is never reported outside this bracket
    lo, up = _cw_bracket(lambda X: np.asarray(apply(X if blocks > 1 else X[0])).reshape(blocks, n, n),
                         n, blocks)
    if not (lo <= top <= up):
        top = min(max(top, lo), up) if math.isfinite(top) else 0.5 * (lo + up)
    return top


#: at and above this many essential coordinates the i.i.d. affine case goes by :class:`_Stein`
#: (the resolvent of ``P -> Abar P Abar^T`` and the low-rank rest) instead of ARPACK, in
#: :meth:`MeanSquare.rho_ms` and :meth:`MeanSquare.unstable` (below, the routes of before)
STEIN_MIN = 100
#: relative tolerance of :meth:`_Stein.radius` (a bracket of this width holds rho_ms)
STEIN_RTOL = 1e-10
#: largest residual of :meth:`_Stein.solve` taken as accurate (relative to |L| |P|; about 1e-16
#: measured 1e-4 and more above rho(Abar)^2, growing like 1e-16 / (mu / rho(Abar)^2 - 1) below)
STEIN_RESIDUAL = 1e-9


#: the diagonal blocks at most this size are solved by LAPACK ``dtrsyl`` in :func:`_lyap_tri`
#: (above, the recursion's BLAS-3 updates; 48: the fastest of 16 to 128 measured at 480 coordinates)
LYAP_BASE = 48


def _cut(T: np.ndarray, k: int) -> int:
    """``k``, or ``k + 1`` when ``k`` would split a 2x2 block of the quasi-triangular ``T``."""
    return k + 1 if 0 < k < T.shape[0] and T[k, k - 1] != 0.0 else k


def _trsyl(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``X`` with ``A X + X B^T = C`` (``A``, ``B`` upper quasi-triangular; LAPACK ``dtrsyl``)."""
    X, scale, info = scipy.linalg.lapack.dtrsyl(A, B, C, trana="N", tranb="T", isgn=1)
    if info < 0:
        raise RuntimeError(f"dtrsyl: argument {-info} illegal")
    return X / scale


def _cayley(T: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Mi, B)`` for ``mu X - T X T^T = C`` with ``T`` upper quasi-triangular (a real Schur
    form): with ``A = T / sqrt(mu)``, ``Mi = (A - I)^-1`` and ``B = Mi (A + I)`` (the Cayley
    transform, quasi-triangular as ``T``), the equation is the Lyapunov equation ``B X + X B^T =
    -2 Mi C Mi^T / mu``. ``B`` keeps ``T``'s 2x2-block structure exactly: a roundoff entry below
    a 1x1 block would make dtrsyl and the splits of :func:`_lyap_tri` read a block that is not
    there (none measured on n50)."""
    n = T.shape[0]
    A = T / math.sqrt(mu)
    Mi = np.triu(np.linalg.inv(A - np.eye(n)), -1)
    B = np.triu(Mi @ (A + np.eye(n)), -1)
    sub = np.flatnonzero(np.diag(T, -1) == 0.0)
    B[sub + 1, sub] = 0.0
    return Mi, np.asfortranarray(B)


def _sylv_tri(A: np.ndarray, B: np.ndarray, C: np.ndarray, base: int) -> np.ndarray:
    """``X`` with ``A X + X B^T = C``, recursively (Jonsson and Kagstrom's recursive blocking):
    the larger of ``A``, ``B`` split at a block boundary, the two halves solved in turn with the
    first one's contribution (a matrix product) moved to the right-hand side."""
    m, n = C.shape
    k = _cut(A, m // 2) if m >= n else _cut(B, n // 2)
    if (m <= base and n <= base) or k >= max(m, n):     # small, or one 2x2 block
        return _trsyl(A, B, C)
    if m >= n:
        X2 = _sylv_tri(A[k:, k:], B, C[k:], base)
        X1 = _sylv_tri(A[:k, :k], B, C[:k] - A[:k, k:] @ X2, base)
        return np.vstack([X1, X2])
    X2 = _sylv_tri(A, B[k:, k:], C[:, k:], base)
    X1 = _sylv_tri(A, B[:k, :k], C[:, :k] - X2 @ B[:k, k:].T, base)
    return np.hstack([X1, X2])


def _lyap_tri(B: np.ndarray, C: np.ndarray, base: int | None = None) -> np.ndarray:
    """``X`` (symmetric) with ``B X + X B^T = C`` for ``C`` symmetric and ``B`` upper
    quasi-triangular: ``B = [[B11, B12], [0, B22]]`` split at a block boundary gives
    ``B22 X22 + X22 B22^T = C22``, then ``B11 X12 + X12 B22^T = C12 - B12 X22`` (Sylvester,
    :func:`_sylv_tri`), then ``B11 X11 + X11 B11^T = C11 - B12 X12^T - X12 B12^T``: the work of
    ``dtrsyl`` on the whole (one dot product per entry) becomes matrix products (9 times faster
    at 480 coordinates, measured), and the symmetry halves it. ``base``: :data:`LYAP_BASE`."""
    base = LYAP_BASE if base is None else base
    n = C.shape[0]
    k = _cut(B, n // 2)
    if n <= base or k >= n:
        X = _trsyl(B, B, C)
        return 0.5 * (X + X.T)
    B11, B12 = B[:k, :k], B[:k, k:]
    X22 = _lyap_tri(B[k:, k:], C[k:, k:], base)
    X12 = _sylv_tri(B11, B[k:, k:], C[:k, k:] - B12 @ X22, base)
    T = B12 @ X12.T
    X11 = _lyap_tri(B11, C[:k, :k] - T - T.T, base)
    return np.block([[X11, X12], [X12.T, X22]])


class _Stein:
    """``L = S + T`` on the symmetric ``n x n`` matrices, for an affine family with independent
    deliveries: ``S(P) = Abar P Abar^T`` and ``T(P) = sum_e w_e F_e (G_e^T P G_e) F_e^T`` (``terms``:
    ``(w_e, F_e, G_e)``, ``B_e = F_e G_e^T`` of width ``k_e``), both completely positive.

    ``T = U W`` has rank ``m = sum_e k_e (k_e + 1) / 2``: ``W(P) = (G_e^T P G_e)_e`` (symmetric
    ``k_e x k_e`` blocks), ``U(Z) = sum_e w_e F_e Z_e F_e^T``. For ``mu > rho(S) = rho(Abar)^2``
    the resolvent ``R_mu = (mu - S)^{-1} = sum_k S^k / mu^(k+1)`` is positive, and (Damm 2004,
    Thm 3.2.10, resolvent-positive operators) ``rho(L) < mu`` iff ``mu P - L(P) = I`` has a
    positive definite solution iff ``rho(M(mu)) < 1`` with ``M(mu) = W R_mu U`` (``m x m``); and
    ``rho(L) >= rho(S)`` (``L >= S``). So ``rho(L)`` never needs a Krylov method on ``L``, whose
    top is a cluster of near-equal products of ``Abar``'s local modes:

    * ``R_mu`` is Bartels-Stewart on one real Schur form ``Abar = Q A Q^T``: ``mu X - A X A^T =
      C`` is, by the Cayley transform ``B = (A' - I)^-1 (A' + I)`` of ``A' = A / sqrt(mu)``, the
      Lyapunov equation ``B X + X B^T = -2 (A' - I)^-1 (C / mu) (A' - I)^-T`` with ``B``
      quasi-triangular (:func:`_lyap_tri`: recursive blocks, LAPACK ``dtrsyl`` on the
      diagonal ones), ``O(n^3)`` per solve, mostly matrix products;
    * ``mu P - L(P) = I`` by Woodbury: ``P = R_mu(I + U z)`` with ``(I - M(mu)) z = W R_mu(I)``,
      solved by GMRES in the ``m`` coordinates (one solve per iteration; ``M``'s spectrum is a
      cluster of the links' similar local loops, so few iterations), or ``M`` formed when GMRES
      stalls; the solution is re-checked against ``L`` itself (:meth:`solve`).

    ``solves`` counts the Stein solves (for the benchmark)."""

    def __init__(self, Abar: np.ndarray, terms: list, apply=None):
        self.n = n = Abar.shape[0]
        self.A, self.Q = scipy.linalg.schur(Abar, output="real")
        ev = _quasi_eigs(self.A)
        self.rho_S = float(np.abs(ev).max()) ** 2 if n else 0.0
        live = [(float(we), F, G) for we, F, G in terms if we > 0]
        widths = [F.shape[1] for _, F, _ in live]
        self.basis = [(e, a, b) for e, k in enumerate(widths) for a in range(k) for b in range(a, k)]
        self.m = len(self.basis)
        off = np.cumsum([0] + widths)
        # U and W through the stacked factors: z -> block-diagonal Z (W x W), rows/cols of each entry
        self._ia = np.array([off[e] + a for e, a, _ in self.basis], dtype=np.intp)
        self._ib = np.array([off[e] + b for e, _, b in self.basis], dtype=np.intp)
        self._w = np.array([live[e][0] for e, _, _ in self.basis])
        self._F = self.Q.T @ np.hstack([F for _, F, _ in live]) if live else np.zeros((n, 0))
        self._G = self.Q.T @ np.hstack([G for _, _, G in live]) if live else np.zeros((n, 0))
        self._Gia = self._G[:, self._ia]
        self.apply = apply          # L on the original coordinates (the a-posteriori check)
        #: the last decision of :meth:`below` is clear of its error (the smallest eigenvalue of
        #: ``Z`` more than 100 times GMRES's tolerance from 0, relative to ``|Z|``)
        self.sure = True
        #: :meth:`radius` holds to this relative tolerance (``rtol``, or the first of 1e-8, 1e-6
        #: right above ``rho(S)`` where the decision was clear)
        self.delta = math.nan
        self.scale = float(np.sum(Abar * Abar)) + sum(we * float(np.sum(F * F)) * float(np.sum(G * G))
                                                      for we, F, G in live)
        self.solves = 0
        self.gmres_its: list = []
        self._mu: float | None = None
        self._pre: tuple | None = None       # LU of I - M(mu0), the last M formed (_links_solve)

    # ------------------------------------------------------------ the pieces
    def _at(self, mu: float) -> None:
        if self._mu == mu:
            return
        Mi, self._B = _cayley(self.A, mu)
        self._Mi = Mi
        self._Phi = Mi @ self._F
        self._MM = Mi @ Mi.T
        self._mu = mu

    def _resolve(self, mu: float, rhs: np.ndarray) -> np.ndarray:
        """``X`` with ``mu X - A X A^T = C`` given ``rhs = -2 Mi C Mi^T / mu`` (Schur coordinates)."""
        self.solves += 1
        return _lyap_tri(self._B, rhs)

    def _R_of(self, mu: float, z: np.ndarray | None, eye: bool) -> np.ndarray:
        """``R_mu(eye * I + U z)`` (Schur coordinates)."""
        self._at(mu)
        rhs = self._MM.copy() if eye else np.zeros((self.n, self.n))
        if z is not None and self.m:
            W = self._F.shape[1]
            Zb = np.zeros((W, W))
            Zb[self._ia, self._ib] = z * self._w
            Zb[self._ib, self._ia] = z * self._w
            rhs += (self._Phi @ Zb) @ self._Phi.T
        return self._resolve(mu, (-2.0 / mu) * rhs)

    def _W(self, X: np.ndarray) -> np.ndarray:
        """The entries ``(G^T X G)[ia, ib]`` (the links' blocks only: one product, not two)."""
        return np.einsum("ir,ir->r", self._Gia, (X @ self._G)[:, self._ib])

    def M(self, mu: float) -> np.ndarray:
        """``M(mu) = W R_mu U`` formed (``m`` solves): column ``r`` is ``W R_mu`` of ``U e_r =
        w_r (F_a F_b^T + F_b F_a^T)`` (``w_r F_a F_a^T`` when ``a = b``), whose right-hand side
        is that rank-2 product (not the product with the block-diagonal ``Z`` of :meth:`_R_of`)."""
        if not self.m:
            return np.zeros((0, 0))
        self._at(mu)
        out = np.empty((self.m, self.m))
        for r, (a, b) in enumerate(zip(self._ia, self._ib)):
            rhs = np.outer(self._Phi[:, a], ((-2.0 / mu) * self._w[r]) * self._Phi[:, b])
            if a != b:
                rhs += rhs.T
            out[:, r] = self._W(self._resolve(mu, rhs))
        return out

    def _links_solve(self, mu: float, b: np.ndarray, tol: float, maxiter: int) -> tuple[np.ndarray, int]:
        """``(z, info)``: ``z`` with ``(I - M(mu)) z = b``. GMRES to ``tol`` (one unrestarted cycle
        of at most ``min(m, maxiter)`` iterations), right-preconditioned by ``(I - M(mu0))^-1``
        when ``M`` was formed before at ``mu0`` (the neighbouring decision of :meth:`radius`: ``M``
        varies slowly with ``mu`` and the preconditioned operator is the identity plus a small
        part, so a few solves replace the ``m`` of forming ``M`` again; the residual GMRES
        measures is the original one); ``info`` nonzero when GMRES did not get there. Then the
        preconditioned iterate is kept if its true residual is at most 10 times the resolvent's
        own error, ``1e-15 rho(S) / (mu - rho(S)) |z|`` (close to ``rho(L)``, where ``I - M`` is
        nearly singular and ``|z|`` large, no solve gets below that floor; ``M`` formed has a
        residual of 0.2 times it, GMRES 0.5 to 2.5 times, measured on n50 at loss 0.9, the two
        solutions' decisions the same), else ``M(mu)`` is formed, solved by LU and kept as the
        next preconditioner."""
        its = [0]

        def mv(v):
            its[0] += 1
            return v - self._W(self._R_of(mu, v, False))
        pre = self._pre
        op = spla.LinearOperator((self.m, self.m), dtype=float, matvec=mv if pre is None else
                                 (lambda v: mv(scipy.linalg.lu_solve(pre, v))))
        y, info = spla.gmres(op, b, rtol=tol, atol=0.0, restart=min(self.m, maxiter), maxiter=1)
        self.gmres_its.append(its[0])
        if info == 0:
            return (y if pre is None else scipy.linalg.lu_solve(pre, y)), 0
        if pre is not None and mu > self.rho_S:
            z = scipy.linalg.lu_solve(pre, y)
            floor = 10.0 * 1e-15 * self.rho_S / (mu - self.rho_S) * float(np.linalg.norm(z))
            if float(np.linalg.norm(b - mv(z))) <= floor:
                return z, info
        self._pre = scipy.linalg.lu_factor(np.eye(self.m) - self.M(mu))
        return scipy.linalg.lu_solve(self._pre, b), info

    # ------------------------------------------------------------ mu P - L(P) = I
    def solve(self, mu: float, *, maxiter: int = 200) -> tuple[np.ndarray, float]:
        """``(P, residual)``: ``P`` with ``mu P - L(P) = I`` (original coordinates; Woodbury, GMRES
        in the ``m`` coordinates to 1e-10, ``M`` formed when GMRES does not get there) and its
        residual ``|mu P - L(P) - I|_max / (|L| |P|_max)`` re-checked with ``apply`` (``L``
        itself; ``|L| = |Abar|_F^2 + sum_e w_e |F_e|_F^2 |G_e|_F^2``): about 1e-16 when the
        solve is accurate, larger only when ``mu`` is within ~1e-8 of ``rho(S)`` (the
        resolvent's conditioning); nan without ``apply``."""
        b = self._W(self._R_of(mu, None, True))
        z = np.zeros(0)
        if self.m:
            z, _ = self._links_solve(mu, b, 1e-10, maxiter)
        Pt = self._R_of(mu, z if self.m else None, True)
        P = self.Q @ Pt @ self.Q.T
        P = 0.5 * (P + P.T)
        res = math.nan
        if self.apply is not None:
            res = float(np.abs(mu * P - self.apply(P) - np.eye(self.n)).max()) / \
                (self.scale * max(float(np.abs(P).max()), 1e-300))
        return P, res

    def upper(self, mu: float) -> float:
        """A Collatz-Wielandt upper bound of ``rho(L)`` that does not trust this class: ``P`` from
        :meth:`solve` at ``mu`` (however accurate), then ``beta = lambda_max(P^-1/2 L(P) P^-1/2)``
        with ``L`` applied by ``apply`` (the operator of :meth:`PatternMaps.operator`) in numpy:
        ``L(P) <= beta P`` with ``P > 0`` gives ``rho(L) <= beta`` (the PSD cone). ``inf`` when
        that ``P`` is not positive definite."""
        if self.apply is None:
            raise ValueError("upper needs the operator (apply)")
        P, _ = self.solve(mu)
        got = _cw_range(P, self.apply(P))
        return math.inf if got is None else got[1]

    def below(self, mu: float, *, maxiter: int = 200) -> tuple[bool, float]:
        """``(rho(L) < mu, g)``, decided in the links' ``m`` coordinates: ``rho(L) < mu`` iff
        ``rho(S) < mu`` and ``rho(M(mu)) < 1``, and (``M`` positive on the block-diagonal PSD
        matrices, ``e`` = the identity blocks, inside that cone) ``rho(M) < 1`` iff the solution
        of ``(I - M) z = e`` is block positive definite (``z = sum_k M^k e``; conversely
        ``M z = z - e <= (1 - t) z`` bounds ``rho(M)`` by Collatz-Wielandt). GMRES to 1e-10
        (to ``1e-13 rho(S) / (mu - rho(S))`` close above ``rho(S)``, at most 1e-3; ``M``
        formed when one GMRES cycle of ``min(m, maxiter)`` iterations does not get there: a
        cluster of ``M``'s eigenvalues near 1, close to the critical loss). ``g = 1 / sum_e tr Z_e`` crosses 0
        linearly at ``rho(L)`` (the pole of ``(I - M(mu))^-1``), positive above. Unlike ``mu P - L(P) = I``
        (:meth:`solve`), whose solution carries ``1 / (mu - rho(S))`` along the top of ``S``,
        ``z`` stays of the size of ``M``'s when the links do not see that top, so the decision
        holds right above ``rho(S)``."""
        if not self.rho_S < mu:
            return False, math.nan
        if not self.m:
            return True, math.nan
        e = (self._ia == self._ib).astype(float)
        # the resolvent is accurate to about 1e-15 rho(S) / (mu - rho(S)) (GMRES's true residual
        # measured on n50: 8.7e-6, 5.8e-8, 1.2e-9 at 1e-10, 1e-8, 1e-6 above rho(S)): no further
        tol = min(1e-3, max(1e-10, 1e-13 * self.rho_S / (mu - self.rho_S)))
        z, info = self._links_solve(mu, e, tol, maxiter)
        W = self._F.shape[1]
        Zb = np.zeros((W, W))
        Zb[self._ia, self._ib] = z
        Zb[self._ib, self._ia] = z
        tr = float(np.trace(Zb))
        low = float(np.linalg.eigvalsh(Zb)[0])
        self.sure = abs(low) > 100.0 * (tol if info == 0 else 1e-10) * float(np.abs(Zb).max())
        return bool(low > 0), (1.0 / tr if tr else math.nan)

    def radius(self, rtol: float = STEIN_RTOL) -> float:
        """``rho(L)`` to ``rtol``: ``rho(S)`` when ``rho(L) < rho(S) (1 + rtol)`` (the links do not
        lift the top of ``S``; ``1 + 1e-8`` or ``1 + 1e-6`` when the decision right above
        ``rho(S)`` is not clear of the resolvent's error there: :attr:`delta`), else the largest
        ``mu`` where :meth:`below` stops holding: a bracket ``[lo, hi]`` of decisions, shrunk by
        regula falsi (Illinois) on ``g(mu)``, which crosses 0 linearly at ``rho(L)`` (positive
        above), bisection when a step leaves the bracket or ``g`` is not negative below. The end
        of the bracket above is re-checked by :meth:`solve` (``mu P - L(P) = I`` positive
        definite, residual against ``L`` itself at most :data:`STEIN_RESIDUAL`) when it lies
        1e-6 or more above ``rho(S)``; RuntimeError if that fails."""
        rs = self.rho_S
        if self.m == 0:
            return rs
        if rs <= 0:
            return self._radius_from_zero(rtol)
        for delta in (rtol, 1e-8, 1e-6):     # right above rho(S), where the resolvent is least accurate
            lo = rs * (1.0 + delta)
            ok, g_lo = self.below(lo)
            if self.sure:
                break
        if ok:
            self.delta = delta
            return rs
        self.delta = rtol
        step = 1e-6                        # the first decision above rho(L): rs (1 + 1e-6), (1 + 1e-5), ...
        while True:
            hi = rs * (1.0 + step)
            if hi > lo:
                ok, g = self.below(hi)
                if ok:
                    g_hi = g
                    break
                lo, g_lo = hi, g
            step *= 10.0 if step < 0.1 else 1.25
        side = 0
        for _ in range(200):
            if hi - lo <= rtol * hi:
                break
            if g_lo < 0 < g_hi:
                cand = hi - g_hi * (hi - lo) / (g_hi - g_lo)
            else:
                cand = 0.5 * (lo + hi)
            eps = 0.25 * rtol * hi
            cand = min(max(cand, lo + eps), hi - eps)
            ok, g = self.below(cand)
            if ok:
                hi, g_hi = cand, g
                if side == 1:
                    g_lo *= 0.5           # Illinois: the retained end moves its weight
                side = 1
            else:
                lo, g_lo = cand, g
                if side == -1:
                    g_hi *= 0.5
                side = -1
        if self.apply is not None and hi >= rs * (1.0 + 1e-6):
            P, res = self.solve(hi)
            low = float(np.linalg.eigvalsh(P)[0])
            if not (res <= STEIN_RESIDUAL and low > 0):
                raise RuntimeError(f"the Stein-Woodbury bracket [{lo!r}, {hi!r}] of rho_ms failed its re-check "
                                   f"(residual {res:.3g}, smallest eigenvalue of P {low:.3g})")
        return 0.5 * (lo + hi)

    def _radius_from_zero(self, rtol: float) -> float:
        """``rho(S) = 0``: the bracket starts at ``[0, hi]``."""
        hi = 1e-300
        while not self.below(hi)[0]:
            hi *= 16.0
            if hi > 1e300:
                return math.inf
        lo = hi / 16.0 if hi > 1e-300 else 0.0
        while hi - lo > rtol * hi:
            mid = 0.5 * (lo + hi)
            if self.below(mid)[0]:
                hi = mid
            else:
                lo = mid
        return hi


def _quasi_eigs(A: np.ndarray) -> np.ndarray:
    """The eigenvalues of a real quasi-triangular (real Schur) matrix, from its 1x1 and 2x2 blocks."""
    n = A.shape[0]
    out: list = []
    i = 0
    while i < n:
        if i + 1 < n and A[i + 1, i] != 0.0:
            out.extend(np.linalg.eigvals(A[i:i + 2, i:i + 2]))
            i += 2
        else:
            out.append(A[i, i])
            i += 1
    return np.asarray(out)


def _vech(K: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``K`` (on ``vec``) restricted to the symmetric matrices, in ``vech`` (lower triangle)
    coordinates, and the duplication matrix."""
    iu = np.tril_indices(n)
    m = len(iu[0])
    lin = np.arange(n * n).reshape(n, n)
    D = np.zeros((n * n, m))
    D[lin[iu], np.arange(m)] = 1.0
    D[lin.T[iu], np.arange(m)] = 1.0
    return K[lin[iu]] @ D, D


def _cw_range(X: np.ndarray, Y: np.ndarray) -> tuple[float, float] | None:
    """The extreme eigenvalues of ``X^-1/2 Y X^-1/2`` (``X`` symmetric, ``Y = L(X)`` symmetrised):
    ``l X <= L(X) <= u X`` (Collatz-Wielandt on the PSD cone: bounds of ``rho(L)``); ``None``
    when ``X`` is not positive definite."""
    w, U = np.linalg.eigh(X)
    if not w[0] > 0:
        return None
    R = U / np.sqrt(w)
    ev = np.linalg.eigvalsh(R.T @ (0.5 * (Y + Y.T)) @ R)
    return float(ev[0]), float(ev[-1])


def _cw_bracket(apply, n: int, blocks: int, iters: int = 200) -> tuple[float, float]:
    """``(lo, up)`` with ``lo <= rho <= up`` (Collatz-Wielandt on the PSD cone, block-diagonal
    PSD matrices for a Markov jump system) from ``iters`` power steps started at the identity."""
    X = np.broadcast_to(np.eye(n), (blocks, n, n)).copy()
    for _ in range(iters):
        Y = apply(X)
        X = Y / max(float(np.abs(Y).max()), 1e-300)
    X = 0.5 * (X + np.swapaxes(X, 1, 2)) + 1e-12 * np.eye(n)
    Y = apply(X)
    lo, up = math.inf, -math.inf
    for b in range(blocks):
        got = _cw_range(X[b], Y[b])
        if got is None:
            return 0.0, math.inf
        lo, up = min(lo, got[0]), max(up, got[1])
    return max(lo, 0.0), up


#: at and above this many essential coordinates the Markov jump operators (Gilbert-Elliott links,
#: delay pmfs) go by :func:`_markov_bracket`, a certified bracket, instead of ARPACK (whose
#: convergence the cluster of near-equal local modes on top prevents; below, the route of before)
MARKOV_BRACKET_MIN = STEIN_MIN
#: most GMRES iterations of each solve of :func:`_markov_bracket`'s upper bound (one application
#: of the operator and one of its preconditioner each), and of all its solves together
MARKOV_KRYLOV = 100
MARKOV_ITERATIONS = 150
#: the preconditioner's largest shift above ``mu`` (relative to the lower bound; ``10 d`` below that)
MARKOV_SHIFT = 0.01
#: a bracket this narrow (relative) is reported as the value
MARKOV_RTOL = 1e-9


@dataclass
class MarkovBracket:
    """``lo <= rho_ms <= up`` for a Markov jump system (:func:`_markov_bracket`): ``lo`` the
    squared spectral radius of the first-moment operator, ``up`` a Collatz-Wielandt bound."""

    lo: float
    up: float
    steps: int                   # GMRES iterations, all solves
    wall_s: float
    lo_s: float = 0.0
    mu: float = math.nan         # the shift of the solve whose X gave ``up``

    @property
    def exact(self) -> bool:
        return self.up - self.lo <= MARKOV_RTOL * self.up

    @property
    def width(self) -> float:
        """``(up - lo) / up``."""
        return (self.up - self.lo) / self.up if self.up > 0 else 0.0

    def to_dict(self) -> dict:
        return {"lo": self.lo, "up": self.up, "relative_width": self.width, "gmres_iterations": self.steps}


def _first_moment_radius(P: np.ndarray, means) -> float:
    """Spectral radius of the first-moment operator ``q_t <- Abar_t sum_s P[s, t] q_s`` of a
    Markov jump system (``means[t]``: ``E[A | mode t]``), formed (``S n`` square) and its
    eigenvalues computed densely (refused by :mod:`bipcons.budget` when it does not fit)."""
    from . import budget
    S, n = len(means), means[0].shape[0]
    budget.guard_dense(S * n, what="the first-moment operator of the Markov jump system", copies=4,
                       advice="fewer Gilbert-Elliott or delay-pmf links (joint chain states) or fewer followers")
    F = np.zeros((S * n, S * n))
    for t, A in enumerate(means):
        F[t * n:(t + 1) * n] = np.kron(P[:, t][None, :], A)
    return float(np.abs(np.linalg.eigvals(F)).max()) if F.size else 0.0


def _cw_upper(apply, X: np.ndarray) -> float:
    """``min beta`` with ``L(X) <= beta X`` for a positive definite tuple ``X`` (each block), so
    ``rho(L) <= beta`` (Collatz-Wielandt on the block PSD cone); ``inf`` when ``X`` is not."""
    Y = apply(X)
    up = 0.0
    for Xb, Yb in zip(X, Y):
        got = _cw_range(0.5 * (Xb + Xb.T), Yb)
        if got is None:
            return math.inf
        up = max(up, got[1])
    return up


class _MarkovStein:
    """``(tau - S)^{-1}`` for ``S(X)_t = Ac (sum_s P[s, t] X_s) Ac^T`` (the Markov jump operator of
    one common map ``Ac``), the preconditioner of :func:`_markov_bracket`: one real Schur form
    of ``P^T`` (back substitution over the chain's coordinates) and one of ``Ac`` (Stein solves
    ``mu X - Ac X Ac^T = C`` by the Cayley transform, :func:`_cayley` as :class:`_Stein`, then
    LAPACK ``dtrsyl`` on the whole matrix: :func:`_lyap_tri`, :class:`_Stein`'s faster solve,
    equal to roundoff, moved the delay pmf's upper end on n50 from 0.9864651725 to 0.9864695992,
    the bracket's GMRES being that sensitive to its preconditioner, so it is not used here);
    the chain's coordinates with an eigenvalue below 0.75 or in a 2 x 2 block take ``1 / tau``
    (a preconditioner need not be exact: the solve is checked by its residual)."""

    def __init__(self, Ac: np.ndarray, P: np.ndarray):
        self.T, self.Q = scipy.linalg.schur(Ac, output="real")
        self.TP, self.ZP = scipy.linalg.schur(P.T, output="real")
        self.n, self.S = Ac.shape[0], len(P)
        self._cay: dict = {}

    def _stein(self, mu: float, C: np.ndarray) -> np.ndarray:
        """``X`` with ``mu X - T X T^T = C`` (Schur coordinates)."""
        got = self._cay.get(mu)
        if got is None:
            got = self._cay[mu] = _cayley(self.T, mu)
        Mi, B = got
        return _trsyl(B, B, (-2.0 / mu) * (Mi @ C @ Mi.T))

    def __call__(self, tau: float, R: np.ndarray) -> np.ndarray:
        TP, S = self.TP, self.S
        Rt = np.tensordot(self.ZP, R, axes=([0], [0]))
        Rt = np.matmul(self.Q.T, np.matmul(Rt, self.Q))
        X = np.zeros_like(Rt)
        KX = np.zeros_like(Rt)
        for k in range(S - 1, -1, -1):
            c = Rt[k].copy()
            for j in range(k + 1, S):
                if TP[k, j] != 0.0:
                    c += TP[k, j] * KX[j]
            lam = TP[k, k]
            pair = (k + 1 < S and TP[k + 1, k] != 0.0) or (k > 0 and TP[k, k - 1] != 0.0)
            X[k] = self._stein(tau / lam, c / lam) if (not pair and lam >= 0.75) else c / tau
            KX[k] = self.T @ X[k] @ self.T.T
        X = np.matmul(self.Q, np.matmul(X, self.Q.T))
        return np.tensordot(self.ZP, X, axes=([1], [0]))


def _markov_bracket(apply, P: np.ndarray, means, *, krylov: int | None = None) -> MarkovBracket:
    """A certified bracket of the spectral radius of the Markov jump operator
    ``L(X)_t = E_t[A (sum_s P[s, t] X_s) A^T]`` (``apply``; ``means[t] = E[A | mode t]``).

    * lower: ``rho(F)^2``, ``F`` the first-moment operator (:func:`_first_moment_radius`).
      ``rho(L) >= rho(F)^2`` (Costa, Fragoso, Marques 2005: mean-square stability implies
      stability of the first moment): with ``q_t = E[x 1{theta = t}]`` and
      ``X_t = E[x x^T 1{theta = t}]``, Cauchy-Schwarz gives ``X_t >= q_t q_t^T / P(theta = t)``, so
      ``|q|^2 <= sum_t tr X_t``; ``q`` evolves by ``F`` and ``X`` by ``L`` from any start.
      When the links do not lift the top (a cluster of the network's near-equal local modes,
      barely moved by the switching), the first moment's eigenvector is close to ``pi_t u`` and
      ``rho(L) - rho(F)^2`` is second order in its deviation;
    * upper: ``mu X - L(X) = I`` solved approximately at ``mu = lower (1 + d)``, ``d = 1e-4,
      1e-5, ...`` (when the first gives no positive definite ``X``: ``1e-3, 1e-2, ..., 10``, then
      bisected between the last failure and the first success; the links lift ``rho`` above the
      first moment there, and the lower end stays ``rho(F)^2``), by GMRES
      (``krylov`` iterations a solve, :data:`MARKOV_ITERATIONS` in all, ten times that on at most
      20,000 unknowns where an iteration is cheap; relative residual 1e-3,
      on the symmetric blocks' lower
      triangles) right-preconditioned by ``(tau - S)^{-1}`` (:class:`_MarkovStein`, ``S`` the
      Markov jump operator of the stationary mean map ``Abar = sum_t pi_t means[t]``) at the
      shifted ``tau = mu + min(10 d, MARKOV_SHIFT) lower`` (again at ``MARKOV_SHIFT`` when that
      does not narrow the bound: a sparse cluster): it resolves the cluster of near-equal
      eigenvalues below ``rho`` (which slows every polynomial method) while staying well
      conditioned. From
      each ``X`` the Collatz-Wielandt bound ``min beta`` with ``L(X) <= beta X``
      (:func:`_cw_upper`, ``L`` applied by ``apply`` in numpy) is a bound whatever the solve's
      accuracy, as long as ``X`` is positive definite. Smaller ``d`` while the last bound was
      three times narrower than the one before, the bracket wider than :data:`MARKOV_RTOL` and
      the iterations left at least those of the last solve; failing all, the bound of 200 power steps
      (:func:`_cw_bracket`).

    The GMRES iterations are bounded by a count (no wall-clock budget), so the bracket is the
    same on a loaded machine."""
    t0 = time.perf_counter()
    krylov = MARKOV_KRYLOV if krylov is None else int(krylov)
    r1 = _first_moment_radius(P, means)
    lo = r1 * r1
    t1 = time.perf_counter()
    S, n = len(means), means[0].shape[0]
    iu = np.tril_indices(n)
    m = len(iu[0])
    eye = np.broadcast_to(np.eye(n), (S, n, n))
    w, vl = np.linalg.eig(P.T)
    pi = np.abs(np.real(vl[:, int(np.argmin(np.abs(w - 1.0)))]))
    pi = pi / pi.sum()
    pre = _MarkovStein(np.tensordot(pi, np.asarray(means), axes=1), P)
    base = lo if lo > 0 else 1.0

    def unpack(v):
        return _unvech(v, S, n, iu)
    rhs = eye[:, iu[0], iu[1]].reshape(-1)
    its = [0]
    budget = MARKOV_ITERATIONS * (10 if S * m <= 20_000 else 1)     # cheap iterations on small systems

    def attempt(d: float, shift: float | None = None) -> tuple[float, float]:
        """(the bound from the solve at lower (1 + d), its relative residual)"""
        left = min(krylov, S * m, budget - its[0])
        mu = base * (1.0 + d)
        tau = mu + (min(MARKOV_SHIFT, 10.0 * d) if shift is None else shift) * base

        def mv(v):
            its[0] += 1
            X = pre(tau, unpack(v))
            return (mu * X - apply(X))[:, iu[0], iu[1]].reshape(-1)
        op = spla.LinearOperator((S * m, S * m), matvec=mv, dtype=float)
        y, _ = spla.gmres(op, rhs, rtol=1e-3, atol=0.0, restart=left, maxiter=1)
        X = pre(tau, unpack(y))
        X = 0.5 * (X + np.swapaxes(X, 1, 2))
        res = float(np.linalg.norm((mu * X - apply(X))[:, iu[0], iu[1]].reshape(-1) - rhs) / np.linalg.norm(rhs))
        return _cw_upper(apply, X), res
    up, mu_up = math.inf, math.nan
    res, failed = math.inf, 0.0
    for d in (1e-4, 1e-3, 1e-2, 1e-1, 0.3, 1.0, 3.0, 10.0):
        if budget - its[0] < 10:
            break
        got, res = attempt(d)
        if got < up:
            up, mu_up = got, d
        if math.isfinite(got):
            break
        failed = d
    if failed and math.isfinite(up):
        # lifted above the first moment (no positive definite X at lower (1 + failed)): bisect
        # the shift geometrically between the last failure and the first success
        ok = mu_up
        while budget - its[0] >= 10 and ok / failed > 1.05:
            mid = math.sqrt(ok * failed)
            got, res = attempt(mid)
            if math.isfinite(got):
                ok = mid
                if got < up:
                    up, mu_up = got, mid
            else:
                failed = mid
    # not lifted: smaller shifts while the bound narrowed at least three times (a solve that did
    # not get there at d does not at d / 10)
    # and the bracket is wider than MARKOV_RTOL, and the iterations left are at least as many as
    # the last solve took (a smaller shift takes more)
    d, width, last = mu_up, up - lo, its[0]
    while (not failed and math.isfinite(up) and d > 1e-12 and up - lo > MARKOV_RTOL * up
           and budget - its[0] >= max(10, last)):
        d *= 0.1
        before = its[0]
        got, res = attempt(d)
        if not got - lo <= width / 3.0 and 10.0 * d < MARKOV_SHIFT and budget - its[0] >= 10:
            got2, res = attempt(d, MARKOV_SHIFT)       # a sparse cluster: the larger shift
            got = min(got, got2)
        last = its[0] - before
        if got < up:
            up, mu_up = got, d
        if not got - lo <= width / 3.0:
            break
        width = got - lo
    if not math.isfinite(up):
        up = _cw_bracket(apply, n, S)[1]
    up = max(up, lo)
    return MarkovBracket(lo=lo, up=up, steps=its[0], wall_s=time.perf_counter() - t0, lo_s=t1 - t0,
                         mu=base * (1.0 + mu_up) if math.isfinite(mu_up) else math.nan)


class MeanSquare:
    """The analysis of one scenario, master settings and link laws: pattern maps per
    ``(h, c)`` (cached), ``rho_ms``, ``rho`` over a schedule's hyper-period."""

    def __init__(self, scenario, laws: LinkLaws, settings: S.LoopSettings | None = None):
        self.scenario, self.laws = scenario, laws
        st = settings or S.LoopSettings.of(scenario)
        self.links = laws.links
        self.st = dataclasses.replace(st, lossy=self.links,
                                      delays={**st.delays, **{n: v.max for n, v in laws.delays.items()}})
        n_chain = 2 ** len(laws.bursts)
        if n_chain > MAX_CHAIN_STATES:      # before building the loop: refused at once
            raise ValueError(f"{len(laws.bursts)} Gilbert-Elliott links give {n_chain} joint chain "
                             f"states (more than {MAX_CHAIN_STATES}): not analysed exactly")
        self.loop = S._loop(scenario, self.st)
        if self.links and self.loop.steps != 1:
            raise ValueError("multi-rate periods together with lossy or scheduled links are not analysed "
                             "(the lifted map would switch inside its hyper-period)")
        self._cache: dict = {}
        self.last_stein: _Stein | None = None
        #: the bracket of the last Markov ``rho_ms`` at :data:`MARKOV_BRACKET_MIN` essential
        #: coordinates and more (None below, where the value is ARPACK's, and for other models)
        self.last_markov: MarkovBracket | None = None
        self._stages: int | None = None
        self._ents: tuple | None = None
        self._wide: tuple | None = None

    @property
    def names(self) -> list:
        return list(self.loop.names)

    def stages(self) -> int:
        """How many deliver calls of one base step carry an analysed link."""
        if self._stages is None:
            self._stages = _count_stages(self.loop, self.links)
        return self._stages

    def _map(self, h: float, c, delivered) -> np.ndarray:
        self.loop.delivered = np.asarray(delivered, dtype=bool)
        try:
            return self.loop.map(float(h), c)
        finally:
            self.loop.delivered = None

    def maps(self, h: float, c) -> PatternMaps:
        """The pattern maps at ``(h, c)`` (``c`` uniform or per follower).

        Affine (one deliver call per step carries the analysed links): two passes of the master,
        the all-lost map ``A0`` and one at all-delivered that also carries, as extra columns of
        the linear slaves' rows, a unit injection into each analysed entry's delivered value
        (:meth:`_factors`): ``B_e = C_e R_e`` without a pass per link. Multi-affine: every
        pattern's map, one pass each."""
        cv = tuple(np.broadcast_to(np.asarray(c, dtype=float), (self.scenario.n_followers,)).tolist())
        key = (float(h), cv)
        got = self._cache.get(key)
        if got is not None:
            return got
        L = len(self.links)
        stages = self.stages() if L else 0
        if stages > 1 and 2 ** L > MAX_PATTERNS:
            raise ValueError(f"{L} lossy links delivered at {stages} points of a step make the step map "
                             f"multi-affine; {2 ** L} patterns exceed the {MAX_PATTERNS} enumerated "
                             "exactly (use Jacobi or fewer lossy links)")
        A0 = self._map(h, cv, np.zeros(L, bool))
        if stages == 1:
            W = len(self._entries()[0])
            self._guard_maps(A0.shape[0], 4, W)
            A1, C, R, cols = self._factors(h, cv)
            scale = max(float(np.abs(A1).max()), float(np.abs(A0).max()), 1e-300)
            err = float(np.abs(A1 - A0 - C @ R).max()) / scale
            if err > AFFINE_RTOL:      # the structural argument and the numbers must agree
                raise RuntimeError(f"the step map should be affine in the deliveries (one stage) but "
                                   f"A(1) - A0 - sum B_e = {err:.3g} (relative)")
            pm = PatternMaps(self.links, A0, None, True, stages, affine_error=err, names=self.names,
                             C=C, R=R, cols=cols)
        else:
            self._guard_maps(A0.shape[0], L + 1 + (2 ** L if stages > 1 else 0))
            B = np.stack([self._map(h, cv, np.eye(L, dtype=bool)[e]) - A0 for e in range(L)]) if L else \
                np.zeros((0,) + A0.shape)
            A1 = self._map(h, cv, np.ones(L, bool))
            scale = max(float(np.abs(A1).max()), float(np.abs(A0).max()), 1e-300)
            err = float(np.abs(A1 - A0 - B.sum(axis=0)).max()) / scale if L else 0.0
            if stages <= 1:
                pm = PatternMaps(self.links, A0, B, True, stages, affine_error=err, names=self.names)
            else:
                bits = _bits(L)
                maps = np.stack([self._map(h, cv, b) for b in bits])
                pm = PatternMaps(self.links, A0, B, False, stages, maps=maps, affine_error=err, names=self.names)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = pm
        return pm

    def _entries(self):
        """The link-effect entries of the analysed links (indices into ``LinkEffects.entries``,
        the same in every execution of the loop) and, per analysed link, the positions of its
        entries among them."""
        if self._ents is None:
            from .orchestrator.run import link_effects
            fx = link_effects(self.loop.net, self.loop.comm)
            ents = [] if fx is None else [i for i, e in enumerate(fx.entries) if e.link in self.links]
            names = [fx.entries[i].link for i in ents] if fx is not None else []
            cols = tuple(np.array([j for j, nm in enumerate(names) if nm == ln], dtype=np.intp)
                         for ln in self.links)
            self._ents = (np.array(ents, dtype=np.intp), cols)
        return self._ents

    def _factors(self, h: float, cv) -> tuple:
        """``(A1, C, R, cols)``: one pass of the master at all-delivered on linear slaves whose rows
        carry ``W`` extra columns, one per analysed entry (``W`` = the analysed links' widths
        summed). At the one deliver call of the step that carries them, ``R``'s row of an entry
        is its delivered sample minus its held value (``v - l``, over the seeded cells), and a
        unit of its extra column is added to the value delivered (to the input bus, times the
        entry's weight, and to the held value, which the delivery sets): ``C``'s column is how
        the end of the step responds. Then ``A(theta) = A1 - sum_e (1 - theta_e) C_e R_e``, so
        ``A0 = A1 - C R`` and ``B_e = C_e R_e`` (checked against the all-lost pass by the caller)."""
        loop = self.loop
        ents, cols = self._entries()
        n, W = len(loop.core), len(ents)
        slot = {int(i): j for j, i in enumerate(ents)}
        with loop.lock:
            ex = self._wide_execution(float(h), cv, n + W)
            fx = ex.links
            R = np.zeros((W, n))
            calls = [0]
            inner = fx.deliver

            def deliver(k, idx):
                sub = fx._subset(idx)
                sel = np.array([i for i in sub if int(i) in slot], dtype=np.intp)
                before = fx._last[sel].copy()
                inner(k, idx)
                if len(sel):
                    calls[0] += 1
                    js = np.array([slot[int(i)] for i in sel], dtype=np.intp)
                    R[js] = fx._last[sel][:, :n] - before[:, :n]
                    fx._last[sel, n + js] += 1.0
                    fx._inbus[fx._pos[sel], n + js] += fx._gain[sel]
            loop.delivered = np.ones(len(self.links), bool)
            fx.deliver = deliver          # type: ignore[method-assign]
            try:
                arrays = loop._arrays(ex)
                for a in arrays.values():
                    a[...] = 0.0
                k = ex.k
                for j, i in enumerate(loop.core):
                    key, idx = loop._index(ex, k, i)
                    arrays[key][idx][j] = 1.0
                ex.run_until(k + loop.steps)
                k = ex.k
                out = np.empty((n, n + W))
                for j, i in enumerate(loop.core):
                    key, idx = loop._index(ex, k, i)
                    out[j] = arrays[key][idx]
            finally:
                del fx.deliver
                loop.delivered = None
        if calls[0] != 1:
            raise RuntimeError(f"the analysed links were delivered in {calls[0]} calls of one step, "
                               "expected 1 (the affine structure)")
        return out[:, :n], out[:, n:], R, cols

    def _wide_execution(self, h: float, cv, width: int):
        """The loop's master at ``h`` on slaves of row width ``width`` (kept for the next ``c``)."""
        from .orchestrator.linear import LinearFollower
        if self._wide is not None and self._wide[0] == h:
            ex = self._wide[1]
            for s, ci in zip([s for s in ex.slaves if isinstance(s, LinearFollower)], cv):
                s.set_c(ci)
            return ex
        if self._wide is not None:
            self._wide[1].close()
            self._wide = None
        ex = self.loop._execution(h, np.asarray(cv, dtype=float), width=width)
        self._wide = (h, ex)
        return ex

    @staticmethod
    def _guard_maps(n: int, count: int, cols: int = 0) -> None:
        """Refuse (:class:`bipcons.budget.BudgetError`) pattern maps that would not fit: ``count``
        dense ``n x n`` maps (and ``cols`` delivery columns: the factors ``C`` and ``R`` of an
        affine family and the wide pass that builds them), held about four times over while
        :class:`PatternMaps` stacks them and spans their essential coordinates (the maps, their
        stack, the family and its ``hstack``)."""
        from . import budget
        budget.guard(4.0 * (count * n + 3 * cols) * n * 8, what="the mean-square analysis' pattern maps",
                     size=f"{count:,} step maps of {n:,} x {n:,}" + (f" and {cols:,} delivery columns" if cols else ""),
                     advice="fewer lossy links (a per-link loss in [communication.links]) or fewer followers")

    # ------------------------------------------------------------ numbers
    def q_static(self, laws: LinkLaws | None = None) -> np.ndarray:
        """Delivery probabilities of the i.i.d. links (1 for the others)."""
        laws = laws or self.laws
        return np.array([1.0 - laws.loss.get(n, 0.0) for n in self.links])

    def rho_ms(self, h: float, c, laws: LinkLaws | None = None) -> float:
        """Spectral radius of the second-moment operator per base step (see the module docstring)."""
        laws = laws or self.laws
        if tuple(laws.links) != tuple(self.links) and not set(laws.links) <= set(self.links):
            raise ValueError("laws name links this analysis was not built for")
        if laws.bursts or laws.delays:
            self._guard_markov(laws)
        pm = self.maps(h, c)
        n = pm.dim
        if not self.links:
            return float(np.abs(np.linalg.eigvals(pm.A0)).max()) ** 2 if pm.n else 0.0
        if laws.delays:
            return self._delay_ms(h, c, laws)
        if laws.schedules:
            return self._scheduled_ms(pm, laws)
        if laws.bursts:
            return self._markov_ms(pm, laws)
        q = self.q_static(laws)
        if pm.maps is None and n >= STEIN_MIN:
            return self.stein(pm, q).radius()
        return _radius(pm.operator(q), n, dense=lambda: pm.kron(q))

    def _guard_markov(self, laws: LinkLaws) -> None:
        """Before any pattern map: refuse (:class:`bipcons.budget.BudgetError`) a Markov jump
        system whose first-moment operator (joint chain states x states, dense, for the bracket
        of :func:`_markov_bracket`) would not fit, estimated on the full state (the essential
        coordinates are fewer)."""
        from . import budget
        S_ = 2 ** len(laws.bursts) if laws.bursts else len(self.delay_chain(laws)[0])
        budget.guard_dense(S_ * len(self.loop.core), what="the first-moment operator of the Markov jump system",
                           copies=4, advice="fewer Gilbert-Elliott or delay-pmf links (joint chain states: "
                           f"{S_:,}) or fewer followers")

    def stein(self, pm: PatternMaps, q) -> "_Stein":
        """The Stein-Woodbury route (:class:`_Stein`) of the affine ``pm`` at delivery
        probabilities ``q`` (kept in :attr:`last_stein` for the benchmark's counts)."""
        if pm.maps is not None:
            raise ValueError("the Stein-Woodbury route is for an affine family (one deliver call per step)")
        q = np.asarray(q, dtype=float)
        self.last_stein = _Stein(pm.mean(q), pm.terms(q), apply=pm.operator(q))
        return self.last_stein

    def unstable(self, h: float, c, laws: LinkLaws | None = None) -> bool:
        """``rho_ms >= 1``, decided without the eigenvalue when the operator is small: for a
        positive operator ``rho(L) < 1`` iff ``P - L(P) = I`` has a positive definite solution
        (``P = sum_k L^k(I)``; if ``rho >= 1`` the PSD left eigenvector ``Y`` would give
        ``(1 - rho) <Y, P> = tr Y > 0``), one LU on the symmetric matrices."""
        laws = laws or self.laws
        if laws.schedules or laws.bursts or laws.delays or not self.links:
            return self.rho_ms(h, c, laws) >= 1.0
        pm = self.maps(h, c)
        n = pm.dim
        iu = np.tril_indices(n)
        m = len(iu[0])
        if m > DENSE_MAX:
            if pm.maps is None and n >= STEIN_MIN:
                return not self.stein(pm, self.q_static(laws)).below(1.0)[0]
            return self.rho_ms(h, c, laws) >= 1.0
        Ks, D = _vech(pm.kron(self.q_static(laws)), n)
        try:
            x = np.linalg.solve(np.eye(m) - Ks, np.eye(n)[iu])
        except np.linalg.LinAlgError:
            return True
        P = np.zeros((n, n))
        P[iu] = x
        P = P + P.T - np.diag(np.diag(P))
        return not float(np.linalg.eigvalsh(P)[0]) > 0

    def delay_chain(self, laws: LinkLaws | None = None):
        """The joint freshest-sample chain of the delay-pmf links: ``(P, modes)`` with ``P``
        the transition matrix over joint states and ``modes[s]`` the forced modes (per
        analysed link, in :attr:`links` order) of joint state ``s``; the start (the state
        before step 0) is joint state 0 for every link (:func:`_freshest_chain`)."""
        laws = laws or self.laws
        chains = [_freshest_chain(laws.delays[n], laws.loss.get(n, 0.0)) for n in self.links]
        P = np.ones((1, 1))
        modes = np.zeros((1, 0), dtype=np.intp)
        for Pl, ml in chains:
            P = np.kron(P, Pl)
            modes = np.array([np.r_[m, x] for m in modes for x in ml], dtype=np.intp)
        if len(P) > MAX_CHAIN_STATES:
            raise ValueError(f"{len(P)} joint freshest-sample states (more than {MAX_CHAIN_STATES})")
        return P, modes

    def mode_map(self, h: float, c, modes) -> np.ndarray:
        """The step map with the analysed links' modes forced (``-1`` hold, ``a >= 0``)."""
        self.loop.forced = np.asarray(modes, dtype=np.intp)
        try:
            return self.loop.map(float(h), c)
        finally:
            self.loop.forced = None

    def _delay_ms(self, h: float, c, laws: LinkLaws) -> float:
        from .certificate import _basis
        P, modes = self.delay_chain(laws)
        uniq = {tuple(m): None for m in modes}
        maps = {m: self.mode_map(h, c, m) for m in uniq}
        fam = list(maps.values())
        U = _basis(np.hstack(fam))
        Y = _basis(np.hstack([(U.T @ M @ U).T for M in fam]))
        V = U @ Y
        R = [V.T @ maps[tuple(m)] @ V for m in modes]
        n = V.shape[1]

        def apply(X):
            Yt = np.einsum("st,sij->tij", P, X)
            return np.stack([Rt @ Yt[t] @ Rt.T for t, Rt in enumerate(R)])
        if n >= MARKOV_BRACKET_MIN:
            return self._bracketed(apply, P, R)
        return _radius(apply, n, blocks=len(P))

    def _bracketed(self, apply, P: np.ndarray, means) -> float:
        """The Markov jump operator's radius by :func:`_markov_bracket` (kept in
        :attr:`last_markov`): its value when the bracket is within :data:`MARKOV_RTOL`, else its
        upper end (mean-square stability is certified when that is < 1; analyse writes both ends)."""
        b = _markov_bracket(apply, P, means)
        self.last_markov = b
        return 0.5 * (b.lo + b.up) if b.exact else b.up

    def _chain(self, laws: LinkLaws):
        """Joint Gilbert-Elliott chain: ``(links, transitions, q per joint state (S, L))``."""
        bl = sorted(laws.bursts)
        base = self.q_static(laws)
        idx = [self.links.index(n) for n in bl]
        states = _bits(len(bl))          # True: bad
        Q = np.repeat(base[None], len(states), axis=0)
        for j, n in enumerate(bl):
            b = laws.bursts[n]
            Q[:, idx[j]] = 1.0 - np.where(states[:, j], b.loss_bad, b.loss_good)
        return bl, [_transition(laws.bursts[n]) for n in bl], Q

    def _markov_ms(self, pm: PatternMaps, laws: LinkLaws) -> float:
        bl, Ps, Q = self._chain(laws)
        ops = [pm.operator(q) for q in Q]
        nb, n = len(bl), pm.dim

        def apply(X):          # X: (S, n, n), S = 2^nb, state j has bit e = chain e is bad
            Y = X.reshape((2,) * nb + (n, n))  # axis nb-1-e is chain e (C order of bits)
            for e, P in enumerate(Ps):
                ax = nb - 1 - e
                Y = np.moveaxis(np.tensordot(P, Y, axes=([0], [ax])), 0, ax)
            Y = Y.reshape(X.shape)
            return np.stack([op(Y[s]) for s, op in enumerate(ops)])
        if n >= MARKOV_BRACKET_MIN:
            Pj = np.ones((1, 1))
            for P in Ps[::-1]:            # joint state j: bit e = chain e bad (chain 0 the low bit)
                Pj = np.kron(Pj, P)
            return self._bracketed(apply, Pj, [pm.mean(q) for q in Q])
        return _radius(apply, n, blocks=2 ** nb)

    def schedule_patterns(self, laws: LinkLaws | None = None) -> np.ndarray:
        """Per base step of the hyper-period: which scheduled links deliver (``(T, L)``; the
        other links: True)."""
        laws = laws or self.laws
        T = 1
        for sc in laws.schedules.values():
            T = T * sc.period // math.gcd(T, sc.period)
        out = np.ones((T, len(self.links)), dtype=bool)
        for n, sc in laws.schedules.items():
            e = self.links.index(n)
            out[:, e] = sc.open(np.arange(T))
        return out

    def hyper_rho(self, h: float, c, laws: LinkLaws | None = None) -> float:
        """Deterministic schedules only: ``rho(A_{T-1} ... A_0)^(1/T)`` per base step."""
        laws = laws or self.laws
        if laws.loss and any(v > 0 for v in laws.loss.values()) or laws.bursts:
            raise ValueError("hyper_rho is for deterministic schedules; with random links use rho_ms")
        pm = self.maps(h, c)
        pats = self.schedule_patterns(laws)
        M = np.eye(pm.n)
        for d in pats:
            M = pm.at(d) @ M
        return float(np.abs(np.linalg.eigvals(M)).max()) ** (1.0 / len(pats))

    def _scheduled_ms(self, pm: PatternMaps, laws: LinkLaws) -> float:
        if laws.bursts:
            raise ValueError("schedules together with Gilbert-Elliott links are not analysed")
        pats = self.schedule_patterns(laws)
        q0 = self.q_static(laws)
        ops = [pm.operator(np.where(d, q0, 0.0)) for d in pats]

        def apply(P):
            for op in ops:
                P = op(P)
            return P
        return _radius(apply, pm.dim) ** (1.0 / len(pats))


def _freshest_chain(pmf, loss: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The freshest-sample rule of one link with delay pmf ``p_d`` (``d = 0 .. D``) and i.i.d.
    loss ``p`` of each sample (a lost sample never arrives: its arrival law is ``(1 - p) p_d``
    at ``d`` and ``p`` at 'never') as a Markov chain: state ``(a, fresh)``, ``a`` the age of the
    freshest sample arrived (0 .. D), ``fresh``: it arrived at this step. Every sample younger
    than ``a`` has not arrived (still in flight, or lost), each independently of the others, so
    at the next step the candidates are ages ``0 .. a`` (the new sample and those), each
    arriving now independently with the hazard ``(1 - p) p_b / ((1 - p) P(d >= b) + p)``
    (``p_b / P(d >= b)`` without loss); the youngest arriving one is the new freshest (mode:
    its age), else nothing new (mode -1: hold, the age grows by one).
    Returns ``(P, modes)`` over the states ``(0, T), (0, F), (1, T), (1, F), ...`` (state 0,
    ``(0, T)``, is also the start: before step 0 nothing older than sample 0 is pending)."""
    D = pmf.max
    p = np.zeros(D + 1)
    for d, pd in pmf.pmf:
        p[int(d)] += float(pd)
    tail = np.cumsum(p[::-1])[::-1]                  # P(d >= b)
    if loss:                                         # 'never' (lost) joins every tail
        q = 1.0 - float(loss)
        haz = (q * p) / (q * tail + float(loss))
    else:
        haz = np.where(tail > 0, p / np.where(tail > 0, tail, 1.0), 1.0)
    S = 2 * (D + 1)
    P = np.zeros((S, S))

    def idx(a, fresh):
        return 2 * a + (0 if fresh else 1)
    for a in range(D + 1):
        for fresh in (True, False):
            s = idx(a, fresh)
            none = 1.0
            for b in range(a + 1):
                P[s, idx(b, True)] += none * haz[b]
                none *= 1.0 - haz[b]
            if none > 0:
                P[s, idx(min(a + 1, D), False)] += none
    modes = np.array([a if fresh else -1 for a in range(D + 1) for fresh in (True, False)], dtype=np.intp)
    return P, modes


def _count_stages(loop, links) -> int:
    """Run one base step of ``loop``'s master and count the deliver calls that carry an entry
    of ``links`` (the structure of ``A(theta)``: 1 call = affine)."""
    ex = loop._execution(S._GENERIC_H, np.ones(loop.scenario.n_followers))
    try:
        fx = ex.links
        calls: list = []
        inner = fx.deliver

        def deliver(k, idx):
            n = fx._subset(idx)
            names = {fx.entries[i].link for i in n} & set(links)
            if names:
                calls.append(names)
            return inner(k, idx)
        fx.deliver = deliver              # type: ignore[method-assign]
        ex.run_until(ex.k + 1)
    finally:
        ex.close()
    return len(calls)


# =========================================================================== front doors
def _settings(scenario, settings):
    return settings or S.LoopSettings.of(scenario)


def rho_ms(scenario, h: float, c, laws: LinkLaws | None = None, *, loss: float | None = None,
           settings: S.LoopSettings | None = None) -> float:
    """``rho_ms(h, c)`` of ``scenario`` under ``laws`` (default: its own links, or ``loss`` on
    every agent link)."""
    laws = laws if laws is not None else LinkLaws.of(scenario, loss=loss)
    return MeanSquare(scenario, laws, _settings(scenario, settings)).rho_ms(h, c)



def critical_loss(scenario, h: float, c, *, links=None, laws: LinkLaws | None = None,
                  settings: S.LoopSettings | None = None, scan=P_SCAN, stats: dict | None = None) -> float | None:
    """``p_star(h, c)``: the smallest i.i.d. loss ``p`` on ``links`` (default every agent link)
    with ``rho_ms >= 1``: the first point of ``scan`` where it holds, refined by bisection
    from the point before (rtol 1e-4); ``None`` when ``rho_ms < 1`` on the whole scan."""
    from .orchestrator.network import link_names
    names = link_names(scenario.graph, scenario.gains.leader_observer)
    links = tuple(sorted(links if links is not None else [n for n, a in names.items() if a]))
    base = laws or LinkLaws()
    top = base.replace_loss(0.5, links)
    ms = MeanSquare(scenario, top, _settings(scenario, settings))
    return critical_loss_of(ms, h, c, base, links, scan, stats)


def critical_gain_ms(scenario, h: float, laws: LinkLaws, *, c_min: float = 1e-3, c_max: float = 20.0,
                     settings: S.LoopSettings | None = None, n_scan: int = 48) -> float | None:
    """``c_star(h, p)``: the smallest uniform ``c`` in ``[c_min, c_max]`` with ``rho_ms >= 1``."""
    ms = MeanSquare(scenario, laws, _settings(scenario, settings))
    f = lambda cc: 1.0 if ms.unstable(h, cc) else 0.0  # noqa: E731
    prev = None
    for cc in np.geomspace(c_min, c_max, n_scan):
        if f(cc) >= 1.0:
            return float(cc) if prev is None else S._bisect(f, prev, float(cc))
        prev = float(cc)
    return None


# =========================================================================== worst case
@dataclass
class WorstCase:
    """A bracket of the joint spectral radius (per base step) over arbitrary delivery sequences
    of ``links`` (each analysed link free to deliver or hold at every step)."""

    lower: float
    upper: float
    upper_from: str
    schedule: dict            # link -> Schedule reproducing ``lower`` (period = product length)
    product_length: int
    n_maps: int
    wall: float

    def scenario(self, scenario):
        """``scenario`` with the destabilising schedule on its links (a co-simulation of it
        reproduces ``lower``); the scenario's other link settings kept. A schedule that never
        delivers on some link (losing it for ever) is refused by the scenario schema
        (:class:`~bipcons.errors.ScenarioError` naming the link)."""
        from .orchestrator.run import communication_for
        comm = scenario.communication
        links = {k: v.to_dict() for k, v in comm.links.items()}
        for n, sc in self.schedule.items():
            links[n] = {**links.get(n, {}), "loss": 0.0, "schedule": sc.to_dict()}
        return scenario.replace(communication=communication_for(scenario, links=links))

    def to_dict(self) -> dict:
        return {"lower": self.lower, "upper": self.upper, "upper_from": self.upper_from,
                "product_length": self.product_length, "n_maps": self.n_maps, "wall_s": self.wall,
                "schedule": {k: v.to_dict() for k, v in self.schedule.items()}}


def _norm_bound(maps: np.ndarray, X: np.ndarray) -> float:
    """``max_i ||A_i||_X`` with ``||z||_X = sqrt(z^T X z)`` (an upper bound of the JSR)."""
    T = np.linalg.cholesky(0.5 * (X + X.T)).T
    Ti = np.linalg.inv(T)
    return max(float(np.linalg.norm(T @ A @ Ti, 2)) for A in maps)


def _reduced(maps):
    """The maps on their essential coordinates (:func:`bipcons.certificate._reduce`): the JSR
    and the second moments are those of the reduced maps."""
    from .certificate import _reduce
    _, _, A = _reduce(list(maps))
    return np.stack(A)


def worst_case(ms: MeanSquare, h: float, c, *, max_len: int = 6, beam: int = 64,
               sdp_max: int = 6000, sdp_iters: int = 8) -> WorstCase:
    """Bracket the JSR of ``{A(theta)}`` (every delivery pattern of the analysed links).

    Lower: beam search over products (all of length 1 and 2 when the beam holds them, then the
    ``beam`` best extended by every map) of ``rho(product)^(1/len)``. Upper: ``max_i ||A_i||_X``
    for ``X`` = identity, the Lyapunov matrix of the worst single map mix, and (when ``n^2 *
    patterns <= sdp_max * n``) the SDP ``min gamma: A_i^T X A_i <= gamma^2 X`` by bisection;
    each bound evaluated in numpy."""
    t0 = time.perf_counter()
    pm = ms.maps(h, c)
    bits, maps = pm.all_maps()
    red = _reduced(maps)
    K = len(red)
    best, best_seq = beam_products(red, max_len=max_len, beam=beam)
    best_seq = best_seq or (0,)
    # upper bounds
    n = red.shape[1]
    cands = [("identity", np.eye(n))]
    try:
        Abar = red.mean(axis=0)
        if float(np.abs(np.linalg.eigvals(Abar)).max()) < 1:
            cands.append(("Lyapunov of the mean map", scipy.linalg.solve_discrete_lyapunov(Abar.T, np.eye(n))))
    except (np.linalg.LinAlgError, ValueError):
        pass
    up, up_from = math.inf, ""
    for name, X in cands:
        try:
            v = _norm_bound(red, X)
        except np.linalg.LinAlgError:
            continue
        if v < up:
            up, up_from = v, f"max-norm bound ({name})"
    if n * K <= sdp_max:
        X = _sdp_bound(red, best, up, iters=sdp_iters)
        if X is not None:
            v = _norm_bound(red, X)
            if v < up:
                up, up_from = v, "common quadratic Lyapunov function (SDP, CLARABEL; norm re-checked in numpy)"
    return WorstCase(lower=best, upper=up, upper_from=up_from, schedule=schedule_of(best_seq, bits, pm.links),
                     product_length=len(best_seq), n_maps=K, wall=time.perf_counter() - t0)


def beam_products(maps: np.ndarray, *, max_len: int, beam: int, codes=None, full: int = 0):
    """``(best, seq)``: the largest ``rho(maps[seq[-1]] ... maps[seq[0]])^(1/len(seq))`` found by a
    beam search over products of length ``<= max_len`` (all of length 1, then the ``beam`` best
    of each length extended by every map; ``seq[0]`` acts first). With ``codes`` (a bit mask per
    map) only products whose masks' union is ``full`` count, and the beam keeps half its places
    for those that cover ``full`` already. ``(0.0, ())`` when no product counts."""
    K = len(maps)
    cover = codes is not None
    code = list(codes) if cover else [0] * K
    best: float = 0.0
    best_seq: tuple[int, ...] = ()
    level: list[tuple[tuple[int, ...], np.ndarray, int]] = [((i,), maps[i], code[i]) for i in range(K)]
    for length in range(1, max_len + 1):
        scored = []
        for seq, P, cov in level:
            r = float(np.abs(np.linalg.eigvals(P)).max()) ** (1.0 / length) if P.size else 0.0
            scored.append((r, seq, P, cov))
            if cov == full and r > best + 1e-12:
                best, best_seq = r, seq
        if length == max_len:
            break
        scored.sort(key=lambda t: -t[0])
        if cover:
            keep = [t for t in scored if t[3] == full][:beam // 2]
            keep += [t for t in scored if t[3] != full][:beam - len(keep)]
        else:
            keep = scored[:beam]
        level = [(seq + (i,), maps[i] @ P, cov | code[i]) for _, seq, P, cov in keep for i in range(K)]
    return best, best_seq


def schedule_of(seq, bits, links) -> dict:
    """The periodic schedule (link -> :class:`Schedule`, period ``len(seq)``) that applies the map of
    pattern ``bits[seq[k]]`` at base step ``k`` (``seq`` in the order the maps act)."""
    return {name: Schedule(period=len(seq), deliver=tuple(k for k, i in enumerate(seq) if bits[i][e]))
            for e, name in enumerate(links)}


def _sdp_bound(maps, lo: float, hi: float, *, iters: int = 8, kappa: float = 1e4):
    """The ``X`` of the smallest ``gamma`` in ``[lo, hi]`` (bisection) with ``A_i^T X A_i <=
    gamma^2 X``, ``I <= X <= kappa I`` feasible (CLARABEL), or None."""
    import cvxpy as cp

    from .lmi import _common
    n = maps.shape[1]
    X = cp.Variable((n, n), symmetric=True)
    g2 = cp.Parameter(nonneg=True)
    t = cp.Variable()
    cons = [X >> np.eye(n), X << kappa * np.eye(n)]
    for A in maps:
        F = A.T @ X @ A - g2 * X
        cons.append((F + F.T) / 2 << -t * np.eye(n))
    prob = cp.Problem(cp.Maximize(t), cons)
    best = None
    a, b = lo, hi if math.isfinite(hi) else lo * 2 + 1
    for _ in range(iters):
        mid = 0.5 * (a + b)
        g2.value = mid ** 2
        try:
            status, _ = _common._solve(prob)
        except Exception:  # noqa: BLE001 - a solver failure leaves the numpy bounds
            break
        ok = X.value is not None and t.value is not None and float(t.value) > 0 and \
            _common._status_ok(status)[0]
        if ok:
            Xv = np.asarray(X.value)
            best, b = 0.5 * (Xv + Xv.T), mid
        else:
            a = mid
    return best


# =========================================================================== design
def certify_box_ms(ms: MeanSquare, h: float, lo, hi, *, kappa: float = 1e3):
    """Mean-square certificate of the gain box ``prod_i [lo_i, hi_i]`` under ``ms.laws``
    (i.i.d. loss): ``P > 0`` with ``sum_theta pi(theta) A_theta(c_v)^T P A_theta(c_v) < P`` at
    every vertex ``c_v``. ``A_theta(c)`` is multi-affine in ``c`` with weights that do not
    depend on ``theta``, so the condition at the vertices holds on the whole box (convexity of
    ``A -> A^T P A``), for every gain sequence in it: ``E[V(z_{k+1}) | z_k] < V(z_k)``.

    Returns ``(certified, reason, margin)``; ``margin = max_v lambda_max(E_v[A^T P A] - P) /
    lambda_max(P)`` re-checked in numpy on the essential coordinates (certificate.py's
    reduction of all vertex and pattern maps)."""
    from . import certificate as CE
    if ms.laws.bursts or ms.laws.schedules:
        raise ValueError("the mean-square cap is designed for i.i.d. loss only")
    lo, hi = CE._box(lo, hi)
    free = CE._free(lo, hi)
    if len(free) > CE.MAX_VERTEX_GAINS:
        return False, f"not certified: {len(free)} free gains (more than {CE.MAX_VERTEX_GAINS})", math.nan
    q = ms.q_static()
    bits = _bits(len(ms.links))
    pi = np.prod(np.where(bits, q, 1.0 - q), axis=1)
    keep = pi > 0
    vert_maps = []
    for _b, c in CE._corners(lo, hi, free):
        _, maps = ms.maps(h, c).all_maps()
        vert_maps.append(maps[keep])
    w = pi[keep]
    flat = [M for Ms in vert_maps for M in Ms]
    U, Y, _ = CE._reduce(flat)
    red = [[Y.T @ (U.T @ M @ U) @ Y for M in Ms] for Ms in vert_maps]
    n = Y.shape[1]
    if n == 0:
        return True, "certified (nilpotent in one step)", -1.0

    def adj(Ms, P):
        return sum(wk * (M.T @ P @ M) for wk, M in zip(w, Ms))
    # conditioning: the stochastic Lyapunov equation at the box centre's vertex mean
    centre = [sum(Ms[k] for Ms in red) / len(red) for k in range(len(w))]
    P0 = _stoch_lyap(centre, w)
    if P0 is None:
        return False, "not certified: the box centre is not mean-square stable", math.nan
    T = np.linalg.cholesky(0.5 * (P0 + P0.T)).T
    Ti = np.linalg.inv(T)
    tred = [[T @ M @ Ti for M in Ms] for Ms in red]

    def margin_of(X):
        return max(float(np.linalg.eigvalsh(0.5 * (F + F.T))[-1]) for F in
                   (adj(Ms, X) - X for Ms in tred)) / float(np.linalg.eigvalsh(X)[-1])
    X = np.eye(n)
    m = margin_of(X)
    if m > -1e-9:
        import cvxpy as cp

        from .lmi import _common
        Xv = cp.Variable((n, n), symmetric=True)
        t = cp.Variable()
        cons = [Xv >> np.eye(n), Xv << kappa * np.eye(n)]
        for Ms in tred:
            F = sum(wk * (M.T @ Xv @ M) for wk, M in zip(w, Ms)) - Xv
            cons.append((F + F.T) / 2 << -t * np.eye(n))
        prob = cp.Problem(cp.Maximize(t), cons)
        status, _ = _common._solve(prob, **CE._SETTINGS)
        if Xv.value is None:
            return False, f"not certified: no stochastic Lyapunov function (solver: {status})", math.nan
        X = 0.5 * (Xv.value + Xv.value.T)
        m = margin_of(X)
    if not m < -CE.RECHECK_RTOL:
        return False, (f"not certified: the numpy re-check gives lambda_max(E[A^T P A] - P) / "
                       f"lambda_max(P) = {m:.3g}"), m
    # the re-check in the reduced coordinates themselves (P = T^T X T)
    P = T.T @ X @ T
    m2 = max(float(np.linalg.eigvalsh(0.5 * (F + F.T))[-1]) for F in (adj(Ms, P) - P for Ms in red))
    if not m2 < 0:
        return False, f"not certified: the re-check in the essential coordinates gives {m2:.3g}", m
    return True, "certified", m


def _stoch_lyap(maps, w) -> np.ndarray | None:
    """``P`` with ``sum_k w_k A_k^T P A_k - P = -I`` (None if the mean-square operator is not stable)."""
    n = maps[0].shape[0]
    from . import budget
    budget.guard_dense(n * n, what="the mean-square certificate's second-moment operator",
                       copies=len(maps) + 3, advice="fewer followers or fewer lossy links")
    K = np.sum([wk * np.kron(A.T, A.T) for wk, A in zip(w, maps)], axis=0)
    try:      # stable in mean square iff the solution is positive definite (see MeanSquare.unstable)
        P = np.linalg.solve(np.eye(n * n) - K, np.eye(n).reshape(-1)).reshape(n, n)
    except np.linalg.LinAlgError:
        return None
    P = 0.5 * (P + P.T)
    return P if float(np.linalg.eigvalsh(P)[0]) > 0 else None


def design_cap_ms(scenario, h: float, laws: LinkLaws, *, settings: S.LoopSettings | None = None,
                  rtol: float = 1e-3, c_limit: float = 20.0) -> dict:
    """The largest ``c_max`` with the box ``[c_i(0), c_max]`` mean-square certified
    (:func:`certify_box_ms`) under ``laws``: bisection between ``max_i c_i(0)`` and the uniform
    ``c_star(h, p)`` (``rho_ms >= 1`` at a uniform vertex: necessary). ``c_max`` None: no cap
    works (not even the box at ``c_i(0)``)."""
    t0 = time.perf_counter()
    ms = MeanSquare(scenario, laws, _settings(scenario, settings))
    c0 = np.atleast_1d(np.asarray(scenario.initial.c, dtype=float))
    cst = critical_gain_ms(scenario, h, laws, c_min=float(c0.max()), c_max=c_limit, settings=settings)
    tried = []

    def cert(top):
        ok, why, m = certify_box_ms(ms, h, c0, np.maximum(c0, top))
        tried.append({"c_max": float(top), "certified": ok, "reason": why, "margin": m})
        return ok
    low = float(c0.max())
    out = {"h": float(h), "laws": laws.to_dict(), "c_star_ms": cst, "rho_ms_c0": ms.rho_ms(h, c0),
           "tried": tried}
    if not cert(low):
        return {**out, "c_max": None, "wall_s": time.perf_counter() - t0}
    high = c_limit if cst is None else cst * (1 - rtol)
    if high > low and cert(high):
        return {**out, "c_max": float(high), "wall_s": time.perf_counter() - t0}
    while high - low > rtol * high:
        mid = 0.5 * (low + high)
        if cert(mid):
            low = mid
        else:
            high = mid
    return {**out, "c_max": float(low), "wall_s": time.perf_counter() - t0}


# =========================================================================== the chart
#: the loss grid of the rho_ms(p, h) chart, and its largest number of steps h
P_CHART = tuple(np.round(np.linspace(0.0, 0.95, 12), 6))
H_CHART = 10


def _run_loss(run, links) -> dict | None:
    """``{"h", "loss"}`` of a run (a results folder or SimResult): its step and the mean loss
    of ``links`` (from its meta.json)."""
    label, res = S._read_run(run)
    meta = res.meta
    step = float(meta.get("h", meta.get("step", 0.0)))
    lk = meta.get("links") or {}
    vals = []
    for n in links:
        v = (lk.get(n) or {}).get("loss", 0.0)
        vals.append(float(v) if isinstance(v, (int, float)) else float(v.get("loss_rate", 0.0))
                    if isinstance(v, dict) else 0.0)
    return {"run": label or meta.get("scenario", ""), "h": step, "loss": float(np.mean(vals)) if vals else 0.0}


def analyse(scenario, *, laws: LinkLaws | None = None, loss: float | None = None, h=None, c=None,
            scheme=None, feedthrough=None, runs=(), observer_u=None, critical_loss: bool = False,
            c_chart: float | None = None):
    """:func:`bipcons.stability.analyse` (``rho`` loss-free, unchanged) with, under the link
    laws (default the scenario's own), ``rho_ms`` on the same ``(h, c)`` grid and the
    mean-square decay rate; with ``critical_loss``: ``p_star(h)`` at the uniform gain
    ``c_chart`` (default ``max_i c_i(0)``) on a subsample of at most :data:`H_CHART` steps of
    the grid, and ``rho_ms(p, h)`` there for the chart (:func:`bipcons.plot.mss_chart`). The
    loss ``p`` is put on the links of the laws' i.i.d. loss, or every agent link when none.
    ``loss``: i.i.d. loss on every agent link (instead of ``laws``). Without link laws (and
    without ``critical_loss``) the result is exactly :func:`bipcons.stability.analyse`'s.
    """
    from .orchestrator.network import link_names
    res = S.analyse(scenario, h=h, c=c, scheme=scheme, feedthrough=feedthrough, runs=runs,
                    observer_u=observer_u)
    laws = laws if laws is not None else LinkLaws.of(scenario, loss=loss)
    st = S.LoopSettings.of(scenario, scheme=scheme, feedthrough=feedthrough, observer_u=observer_u)
    names = link_names(scenario.graph, scenario.gains.leader_observer)
    on = tuple(sorted(laws.loss)) or tuple(sorted(n for n, a in names.items() if a and not n.startswith("leader")))
    if laws.unmodelled:
        res.settings["unmodelled"] = (f"quantizers on {', '.join(laws.unmodelled)}: not in rho_ms (the "
                                      "sector bound is not implemented)")
    if laws.empty and not critical_loss:
        return res
    t0 = time.perf_counter()
    ms = MeanSquare(scenario, laws if not laws.empty else laws.replace_loss(0.5, on), st)
    brackets: list = []

    def one(hh, cc):
        if laws.empty:
            return S.spectral_radius(scenario, hh, cc, st) ** 2
        ms.last_markov = None
        v = ms.rho_ms(hh, cc, laws)
        b = ms.last_markov
        brackets.append(None if b is None or b.exact else b)
        return v
    rms = np.array([[one(hh, cc) for cc in res.c] for hh in res.h])
    res.rho_ms = rms
    mss: dict = {"laws": laws.to_dict(), "rule": "rho_ms = spectral radius of E[A kron A] per base step "
                 "(Markov jump operator for Gilbert-Elliott links, composed over the hyper-period for "
                 "schedules); mean-square stable iff rho_ms < 1; E||z_k||^2 ~ rho_ms^k",
                 "decay_ms": [[(-math.log(v) / (2 * hh) if 0 < v < 1 else None) for v in row]
                              for hh, row in zip(res.h.tolist(), rms.tolist())],
                 "decay_rule": "mean-square decay rate -ln(rho_ms) / (2 h) [1/s] (null when rho_ms >= 1)",
                 "structure": "affine in the deliveries" if ms.stages() <= 1 else
                 "multi-affine (every pattern enumerated)"}
    if any(b is not None for b in brackets):
        it = iter(brackets)
        mss["rho_ms_bracket"] = [[(lambda b: None if b is None else [b.lo, b.up])(next(it)) for _ in res.c]
                                 for _ in res.h]
        mss["rho_ms_bracket_rule"] = (
            "where not null, rho_ms is not exact: the Markov jump operator at this size is bracketed, "
            "lo = rho(first-moment operator)^2 <= rho_ms <= up (Collatz-Wielandt from power sums), and "
            "rho_ms holds up (mean-square stable if up < 1, unstable if lo >= 1)")
    if critical_loss:
        cc = float(np.max(scenario.initial.c)) if c_chart is None else float(c_chart)
        idx = np.unique(np.linspace(0, len(res.h) - 1, min(H_CHART, len(res.h))).round().astype(int))
        hs = res.h[idx]
        base = dataclasses.replace(laws, loss={k: v for k, v in laws.loss.items() if k not in on})
        top = base.replace_loss(0.5, on)
        msp = MeanSquare(scenario, top, st)
        grid = [[msp.rho_ms(hh, cc, base.replace_loss(p, on)) for p in P_CHART] for hh in hs]
        pst = [critical_loss_of(msp, hh, cc, base, on) for hh in hs]
        mss.update({"c": cc, "h": hs.tolist(), "p": list(P_CHART), "rho_ms_ph": grid, "p_star": pst,
                    "on": ", ".join(on) if len(on) <= 3 else f"{len(on)} links",
                    "links_p": list(on),
                    "p_star_rule": "smallest i.i.d. loss p on the links_p with rho_ms >= 1 at uniform c, "
                                   "scanned on P_SCAN then bisected (rtol 1e-4); null if none below 0.999",
                    "runs": [q for q in (_run_loss(r, on) for r in runs) if q is not None]})
    mss["wall_s"] = time.perf_counter() - t0
    res.mss = mss
    res.settings["frozen"] = (res.settings["frozen"].split(";")[0] + "; leader observer, theta_hat, leader "
                              "and faults exogenous; rho: loss-free links; rho_ms: under the link laws "
                              "in mss.laws")
    return res


def critical_loss_of(ms: MeanSquare, h: float, c, base: LinkLaws, on, scan=P_SCAN,
                     stats: dict | None = None) -> float | None:
    """:func:`critical_loss` on an analysis already built (``ms`` with ``on`` among its links).
    ``stats`` (a dict, optional) gets the number of decisions and of Stein solves."""
    def count(st):
        if stats is not None:
            stats["decisions"] = stats.get("decisions", 0) + 1
            stats["solves"] = stats.get("solves", 0) + (st.solves if st is not None else 0)

    def f(p):
        ms.last_stein = None
        out = 1.0 if ms.unstable(h, c, base.replace_loss(p, on)) else 0.0
        count(ms.last_stein)
        return out
    prev = None
    for p in scan:
        if f(float(p)) >= 1.0:
            if prev is None:
                return float(p)
            pm = ms.maps(h, c)
            if pm.maps is None and pm.dim >= STEIN_MIN and pm.dim * (pm.dim + 1) // 2 > DENSE_MAX:
                return _stein_crossing(ms, pm, h, c, base, on, prev, float(p), count)
            return S._bisect(f, prev, float(p))
        prev = float(p)
    return None


def _stein_crossing(ms: MeanSquare, pm: PatternMaps, h, c, base: LinkLaws, on, lo: float, hi: float,
                    count) -> float:
    """The loss in ``[lo, hi]`` (stable at ``lo``, not at ``hi``) where ``rho_ms`` crosses 1, by
    Brent's method on ``psi(p) = rho(M_p(1)) - 1`` (:class:`_Stein`: ``rho_ms(p) < 1`` iff
    ``rho(Abar_p)^2 < 1`` and ``psi(p) < 0``; ``psi`` is continuous where ``rho(Abar_p) < 1``,
    and set to 1 where not) to ``1e-6 hi``, instead of bisecting the decision: near the critical
    loss ``M`` has a cluster of eigenvalues near 1 and GMRES needs about ``m`` iterations, so
    ``M`` is formed (``m`` solves) and a handful of its eigenvalues replace the 10 to 14 halvings."""
    import scipy.optimize

    def psi(p):
        laws = base.replace_loss(p, on)
        st = ms.stein(pm, ms.q_static(laws))
        out = 1.0 if not st.rho_S < 1.0 else float(np.abs(np.linalg.eigvals(st.M(1.0))).max()) - 1.0
        count(st)
        return out
    a, b = psi(lo), psi(hi)
    if not (a < 0 <= b):          # the decisions and the eigenvalues disagree: bisect the decision
        return S._bisect(lambda p: 1.0 if psi(p) >= 0 else 0.0, lo, hi)
    return float(scipy.optimize.brentq(psi, lo, hi, xtol=1e-6 * hi, rtol=1e-12))


def design_text(scenario, design: dict) -> str:
    """``scenario`` at the design's step with its i.i.d. loss and ``gains.c_max`` (rounded down to
    6 digits: a smaller box, still certified) as the text of a complete scenario file, whose header
    :func:`bipcons.api.written_by_design` recognises (``design --write`` replaces only such a file)."""
    from .tomlfile import dumps
    c_max = design["c_max"]
    digits = 10 ** (5 - math.floor(math.log10(c_max)))
    c_max = max(math.floor(c_max * digits) / digits, float(np.max(scenario.initial.c)))
    comm = scenario.communication.replace(h=design["h"], links={
        **{k: {"delay": v.delay, "loss": v.loss} for k, v in scenario.communication.links.items()},
        **{n: {"loss": p} for n, p in design["laws"]["loss"].items()}})
    s = scenario.replace(name=f"{scenario.name}_h{design['h'] * 1e3:g}ms_ms", communication=comm,
                         gains=dataclasses.replace(scenario.gains, c_max=c_max))
    header = (f"Scenario {s.name!r} written by bipcons design from {scenario.path or 'a scenario'} (--loss):\n"
              f"the step h = {design['h']:g} s, i.i.d. loss on {len(design['laws']['loss'])} links and the cap "
              f"gains.c_max = {c_max!r}: c_i in [c_i(0), c_max] is mean-square certified (a stochastic Lyapunov "
              f"function P with E[A^T P A] < P at every vertex of the gain box). See docs/stability.md.")
    return dumps(s.to_data(), header=header)
