"""Dimensions and meaning of a parsed scenario file (after :mod:`bipcons.schema`).

Each ``check_*`` takes the tables it needs (and what earlier checks found: ``n``, ``N``...) and
returns the checked values as frozen arrays, or raises :class:`~bipcons.fieldpath.FieldError`
naming the field and what was expected (``graph.pinning: expected N = 4 entries (one per
follower, N from graph.adjacency), got 3``). :func:`bipcons.scenario.from_data` runs them part by
part, collects every problem and builds the dataclasses from what they return.
"""

from __future__ import annotations

import json

import numpy as np

from .checks import spd_problem
from .errors import AssumptionError, GraphError, ProfileSpecError
from .fieldpath import FieldError, check_field_path
from .graph import SignedDigraph
from .profiles import Constant, Profile, from_spec
from .schema import MAX_FOLLOWERS, AgentsT, FaultT, FileT, GainsT, GraphT, InitialT, LeaderT, ReferenceT
from .timing import MAX_REFERENCE_DT, integer_ratio, too_many_steps

__all__ = ["frozen", "need_shape", "spd", "check_agents", "check_graph", "check_gain_shapes",
           "check_varrho", "check_c0", "check_cap", "check_leader", "check_faults",
           "check_profiles_finite", "check_initial", "check_timing", "check_unspecified"]


def frozen(a) -> np.ndarray:
    """``a`` as a read-only float array."""
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _shape_error(field: str, got: tuple, expected: tuple, why: str) -> FieldError:
    exp = "(" + ", ".join(str(e) for e in expected) + ("," if len(expected) == 1 else "") + ")"
    return FieldError(field, f"expected shape {exp} ({why}), got {tuple(got)}")


def need_shape(field, arr, expected, why):
    """``arr`` must have the shape ``expected`` (``why``: where its sizes come from)."""
    if arr.shape != tuple(expected):
        raise _shape_error(field, arr.shape, expected, why)


def spd(field: str, P: np.ndarray, n: int, why: str | None = None):
    """``P`` must be a symmetric positive-definite (n, n) matrix (``why``: where n comes from)."""
    need_shape(field, P, (n, n), why or f"n = {n} from agents.A")
    problem = spd_problem(P)  # the reason text of bipcons.checks, after the field path
    if problem:
        raise FieldError(field, problem)


def _multiple_of(x: float, h: float) -> bool:
    return (integer_ratio(x, h) or 0) >= 1


def _profile(spec, path: str) -> Profile:
    try:
        return from_spec(spec, path)
    except ProfileSpecError as e:
        raise FieldError(e.path or path, e.detail) from None


def _check_finite(profile: Profile, path: str, t_end: float) -> None:
    """A profile must stay finite over the horizon (``slope = 1e307`` overflows by t = 20)."""
    t = np.linspace(0.0, t_end, 2001)
    with np.errstate(all="ignore"):
        v = np.asarray(profile(t), dtype=float)
    bad = np.flatnonzero(~np.isfinite(v))
    if len(bad):
        raise FieldError(path, f"the profile is not finite at t = {t[bad[0]]:g} (value "
                         f"{v[bad[0]]:g}); it must stay finite over [0, reference.t_end = "
                         f"{t_end:g}]")


# --------------------------------------------------------------------------- the parts
def check_agents(t: AgentsT) -> tuple[np.ndarray, ...]:
    """``(A, B, C, E)``: shapes, and the assumptions of SPEC section 2."""
    A, B, C, E = t.A, t.B, t.C, t.E
    if A.shape[0] != A.shape[1]:
        raise FieldError("agents.A", f"expected a square (n, n) matrix, got shape {A.shape}")
    n = A.shape[0]
    if B.shape[0] != n:
        raise _shape_error("agents.B", B.shape, (n, "m"), f"n = {n} from agents.A")
    if C.shape[1] != n:
        raise _shape_error("agents.C", C.shape, ("p", n), f"n = {n} from agents.A")
    if E.shape[0] != n:
        raise _shape_error("agents.E", E.shape, (n, "q"), f"n = {n} from agents.A")
    from .lmi import check_assumptions  # lazily: lmi is the heavy module (cvxpy inside)
    try:
        check_assumptions(A, B, C, E)
    except AssumptionError as e:
        raise FieldError("agents", str(e)) from None
    return tuple(map(frozen, (A, B, C, E)))


