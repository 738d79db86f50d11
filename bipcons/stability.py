"""Sampled-data stability of the co-simulation: the linear step map, rho(h, c), c*(h), h*(c).

SPEC section 9. With the adaptive gains frozen (``c_i`` constant) and the leader observer,
``theta_hat``, the leader and the faults taken as exogenous signals, what the master does in
one communication step is a linear map ``z_{k+1} = M(h, c) z_k`` of everything the
co-simulation remembers from one communication point to the next: the FMUs' states and held
values (per follower ``w_i = [xh_i; zh_i]``, the latched ``u_i``, its inputs; per plant
``x_i``), the master's output bus (a value read after one step is used in the next) and the
link FIFOs (a delay of d steps holds d samples per connection).

:func:`step_map` does not model the master: it runs it. The scenario's network
(:func:`bipcons.orchestrator.network.network`) is built with *linear slaves*
(:mod:`bipcons.orchestrator.linear`: the FMUs' homogeneous step maps with their FMI semantics,
the follower's latched ``u`` included) and stepped by the real
:class:`~bipcons.orchestrator.execution.Execution` with the real algorithm (Jacobi levels or the
Gauss-Seidel order, feedthrough honoured or not), link effects (delays, weight events) and
multi-rate periods, on buses whose entries are rows over ``z``: every memory cell is seeded
with its unit row, and one pass (one hyper-period of the periods) leaves in each cell its row
of ``M``. Cells that cannot matter (never read before they are overwritten, or overwritten
from nothing: the inputs a slave takes anew every step, the exogenous signals) are found once
per scenario and settings and left out: that removes exact zero eigenvalues only. The FMUs'
discretisations are the exact ZOH maps of SPEC 9, which the tests check against the FMUs' own
step maps (:class:`bipcons.fmus.runtime.maps.FollowerMap`, ``PlantMap``); the linear slaves are
checked against the real slave classes call by call, and the map against co-simulations with
the real FMUs.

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
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .orchestrator.linear import follower_output, observer_matrices, plant_matrices

if TYPE_CHECKING:
    from .orchestrator.execution import Execution

__all__ = ["LoopSettings", "StepMap", "step_map", "spectral_radius", "critical_gain",
           "critical_step", "StabilityResult", "analyse", "predict", "gain_stepper", "observer_matrices",
           "plant_matrices", "follower_output"]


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
    offsets: dict = field(default_factory=dict)
    #: links whose per-step delivery :mod:`bipcons.mss` forces (their held values join the state)
    lossy: tuple = ()

    def __post_init__(self):
        if self.scheme not in ("jacobi", "gauss-seidel"):
            raise ValueError(f"scheme {self.scheme!r}: expected 'jacobi' or 'gauss-seidel'")
        if self.observer_u not in ("reported", "recomputed"):
            raise ValueError(f"observer_u {self.observer_u!r}: expected 'reported' or "
                             "'recomputed'")

    @classmethod
    def of(cls, scenario, *, at: float = 0.0, **over) -> "LoopSettings":
        """The scenario's ``[communication]`` (events up to time ``at``), with overrides."""
        from .orchestrator.network import link_names
        comm = scenario.communication
        names = link_names(scenario.graph, scenario.gains.leader_observer)
        delays = {n: comm.link(n, agent=a).delay for n, a in names.items()
                  if not n.startswith("leader") and comm.link(n, agent=a).delay}
        weights = {e.link: e.weight for e in comm.events if e.t <= at}
        kw = dict(scheme=comm.scheme, feedthrough=comm.feedthrough, delays=delays,
                  periods=dict(comm.periods), weights=weights, offsets=dict(comm.offsets))
        kw.update({k: v for k, v in over.items() if v is not None})
        return cls(**kw)

    @classmethod
    def of_run(cls, meta: dict, scenario) -> tuple["LoopSettings", float]:
        """The settings a run used and its step h, from its meta.json (scheme, feedthrough,
        links, ...)."""
        links = meta.get("links") or {}
        delays = {n: int(v.get("delay", 0)) for n, v in links.items()
                  if not n.startswith("leader") and int(v.get("delay", 0))}
        # a results folder whose meta.json names the step "step" (its old name) is still read
        step = float(meta.get("h", meta.get("step", scenario.communication.h)))
        weights = {}
        for e in meta.get("events") or []:
            weights[e["link"]] = e["weight"]   # the last one wins (the chart is for late times)
        order = meta.get("order")
        return cls(scheme=meta.get("scheme", "jacobi"),
                   feedthrough=bool(meta.get("feedthrough", True)), delays=delays,
                   periods=dict(meta.get("periods") or {}), weights=weights,
                   order=tuple(order) if order else None,
                   offsets=dict(meta.get("offsets") or {})), step

    def key(self) -> tuple:
        """A hashable summary (the cache key of the analysis' master)."""
        return (self.scheme, self.feedthrough, tuple(sorted(self.delays.items())),
                tuple(sorted(self.periods.items())), tuple(sorted(self.weights.items())),
                None if self.order is None else tuple(self.order), self.observer_u,
                tuple(sorted(self.offsets.items()))) + ((tuple(self.lossy),) if self.lossy else ())

    def communication(self, scenario, h: float):
        """The :class:`~bipcons.scenario.Communication` the master runs with: these settings,
        loss-free, the weights in effect from t = 0 (validated and its names checked:
        :class:`~bipcons.errors.ScenarioError`)."""
        from .orchestrator.network import checked
        from .scenario import Communication, Link, LinkEvent
        return checked(Communication(
            h=h, scheme=self.scheme, feedthrough=self.feedthrough,
            links={n: Link(delay=self.delays.get(n, 0), loss=0.5 if n in self.lossy else 0.0)
                   for n in set(self.delays) | set(self.lossy)}, periods=dict(self.periods),
            offsets=dict(self.offsets),
            events=tuple(LinkEvent(0.0, n, w) for n, w in self.weights.items())), scenario)


