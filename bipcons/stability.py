"""Sampled-data stability of the co-simulation: the linear step map, rho(h, c), c*(h), h*(c).

SPEC section 9. With the adaptive gains frozen (``c_i`` constant) and the leader observer,
``theta_hat``, the leader and the faults taken as exogenous signals, what the master does in
one communication step is a linear map ``z_{k+1} = M(h, c) z_k`` of

* the FMUs' states: per follower ``w_i = [xh_i; zh_i]``, per plant ``x_i``;
* the master's own memory: the inputs each FMU holds (zero-order hold), the outputs on the
  bus (a value read after one step is used in the next), and one shift register per delayed
  connection (``delay`` entries: a delay of d steps adds d states per connection).

:func:`step_map` builds ``M`` by running the master's algorithm (:mod:`bipcons.orchestrator.
algorithm`: Jacobi levels or the Gauss-Seidel order, feedthrough honoured or not, link delays,
multi-rate periods, weight events) on *linear expressions* instead of numbers: each variable
holds the row of ``M`` that gives its value from ``z_k``. The FMUs' discretisations are the
exact ZOH maps of SPEC 9 (``expm``), which the tests check against the FMUs' own step maps
(:class:`bipcons.fmus.runtime.maps.FollowerMap`, ``PlantMap``); the whole map is checked
against the real master stepping linear mock slaves, and ``rho`` against the decay rate of a
co-simulation with the real FMUs at ``tau2 = 0``.

Neglected. The leader-observer states ``xh0_i, th_i`` do not feed back into ``w, x`` (they
enter ``u_i`` as an exogenous term); in the ``central`` form they depend on ``x_0`` only, so
nothing is lost. In the ``distributed`` form they form their own sampled consensus loop over
the neighbours' held ``xh0_j`` (time-varying through ``phi_0(t)``): that loop's stability is
*not* part of ``rho`` here (it is a cascade: the whole is stable iff both are). Packet loss
makes the map random (a switched system): ``rho`` is that of the loss-free links. The growth
of ``c_i`` itself (``tau2 > 0``) is what the run trajectory on the chart shows: ``c`` is frozen
at each point of the chart.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.linalg

__all__ = ["LoopSettings", "StepMap", "step_map", "spectral_radius", "critical_gain",
           "critical_step", "StabilityResult", "analyse", "predict", "gain_stepper", "observer_matrices",
           "plant_matrices", "follower_output"]


# =========================================================================== FMU models
def _zoh(Ac: np.ndarray, Bc: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    n, k = Bc.shape
    M = np.zeros((n + k, n + k))
    M[:n, :n], M[:n, n:] = Ac, Bc
    F = scipy.linalg.expm(h * M)
    return F[:n, :n], F[:n, n:]


def observer_matrices(params, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``w+ = Phi w + Gu u + Gy y`` over a step ``h`` with ``u, y`` held (SPEC 9):
    ``Aw = [[A + E K - Lbar C, E], [-K A - K E K, -K E]]``, ``Bu = [B; -K B]``,
    ``By = [Lbar; 0]``, discretised exactly."""
    A, B, C, E, K, Lb = params.A, params.B, params.C, params.E, params.K, params.Lbar
    q = E.shape[1]
    Aw = np.block([[A + E @ K - Lb @ C, E], [-K @ A - K @ E @ K, -K @ E]])
    Bu = np.vstack([B, -K @ B])
    By = np.vstack([Lb, np.zeros((q, C.shape[0]))])
    Phi, G = _zoh(Aw, np.hstack([Bu, By]), h)
    m = B.shape[1]
    return Phi, G[:, :m], G[:, m:]