def _adjacency(t: GraphT, adj: np.ndarray) -> np.ndarray:
    """The adjacency matrix as given (``graph.adjacency``, ``adj``)."""
    if t.n_followers is not None:
        raise FieldError("graph.n_followers", "only used with graph.edges (the size of "
                         "graph.adjacency gives N)")
    if adj.shape[0] != adj.shape[1]:
        raise FieldError("graph.adjacency", f"expected a square (N, N) matrix, got shape "
                         f"{adj.shape}")
    for i in range(adj.shape[0]):
        if adj[i, i] != 0:
            raise FieldError(f"graph.adjacency[{i}][{i}]", f"must be 0 (no self-loops), got "
                             f"{adj[i, i]:g}")
    return adj


def _edges(t: GraphT) -> np.ndarray:
    """The adjacency matrix of ``graph.edges`` (1-based followers) and ``graph.n_followers``."""
    if t.n_followers is None:
        raise FieldError("graph.n_followers", "missing (required with graph.edges)")
    n = t.n_followers
    if not 1 <= n <= MAX_FOLLOWERS:
        raise FieldError("graph.n_followers", f"must be in 1..{MAX_FOLLOWERS} (the graph is "
                         f"held as a dense N x N matrix), got {n}")
    adj = np.zeros((n, n))
    for k, e in enumerate(t.edges or ()):
        where = f"graph.edges[{k}]"
        for key, v in (("from", e.from_), ("to", e.to)):
            if not 1 <= v <= n:
                raise FieldError(f"{where}.{key}", f"expected a follower in 1..{n}, got {v}")
        if e.from_ == e.to:
            raise FieldError(where, f"self-loop {e.to} -> {e.to} (not allowed)")
        if adj[e.to - 1, e.from_ - 1] != 0:
            raise FieldError(where, f"edge {e.from_} -> {e.to} is given twice")
        if e.weight == 0:
            raise FieldError(f"{where}.weight", "must be non-zero (omit the edge instead)")
        adj[e.to - 1, e.from_ - 1] = e.weight
    return adj


def _partition(t: GraphT, n: int) -> np.ndarray | None:
    """``graph.partition`` as stated (None when not given)."""
    if t.partition is None:
        return None
    stated = np.asarray(t.partition, dtype=int)
    if stated.shape != (n,):
        raise FieldError("graph.partition", f"expected N = {n} entries of +1 or -1, got "
                         f"{stated.shape[0]}")
    for i, di in enumerate(t.partition):
        if di not in (1, -1):
            raise FieldError(f"graph.partition[{i}]", f"expected +1 or -1, got {di}")
    return stated


def check_graph(t: GraphT) -> tuple[SignedDigraph, np.ndarray, str]:
    """The validated graph, its partition ``d`` and the field that gives N."""
    if (t.adjacency is None) == (t.edges is None):
        raise FieldError("graph", "give either adjacency = [[...]] or edges = [...] with "
                         "n_followers" + (", not both" if t.edges is not None else ""))
    if t.adjacency is not None:
        where, n_src, adj = "graph.adjacency", "graph.adjacency", _adjacency(t, t.adjacency)
    else:
        where, n_src, adj = "graph.edges", "graph.n_followers", _edges(t)
    n = adj.shape[0]
    g = t.pinning
    if g.shape != (n,):
        raise FieldError("graph.pinning", f"expected N = {n} entries (one per follower, N from "
                         f"{n_src}), got {g.shape[0]}")
    for i, gi in enumerate(g):
        if gi < 0:
            raise FieldError(f"graph.pinning[{i}]", f"must be >= 0, got {gi:g}")
    stated = _partition(t, n)
    graph = SignedDigraph(adj, g)
    try:
        graph.partition()
    except GraphError as e:
        raise FieldError(where, str(e)) from None
    try:
        d = graph.validate(stated)
    except GraphError as e:
        raise FieldError(where if graph.unreachable() else "graph.partition", str(e)) from None
    d = np.array(d, dtype=int)
    d.setflags(write=False)
    return graph, d, n_src


def check_gain_shapes(t: GainsT, n: int, p: int) -> None:
    """Given matrices ``Lbar`` (n, p), ``P1``, ``P2`` (n, n) symmetric positive definite."""
    if isinstance(t.Lbar, np.ndarray):
        need_shape("gains.Lbar", t.Lbar, (n, p), f"n = {n} from agents.A, p = {p} from agents.C")
    for k in ("P1", "P2"):
        if isinstance(getattr(t, k), np.ndarray):
            spd(f"gains.{k}", getattr(t, k), n)


