"""The paper's system as FMU instances and signed-digraph connections (SPEC section 8).

Instances: ``leader``, ``plant1..N``, ``follower1..N`` (1-based like the paper). Connections:

* ``plant<i>.y -> follower<i>.y``; ``follower<i>.u -> plant<i>.u`` (held over the step);
* for every edge ``j -> i`` (``a_ij != 0``), slot s of follower i (its in-neighbours in
  increasing j): ``follower<j>.xh -> follower<i>.xh_nb<s>`` (and ``xh0 -> xh0_nb<s>`` for the
  distributed leader observer), with ``follower<i>.a_nb[s] = a_ij``;
* ``leader.x0 -> follower<i>.x0`` for every follower (central form) or the pinned ones
  (``g_i > 0``, distributed form);
* the fault profile ``f_i`` (a manipulator signal ``fault:plant<i>.f[k]``) ``-> plant<i>.f``.

Every matrix, gain, weight and initial state is passed as an FMU parameter. The names of
instances and links are written here once (:func:`instance_names`, :func:`link_names`): the
scenario loader checks ``[communication]`` against them (:func:`check_names`) and the master,
the stability analysis and ``bipcons validate`` use them.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

import numpy as np

from .. import profiles as pf
from .. import signals
from ..errors import ScenarioError
from ..fieldpath import FieldError
from ..fmus.build import FMUSpec
from ..signals import element_names

__all__ = ["Instance", "Network", "network", "link_entries", "instance_names", "link_names",
           "edge_names", "check_names", "checked"]


# --------------------------------------------------------------------------- names
def instance_names(n_followers: int) -> list[str]:
    """``leader``, then ``plant<i>``, ``follower<i>`` for every follower (1-based)."""
    return ["leader"] + [f"{k}{i + 1}" for i in range(n_followers) for k in ("plant", "follower")]


def link_names(graph, leader_observer: str = "central") -> dict[str, bool]:
    """Every link of the co-simulation: ``{"SRC->DST": is an agent link}`` (SPEC section 8)."""
    out = {}
    for i in range(graph.n_followers):
        fo = f"follower{i + 1}"
        if leader_observer == "central" or graph.g[i] > 0:
            out[f"leader->{fo}"] = True
        for j in graph.in_neighbours(i):
            out[f"follower{int(j) + 1}->{fo}"] = True
        out[f"plant{i + 1}->{fo}"] = False
        out[f"{fo}->plant{i + 1}"] = False
    return out


def edge_names(graph) -> set[str]:
    """The links that are graph edges: ``"follower<j>->follower<i>"`` for ``a_ij != 0``."""
    return {k for k in link_names(graph) if k.startswith("follower") and "->follower" in k}


def _known(field: str, name: str, choices, kind: str = "link") -> None:
    if name not in choices:
        close = difflib.get_close_matches(name, list(choices), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise FieldError(field, f"no {kind} {name!r} in this scenario{hint}; {kind}s are "
                         "'SRC->DST' between instances, e.g. 'follower2->follower1'")


def check_names(com, graph, leader_observer: str = "central", *,
                t_end: float | None = None) -> None:
    """The link, instance and edge names of ``com`` (a ``[communication]`` table or a
    :class:`~bipcons.scenario.Communication`) exist in the network of ``graph``; events no
    later than ``t_end`` (the reference horizon) when given. Raises
    :class:`~bipcons.fieldpath.FieldError` at the field."""
    names = link_names(graph, leader_observer)
    for name in com.links:
        _known(f"communication.links.{name}", name, names)
    instances = instance_names(graph.n_followers)
    for key in ("periods", "offsets"):
        for name in getattr(com, key):
            if name not in instances:
                raise FieldError(f"communication.{key}.{name}", "not an instance; expected one "
                                 f"of {', '.join(instances)}")
    edges = edge_names(graph)
    for k, e in enumerate(com.events):
        if e.link not in edges:
            _known(f"communication.events[{k}].link", e.link, edges, "graph edge")
        if t_end is not None and e.t > t_end:
            raise FieldError(f"communication.events[{k}].t", f"{e.t:g} is after reference.t_end "
                             f"= {t_end:g}")


def checked(communication, scenario):
    """``communication`` for ``scenario``, its names checked as the file loader checks them
    (:class:`~bipcons.errors.ScenarioError` naming the field); returns it."""
    try:
        check_names(communication, scenario.graph, scenario.gains.leader_observer)
    except FieldError as e:
        raise ScenarioError(f"{e.field}: {e.message}", problems=[(e.field, e.message)]) from None
    return communication


# --------------------------------------------------------------------------- the network


@dataclass
class Instance:
    name: str
    spec: FMUSpec
    parameters: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)
    outputs: list = field(default_factory=list)


@dataclass
class Network:
    instances: list            # of Instance, in the default Gauss-Seidel order
    connections: list          # of (source, target) names
    signals: dict              # manipulator signal name -> profile
    record: dict               # series name -> list of bus names (row-major per sample)
    # link name "SRC->DST" -> {"agent": bool, "targets": [input refs], "own": [bus names or
    # None], "kind": ["xh" | "xh0" | None per target], "weight": a_ij or None}
    links: dict = field(default_factory=dict)


def _flat(params: dict, name: str, value) -> None:
    a = np.asarray(value, dtype=float)
    for el, v in zip(element_names(name, a.shape), a.ravel()):
        params[el] = float(v)


class _Wiring:
    """Connections in order, and the links they belong to (``"SRC->DST"``, for link effects)."""

    def __init__(self):
        self.connections: list = []
        self.links: dict = {}

    def connect(self, source: str, target: str, *, link: tuple | None = None, agent=False,
                own=None, kind=None, weight=None):
        """``source -> target`` (bus names); ``link = (src, dst)`` instances it belongs to."""
        self.connections.append((source, target))
        if link is not None:
            e = self.links.setdefault(f"{link[0]}->{link[1]}", {
                "agent": agent, "targets": [], "own": [], "kind": [], "weight": weight})
            e["targets"].append(target)
            e["own"].append(own)
            e["kind"].append(kind)


def _leader(scenario) -> Instance:
    ag, ld = scenario.agents, scenario.leader
    dims = scenario.dims
    lp: dict = {}
    _flat(lp, "A", ag.A)
    _flat(lp, "B", ag.B)
    _flat(lp, "theta0", np.asarray(ld.theta0).reshape(dims.r, dims.m))
    _flat(lp, "x0_init", ld.x0)
    lp["phi0"] = pf.dumps(ld.phi)
    return Instance("leader", FMUSpec("leader", (dims.n, dims.m, dims.r)), lp, [],
                    element_names("x0", (dims.n,)))


def _plant(scenario, i: int) -> Instance:
    ag, dims = scenario.agents, scenario.dims
    n, m, p, q = dims.n, dims.m, dims.p, dims.q
    pp: dict = {}
    for key in ("A", "B", "C", "E"):
        _flat(pp, key, getattr(ag, key))
    _flat(pp, "x_init", scenario.initial.x[i])
    return Instance(f"plant{i + 1}", FMUSpec("plant", (n, m, p, q)), pp,
                    element_names("u", (m,)) + element_names("f", (q,)),
                    element_names("y", (p,)) + element_names("x", (n,)))


def _follower_parameters(scenario, i: int, nb: list) -> dict:
    """Every parameter of follower i: matrices, gains, its d_i, g_i, a_ij, initial states."""
    ag, gn, ini, graph = scenario.agents, scenario.gains, scenario.initial, scenario.graph
    dims = scenario.dims
    fp: dict = {}
    for key in ("A", "B", "C", "E"):
        _flat(fp, key, getattr(ag, key))
    for key in ("Lbar", "P1", "P2"):
        _flat(fp, key, getattr(gn, key))
    for key in ("iota", "varrho", "rho", "tau1", "alpha1", "tau2"):
        fp[key] = float(getattr(gn, key))
    fp["d"] = float(np.asarray(scenario.d)[i])
    fp["g"] = float(graph.g[i])
    _flat(fp, "a_nb", [graph.adj[i, j] for j in nb])
    _flat(fp, "xh_init", ini.xh[i])
    _flat(fp, "zh_init", ini.zh[i])
    _flat(fp, "xh0_init", ini.xh0[i])
    _flat(fp, "theta_hat_init", np.asarray(ini.theta_hat[i]).reshape(dims.r, dims.m))
    fp["c_init"] = float(ini.c[i])
    fp["c_max"] = 0.0 if gn.c_max is None else float(gn.c_max)   # 0: no cap
    fp["phi0"] = pf.dumps(scenario.leader.phi)
    fp["observer_sign"] = gn.observer_sign
    return fp


def _reads_x0(scenario, i: int) -> bool:
    """Central form: every follower reads x_0; distributed: the pinned ones (g_i > 0)."""
    return scenario.gains.leader_observer != "distributed" or scenario.graph.g[i] > 0


def _follower(scenario, i: int, nb: list) -> Instance:
    dims = scenario.dims
    n, m, p, q, r = dims.n, dims.m, dims.p, dims.q, dims.r
    distributed = scenario.gains.leader_observer == "distributed"
    inputs = element_names("y", (p,))
    if _reads_x0(scenario, i):
        inputs += element_names("x0", (n,))
    for s in range(len(nb)):
        inputs += element_names(f"xh_nb{s + 1}", (n,))
    if distributed:
        for s in range(len(nb)):
            inputs += element_names(f"xh0_nb{s + 1}", (n,))
    outputs = (element_names("u", (m,)) + element_names("xh", (n,)) +
               element_names("fh", (q,)) + element_names("xh0", (n,)) +
               element_names("theta_hat", (r, m)) + ["c"])
    spec = FMUSpec("follower", (n, m, p, q, r), k=len(nb), distributed=distributed)
    return Instance(f"follower{i + 1}", spec, _follower_parameters(scenario, i, nb), inputs,
                    outputs)


def _wire_follower(scenario, i: int, nb: list, w: _Wiring, sources: dict) -> None:
    """Plant i <-> follower i, leader -> follower i, neighbours -> follower i, fault -> plant i."""
    n, m, p, q = (getattr(scenario.dims, k) for k in ("n", "m", "p", "q"))
    pl, fo = f"plant{i + 1}", f"follower{i + 1}"
    for v in element_names("y", (p,)):
        w.connect(f"{pl}.{v}", f"{fo}.{v}", link=(pl, fo))
    for v in element_names("u", (m,)):
        w.connect(f"{fo}.{v}", f"{pl}.{v}", link=(fo, pl))
    if _reads_x0(scenario, i):
        for v in element_names("x0", (n,)):
            w.connect(f"leader.{v}", f"{fo}.{v}", link=("leader", fo), agent=True)
    distributed = scenario.gains.leader_observer == "distributed"
    for s, j in enumerate(nb):
        src, a_ij = f"follower{j + 1}", float(scenario.graph.adj[i, j])
        for var in ("xh", "xh0") if distributed else ("xh",):
            for e, v in enumerate(element_names(var, (n,))):
                w.connect(f"{src}.{v}", f"{fo}.{var}_nb{s + 1}[{e + 1}]", link=(src, fo),
                          agent=True, own=f"{fo}.{v}", kind=var, weight=a_ij)
    for c, v in enumerate(element_names("f", (q,))):
        sig = f"fault:{pl}.{v}"
        sources[sig] = scenario.faults[i][c]
        w.connect(sig, f"{pl}.{v}")


def network(scenario) -> Network:
    """The instances, connections, fault signals and recorded columns of a scenario."""
    instances = [_leader(scenario)]
    wiring = _Wiring()
    sources: dict = {}    # fault signal name -> its profile
    for i in range(scenario.n_followers):
        nb = [int(j) for j in scenario.graph.in_neighbours(i)]
        instances += [_follower(scenario, i, nb), _plant(scenario, i)]
        _wire_follower(scenario, i, nb, wiring, sources)
    return Network(instances=instances, connections=wiring.connections, signals=sources,
                   record=record(scenario.dims, instances, wiring.connections),
                   links=wiring.links)


def record(dims, instances, connections) -> dict:
    """The bus names that carry each series of :data:`bipcons.signals.SERIES`.

    A series' element ``inst.var[k]`` is recorded from that FMU output, or, when it is an input
    (the plant's fault ``f``), from whatever drives it (a manipulator signal)."""
    outputs = {f"{i.name}.{v}" for i in instances for v in i.outputs}
    driver = {target: source for source, target in connections}
    out = {}
    for s in signals.SERIES:
        names = []
        for col in s.columns(dims):
            if col in outputs:
                names.append(col)
            elif col in driver:
                names.append(driver[col])
            else:
                raise ValueError(f"series {s.name!r}: no FMU output or driven input {col}")
        out[s.name] = names
    return out


def event_gains(a: float, a_new: float, kind: str) -> tuple[float, float]:
    """``(gain, own_gain)`` that turn edge weight ``a`` into ``a_new`` in the connection.

    The follower computes ``|a| xh_i - a v`` from the received ``v`` (SPEC 5, ``phi_i``);
    delivering ``v = (a_new / a) xh_j + ((|a| - |a_new|) / a) xh_i`` makes that
    ``|a_new| xh_i - a_new xh_j`` exactly (``a_new = 0``: the edge drops out, ``-a``: its sign
    flips). The distributed leader observer uses ``|a| (v - xh0_i)``:
    ``v = (|a_new| / |a|) xh0_j + (1 - |a_new| / |a|) xh0_i``. The follower's parameters (FMI
    "fixed") stay as they were. Exact at the communication points (hence for ``u``, the plant
    and the observer); a sign flip (``own_gain = 0``) is exact throughout; otherwise the
    follower's quadrature of ``c`` inside a step sees the own term held from ``t_k`` (O(h)).
    """
    if kind == "xh":
        return a_new / a, (abs(a) - abs(a_new)) / a
    return abs(a_new) / abs(a), 1.0 - abs(a_new) / abs(a)


def link_entries(net: Network, comm) -> list:
    """The :class:`~.manipulators.LinkEntry` list of a network under ``comm``
    (:class:`bipcons.scenario.Communication`)."""
    from .manipulators import LinkEntry
    events: dict = {}
    for ev in comm.events:
        events.setdefault(ev.link, []).append(ev)
    out = []
    for name, L in net.links.items():
        eff = comm.link(name, agent=L["agent"])
        for target, own, kind in zip(L["targets"], L["own"], L["kind"]):
            evs = tuple((ev.t, *event_gains(L["weight"], ev.weight, kind))
                        for ev in events.get(name, ()))
            out.append(LinkEntry(target, name, delay=eff.delay, loss=eff.loss,
                                 own=own if evs else None, events=evs, delay_pmf=eff.delay_pmf,
                                 burst=eff.burst, schedule=eff.schedule,
                                 quantizer=eff.quantizer))
    return out