# =========================================================================== the step map
@dataclass
class StepMap:
    """``M`` (per base step; over ``len(steps)`` base steps when multi-rate) and its layout.

    ``names[i]`` says what state ``z[i]`` is: ``"follower1:w[2]"`` (a slave's memory: ``w``,
    ``u``, ``vin.<input>``, ``win.<input>``, ``pub.<output>``; see
    :mod:`bipcons.orchestrator.linear`), ``"bus:plant1.y[1]"`` (the master's output bus),
    ``"fifo:follower1.xh_nb1[1][0]"`` (a delayed sample, due in 0 steps). ``layout`` groups
    the indices: ``{"slaves": {name: {memory: [i, ...]}}, "bus": {entry: i}, "fifo": {cell: i}}``.
    The states are the same for every ``h`` and ``c`` of one scenario and settings.
    """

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


_GENERIC_H = 1.1e-3      # where the cells that matter are found: any h > 0 and c > 0 would do


# a memory cell: (array key, row index or (link, slot) of a fifo, name)
_Cell = tuple[tuple, int | tuple[int, int], str]


def _cells(ex) -> list[_Cell]:
    """Every memory cell of an execution of linear slaves: ``(array key, index, name)``."""
    out: list[_Cell] = []
    for s in ex.slaves:
        for mem, arr in s.memory.items():
            labels = (s.inputs if mem in ("vin", "win") else s.outputs if mem == "pub" else
                      [f"[{r + 1}]" for r in range(arr.shape[0])])
            sep = "." if mem in ("vin", "win", "pub") else ""
            out += [(("slave", s.name, mem), r, f"{s.name}:{mem}{sep}{labels[r]}")
                    for r in range(arr.shape[0])]
    out += [(("bus",), r, f"bus:{name}") for r, name in enumerate(ex.bus_names)]
    if ex.links is not None:       # held(0): the slot of the sample due in a steps is a
        out += [(("fifo",), (n, a), name) for name, n, a in ex.links.held(0)]
    return out


def _core(M: np.ndarray) -> np.ndarray:
    """The cells left after dropping, as long as there is one, a cell whose row or column is
    zero among those left: each such drop removes one zero eigenvalue and nothing else
    (``det(lambda I - M) = lambda det(lambda I - M')``)."""
    keep = np.ones(M.shape[0], dtype=bool)
    while True:
        idx = np.flatnonzero(keep)
        sub = M[np.ix_(idx, idx)]
        dead = ~sub.any(axis=0) | ~sub.any(axis=1)
        if not dead.any():
            return idx
        keep[idx[dead]] = False


