"""The step map of identical agents, decomposed: ``N`` small eigenproblems instead of one large.

With the gains frozen, the follower's latched input is ``u_i = -c_i K1 phi_i - (local terms)``,
``phi_i = sum_j (L_G)_ij xh_j`` (SPEC 9), and everything else the master does in one step is
local to an agent. When the master reads every ``xh_j`` at the same communication point as the
follower's own (Jacobi, the declared feedthrough honoured, no link delay, no multi-rate period,
no weight event), the step map is, up to copies of states the master keeps (the output bus)
and a reordering of the states,

    M(h, c) = I_N (x) Phi(h) + (diag(c) L_G) (x) Gamma(h)

with the per-agent ``Phi`` and ``Gamma`` of one follower pinned to the leader: its own map is
``Phi + c g Gamma`` for a pinning gain ``g``, so two maps of that one-follower network
(:func:`agent_map`, run through the same real master as :func:`bipcons.stability.step_map`)
give both.

**When the spectrum is the union (exactly).** Let ``diag(c) L_G = Q T Q^*`` be a Schur form
(``Q`` unitary, ``T`` upper triangular with the eigenvalues ``mu_k`` of ``diag(c) L_G`` on its
diagonal). Then ``(Q (x) I)^* M (Q (x) I) = I (x) Phi + T (x) Gamma`` is block upper triangular
with diagonal blocks ``Phi + mu_k Gamma``: the spectrum of ``M`` is the union over ``k`` of the
spectra of ``Phi + mu_k Gamma`` for **every** ``L_G`` and every gain vector ``c``, diagonalisable
or not (the copies the master keeps add zero eigenvalues only). The non-normal part of
``diag(c) L_G`` (the strictly upper part of ``T``) couples the blocks: it does not move the
eigenvalues but it does change norms and transients, so this decomposition answers spectral
questions (``rho``, ``c*(h)``, whether the spectrum is inside a disk) and **not** Lyapunov or norm
questions (the certificate keeps the whole map). Numerically: the ``mu_k`` are computed to
``eps ||L_G|| kappa(V)`` for a diagonalisable ``diag(c) L_G`` with eigenvector matrix ``V``; a
defective one (Jordan blocks of size ``m``) has eigenvalues sensitive to ``eps^(1/m)``, which
:func:`spectrum` inherits (as ``numpy.linalg.eigvals`` of the whole map would). Tests check the
union against the whole map's spectrum at N = 6 and 12, for uniform and heterogeneous gains.

Other masters (Gauss-Seidel, feedthrough not honoured, delays, periods, weight events) couple
values of different communication points and do not have this form: :func:`exact_for` says why,
and callers keep the whole map there.
"""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

__all__ = ["AgentMap", "exact_for", "agent_map", "spectrum", "spectral_radius", "outside",
           "DECOMPOSE_ABOVE"]

#: networks with more followers use the decomposition where it is exact (smaller ones keep the
#: whole map, so every number of the paper and of the small scenarios is unchanged)
DECOMPOSE_ABOVE = 8


@dataclass(frozen=True, eq=False)
class AgentMap:
    """``Phi``, ``Gamma`` of one agent at the step ``h`` (``M = I (x) Phi + (diag(c) L_G) (x)
    Gamma``) and the eigenvalues ``lam`` of ``L_G``."""

    h: float
    Phi: np.ndarray
    Gamma: np.ndarray
    L_G: np.ndarray
    steps: int = 1
    _cache: dict = dataclasses.field(default_factory=dict, repr=False)

    def eigvals(self, c) -> np.ndarray:
        """Every eigenvalue of ``M(h, c)`` but the zeros of the master's copies: the union over
        the eigenvalues ``mu_k`` of ``diag(c) L_G`` of those of ``Phi + mu_k Gamma``."""
        c = np.broadcast_to(np.asarray(c, dtype=float), (self.L_G.shape[0],))
        if np.all(c == c[0]):        # uniform: c lambda(L_G), the eigenvalues of L_G kept
            if "lam" not in self._cache:
                self._cache["lam"] = np.linalg.eigvals(self.L_G)
            mu = c[0] * self._cache["lam"]
        else:
            mu = np.linalg.eigvals(c[:, None] * self.L_G)
        blocks = self.Phi[None, :, :] + mu[:, None, None] * self.Gamma[None, :, :]
        return np.linalg.eigvals(blocks).ravel()


def exact_for(scenario, st) -> str | None:
    """``None`` when the master of ``st`` (a :class:`bipcons.stability.LoopSettings`) has the
    Kronecker form above for ``scenario``; else the reason it has not."""
    if st.scheme != "jacobi":
        return f"the {st.scheme} master reads some neighbours after they stepped"
    if not st.feedthrough:
        return "a master that does not honour the feedthrough reads the neighbours' xh one step late"
    if st.delays:
        return "link delays hold samples of earlier steps"
    if any(int(p) != 1 for p in st.periods.values()):
        return "multi-rate periods"
    if st.weights:
        return "weight events change the graph in the connections"
    if st.order is not None:
        return "a given order"
    if st.observer_u != "reported":
        return "observer_u = 'recomputed'"
    if scenario.gains.leader_observer != "central":
        return "the distributed leader observer"
    return None