def check_varrho(t: GainsT, graph: SignedDigraph) -> tuple[float, str]:
    """``(varrho, where it comes from)``."""
    if t.varrho == "auto":
        try:
            with np.errstate(all="ignore"):
                return graph.varrho(), "auto: 1 / min Re lambda(L_G)"
        except GraphError as e:
            raise FieldError("gains.varrho", f'"auto" needs min Re lambda(L_G) > 0, but {e}'
                             ) from None
    if t.varrho <= 0:
        raise FieldError("gains.varrho", f"must be > 0, got {t.varrho:g}")
    return t.varrho, "given"


def check_c0(t: GainsT, n_followers: int, n_src: str) -> np.ndarray:
    """``c_i(0)`` for every follower (one number or N)."""
    c0 = t.c0
    if isinstance(c0, np.ndarray):
        if c0.shape != (n_followers,):
            raise FieldError("gains.c0", f"expected one number or N = {n_followers} entries (N "
                             f"from {n_src}), got {c0.shape[0]}")
        for i, ci in enumerate(c0):
            if ci <= 0:
                raise FieldError(f"gains.c0[{i}]", f"must be > 0, got {ci:g}")
        return frozen(c0)
    if c0 <= 0:
        raise FieldError("gains.c0", f"must be > 0, got {c0:g}")
    return frozen(np.full(n_followers, c0))


def check_cap(t: GainsT, c0: np.ndarray) -> None:
    """``gains.c_max`` keeps what the proof of Theorem 2 uses from ``c``: ``c_i(t) >= c_n``, with
    ``c_i`` non-decreasing from ``c_i(0) >= c_n`` (SPEC 5). A cap below some ``c_i(0)`` would lower
    that gain, one below ``c_n`` would break ``c_i >= c_n``: both are refused."""
    if t.c_max is None:
        return
    i = int(np.argmax(c0))
    if t.c_max < c0[i]:
        raise FieldError("gains.c_max", f"{t.c_max:g} is below c_{i + 1}(0) = {c0[i]:g} (gains.c0): "
                         "the cap must keep every c_i at or above its start value (SPEC 5: c_i(t) "
                         ">= c_i(0) >= c_n)")
    c_n = t.design.c_n if t.design is not None and t.design.c_n is not None else None
    if c_n is not None and t.c_max < c_n:
        raise FieldError("gains.c_max", f"{t.c_max:g} is below gains.design.c_n = {c_n:g}: the "
                         "proof of Theorem 2 needs c_i(t) >= c_n (SPEC 5)")


def check_leader(t: LeaderT, n: int, m: int) -> tuple[np.ndarray, np.ndarray, tuple]:
    """``(x0, theta0 (r, m), phi)`` of the leader."""
    need_shape("leader.x0", t.x0, (n,), f"n = {n} from agents.A")
    if not t.phi:
        raise FieldError("leader.phi", "expected at least one profile (the regressor phi_0)")
    phi = tuple(_profile(s, f"leader.phi[{k}]") for k, s in enumerate(t.phi))
    r = len(phi)
    theta0 = t.theta0
    if theta0.ndim == 1:
        if m != 1:
            raise FieldError("leader.theta0", f"a flat array needs m = 1, but agents.B has "
                             f"m = {m} columns: give an (r, m) = ({r}, {m}) matrix")
        theta0 = theta0[:, None]
    need_shape("leader.theta0", theta0, (r, m),
               f"r = {r} from leader.phi, m = {m} from agents.B")
    return frozen(t.x0), frozen(theta0), phi


def check_faults(faults: list[FaultT], n_followers: int, q: int) -> tuple:
    """Per follower, its ``q`` fault profiles (zero for a follower without a fault)."""
    out: list = [None] * n_followers
    seen: dict[int, int] = {}
    for k, t in enumerate(faults):
        where = f"faults[{k}]"
        if not 1 <= t.follower <= n_followers:
            raise FieldError(f"{where}.follower", f"expected a follower in 1..{n_followers}, "
                             f"got {t.follower}")
        if t.follower in seen:
            raise FieldError(f"{where}.follower", f"follower {t.follower} already has a fault "
                             f"(faults[{seen[t.follower]}])")
        seen[t.follower] = k
        prof: tuple[Profile, ...]
        if t.profile is not None and t.profiles is None:
            if q != 1:
                raise FieldError(f"{where}.profile", f"one profile needs q = 1, but agents.E has "
                                 f"q = {q} columns: give profiles = [...] with {q} entries")
            prof = (_profile(t.profile, f"{where}.profile"),)
        elif t.profiles is not None and t.profile is None:
            if len(t.profiles) != q:
                raise FieldError(f"{where}.profiles", f"expected q = {q} profiles (the columns of "
                                 f"agents.E), got {len(t.profiles)}")
            prof = tuple(_profile(s, f"{where}.profiles[{j}]") for j, s in enumerate(t.profiles))
        else:
            raise FieldError(where, "give either profile = {...} (q = 1) or profiles = [...] "
                             f"(q profiles){', not both' if t.profile is not None else ''}")
        out[t.follower - 1] = prof
    zero = tuple(Constant(0.0) for _ in range(q))
    return tuple(zero if f is None else f for f in out)


