"""Quantized links in the analysis: the sector bound of a logarithmic quantizer and the ultimate
bound of a uniform one (issue 23, item 1 last bullet), on the step map of :mod:`bipcons.stability`.

**Where the quantizer acts.** The master quantizes the value sent on a link, before the FIFO and
the hold (:data:`bipcons.linkmodels.RULES` ``"quantizer"``). Build the step map with the
quantized links as *analysed* links (:class:`bipcons.mss.MeanSquare`: their held values join the
state as ``last:<target>``) and take the all-delivered map ``A1 = A0 + sum_e B_e``. For an entry
``j`` of link ``e`` (one transmitted scalar) with held state ``l_j``: the next held value is the
value delivered, so ``c_j = A1[l_j, :]`` is the row that gives the delivered value from the
state, and ``g_j = A0[:, l_j]`` (the map with the link holding reads the slot only through
``l_j``) is how the next state depends on the slot. Quantizing the entry, ``q(v) = v + w_j``,
gives ``z+ = A1 z + G w`` with ``G = [g_j]`` and ``v = C z`` (``C`` the rows ``c_j``).

* **logarithmic** (density ``rho_q``): ``|q(v) - v| <= d |v|``, ``d = (1 - rho_q) / (1 + rho_q)``
  (Fu & Xie 2005), so ``w_j = Delta_j c_j z`` with ``|Delta_j| <= d``, time-varying: the step map
  is ``A1 + G Delta C``. Robust stability for every such sequence is certified by the
  S-procedure with diagonal multipliers: ``P > 0``, ``T = diag(tau_j) >= 0`` with

      [A1^T P A1 - P + d^2 C^T T C,  A1^T P G ]
      [G^T P A1,                     G^T P G - T]  < 0

  (then ``V = z^T P z`` decreases along every quantized path). It is a *sufficient* condition
  (the sector bound forgets which levels exist, and a quadratic ``V`` with diagonal multipliers
  is one choice): conservative. :func:`certified_density` bisects the smallest density it
  certifies.
* **uniform** (step ``D``): ``|w_j| <= D / 2``, a bounded input. When ``rho(A1) < 1`` every state
  component is ultimately bounded by ``b_i = D / 2 * sum_{t >= 0} sum_j |(A1^t G)_{ij}|`` (the
  l1 norm of the impulse response from the quantization errors), and along any path
  ``|z_k,i| <= |(A1^k z0)_i| + b_i``. Exact as a bound over all error sequences (the worst
  sequence, ``w`` the signs of the impulse response, attains it as ``k -> infinity``),
  conservative for the quantizer itself (its errors are not free).

Links from the leader carry exogenous values (zero in the map): their quantization is not
analysed here (named in the result). Random or scheduled links together with quantizers are not
analysed (refused in one line).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from . import mss as Q
from . import stability as S

__all__ = ["QuantizedMap", "quantized_map", "sector_certificate", "certified_density", "ultimate_bound",
           "analyse", "density_of", "sector_of", "MAX_POINTS"]

#: most (h, c) points of one analysis from the command line (each is an LMI bisection)
MAX_POINTS = 5
#: the impulse response is summed until ||A^t G|| falls below this fraction of its first term
TAIL_RTOL = 1e-12
#: most terms of that sum (a loop this slow has no useful bound)
MAX_TERMS = 200_000
#: the LMI is strict: lambda_max of the block matrix re-checked in numpy below -this * lambda_max(P)
RECHECK = 1e-9


def sector_of(density: float) -> float:
    """``d = (1 - rho_q) / (1 + rho_q)``."""
    return (1.0 - density) / (1.0 + density)


def density_of(d: float) -> float:
    """The density of sector ``d``: ``rho_q = (1 - d) / (1 + d)``."""
    return (1.0 - d) / (1.0 + d)


@dataclasses.dataclass
class QuantizedMap:
    """``z+ = A z + G w``, ``v = C z``: the loss-free step map with the quantization errors ``w``
    of the transmitted values ``v`` (one column of ``G`` / row of ``C`` per quantized entry)."""

    A: np.ndarray
    G: np.ndarray
    C: np.ndarray
    entries: list          # per column: (link, held-state name)
    names: list            # the state's names (bipcons.stability.StepMap.names, with last:...)

    def step(self, z: np.ndarray, q) -> np.ndarray:
        """One step with each transmitted value quantized by ``q`` (a callable), ``z`` (n,) or
        (n, paths)."""
        v = self.C @ z
        return self.A @ z + self.G @ (q(v) - v)


def quantized_map(scenario, h: float, c, links, *, settings: S.LoopSettings | None = None) -> QuantizedMap:
    """The :class:`QuantizedMap` of ``scenario`` at ``(h, c)`` with quantizers on ``links``."""
    links = tuple(sorted(n for n in links if not n.startswith("leader")))
    if not links:
        raise ValueError("no quantized agent link (quantizers on links from the leader act on exogenous values)")
    laws = Q.LinkLaws(loss={n: 0.5 for n in links})
    ms = Q.MeanSquare(scenario, laws, settings or S.LoopSettings.of(scenario))
    if ms.stages() > 1:
        raise ValueError("quantized links delivered at several points of one step (Gauss-Seidel, or actuation "
                         "links beside agent links under Jacobi with feedthrough): a value sent later reads "
                         "earlier quantized ones; not analysed (quantize one group of links)")
    pm = ms.maps(h, c)
    names = ms.names
    B = pm.Bs
    A1 = pm.A0 + B.sum(axis=0)
    cols, rows, entries = [], [], []
    for e, n in enumerate(ms.links):
        held = [i for i, nm in enumerate(names) if nm.startswith("last:") and abs(B[e][i, i] + 1.0) < 1e-9]
        if not held:
            raise RuntimeError(f"link {n}: no held state found in the step map")
        for i in held:
            cols.append(pm.A0[:, i])
            rows.append(A1[i, :])
            entries.append((n, names[i]))
    return QuantizedMap(A=A1, G=np.stack(cols, axis=1), C=np.stack(rows), entries=entries, names=list(names))


def _lmi_margin(qm: QuantizedMap, d: float, P: np.ndarray, tau: np.ndarray) -> float:
    """``lambda_max`` of the S-procedure block matrix over ``lambda_max(P)`` (numpy)."""
    A, G, C = qm.A, qm.G, qm.C
    M = np.block([[A.T @ P @ A - P + d * d * C.T @ np.diag(tau) @ C, A.T @ P @ G],
                  [G.T @ P @ A, G.T @ P @ G - np.diag(tau)]])
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[-1]) / float(np.linalg.eigvalsh(P)[-1])


def _reduced(qm: QuantizedMap) -> QuantizedMap:
    """The map on the coordinates the quantized dynamics reaches and reads (``certificate._reduce``
    over ``A`` and ``G C``): a nilpotent or unread part carries no energy."""
    from .certificate import _basis
    fam = [qm.A, qm.G @ qm.C]
    U = _basis(np.hstack(fam + [qm.G]))
    Y = _basis(np.hstack([(U.T @ M @ U).T for M in fam] + [(qm.C @ U).T]))
    V = U @ Y
    return QuantizedMap(A=V.T @ qm.A @ V, G=V.T @ qm.G, C=qm.C @ V, entries=qm.entries, names=[])


def _problem(r: QuantizedMap, kappa: float):
    """The S-procedure LMI of the reduced map with the sector ``d^2`` a parameter (compiled once,
    solved again for each ``d`` of a bisection)."""
    import cvxpy as cp
    n, m = r.A.shape[0], r.G.shape[1]
    P = cp.Variable((n, n), symmetric=True)
    tau = cp.Variable(m, nonneg=True)
    t = cp.Variable()
    d2 = cp.Parameter(nonneg=True)
    A, G, C = r.A, r.G, r.C
    M = cp.bmat([[A.T @ P @ A - P + d2 * (C.T @ cp.diag(tau) @ C), A.T @ P @ G],
                 [G.T @ P @ A, G.T @ P @ G - cp.diag(tau)]])
    cons = [P >> np.eye(n), P << kappa * np.eye(n), (M + M.T) / 2 << -t * np.eye(n + m)]
    return cp.Problem(cp.Maximize(t), cons), P, tau, d2


def sector_certificate(qm: QuantizedMap, d: float, *, kappa: float = 1e6, _cache: dict | None = None):
    """``(certified, P, tau, margin)``: the S-procedure LMI at sector ``d`` (CLARABEL) on the
    reduced map, the margin re-checked in numpy (< 0 means certified)."""
    from .lmi import _common
    cache = {} if _cache is None else _cache
    if "r" not in cache:
        cache["r"] = _reduced(qm)
    r = cache["r"]
    n, m = r.A.shape[0], r.G.shape[1]
    if n == 0:
        return True, np.zeros((0, 0)), np.zeros(m), -1.0
    if "prob" not in cache:
        cache["prob"] = _problem(r, kappa)
    prob, P, tau, d2 = cache["prob"]
    d2.value = float(d) ** 2
    try:
        status, _ = _common._solve(prob)
    except Exception:  # noqa: BLE001 - a solver failure is 'not certified'
        return False, None, None, math.nan
    if P.value is None or tau.value is None:
        return False, None, None, math.nan
    Pv = 0.5 * (P.value + P.value.T)
    tv = np.maximum(np.asarray(tau.value, dtype=float), 0.0)
    if float(np.linalg.eigvalsh(Pv)[0]) <= 0:
        return False, Pv, tv, math.nan
    margin = _lmi_margin(r, d, Pv, tv)
    return bool(margin < -RECHECK and _common._status_ok(status)[0]), Pv, tv, margin


def certified_density(qm: QuantizedMap, *, rtol: float = 1e-2) -> float | None:
    """The smallest logarithmic density ``rho_q`` the sector certificate accepts (bisection on
    ``d`` to ``rtol``; certified sets are nested in ``d``), or None when not even ``d -> 0`` is
    certified (the loss-free loop itself is not stable)."""
    cache: dict = {}
    if not sector_certificate(qm, 1e-6, _cache=cache)[0]:
        return None
    lo, hi = 1e-6, 1.0           # d = 1 is density 0 (every value may be sent as 0)
    if sector_certificate(qm, hi, _cache=cache)[0]:
        return 0.0
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        if sector_certificate(qm, mid, _cache=cache)[0]:
            lo = mid
        else:
            hi = mid
    return density_of(lo)


def ultimate_bound(qm: QuantizedMap, step: float, rows=None) -> np.ndarray | None:
    """``b_i = step / 2 * sum_t sum_j |(A^t G)_{ij}|`` for the state rows ``rows`` (default all);
    None when ``rho(A) >= 1`` (no ultimate bound)."""
    if float(np.abs(np.linalg.eigvals(qm.A)).max()) >= 1.0:
        return None
    rows = np.arange(qm.A.shape[0]) if rows is None else np.asarray(rows)
    M = qm.G.copy()
    acc = np.zeros(len(rows))
    first = max(float(np.abs(M).sum()), 1e-300)
    for _ in range(MAX_TERMS):
        acc += np.abs(M[rows]).sum(axis=1)
        M = qm.A @ M
        if float(np.abs(M).sum()) < TAIL_RTOL * first:
            return acc * step / 2.0
    return None


def analyse(scenario, quantizers: dict, points, *, settings: S.LoopSettings | None = None) -> dict:
    """The quantizer analysis at each ``(h, c)``: ``quantizers`` maps link -> Quantizer (the
    scenario's or the option's). Logarithmic ones: the sector certificate at their sector bound
    (the largest one, on every quantized entry) and the smallest certified density; uniform ones:
    the ultimate bound of the consensus error (the plants' states, the leader at rest) for the
    largest step."""
    t0 = time.perf_counter()
    agent = {n: q for n, q in quantizers.items() if not n.startswith("leader")}
    out: dict = {"links": sorted(agent), "leader_links_not_analysed": sorted(set(quantizers) - set(agent)),
                 "rule": ("log quantizer: sector [1 - d, 1 + d], d = (1 - density)/(1 + density), on every "
                          "quantized value; certified by a quadratic Lyapunov function with diagonal "
                          "S-procedure multipliers (sufficient, conservative). uniform quantizer: errors "
                          "|w| <= step/2; ultimate bound of each state = step/2 x the l1 norm of the impulse "
                          "response from the errors (exact over all error sequences, conservative for the "
                          "quantizer)"), "points": []}
    logs = [q for q in agent.values() if q.kind == "log"]
    unis = [q for q in agent.values() if q.kind == "uniform"]
    for h, c in points:
        qm = quantized_map(scenario, h, c, agent, settings=settings)
        plant = [i for i, nm in enumerate(qm.names) if nm.startswith("plant") and ":x[" in nm]
        cv = np.broadcast_to(np.asarray(c, dtype=float), (scenario.n_followers,))
        pt: dict = {"h": float(h), "c": float(cv[0]) if np.all(cv == cv[0]) else cv.tolist(),
                    "entries": len(qm.entries), "rho": float(np.abs(np.linalg.eigvals(qm.A)).max())}
        if logs:
            dens = min(float(q.density) for q in logs)
            d = sector_of(dens)
            ok, _, _, margin = sector_certificate(qm, d)
            pt["log"] = {"density": dens, "sector": d, "certified": ok,
                         "margin": None if not math.isfinite(margin) else margin,
                         "certified_density": certified_density(qm)}
        if unis:
            D = max(float(q.step) for q in unis)
            b = ultimate_bound(qm, D, plant)
            pt["uniform"] = {"step": D, "bound_delta_max": None if b is None else float(b.max()),
                             "bound_delta": None if b is None else b.tolist(),
                             "states": [qm.names[i] for i in plant]}
        out["points"].append(pt)
    out["wall_s"] = time.perf_counter() - t0
    return out