class _Loop:
    """The master of one scenario under one :class:`LoopSettings`, on linear slaves."""

    def __init__(self, scenario, st: LoopSettings):
        from .orchestrator.network import network
        self.scenario, self.st = scenario, st
        self.net = network(scenario)
        self.params = scenario.params()
        self.comm = st.communication(scenario, _GENERIC_H)
        self.steps = 1
        for v in self.comm.periods.values():
            self.steps = self.steps * int(v) // math.gcd(self.steps, int(v))
        self.lock = threading.Lock()
        self._last: tuple[float, Execution] | None = None   # (h, execution) of the last pass
        # bipcons.mss: per analysed link (st.lossy order) is the sample of this step delivered
        self.delivered: np.ndarray | None = None
        self.forced: np.ndarray | None = None      # or the modes per analysed link
        self.width = None
        N = scenario.n_followers
        with self._execution(_GENERIC_H, np.ones(N), width=1) as probe:
            self.cells = _cells(probe)
        self.width = len(self.cells)
        if self.width > 256:   # every cell carries a row over all the cells, then the map
            from . import budget
            budget.guard_dense(self.width, what="the step map's rows", copies=4,
                               advice="fewer followers, or the Jacobi master with the feedthrough "
                                      "honoured (its map decomposes: docs/stability.md)")
        with self._execution(_GENERIC_H, 1.0 + 0.37 * np.arange(1, N + 1) / N) as ex:
            seeds = np.arange(len(self.cells))
            # with forced links: the cells that matter under some delivery pattern (all
            # delivered, all lost and a few mixed ones); without: the one loss-free map
            # (summed as they come: one pattern's map held at a time, as the guard above counts)
            acc: np.ndarray | None = None
            for _ in self._patterns():
                a = np.abs(self._pass(ex, seeds))
                acc = a if acc is None else np.add(acc, a, out=acc)
            assert acc is not None                      # _patterns yields at least once
            self.core = _core(acc)
        self.width = len(self.core)
        self.names = [self.cells[i][2] for i in self.core]
        layout: dict = {"slaves": {}, "bus": {}, "fifo": {}}
        for j, i in enumerate(self.core):
            key, r, name = self.cells[i]
            if key[0] == "slave":
                layout["slaves"].setdefault(key[1], {}).setdefault(key[2], []).append(j)
            else:
                layout.setdefault(key[0], {})[name[len(key[0]) + 1:]] = j
        self.layout = layout

    def _patterns(self):
        """Set :attr:`delivered` to each probe pattern in turn (none without forced links)."""
        L = len(self.st.lossy)
        if not L:
            yield None
            return
        rng = np.random.default_rng(1)
        for pat in [np.ones(L, bool), np.zeros(L, bool)] + [rng.random(L) < 0.5 for _ in range(4)]:
            self.delivered = pat
            yield pat
        self.delivered = None

    def _modes(self, links):
        """The modes forced from :attr:`delivered` (per analysed link: its fixed delay when
        delivered, -1 when held; the other links: their fixed delay)."""
        names = list(links.links)
        base = np.array([self.st.delays.get(n, 0) for n in names], dtype=np.intp)
        at = np.array([names.index(n) for n in self.st.lossy], dtype=np.intp)

        def modes(k):
            out = base.copy()
            if self.forced is not None:            # the modes themselves (delay pmfs)
                out[at] = self.forced
            elif self.delivered is not None:
                out[at] = np.where(np.asarray(self.delivered, dtype=bool), base[at], -1)
            return out
        return modes

    def _execution(self, h: float, c, *, width=None):
        """The scenario's master on linear slaves, initialised and stepped through one
        hyper-period (from then on every slave's flags are as at every later point)."""
        from .orchestrator.execution import Connection, Execution
        from .orchestrator.linear import ZeroSignals, linear_slaves
        from .orchestrator.run import algorithm, link_effects
        from .plan import Plan
        net, comm = self.net, dataclasses.replace(self.comm, h=h)
        width = self.width if width is None else width
        slaves = linear_slaves(net, self.params, c=c, h=h, latch=self.st.observer_u == "reported",
                               width=width)
        ex = Execution(slaves, [Connection(a, b) for a, b in net.connections], plan=Plan.of(comm),
                       algorithm=algorithm(net, comm, self.st.order),
                       manipulators=[ZeroSignals(net.signals)], links=link_effects(net, comm),
                       periods=comm.periods, offsets=comm.offsets, width=width)
        if self.st.lossy and ex.links is not None:
            ex.links.force_modes(self._modes(ex.links))
        ex.initialize()
        ex.run_until(self.steps)
        return ex

    def _arrays(self, ex) -> dict:
        out: dict[tuple, np.ndarray] = {("slave", s.name, m): a for s in ex.slaves for m, a in s.memory.items()}
        out[("bus",)] = ex.bus
        if ex.links is not None:
            out[("fifo",)] = ex.links.buffer
        return out

    def _index(self, ex, k: int, i: int):
        key, r, name = self.cells[i]
        if not isinstance(r, tuple):   # a slave's or the bus's row (a fifo slot is (link, slot))
            return key, r
        n, a = r
        if name.startswith("last:"):   # the held value (LinkEffects.held): a fixed column
            return key, r
        return key, (n, (k + a) % ex.links.entries[n].depth)

    def _pass(self, ex, seeds: np.ndarray) -> np.ndarray:
        """Seed cell ``seeds[j]`` with unit row j (every other cell 0), step one hyper-period,
        return the rows the seeded cells then hold (the map among them)."""
        arrays = self._arrays(ex)
        for a in arrays.values():
            a[...] = 0.0
        k = ex.k
        for j, i in enumerate(seeds):
            key, idx = self._index(ex, k, i)
            arrays[key][idx][j] = 1.0
        ex.run_until(k + self.steps)
        k = ex.k
        out = np.empty((len(seeds), len(seeds)))
        for j, i in enumerate(seeds):
            key, idx = self._index(ex, k, i)
            out[j] = arrays[key][idx]
        return out

    def map(self, h: float, c) -> np.ndarray:
        """``M(h, c)`` on the core cells (the execution of the last ``h`` is stepped on)."""
        from .orchestrator.linear import LinearFollower
        c = np.broadcast_to(np.asarray(c, dtype=float), (self.scenario.n_followers,))
        with self.lock:
            if self._last is not None and self._last[0] == h:
                ex = self._last[1]
                followers = [s for s in ex.slaves if isinstance(s, LinearFollower)]
                for s, ci in zip(followers, c):
                    s.set_c(ci)
            else:
                if self._last is not None:
                    self._last[1].close()
                    self._last = None
                ex = self._execution(h, c)
                self._last = (h, ex)
            return self._pass(ex, self.core)