def check_profiles_finite(f: FileT, phi: tuple, faults: tuple) -> None:
    """Every profile stays finite over [0, t_end] (a huge amplitude or rate overflows)."""
    T = f.reference.t_end
    for k, prof in enumerate(phi):
        _check_finite(prof, f"leader.phi[{k}]", T)
    for k, ft in enumerate(f.faults):
        for j, prof in enumerate(faults[ft.follower - 1]):
            _check_finite(prof, f"faults[{k}].profile" if ft.profile is not None
                          else f"faults[{k}].profiles[{j}]", T)


def check_initial(t: InitialT, c0: np.ndarray, n_src: str, *, n: int, m: int, q: int,
                  r: int) -> dict[str, np.ndarray]:
    """The initial states ``x, xh, zh, xh0, theta_hat`` (zero where not given) and ``c``."""
    N = c0.shape[0]
    why = f"N = {N} from {n_src}, n = {n} from agents.A"
    need_shape("initial.x", t.x, (N, n), why)
    arrays = {"x": t.x}
    for name, shape, w in (("xh", (N, n), why),
                           ("zh", (N, q), f"N = {N} from {n_src}, q = {q} from agents.E"),
                           ("xh0", (N, n), why)):
        v = getattr(t, name)
        if v is None:
            v = np.zeros(shape)
        need_shape(f"initial.{name}", v, shape, w)
        arrays[name] = v
    th = np.zeros((N, r, m)) if t.theta_hat is None else t.theta_hat
    if th.ndim == 2 and m == 1:
        th = th[:, :, None]
    need_shape("initial.theta_hat", th, (N, r, m), f"N = {N} from {n_src}, r = {r} from "
               f"leader.phi, m = {m} from agents.B")
    arrays["theta_hat"] = th
    return {k: frozen(v) for k, v in arrays.items()} | {"c": c0}


def check_timing(ref: ReferenceT, com, graph: SignedDigraph, leader_observer: str) -> None:
    """Timing and link settings. The communication step need not divide anything (the master
    ends with one shorter step and rounds the recording interval to a multiple of it); the
    names of links, instances and edges are the master's (:mod:`bipcons.orchestrator.network`)."""
    for name, h in (("reference.dt", ref.dt), ("communication.h", com.h)):
        why = too_many_steps(ref.t_end, h, what="reference.t_end", step=name)
        if why:
            raise FieldError(None, why)
    if ref.dt > MAX_REFERENCE_DT:
        raise FieldError(None, f"reference.dt = {ref.dt:g} is too large: fixed-step RK4 needs "
                         "dt <= 2e-3 (the consensus loop is about 475 rad/s)")
    if not _multiple_of(ref.t_end, ref.dt):
        raise FieldError("reference.t_end", f"{ref.t_end:.12g} is not an integer multiple "
                         f"of reference.dt = {ref.dt:.12g} (ratio {ref.t_end / ref.dt:.12g})")
    if not _multiple_of(com.output_interval, ref.dt):
        raise FieldError("communication.output_interval", f"{com.output_interval:.12g} is "
                         f"not an integer multiple of reference.dt = {ref.dt:.12g} (ratio "
                         f"{com.output_interval / ref.dt:.12g})")
    if not _multiple_of(ref.t_end, com.output_interval):
        raise FieldError("communication.output_interval", f"{com.output_interval:.12g} does not "
                         f"divide reference.t_end = {ref.t_end:.12g} (ratio "
                         f"{ref.t_end / com.output_interval:.12g})")
    from .orchestrator.network import check_names
    check_names(com, graph, leader_observer, t_end=ref.t_end)


def check_unspecified(texts: list[str]) -> None:
    """Every entry of ``unspecified`` is a field path of a scenario."""
    for k, text in enumerate(texts):
        why = check_field_path(text, FileT)
        if why:
            raise FieldError(f"unspecified[{k}]", f"{json.dumps(text)} is not a field path of "
                             f"a scenario ({why})")
