"""The sampled-data analysis: its FMU models against the FMUs' own step maps, its linear slaves
against the slave classes inside the FMUs (call by call, and stepped by the real master), its
step map against the linear co-simulation it is read from, and rho against the decay rate of a
co-simulation of the frozen-c loop with the built FMUs."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from bipcons import scenario
from bipcons import stability as S
from bipcons.fmus.runtime.maps import FollowerLayout, FollowerMap, PlantMap
from bipcons.fmus.runtime.slaves import Follower, Leader, Plant
from bipcons.orchestrator.execution import Connection, Execution
from bipcons.orchestrator.linear import ZeroSignals, linear_slaves
from bipcons.orchestrator.network import network
from bipcons.orchestrator.observers import Recorder
from bipcons.orchestrator.run import algorithm, link_effects


@pytest.fixture(scope="module")
def paper(paper_scenario):
    return paper_scenario


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


# --------------------------------------------------------------------------- FMU maps
@pytest.mark.parametrize("h", [1e-3, 4.7e-3])
@pytest.mark.parametrize("i", [0, 3])
def test_the_analysis_models_are_the_fmus_own_step_maps(paper, h, i):
    p = paper.params()
    a = paper.agents
    nb = [int(j) for j in paper.graph.in_neighbours(i)]
    lay = FollowerLayout(a.n, a.m, a.p, a.q, len(paper.leader.phi), len(nb), False)
    fm = FollowerMap(p, lay, a_nb=[paper.graph.adj[i, j] for j in nb], g=paper.graph.g[i],
                     d=paper.d[i])
    fm.set_step(h)
    T = fm.TR[0]                       # phi0 = 0: the observer rows do not depend on phi0
    Phi, Gu, Gy = S.observer_matrices(p, h)
    ob = lay.obs
    np.testing.assert_allclose(T[ob, ob], Phi, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(T[ob, lay.u], Gu, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(T[ob, lay.y], Gy, rtol=1e-12, atol=1e-12)
    # the control output u = u0(phi0) - c K1 phi at phi0 = 0, on (xh, zh) and the xh_nb
    c = 1.37
    Z = fm.outputs_at(np.zeros(len(paper.leader.phi)))
    U = Z[:a.m, :lay.nv] - c * Z[fm.k1, :lay.nv]
    Cu, Du = S.follower_output(p, c, [paper.graph.adj[i, j] for j in nb], paper.graph.g[i])
    np.testing.assert_allclose(U[:, ob], Cu, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(U[:, lay.xh_nb], Du, rtol=1e-12, atol=1e-12)
    pm = PlantMap.build(p, a.n, a.m, a.q, h)
    Ad, Bd = S.plant_matrices(p, h)
    np.testing.assert_allclose(pm.M[a.p:, :a.n], Ad, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pm.M[a.p:, a.n:a.n + a.m], Bd, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- the real slaves
class InProcess:
    """A bipcons slave class (the code inside the FMUs) behind the master's slave interface,
    called as :class:`~bipcons.orchestrator.slave.FMUSlave` calls the FMU, without building it."""

    def __init__(self, inst, extra=None):
        base = {"leader": Leader, "plant": Plant, "follower": Follower}[inst.spec.kind]
        cfg = inst.spec.config                          # what the built FMU's class holds
        self.cls = type(base.__name__, (base,), {"CONFIG": cfg})
        ft = tuple(base.feedthrough(cfg))
        is_ft = [v.split("[")[0] in ft for v in inst.outputs]
        self.name, self.inputs = inst.name, tuple(inst.inputs)
        self.outputs = tuple([v for v, f in zip(inst.outputs, is_ft) if f] +
                             [v for v, f in zip(inst.outputs, is_ft) if not f])
        self.n_feedthrough = sum(is_ft)
        self.params = dict(inst.parameters, **(extra or {}))

    def instantiate(self):
        self.s = self.cls(instance_name=self.name)
        vr = {v.name: k for k, v in self.s.vars.items()}
        for k, v in self.params.items():
            (self.s.set_string if isinstance(v, str) else self.s.set_real)([vr[k]], [v])
        self._vin = [vr[v] for v in self.inputs]
        self._vft = [vr[v] for v in self.outputs[:self.n_feedthrough]]
        self._vout = [vr[v] for v in self.outputs[self.n_feedthrough:]]

    def enter_initialization(self, t0):
        self.s.setup_experiment(t0)
        self.s.enter_initialization_mode()

    def exit_initialization(self):
        self.s.exit_initialization_mode()

    def bind(self, outputs, inputs):
        self.out, self.inp = outputs, inputs

    def set_inputs(self):
        self.s.set_real(self._vin, self.inp.tolist())
        return 0

    def get_feedthrough(self):
        self.out[:self.n_feedthrough] = self.s.get_real(self._vft)
        return 0

    def get_outputs(self):
        self.out[self.n_feedthrough:] = self.s.get_real(self._vout)
        return 0

    def do_step(self, t, h, _):
        self.s.do_step(t, h)
        return 0

    def log_tail(self):
        return ""

    def terminate(self):
        pass

    def free(self):
        pass


def _homogeneous(paper, c, *, seed=5):
    """The paper scenario with every exogenous signal zero (leader at rest, theta_0 = 0, no
    faults) and c frozen (tau2 = 0): the co-simulation is then the linear loop of SPEC 9 itself."""
    rng = np.random.default_rng(seed)
    data = paper.to_data()
    N = paper.n_followers
    data["leader"].update(x0=[0.0, 0.0], theta0=[[0.0], [0.0]])
    data["faults"] = []
    data["gains"].update(tau2=0.0, c0=list(c))
    data["initial"].update(xh=rng.standard_normal((N, 2)).tolist(),
                           zh=rng.standard_normal((N, 1)).tolist())
    return scenario.from_data(data, path="<homogeneous paper>")


def _master(net, comm, slaves, h, columns, K):
    """``K`` steps of the master as ``run`` assembles it; the recorded columns, every step."""
    rec = Recorder(columns, every=1, capacity=K + 1)
    ex = Execution(slaves, [Connection(a, b) for a, b in net.connections], h=h,
                   algorithm=algorithm(net, comm), manipulators=[ZeroSignals(net.signals)],
                   observers=[rec], links=link_effects(net, comm), periods=comm.periods)
    return ex, rec


def _state(ex, names):
    """The values the named states of a :class:`StepMap` hold in ``ex`` (read from the names)."""
    out = []
    fifo = {f"fifo:{t}": n for t, n in zip([e.target for e in ex.links.entries] if ex.links else [],
                                           range(len(ex.links.entries) if ex.links else 0))}
    for name in names:
        if name.startswith("bus:"):
            out.append(ex.bus[ex.index[name[4:]]])
        elif name.startswith("fifo:"):
            cell, a = name.rsplit("[", 1)
            n, a = fifo[cell], int(a[:-1])
            out.append(ex.links.buffer[n, (ex.k + a) % ex.links.entries[n].delay])
        else:
            slave, rest = name.split(":")
            mem, _, sub = rest.partition(".") if "." in rest else (rest.split("[")[0], "", rest)
            s = ex.by_name[slave]
            labels = (s.inputs if mem in ("vin", "win") else s.outputs if mem == "pub" else None)
            r = labels.index(sub) if labels else int(rest.split("[")[1][:-1]) - 1
            out.append(s.memory[mem][r])
    return np.array(out)


SETTINGS = [
    S.LoopSettings(),
    S.LoopSettings(feedthrough=False),
    S.LoopSettings(feedthrough=False, observer_u="recomputed"),
    S.LoopSettings(scheme="gauss-seidel"),
    S.LoopSettings(scheme="gauss-seidel", feedthrough=False),
    S.LoopSettings(delays={"follower2->follower1": 2, "follower1->plant1": 1,
                           "plant3->follower3": 3}),
    S.LoopSettings(scheme="gauss-seidel", delays={"follower3->follower4": 1}),
    S.LoopSettings(periods={"plant2": 2, "follower4": 3}),
    S.LoopSettings(weights={"follower2->follower1": -2.0, "follower1->follower4": 0.0}),
]
IDS = ["jacobi", "jacobi-noft", "jacobi-noft-recomputed", "gs", "gs-noft", "delays", "gs-delay",
       "multirate", "weights"]


@pytest.mark.parametrize("st", SETTINGS, ids=IDS)
def test_the_step_map_is_what_the_master_does_with_the_fmus(paper, st):
    """Three things that can each fail: (1) the real slave classes (the code inside the FMUs)
    stepped by the real master on the homogeneous paper loop give the trajectory of the linear
    slaves stepped by the same master, to rounding; (2) along the linear co-simulation, the
    states the step map names evolve by ``z_{n+1} = M z_n``, read back from those names; (3)
    so ``M`` is what the master does with the FMUs."""
    h, c, K = 3e-3, [1.3, 1.1, 1.5, 1.2], 48
    sc = _homogeneous(paper, c)
    net = network(sc)
    comm = st.communication(sc, h)
    cols = net.record["x"] + net.record["xh"]
    extra = {} if st.observer_u == "reported" else {"u_sampling": "recomputed"}
    real = [InProcess(i, extra if i.spec.kind == "follower" else None) for i in net.instances]
    ex, rec = _master(net, comm, real, h, cols, K)
    with ex:
        ex.run_until(K)
    want = rec.data[:rec.n]
    lin = linear_slaves(net, sc.params(), c=c, h=h, latch=st.observer_u == "reported")
    ex, rec = _master(net, comm, lin, h, cols, K)
    sm = S.step_map(sc, h, c, st)
    zs = []
    with ex:
        ex.initialize()
        for n in range(K // sm.steps):
            ex.run_until((n + 1) * sm.steps)
            zs.append(_state(ex, sm.names))
    got = rec.data[:rec.n]
    assert np.abs(want).max() > 0.1 and np.abs(want[-1]).max() > 1e-3   # not decayed away
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * np.abs(want).max())
    Z = np.array(zs[3:])
    pred = Z[:-1] @ sm.M.T
    np.testing.assert_allclose(Z[1:], pred, rtol=0, atol=1e-12 * np.abs(Z).max())


@pytest.mark.parametrize("latch", [True, False])
def test_the_linear_follower_latches_u_as_the_fmu_does(paper, latch):
    """The follower class inside the FMU and the linear follower, driven by the same random
    sequence of FMI calls (sets, reads of u and of the other outputs, steps, in any order),
    return the same values at every read."""
    sc = _homogeneous(paper, [1.3, 1.1, 1.5, 1.2])
    inst = network(sc).instances[-2]            # follower4: two neighbour slots
    assert inst.name == "follower4"
    real = InProcess(inst, {} if latch else {"u_sampling": "recomputed"})
    lin = linear_slaves(SimpleNamespace(instances=[inst]), sc.params(), c=[1.2], h=2e-3,
                        latch=latch)[0]
    n_in, n_out = len(inst.inputs), len(inst.outputs)
    views = []
    for s in (real, lin):
        s.instantiate()
        s.enter_initialization(0.0)
        views.append((np.zeros(n_out), np.zeros(n_in)))
        s.bind(*views[-1])
    rng = np.random.default_rng(11)
    x0 = np.array([v.startswith("x0") for v in inst.inputs])
    for s in (real, lin):
        s.set_inputs()                                   # the initial exchange (inputs 0)
        s.get_feedthrough()
        s.get_outputs()
        s.exit_initialization()
    ops = rng.choice(["set", "get_u", "get_rest", "step"], size=400, p=[0.3, 0.25, 0.15, 0.3])
    t = 0.0
    for op in ops:
        if op == "set":
            v = rng.standard_normal(n_in)
            v[x0] = 0.0                                  # the leader is at rest
            for s, (_, inp) in zip((real, lin), views):
                inp[:] = v
                s.set_inputs()
        elif op == "step":
            for s in (real, lin):
                s.do_step(t, 2e-3, 1)
            t += 2e-3
        else:
            for s in (real, lin):
                (s.get_feedthrough if op == "get_u" else s.get_outputs)()
            a, b = views[0][0], views[1][0]
            part = slice(0, 1) if op == "get_u" else slice(1, 5)   # u; xh, fh
            np.testing.assert_allclose(b[part], a[part], rtol=1e-11, atol=1e-11)


def test_what_the_master_does_moves_the_critical_gain(paper):
    base = S.critical_gain(paper, 4e-3)
    assert 1.3 < base < 1.5
    # the critical mode is a period-2 oscillation (eigenvalue -1) of u and the fault estimate
    ev = np.linalg.eigvals(S.step_map(paper, 4e-3, base * 1.01).M)
    assert abs(ev[np.argmax(abs(ev))] + 1) < 0.05
    # plain Jacobi with an observer that recomputes u from the new inputs: a lower limit
    rec = S.LoopSettings(feedthrough=False, observer_u="recomputed")
    assert S.critical_gain(paper, 4e-3, settings=rec) < 0.85 * base
    # Gauss-Seidel (fresh neighbour estimates) tolerates more than twice the gain
    assert S.critical_gain(paper, 4e-3, settings=S.LoopSettings(scheme="gauss-seidel")) > 2 * base
    late = S.LoopSettings(delays={"follower1->plant1": 1, "follower2->plant2": 1,
                                  "follower3->plant3": 1, "follower4->plant4": 1})
    assert S.critical_gain(paper, 4e-3, settings=late) < base


# --------------------------------------------------------------------------- the real FMUs
def _frozen(paper, c, x):
    N = paper.n_followers
    return paper.replace(gains=dataclasses.replace(paper.gains, tau2=0.0),
                         initial=dataclasses.replace(paper.initial, c=np.full(N, c),
                                                     x=np.asarray(x, dtype=float)))


@pytest.mark.parametrize("h, c", [(2e-3, 1.0), (5e-3, 1.222)])
def test_rho_is_the_decay_rate_of_the_frozen_loop_cosimulated(paper, fmu_dir, h, c):
    """Two co-simulations (real FMUs, tau2 = 0) that differ only in the plants' initial states:
    their difference evolves by the homogeneous step map alone (the leader observer, theta_hat
    and the faults are the same in both), so its growth per step is rho(h, c)."""
    from bipcons import orchestrator
    rho = S.spectral_radius(paper, h, c)
    x = np.asarray(paper.initial.x)
    K = 600
    runs = [orchestrator.run(_frozen(paper, c, x + dx), t_end=K * h, h=h, output_interval=h,
                             fmu_dir=fmu_dir)
            for dx in (0.0, np.array([[0.3, -0.2], [0.1, 0.4], [-0.2, 0.1], [0.25, 0.05]]))]
    diff = np.concatenate([(runs[1].x - runs[0].x).reshape(K + 1, -1),
                           (runs[1].xh - runs[0].xh).reshape(K + 1, -1)], axis=1)
    norm = np.linalg.norm(diff, axis=1)
    a, b = K // 2, K           # after the fast modes have gone
    measured = (norm[b] / norm[a]) ** (1.0 / (b - a))
    assert measured == pytest.approx(rho, abs=2e-3 * abs(1 - rho) + 2e-4)


def test_analyse_writes_the_chart_and_the_json(paper, tmp_path):
    res = S.analyse(paper, h=[1e-3, 4e-3, 5e-3], c=[0.8, 1.0, 1.3, 1.6, 4.0, 8.0])
    path = res.write(tmp_path)
    data = json.loads(path.read_text())
    assert data["h"] == [1e-3, 4e-3, 5e-3] and len(data["rho"]) == 3 and len(data["rho"][0]) == 6
    assert data["c_star"][0] == pytest.approx(S.critical_gain(paper, 1e-3), rel=1e-3)
    assert 1.3 < data["c_star"][1] < 1.6 and 1.0 < data["c_star"][2] < 1.3
    assert data["h_star"][0] is None and data["h_star"][-1] is not None
    assert (tmp_path / "stability_chart.png").stat().st_size > 10_000