_LOOPS: OrderedDict = OrderedDict()
_LOOPS_LOCK = threading.Lock()


def _loop(scenario, st: LoopSettings) -> _Loop:
    """The analysis' master of ``scenario`` under ``st`` (the last few are kept)."""
    key = (id(scenario), st.key())
    with _LOOPS_LOCK:
        got = _LOOPS.get(key)
        if got is not None and got[0] is scenario:
            _LOOPS.move_to_end(key)
            return got[1]
    loop = _Loop(scenario, st)
    with _LOOPS_LOCK:
        _LOOPS[key] = (scenario, loop)
        while len(_LOOPS) > 8:
            _LOOPS.popitem(last=False)
    return loop


def step_map(scenario, h: float, c, settings: LoopSettings | None = None) -> StepMap:
    """The linear step map of the frozen-``c`` loop as the master executes it (see the module
    docstring): the real master stepping the scenario's network of linear slaves.

    ``c``: one number (uniform) or one per follower; ``M`` is affine in each ``c_i`` (over one
    base step). ``settings`` default to the scenario's. ``h`` is checked as the master checks
    a communication step (:class:`~bipcons.errors.ScenarioError` for ``h <= 0``).
    """
    st = settings or LoopSettings.of(scenario)
    loop = _loop(scenario, st)
    return StepMap(M=loop.map(float(h), c), names=list(loop.names), layout=loop.layout,
                   steps=loop.steps)


def spectral_radius(scenario, h: float, c, settings: LoopSettings | None = None) -> float:
    """``rho(h, c)`` per base step (see :func:`step_map`). Above
    :data:`bipcons.agentmap.DECOMPOSE_ABOVE` followers, where the master has the Kronecker form
    (:func:`bipcons.agentmap.exact_for`), from its ``N`` small eigenproblems (the same spectrum,
    :mod:`bipcons.agentmap`); otherwise from the whole map."""
    from . import agentmap
    st = settings or LoopSettings.of(scenario)
    if scenario.n_followers > agentmap.DECOMPOSE_ABOVE and agentmap.exact_for(scenario, st) is None:
        return agentmap.spectral_radius(scenario, h, c, st)
    sm = step_map(scenario, h, c, st)
    if len(sm.M) > 256:     # LAPACK's copy, workspace and the eigenvalues beside the map
        from . import budget
        budget.guard_dense(len(sm.M), what="the eigenvalues of the step map", copies=4,
                           advice="fewer followers, or the Jacobi master with the feedthrough "
                                  "honoured (its map decomposes: docs/stability.md)")
    return sm.rho