def plant_matrices(params, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``x+ = Ad x + Bd u`` (``u`` held; the fault is exogenous)."""
    return _zoh(params.A, params.B, h)


def follower_output(params, c: float, a_nb, g: float) -> tuple[np.ndarray, np.ndarray]:
    """``u = Cu w + Du [xh_nb_1; ...; xh_nb_k]``, the homogeneous part of SPEC 5:
    ``u = -c K1 phi - Ebar (zh + K xh)``, ``phi = (sum_j |a_ij| + g_i) xh - sum_s a_s xh_nb_s``."""
    K1, Eb, K = params.K1, params.Ebar, params.K
    n, q = K1.shape[1], Eb.shape[1]
    a = np.asarray(a_nb, dtype=float)
    deg = float(np.abs(a).sum() + g)
    Cu = np.hstack([-c * deg * K1 - Eb @ K, -Eb])
    Du = np.hstack([c * s * K1 for s in a]) if len(a) else np.zeros((K1.shape[0], 0))
    assert Cu.shape[1] == n + q
    return Cu, Du


# =========================================================================== settings
@dataclass(frozen=True)
class LoopSettings:
    """How the master runs the loop (the analysis' view of ``[communication]``).

    ``delays`` maps link names (``"follower2->follower1"``, ``"plant1->follower1"``,
    ``"follower1->plant1"``) to whole steps; ``periods`` instance names to base steps;
    ``weights`` graph edges ``"follower<j>->follower<i>"`` to the weight in effect (after
    weight events, applied in the connection as the master does); ``observer_u``: which ``u``
    the follower's observer integrates when the master does not honour the feedthrough —
    ``"reported"`` (the value the FMU last gave the master, hence the plant: SPEC 9) or
    ``"recomputed"`` (from the inputs set for the step; the plant got the other one).
    """

    scheme: str = "jacobi"
    feedthrough: bool = True
    delays: dict = field(default_factory=dict)
    periods: dict = field(default_factory=dict)
    weights: dict = field(default_factory=dict)
    order: tuple | None = None
    observer_u: str = "reported"

    def __post_init__(self):
        if self.scheme not in ("jacobi", "gauss-seidel"):
            raise ValueError(f"scheme {self.scheme!r}: expected 'jacobi' or 'gauss-seidel'")
        if self.observer_u not in ("reported", "recomputed"):
            raise ValueError(f"observer_u {self.observer_u!r}: expected 'reported' or "
                             "'recomputed'")

    @classmethod
    def of(cls, scenario, *, at: float = 0.0, **over) -> "LoopSettings":
        """The scenario's ``[communication]`` (events up to time ``at``), with overrides."""
        from .scenario import link_names
        comm = scenario.communication
        names = link_names(scenario.graph, scenario.gains.leader_observer)
        delays = {n: comm.link(n, agent=a).delay for n, a in names.items()
                  if not n.startswith("leader") and comm.link(n, agent=a).delay}
        weights = {e.link: e.weight for e in comm.events if e.t <= at}
        kw = dict(scheme=comm.scheme, feedthrough=comm.feedthrough, delays=delays,
                  periods=dict(comm.periods), weights=weights)
        kw.update({k: v for k, v in over.items() if v is not None})
        return cls(**kw)

    @classmethod
    def of_run(cls, meta: dict, scenario) -> "LoopSettings":
        """The settings a run used, from its meta.json (scheme, feedthrough, links, ...)."""
        links = meta.get("links") or {}
        delays = {n: int(v.get("delay", 0)) for n, v in links.items()
                  if not n.startswith("leader") and int(v.get("delay", 0))}
        step = float(meta.get("step", scenario.communication.step))
        weights = {}
        for e in meta.get("events") or []:
            weights[e["link"]] = e["weight"]   # the last one wins (the chart is for late times)
        order = meta.get("order")
        return cls(scheme=meta.get("scheme", "jacobi"),
                   feedthrough=bool(meta.get("feedthrough", True)), delays=delays,
                   periods=dict(meta.get("periods") or {}), weights=weights,
                   order=tuple(order) if order else None), step


# =========================================================================== the symbolic master
class _Sym:
    """Variables of the master and the FMUs as rows of a matrix over ``z_k``."""

    def __init__(self):
        self.n = 0
        self.names: list[str] = []

    def alloc(self, name: str, size: int) -> np.ndarray:
        idx = np.arange(self.n, self.n + size)
        self.n += size
        self.names += [f"{name}[{k}]" for k in range(size)]
        return idx


@dataclass
class StepMap:
    """``M`` (per base step; over ``len(steps)`` base steps when multi-rate) and its layout."""

    M: np.ndarray
    names: list
    layout: dict
    steps: int = 1

    @property
    def rho(self) -> float:
        """Spectral radius per base step."""
        ev = np.linalg.eigvals(self.M)
        r = float(np.abs(ev).max()) if ev.size else 0.0
        return r ** (1.0 / self.steps)


def _network(scenario):
    """Per follower i: its in-neighbours j (graph order) and weights; the pinning gains."""
    g = scenario.graph
    N = g.n_followers
    nb = [[int(j) for j in g.in_neighbours(i)] for i in range(N)]
    return N, nb, g


def step_map(scenario, h: float, c, settings: LoopSettings | None = None) -> StepMap:
    """The linear step map of the frozen-``c`` loop as the master executes it.

    ``c``: one number (uniform) or one per follower. ``settings`` default to the scenario's.
    """
    st = settings or LoopSettings.of(scenario)
    p = scenario.params()
    n, m, pp, q = scenario.agents.n, scenario.agents.m, scenario.agents.p, scenario.agents.q
    N, nb, graph = _network(scenario)
    cs = np.broadcast_to(np.asarray(c, dtype=float), (N,))
    S = _Sym()
    L: dict = {}
    for i in range(N):
        fo, pl = f"follower{i + 1}", f"plant{i + 1}"
        L[fo] = dict(state=S.alloc(f"{fo}.w", n + q), held=S.alloc(f"{fo}.held", pp + len(nb[i]) * n),
                     u=S.alloc(f"{fo}.u", m), xh=S.alloc(f"{fo}.xh", n))
        L[pl] = dict(state=S.alloc(f"{pl}.x", n), held=S.alloc(f"{pl}.held", m),
                     y=S.alloc(f"{pl}.y", pp))
    # input bus: per slave, entries in the order of its held inputs, each with its source
    inb, src, link_of, own, targets = {}, [], [], [], []

    def entry(e, source, link, target, mine=None):
        e.append(len(src))
        src.append(source)
        link_of.append(link)
        targets.append(target)
        own.append(mine)
    for i in range(N):
        fo, pl = f"follower{i + 1}", f"plant{i + 1}"
        e = []
        for k in range(pp):
            entry(e, L[pl]["y"][k], f"{pl}->{fo}", f"{fo}.y[{k + 1}]")
        for s_, j in enumerate(nb[i]):
            for k in range(n):
                entry(e, L[f"follower{j + 1}"]["xh"][k], f"follower{j + 1}->{fo}",
                      f"{fo}.xh_nb{s_ + 1}[{k + 1}]", L[fo]["xh"][k])
        inb[fo] = np.array(e)
    for i in range(N):
        fo, pl = f"follower{i + 1}", f"plant{i + 1}"
        e = []
        for k in range(m):
            entry(e, L[fo]["u"][k], f"{fo}->{pl}", f"{pl}.u[{k + 1}]")
        inb[pl] = np.array(e)
    n_in = len(src)
    IN = S.alloc("inbus", n_in)
    src = np.array(src)
    for name in list(st.delays) + list(st.weights):
        if name not in set(link_of):
            raise ValueError(f"no link {name!r} in the consensus loop of this scenario")
    regs = {}
    for j in range(n_in):
        d = int(st.delays.get(link_of[j], 0))
        if d:
            regs[j] = S.alloc(f"delay{j}", d)
    gains = {}
    for j in range(n_in):
        if link_of[j] in st.weights:
            dst = int(link_of[j].split("->follower")[1]) - 1
            srcf = int(link_of[j].split("->")[0][len("follower"):]) - 1
            a = float(graph.adj[dst, srcf])
            from .orchestrator.network import event_gains
            gains[j] = event_gains(a, float(st.weights[link_of[j]]), "xh")

    # FMU matrices per distinct period (a slave with period p steps over p h)
    def per(name):
        return int(st.periods.get(name, 1))
    mats = {}
    for i in range(N):
        for kind, name, make in (("f", f"follower{i + 1}", observer_matrices),
                                 ("p", f"plant{i + 1}", plant_matrices)):
            key = (kind, per(name) * h)
            if key not in mats:
                mats[key] = make(p, key[1])
    outs = [follower_output(p, cs[i], [graph.adj[i, j] for j in nb[i]], graph.g[i])
            for i in range(N)]

    nz = S.n

    def run_base_step(k: int) -> np.ndarray:
        X = np.eye(nz)

        def gather(entries):
            X[IN[entries]] = X[src[entries]]

        def deliver(entries):
            for j in entries:
                if j in regs:
                    r = regs[j]
                    fresh = X[IN[j]].copy()
                    X[IN[j]] = X[r[-1]]
                    for a in range(len(r) - 1, 0, -1):
                        X[r[a]] = X[r[a - 1]]
                    X[r[0]] = fresh
                if j in gains:
                    gg, b = gains[j]
                    X[IN[j]] = gg * X[IN[j]] + b * X[own[j]]

        def active(name):
            return k % per(name) == 0

        def reads(name):
            return (k + 1) % per(name) == 0

        def set_inputs(name):
            X[L[name]["held"]] = X[IN[inb[name]]]

        def u_of(i):
            Cu, Du = outs[i]
            fo = L[f"follower{i + 1}"]
            held = fo["held"]
            return Cu @ X[fo["state"]] + Du @ X[held[pp:]]

        def get_ft(i):
            X[L[f"follower{i + 1}"]["u"]] = u_of(i)

        def do_step(name):
            d = L[name]
            hp = per(name) * h
            if name.startswith("plant"):
                Ad, Bd = mats[("p", hp)]
                X[d["state"]] = Ad @ X[d["state"]] + Bd @ X[d["held"]]
            else:
                i = int(name[len("follower"):]) - 1
                Phi, Gu, Gy = mats[("f", hp)]
                if st.feedthrough or st.observer_u == "reported":
                    u = X[d["u"]]
                else:
                    u = u_of(i)
                X[d["state"]] = Phi @ X[d["state"]] + Gu @ u + Gy @ X[d["held"][:pp]]

        def get_outputs(name, with_ft):
            d = L[name]
            if name.startswith("plant"):
                X[d["y"]] = p.C @ X[d["state"]]
            else:
                X[d["xh"]] = X[d["state"][:n]]
                if with_ft:
                    get_ft(int(name[len("follower"):]) - 1)

        followers = [f"follower{i + 1}" for i in range(N)]
        plants = [f"plant{i + 1}" for i in range(N)]
        if st.scheme == "jacobi":
            everything = np.arange(n_in)
            gather(everything)
            if st.feedthrough:
                late = np.concatenate([inb[pl] for pl in plants])   # sourced from u (feedthrough)
                first = np.setdiff1d(everything, late)
                deliver(first)
                for fo in followers:                                # level 0
                    if active(fo):
                        set_inputs(fo)
                for i, fo in enumerate(followers):
                    if active(fo):
                        get_ft(i)
                gather(late)                                        # level 1
                deliver(late)
                for pl in plants:
                    if active(pl):
                        set_inputs(pl)
            else:
                deliver(everything)
                for name in followers + plants:
                    if active(name):
                        set_inputs(name)
            for name in followers + plants:
                if active(name):
                    do_step(name)
            for name in followers + plants:
                if reads(name):
                    get_outputs(name, with_ft=not st.feedthrough)
        elif st.scheme == "gauss-seidel":
            order = [o for o in (st.order or ["leader"] + [x for i in range(N) for x in
                                                           (followers[i], plants[i])])
                     if o != "leader"]
            for name in order:
                gather(inb[name])
                deliver(inb[name])
                if active(name):
                    set_inputs(name)
                    if name.startswith("follower") and st.feedthrough:
                        get_ft(int(name[len("follower"):]) - 1)
                    do_step(name)
                if reads(name):
                    get_outputs(name, with_ft=not st.feedthrough)
        else:
            raise ValueError(f"unknown scheme {st.scheme!r}; expected 'jacobi' or 'gauss-seidel'")
        return X

    steps = 1
    for v in st.periods.values():
        steps = steps * int(v) // math.gcd(steps, int(v))
    M = np.eye(nz)
    for k in range(steps):
        M = run_base_step(k) @ M
    return StepMap(M=M, names=S.names, layout={"slaves": L, "inbus": IN, "registers": regs,
                                                 "targets": targets, "links": link_of},
                   steps=steps)


def spectral_radius(scenario, h: float, c, settings: LoopSettings | None = None) -> float:
    """``rho(h, c)`` per base step (see :func:`step_map`)."""
    return step_map(scenario, h, c, settings).rho


def _bisect(f, lo: float, hi: float, *, rtol: float = 1e-4) -> float:
    """The crossing of ``f >= 1`` in ``[lo, hi]`` with ``f(lo) < 1 <= f(hi)``."""
    for _ in range(60):
        if hi - lo <= rtol * hi:
            break
        mid = 0.5 * (lo + hi)
        if f(mid) >= 1.0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def critical_gain(scenario, h: float, *, c_max: float = 20.0, c_min: float = 1e-3,
                  settings=None, n_scan: int = 48) -> float | None:
    """``c*(h)``: the smallest uniform ``c`` in ``[c_min, c_max]`` with ``rho >= 1``, or None."""
    cs = np.geomspace(c_min, c_max, n_scan)
    f = lambda c: spectral_radius(scenario, h, c, settings)  # noqa: E731
    prev = None
    for c in cs:
        r = f(c)
        if r >= 1.0:
            return float(c) if prev is None else _bisect(f, prev, float(c))
        prev = float(c)
    return None


def critical_step(scenario, c: float, *, h_min: float = 1e-4, h_max: float = 2e-2,
                  settings=None, n_scan: int = 48) -> float | None:
    """``h*(c)``: the smallest ``h`` in ``[h_min, h_max]`` with ``rho(h, c) >= 1``, or None."""
    hs = np.geomspace(h_min, h_max, n_scan)
    f = lambda h: spectral_radius(scenario, h, c, settings)  # noqa: E731
    prev = None
    for h in hs:
        if f(h) >= 1.0:
            return float(h) if prev is None else _bisect(f, prev, float(h))
        prev = float(h)
    return None


# =========================================================================== runs on the chart
_T_AT = re.compile(r"t = ([-+0-9.eE]+) s")


def gain_stepper(scenario, h: float, settings: LoopSettings | None = None):
    """``step(c) -> (M, base_steps)``: the step map at the gains ``c`` (one per follower), as
    :mod:`bipcons.certificate` takes it."""
    st = settings or LoopSettings.of(scenario)

    def step(c):
        sm = step_map(scenario, h, c, st)
        return sm.M, sm.steps
    return step


def _moments(C: np.ndarray, rtol: float) -> list[int]:
    """The samples at which some ``c_i`` has moved by more than ``rtol`` (relative) since the
    last sample kept, with the first and the last: where the frozen map is evaluated."""
    if not len(C):
        return []
    keep, ref = [0], C[0]
    for k in range(1, len(C)):
        if np.any(np.abs(C[k] - ref) > rtol * np.abs(ref)):
            keep.append(k)
            ref = C[k]
    if keep[-1] != len(C) - 1:
        keep.append(len(C) - 1)
    return keep


def predict(run, scenario, *, c_max: float = 20.0, settings: LoopSettings | None = None,
            h: float | None = None, observer_u: str = "reported", certify: bool = True,
            c_rtol: float = 1e-3) -> dict:
    """The prediction for one run (a :class:`~bipcons.results.SimResult` or a results folder),
    from the run's own per-follower gains ``c(t)``, with the run's step and master settings
    (from its meta.json).

    * Along the run: the spectral radius of the frozen map at the run's gains ``c(t_k)``,
      evaluated at the samples where some ``c_i`` has moved by more than ``c_rtol`` since the
      last evaluation (each ``c_i`` only grows, so between two evaluations the gains stay within
      ``c_rtol`` of both). The first evaluation with ``rho >= 1`` predicts instability from that
      time (interpolated linearly in ``rho`` from the evaluation before).
    * Otherwise the run is predicted stable, and (``certify``) the box ``[c_i(0), max_t c_i(t)]``
      that holds its gains is put to :func:`bipcons.certificate.certify_box`: when certified, the
      prediction holds for every gain sequence in that box (``basis = "certified box"``), else it
      rests on the frozen gains (``"frozen gains"``: slowly varying gains with ``rho < 1``).

    ``c_star`` (the uniform critical gain, for the chart) is reported too; the time the run
    diverged (``None`` if it completed) is the observation.
    """
    from .results import SimResult
    label = None
    if not isinstance(run, SimResult):
        folder = Path(run)
        label = str(folder)
        table = next((folder / f"timeseries.{e}" for e in ("parquet", "csv")
                      if (folder / f"timeseries.{e}").exists()), None)
        if table is None:
            raise FileNotFoundError(f"{folder}: no timeseries.parquet or timeseries.csv")
        run = SimResult.read(table)
    st, step = LoopSettings.of_run(run.meta, scenario)
    st = dataclasses.replace(st, observer_u=observer_u)
    if settings is not None:
        st = settings
    if h is not None:
        step = h
    cstar = critical_gain(scenario, step, c_max=c_max, settings=st)
    C = np.asarray(run.c, dtype=float).reshape(len(run.t), -1) if len(run.t) else np.zeros((0, 0))
    cmax = np.max(C, axis=1) if len(C) else np.zeros(0)
    t_cross, rho_max, prev = None, None, None
    for k in _moments(C, c_rtol):
        r = spectral_radius(scenario, step, C[k], st)
        rho_max = r if rho_max is None else max(rho_max, r)
        if r >= 1.0:
            if prev is None or prev[1] >= 1.0:
                t_cross = float(run.t[k])
            else:
                kp, rp = prev
                t_cross = float(run.t[kp] + (1.0 - rp) / (r - rp) * (run.t[k] - run.t[kp]))
            break
        prev = (k, r)
    box = None
    if t_cross is None and certify and len(C):
        from .certificate import certify_box
        box = certify_box(gain_stepper(scenario, step, st), C[0], C.max(axis=0), h=step)
    t_div = None
    if run.status == "diverged":
        m = _T_AT.search(run.message or "")
        t_div = float(m.group(1)) if m else float(run.t[-1])
    predicted = "unstable" if t_cross is not None else "stable"
    observed = "diverged" if t_div is not None else ("stable" if run.status == "complete"
                                                     else run.status)
    agrees = (predicted == "unstable") == (observed == "diverged") and (
        t_div is None or t_cross is None or t_cross <= t_div)
    return {"run": label or run.meta.get("scenario", ""), "h": step, "scheme": st.scheme,
            "feedthrough": st.feedthrough, "c_star": cstar,
            "c_max_start": float(cmax[0]) if len(cmax) else None,
            "c_max_end": float(cmax[-1]) if len(cmax) else None,
            "c_end": C[-1].tolist() if len(C) else None,
            "t_end": float(run.t[-1]) if len(run.t) else None,
            "t_cross_predicted": t_cross, "rho_max": rho_max,
            "basis": None if t_cross is not None else
            ("certified box" if box is not None and box.certified else "frozen gains"),
            "box": None if box is None else {"lo": box.lo.tolist(), "hi": box.hi.tolist(),
                                             "certified": box.certified, "reason": box.reason},
            "t_diverged": t_div, "predicted": predicted,
            "observed": observed, "agrees": bool(agrees),
            "trajectory": {"t": run.t.tolist(), "c_max": cmax.tolist()}}


# =========================================================================== the chart
@dataclass
class StabilityResult:
    """rho on the grid ``h x c``, the critical curves and the runs' predictions."""

    h: np.ndarray
    c: np.ndarray
    rho: np.ndarray                 # (len(h), len(c))
    c_star: list                    # per h: float or None
    h_star: list                    # per c: float or None
    predictions: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)

    def to_dict(self, *, trajectories: bool = False) -> dict:
        preds = [dict(p) if trajectories else {k: v for k, v in p.items() if k != "trajectory"}
                 for p in self.predictions]
        return {"h": self.h.tolist(), "c": self.c.tolist(), "rho": self.rho.tolist(),
                "c_star": list(self.c_star), "h_star": list(self.h_star), "predictions": preds,
                "settings": self.settings}

    def write(self, out_dir, *, plot: bool = True) -> Path:
        """``stability.json`` (and ``stability_chart.png``) in ``out_dir``; returns the json path."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "stability.json"
        path.write_text(json.dumps(self.to_dict(), indent=1, allow_nan=False))
        if plot:
            self.plot(out / "stability_chart.png")
        return path

    def plot(self, path=None):
        """The stability chart (see :func:`bipcons.plot.stability_chart`)."""
        from .plot import stability_chart
        fig = stability_chart(self)
        if path is not None:
            fig.savefig(path, dpi=130, bbox_inches="tight")
        return fig


def analyse(scenario, *, h=None, c=None, scheme=None, feedthrough=None, runs=(),
            observer_u=None, c_max: float | None = None) -> StabilityResult:
    """Stability chart of ``scenario``: rho on ``h x c`` grids, c*(h), h*(c), predictions.

    ``h`` default: 40 steps from 0.5 ms to 10 ms; ``c`` default: 60 uniform gains, log-spaced
    from 0.5 to 10. ``scheme``/``feedthrough`` override the scenario's master; ``runs``: results
    folders or :class:`~bipcons.results.SimResult` objects, each predicted with its own
    settings (:func:`predict`).
    """
    hs = np.asarray(np.linspace(5e-4, 1e-2, 40) if h is None else h, dtype=float).ravel()
    cs = np.asarray(np.geomspace(0.5, 10.0, 60) if c is None else c, dtype=float).ravel()
    if hs.size == 0 or cs.size == 0 or np.any(hs <= 0) or np.any(cs <= 0) or \
            not (np.all(np.isfinite(hs)) and np.all(np.isfinite(cs))):
        raise ValueError("h and c must be non-empty lists of finite numbers > 0")
    hs, cs = np.sort(hs), np.sort(cs)
    st = LoopSettings.of(scenario, scheme=scheme, feedthrough=feedthrough, observer_u=observer_u)
    rho = np.array([[spectral_radius(scenario, hh, cc, st) for cc in cs] for hh in hs])
    top = float(cs[-1]) if c_max is None else float(c_max)

    def refine_c(i):
        row = rho[i]
        if not np.any(row >= 1):
            return None
        k = int(np.argmax(row >= 1))
        if k == 0:
            return critical_gain(scenario, hs[i], c_max=float(cs[0]), c_min=float(cs[0]) / 50,
                                 settings=st) or float(cs[0])
        f = lambda cc: spectral_radius(scenario, hs[i], cc, st)  # noqa: E731
        return _bisect(f, float(cs[k - 1]), float(cs[k]))

    def refine_h(j):
        col = rho[:, j]
        if not np.any(col >= 1):
            return None
        k = int(np.argmax(col >= 1))
        if k == 0:
            return float(hs[0])
        f = lambda hh: spectral_radius(scenario, hh, cs[j], st)  # noqa: E731
        return _bisect(f, float(hs[k - 1]), float(hs[k]))
    c_star = [refine_c(i) for i in range(len(hs))]
    h_star = [refine_h(j) for j in range(len(cs))]
    preds = [predict(r, scenario, c_max=max(top, 20.0), observer_u=st.observer_u) for r in runs]
    settings = {"scheme": st.scheme, "feedthrough": st.feedthrough, "delays": dict(st.delays),
                "periods": dict(st.periods), "weights": dict(st.weights),
                "observer_u": st.observer_u, "scenario": scenario.name,
                "frozen": "c_i uniform = c; leader observer, theta_hat, leader and faults "
                          "exogenous; loss-free links",
                "c_star_rule": "smallest c on the grid with rho >= 1, refined by bisection "
                               "(rtol 1e-4); null if rho < 1 on the whole c grid",
                "h_star_rule": "smallest h on the grid with rho >= 1, refined by bisection; "
                               "null if rho < 1 on the whole h grid"}
    return StabilityResult(h=hs, c=cs, rho=rho, c_star=c_star, h_star=h_star, predictions=preds,
                           settings=settings)