def _probe(scenario):
    """One follower of ``scenario`` pinned to the leader with ``g = 1`` (its own ``varrho``,
    hence its ``K1``, kept). The scenario's settings per link or instance (links, events,
    periods, offsets) name the other followers too and are not the probe's: the maps built from
    it take the master's settings from the caller's ``LoopSettings``, which :func:`exact_for` checked."""
    from .graph import SignedDigraph
    ini = scenario.initial
    first = {k: np.asarray(getattr(ini, k))[:1] for k in ("x", "xh", "zh", "xh0", "theta_hat", "c")}
    comm = dataclasses.replace(scenario.communication, links={}, events=(), periods={}, offsets={})
    return scenario.replace(
        name=f"{scenario.name}_agent", graph=SignedDigraph(np.zeros((1, 1)), np.ones(1)),
        d=np.ones(1, dtype=int), initial=dataclasses.replace(ini, **first), communication=comm,
        faults=scenario.faults[:1], gains=dataclasses.replace(scenario.gains, varrho=float(scenario.gains.varrho)))


_CACHE: OrderedDict = OrderedDict()
_LOCK = threading.Lock()
_PROBES: dict = {}
_GRAPHS: dict = {}


def _graph_cache(scenario) -> dict:
    """A dict kept per scenario object: the eigenvalues of its ``L_G`` (the same at every h)."""
    got = _GRAPHS.get(id(scenario))
    if got is None or got[0] is not scenario:
        got = (scenario, {})
        _GRAPHS.clear()
        _GRAPHS[id(scenario)] = got
    return got[1]


def _probes(scenario):
    """:func:`_probe` of ``scenario``, made once per scenario object."""
    got = _PROBES.get(id(scenario))
    if got is None or got[0] is not scenario:
        got = (scenario, _probe(scenario))
        _PROBES.clear()
        _PROBES[id(scenario)] = got
    return got[1]


def agent_map(scenario, h: float, st, *, Lbar=None) -> AgentMap:
    """``Phi``, ``Gamma`` at the step ``h`` from two maps of the one-follower network
    (``c = 1`` and ``2``, pinning 1: ``M(c) = Phi + c Gamma``, affine in ``c``); with ``Lbar``,
    for that observer gain instead of the scenario's (only the one-follower network is
    rebuilt). Raises ``ValueError`` when :func:`exact_for` does not hold."""
    why = exact_for(scenario, st)
    if why is not None:
        raise ValueError(f"the step map has no Kronecker form here: {why}")
    lkey = None if Lbar is None else np.asarray(Lbar, dtype=float).tobytes()
    key = (id(scenario), float(h), st.key(), lkey)
    with _LOCK:
        got = _CACHE.get(key)
        if got is not None and got[0] is scenario:
            return got[1]
    from .stability import step_map
    probe = _probes(scenario)
    if Lbar is not None:
        # a candidate gain of the observer search (bipcons.lmi.step_observer), hundreds per
        # design: the probe, a one-follower copy of a validated scenario, with only Lbar replaced,
        # is built without validating it again (that was 23 ms of the 36 ms per gain at N = 50)
        from .scenario import unchecked
        with unchecked():
            probe = probe.replace(gains=dataclasses.replace(probe.gains, Lbar=np.asarray(Lbar, dtype=float)))
    one = step_map(probe, h, 1.0, st)
    two = step_map(probe, h, 2.0, st).M
    gamma = two - one.M
    am = AgentMap(h=float(h), Phi=one.M - gamma, Gamma=gamma, L_G=scenario.graph.laplacian_g,
                  steps=one.steps, _cache=_graph_cache(scenario))
    with _LOCK:
        _CACHE[key] = (scenario, am)
        while len(_CACHE) > 64:
            _CACHE.popitem(last=False)
    return am


def spectrum(scenario, h: float, c, st, *, Lbar=None) -> np.ndarray:
    """The spectrum of :func:`bipcons.stability.step_map` but zeros of the master's copies (see
    above); ``Lbar`` as :func:`agent_map`'s."""
    return agent_map(scenario, h, st, Lbar=Lbar).eigvals(c)


def spectral_radius(scenario, h: float, c, st) -> float:
    """``rho(h, c)`` per base step from the decomposition."""
    return float(np.abs(spectrum(scenario, h, c, st)).max())


def outside(scenario, h: float, c, st, gamma: float, beta: float, *, Lbar=None) -> float:
    """``max |lambda - a| / r`` over the spectrum (the disk ``[-beta, gamma]``, as
    :func:`bipcons.certificate._outside`), from the decomposition."""
    from .certificate import _outside_of
    return _outside_of(spectrum(scenario, h, c, st, Lbar=Lbar), gamma, beta)