def _bisect(f, lo: float, hi: float, *, rtol: float = 1e-4) -> float:
    """The crossing of ``f >= 1`` in ``[lo, hi]`` with ``f(lo) < 1 <= f(hi)`` (a step, a gain or a
    loss probability; ``rtol`` relative to ``hi``, at least 1e-12 absolute)."""
    for _ in range(60):
        if hi - lo <= rtol * max(hi, 1e-12):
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


def _read_run(run):
    """``(label, SimResult)`` of a run given as a result or as its results folder."""
    from .results import SimResult
    if isinstance(run, SimResult):
        return None, run
    folder = Path(run)
    table = next((folder / f"timeseries.{e}" for e in ("parquet", "csv")
                  if (folder / f"timeseries.{e}").exists()), None)
    if table is None:
        raise FileNotFoundError(f"{folder}: no timeseries.parquet or timeseries.csv")
    return str(folder), SimResult.read(table)


def check_run(label, run, scenario) -> None:
    """Refuse a run that is not one of ``scenario`` (its name, dimensions, partition and
    network), or whose meta.json fields the prediction reads are not what bipcons writes:
    :class:`~bipcons.results.ResultFileError` naming the folder and the field. The run's own
    step, master and links are what it is predicted with (a run at another step of the same
    scenario is the point of ``--run``), so they are checked for type, not against the
    scenario's."""
    import math

    from .orchestrator.network import link_names
    from .results import ResultFileError
    where = label or "the run"
    meta = run.meta

    def bad(field, why):
        raise ResultFileError(f"{where}: meta.json: {field}: {why}")
    if not len(run.t):
        bad("n_samples", "0: a run without a sample cannot be predicted")
    name = meta.get("scenario")
    if name is not None and name != scenario.name:
        bad("scenario", f"a run of scenario {name!r}, not {scenario.name!r}")
    N, n = scenario.n_followers, scenario.dims.n
    if len(run.d) != N or not np.array_equal(np.asarray(run.d, dtype=float), np.asarray(scenario.d, dtype=float)):
        bad("d", f"the partition {np.asarray(run.d).tolist()} is not the scenario's "
                 f"{np.asarray(scenario.d).tolist()}")
    if run.x.shape[1:] != (N, n):
        bad("shapes.x", f"{list(run.x.shape[1:])} is not the scenario's [{N}, {n}] (followers, states)")
    for key in ("h", "step"):
        if key in meta:
            v = meta[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                bad(key, f"expected a finite number > 0 (the communication step), got {v!r}")
            break
    if meta.get("scheme", "jacobi") not in ("jacobi", "gauss-seidel"):
        bad("scheme", f"expected 'jacobi' or 'gauss-seidel', got {meta.get('scheme')!r}")
    if not isinstance(meta.get("feedthrough", True), bool):
        bad("feedthrough", f"expected true or false, got {meta.get('feedthrough')!r}")
    links = meta.get("links") or {}
    if not isinstance(links, dict) or not all(isinstance(v, dict) for v in links.values()):
        bad("links", "expected an object of links, each an object")
    for name, v in links.items():
        d = v.get("delay", 0)
        if isinstance(d, dict):     # a delay distribution (a link model): not a fixed delay
            bad(f"links.{name}.delay", "a delay distribution; the chart predicts runs whose "
                                      "links have fixed delays")
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 10**6:
            bad(f"links.{name}.delay", f"expected a whole number of steps in [0, 1e6], got {d!r}")
    known = set(link_names(scenario.graph, scenario.gains.leader_observer))
    extra = sorted(set(links) - known)      # meta.json lists the links with an effect
    if extra:
        bad("links", f"another network: {', '.join(extra[:3])} not in the scenario's graph")
    for e in meta.get("events") or []:
        if not (isinstance(e, dict) and isinstance(e.get("link"), str) and isinstance(e.get("weight"), (int, float))
                and not isinstance(e.get("weight"), bool) and math.isfinite(e["weight"])):
            bad("events", "expected objects with a link name and a finite weight")
    periods = meta.get("periods") or {}
    if not (isinstance(periods, dict) and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1
                                              for v in periods.values())):
        bad("periods", "expected an object of whole periods >= 1")
    order = meta.get("order")
    if order is not None and not (isinstance(order, list) and all(isinstance(x, str) for x in order)):
        bad("order", "expected an array of instance names")
    C = np.asarray(run.c, dtype=float)
    if not np.all(np.isfinite(C)):
        k, i = np.argwhere(~np.isfinite(C.reshape(len(run.t), -1)))[0]
        raise ResultFileError(f"{where}: the gain follower{i + 1}.c is {C.reshape(len(run.t), -1)[k, i]} at t = "
                              f"{run.t[k]:g} s; the gains of a run must be finite to predict it")


