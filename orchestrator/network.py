"""The paper's system as FMU instances and signed-digraph connections (SPEC section 8).

Instances: ``leader``, ``plant1..N``, ``follower1..N`` (1-based like the paper). Connections:

* ``plant<i>.y -> follower<i>.y``; ``follower<i>.u -> plant<i>.u`` (held over the step);
* for every edge ``j -> i`` (``a_ij != 0``), slot s of follower i (its in-neighbours in
  increasing j): ``follower<j>.xh -> follower<i>.xh_nb<s>`` (and ``xh0 -> xh0_nb<s>`` for the
  distributed leader observer), with ``follower<i>.a_nb[s] = a_ij``;
* ``leader.x0 -> follower<i>.x0`` for every follower (central form) or the pinned ones
  (``g_i > 0``, distributed form);
* the fault profile ``f_i`` (a manipulator signal ``fault:plant<i>.f[k]``) ``-> plant<i>.f``.

Every matrix, gain, weight and initial state is passed as an FMU parameter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import profiles as pf
from ..fmus.build import FMUSpec
from ..fmus.runtime.base import element_names

__all__ = ["Instance", "Network", "network", "link_entries"]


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
    record: dict               # SimResult field -> list of bus names (row-major per sample)
    # link name "SRC->DST" -> {"agent": bool, "targets": [input refs], "own": [bus names or
    # None], "kind": ["xh" | "xh0" | None per target], "weight": a_ij or None}
    links: dict = field(default_factory=dict)


def _flat(params: dict, name: str, value) -> None:
    a = np.asarray(value, dtype=float)
    for el, v in zip(element_names(name, a.shape), a.ravel()):
        params[el] = float(v)


def network(scenario) -> Network:
    """The instances, connections, fault signals and recorded columns of a scenario."""
    ag, gn, ld, ini = scenario.agents, scenario.gains, scenario.leader, scenario.initial
    n, m, p, q = ag.n, ag.m, ag.p, ag.q
    r = len(ld.phi)
    N = scenario.n_followers
    graph = scenario.graph
    d = np.asarray(scenario.d)
    distributed = gn.leader_observer == "distributed"
    phi_text = pf.dumps(ld.phi)

    ins, conns, signals = [], [], {}
    links: dict = {}

    def link(src, dst, target, *, agent, own=None, kind=None, weight=None):
        e = links.setdefault(f"{src}->{dst}", {"agent": agent, "targets": [], "own": [],
                                               "kind": [], "weight": weight})
        e["targets"].append(target)
        e["own"].append(own)
        e["kind"].append(kind)
    rec = {key: [] for key in ("x0", "x", "f", "xh", "fh", "xh0", "th", "c", "u")}

    lp = {}
    _flat(lp, "A", ag.A)
    _flat(lp, "B", ag.B)
    _flat(lp, "theta0", np.asarray(ld.theta0).reshape(r, m))
    _flat(lp, "x0_init", ld.x0)
    lp["phi0"] = phi_text
    leader = Instance("leader", FMUSpec("leader", (n, m, r)), lp, [],
                      element_names("x0", (n,)))
    ins.append(leader)
    rec["x0"] = [f"leader.{v}" for v in leader.outputs]

    for i in range(N):
        nb = [int(j) for j in graph.in_neighbours(i)]
        k = len(nb)
        pl = f"plant{i + 1}"
        fo = f"follower{i + 1}"
        pp = {}
        for key in ("A", "B", "C", "E"):
            _flat(pp, key, getattr(ag, key))
        _flat(pp, "x_init", ini.x[i])
        plant = Instance(pl, FMUSpec("plant", (n, m, p, q)), pp,
                         element_names("u", (m,)) + element_names("f", (q,)),
                         element_names("y", (p,)) + element_names("x", (n,)))

        fp = {}
        for key in ("A", "B", "C", "E"):
            _flat(fp, key, getattr(ag, key))
        for key in ("Lbar", "P1", "P2"):
            _flat(fp, key, getattr(gn, key))
        for key in ("iota", "varrho", "rho", "tau1", "alpha1", "tau2"):
            fp[key] = float(getattr(gn, key))
        fp["d"] = float(d[i])
        fp["g"] = float(graph.g[i])
        _flat(fp, "a_nb", [graph.adj[i, j] for j in nb])
        _flat(fp, "xh_init", ini.xh[i])
        _flat(fp, "zh_init", ini.zh[i])
        _flat(fp, "xh0_init", ini.xh0[i])
        _flat(fp, "th_init", np.asarray(ini.th[i]).reshape(r, m))
        fp["c_init"] = float(ini.c[i])
        fp["phi0"] = phi_text
        fp["observer_sign"] = gn.observer_sign
        f_inputs = element_names("y", (p,))
        reads_x0 = (not distributed) or graph.g[i] > 0
        if reads_x0:
            f_inputs += element_names("x0", (n,))
        for s in range(k):
            f_inputs += element_names(f"xh_nb{s + 1}", (n,))
        if distributed:
            for s in range(k):
                f_inputs += element_names(f"xh0_nb{s + 1}", (n,))
        f_outputs = (element_names("u", (m,)) + element_names("xh", (n,)) +
                     element_names("fh", (q,)) + element_names("xh0", (n,)) +
                     element_names("theta_hat", (r, m)) + ["c"])
        follower = Instance(fo, FMUSpec("follower", (n, m, p, q, r), k=k, distributed=distributed),
                            fp, f_inputs, f_outputs)
        ins += [follower, plant]

        for a, b in zip(element_names("y", (p,)), element_names("y", (p,))):
            conns.append((f"{pl}.{a}", f"{fo}.{b}"))
            link(pl, fo, f"{fo}.{b}", agent=False)
        for v in element_names("u", (m,)):
            conns.append((f"{fo}.{v}", f"{pl}.{v}"))
            link(fo, pl, f"{pl}.{v}", agent=False)
        if reads_x0:
            for v in element_names("x0", (n,)):
                conns.append((f"leader.{v}", f"{fo}.{v}"))
                link("leader", fo, f"{fo}.{v}", agent=True)
        for s, j in enumerate(nb):
            src = f"follower{j + 1}"
            for e, v in enumerate(element_names("xh", (n,))):
                conns.append((f"{src}.{v}", f"{fo}.xh_nb{s + 1}[{e + 1}]"))
                link(src, fo, f"{fo}.xh_nb{s + 1}[{e + 1}]", agent=True, own=f"{fo}.{v}",
                     kind="xh", weight=float(graph.adj[i, j]))
            if distributed:
                for e, v in enumerate(element_names("xh0", (n,))):
                    conns.append((f"{src}.{v}", f"{fo}.xh0_nb{s + 1}[{e + 1}]"))
                    link(src, fo, f"{fo}.xh0_nb{s + 1}[{e + 1}]", agent=True, own=f"{fo}.{v}",
                         kind="xh0", weight=float(graph.adj[i, j]))
        for c, v in enumerate(element_names("f", (q,))):
            sig = f"fault:{pl}.{v}"
            signals[sig] = scenario.faults[i][c]
            conns.append((sig, f"{pl}.{v}"))
            rec["f"].append(sig)

        rec["x"] += [f"{pl}.{v}" for v in element_names("x", (n,))]
        rec["xh"] += [f"{fo}.{v}" for v in element_names("xh", (n,))]
        rec["fh"] += [f"{fo}.{v}" for v in element_names("fh", (q,))]
        rec["xh0"] += [f"{fo}.{v}" for v in element_names("xh0", (n,))]
        rec["th"] += [f"{fo}.{v}" for v in element_names("theta_hat", (r, m))]
        rec["c"].append(f"{fo}.c")
        rec["u"] += [f"{fo}.{v}" for v in element_names("u", (m,))]

    return Network(instances=ins, connections=conns, signals=signals, record=rec, links=links)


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
                                 own=own if evs else None, events=evs))
    return out