def _first_crossing(scenario, step: float, st: LoopSettings, t, C, c_rtol: float):
    """``(t_cross, rho_max)``: the first time the frozen map at the gains ``C[k]`` (evaluated
    where they moved by ``c_rtol``) has ``rho >= 1``, interpolated linearly in ``rho`` from the
    evaluation before (``None``: never), and the largest ``rho`` evaluated."""
    t_cross, rho_max, prev = None, None, None
    for k in _moments(C, c_rtol):
        r = spectral_radius(scenario, step, C[k], st)
        rho_max = r if rho_max is None else max(rho_max, r)
        if r >= 1.0:
            if prev is None or prev[1] >= 1.0:
                t_cross = float(t[k])
            else:
                kp, rp = prev
                t_cross = float(t[kp] + (1.0 - rp) / (r - rp) * (t[k] - t[kp]))
            break
        prev = (k, r)
    return t_cross, rho_max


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
    label, run = _read_run(run)
    check_run(label, run, scenario)
    st, step = LoopSettings.of_run(run.meta, scenario)
    st = dataclasses.replace(st, observer_u=observer_u)
    if settings is not None:
        st = settings
    if h is not None:
        step = h
    cstar = critical_gain(scenario, step, c_max=c_max, settings=st)
    C = np.asarray(run.c, dtype=float).reshape(len(run.t), -1) if len(run.t) else np.zeros((0, 0))
    cmax = np.max(C, axis=1) if len(C) else np.zeros(0)
    t_cross, rho_max = _first_crossing(scenario, step, st, run.t, C, c_rtol)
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
    #: under lossy links (bipcons.mss.analyse): rho_ms on the same grid, and its extra numbers
    rho_ms: np.ndarray | None = None
    mss: dict | None = None

    def to_dict(self, *, trajectories: bool = False) -> dict:
        preds = [dict(p) if trajectories else {k: v for k, v in p.items() if k != "trajectory"}
                 for p in self.predictions]
        out = {"h": self.h.tolist(), "c": self.c.tolist(), "rho": self.rho.tolist(),
               "c_star": list(self.c_star), "h_star": list(self.h_star), "predictions": preds,
               "settings": self.settings}
        if self.rho_ms is not None:
            out["rho_ms"] = self.rho_ms.tolist()
        if self.mss is not None:
            out["mss"] = self.mss
        return out

    def write(self, out_dir, *, plot: bool = True) -> Path:
        """``stability.json`` (and ``stability_chart.png``) in ``out_dir``; returns the json path."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "stability.json"
        path.write_text(json.dumps(self.to_dict(), indent=1, allow_nan=False))
        if plot:
            self.plot(out / "stability_chart.png")
            if self.mss is not None and self.mss.get("rho_ms_ph") is not None:
                from .plot import mss_chart, save
                save(mss_chart(self), out / "mss_chart.png", dpi=130)
        return path

    def plot(self, path=None, *, ax=None):
        """The stability chart (:func:`bipcons.plot.stability_chart`, drawn into ``ax`` when
        given); with ``path`` also saved there as PNG."""
        from .plot import stability_chart
        fig = stability_chart(self, ax=ax)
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
                "periods": dict(st.periods), "offsets": dict(st.offsets), "weights": dict(st.weights),
                "observer_u": st.observer_u, "scenario": scenario.name,
                "frozen": "c_i uniform = c; leader observer, theta_hat, leader and faults "
                          "exogenous; loss-free links (fixed delays only: delay pmfs, bursty "
                          "loss, schedules and quantizers are not in rho)",
                "c_star_rule": "smallest c on the grid with rho >= 1, refined by bisection "
                               "(rtol 1e-4); null if rho < 1 on the whole c grid",
                "h_star_rule": "smallest h on the grid with rho >= 1, refined by bisection; "
                               "null if rho < 1 on the whole h grid"}
    return StabilityResult(h=hs, c=cs, rho=rho, c_star=c_star, h_star=h_star, predictions=preds,
                           settings=settings)
