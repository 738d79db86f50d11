"""The sampled-data analysis: its FMU models against the FMUs' own step maps, its step map
against the real master stepping linear mock slaves, and rho against the decay rate of a
co-simulation of the frozen-c loop with the real FMUs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from bipcons import stability as S
from bipcons.fmus.runtime.maps import FollowerLayout, FollowerMap, PlantMap
from bipcons.orchestrator.algorithm import GaussSeidel, Jacobi
from bipcons.orchestrator.execution import Connection, Execution
from bipcons.orchestrator.manipulators import LinkEffects, LinkEntry
from bipcons.orchestrator.network import event_gains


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


# --------------------------------------------------------------------------- the master, mirrored
class _Linear:
    """A linear mock slave (the analysis' FMU models) with the master's slave interface."""

    def __init__(self, name, inputs, outputs, n_ft, state):
        self.name, self.inputs, self.outputs, self.n_feedthrough = name, inputs, outputs, n_ft
        self.s = np.array(state, dtype=float)
        self.v = np.zeros(len(inputs))

    def instantiate(self):
        pass

    def enter_initialization(self, t0):
        pass

    def exit_initialization(self):
        pass

    def bind(self, outputs, inputs):
        self.out, self.inp = outputs, inputs

    def set_inputs(self):
        self.v = self.inp.copy()
        return 0

    def log_tail(self):
        return ""

    def terminate(self):
        pass

    def free(self):
        pass


class LinFollower(_Linear):
    def __init__(self, name, p, c, a_nb, g, k, state, observer_u):
        n, m, pp = p.A.shape[0], p.B.shape[1], p.C.shape[0]
        inputs = tuple(f"y[{e + 1}]" for e in range(pp)) + tuple(
            f"xh_nb{s + 1}[{e + 1}]" for s in range(k) for e in range(n))
        outputs = tuple(f"u[{e + 1}]" for e in range(m)) + tuple(f"xh[{e + 1}]" for e in range(n))
        super().__init__(name, inputs, outputs, m, state)
        self.p, self.n, self.m, self.pp, self.mode = p, n, m, pp, observer_u
        self.Cu, self.Du = S.follower_output(p, c, a_nb, g)
        self.u = np.zeros(m)

    def _u(self):
        return self.Cu @ self.s + self.Du @ self.v[self.pp:]

    def get_feedthrough(self):
        self.u = self._u()
        self.out[:self.m] = self.u
        return 0

    def get_outputs(self):
        self.out[self.m:] = self.s[:self.n]
        return 0

    def do_step(self, t, h, _):
        Phi, Gu, Gy = S.observer_matrices(self.p, h)
        u = self.u if self.mode == "reported" else self._u()
        self.s = Phi @ self.s + Gu @ u + Gy @ self.v[:self.pp]
        return 0


class LinPlant(_Linear):
    def __init__(self, name, p, state):
        m, pp = p.B.shape[1], p.C.shape[0]
        super().__init__(name, tuple(f"u[{e + 1}]" for e in range(m)),
                         tuple(f"y[{e + 1}]" for e in range(pp)), 0, state)
        self.p = p

    def get_feedthrough(self):
        return 0

    def get_outputs(self):
        self.out[:] = self.p.C @ self.s
        return 0

    def do_step(self, t, h, _):
        Ad, Bd = S.plant_matrices(self.p, h)
        self.s = Ad @ self.s + Bd @ self.v
        return 0


def _mirror(paper, h, c, st: S.LoopSettings, *, steps=12, seed=3):
    """Run the real master on linear mocks; return its FMU states and the step map's."""
    p = paper.params()
    g = paper.graph
    N, n, q = g.n_followers, paper.agents.n, paper.agents.q
    rng = np.random.default_rng(seed)
    slaves, conns, entries = [], [], []
    for i in range(N):
        nb = [int(j) for j in g.in_neighbours(i)]
        fo, pl = f"follower{i + 1}", f"plant{i + 1}"
        slaves.append(LinFollower(fo, p, c, [g.adj[i, j] for j in nb], g.g[i], len(nb),
                                  rng.standard_normal(n + q), st.observer_u))
        slaves.append(LinPlant(pl, p, rng.standard_normal(n)))
        for e in range(paper.agents.p):
            conns.append(Connection(f"{pl}.y[{e + 1}]", f"{fo}.y[{e + 1}]"))
        conns.append(Connection(f"{fo}.u[1]", f"{pl}.u[1]"))
        for s_, j in enumerate(nb):
            for e in range(n):
                conns.append(Connection(f"follower{j + 1}.xh[{e + 1}]", f"{fo}.xh_nb{s_ + 1}[{e + 1}]"))
    for cn in conns:
        a, b = cn.source.split(".")[0], cn.target.split(".")[0]
        link = f"{a}->{b}"
        evs = ()
        if link in st.weights:
            i, j = int(b[len("follower"):]) - 1, int(a[len("follower"):]) - 1
            gg, bb = event_gains(g.adj[i, j], st.weights[link], "xh")
            evs = ((0.0, gg, bb),)
        e = cn.target.split("[")[1]
        own = f"{b}.xh[{e}" if evs else None
        entries.append(LinkEntry(cn.target, link, delay=st.delays.get(link, 0), own=own,
                                 events=evs))
    algo = (Jacobi(feedthrough=st.feedthrough) if st.scheme == "jacobi" else
            GaussSeidel([x for i in range(N) for x in (f"follower{i + 1}", f"plant{i + 1}")],
                        feedthrough=st.feedthrough))
    links = LinkEffects(entries)
    ex = Execution(slaves, conns, step=h, algorithm=algo, links=links if links else None,
                   periods=st.periods)
    sm = S.step_map(paper, h, c, st)
    lay = sm.layout
    with ex:
        ex.initialize()
        z = np.zeros(len(sm.names))
        for sl in slaves:
            d = lay["slaves"][sl.name]
            z[d["state"]] = sl.s
            z[d["held"]] = sl.v
            if sl.name.startswith("follower"):
                z[d["u"]] = ex.bus[[ex.index[f"{sl.name}.u[{e + 1}]"] for e in range(len(d["u"]))]]
                z[d["xh"]] = ex.bus[[ex.index[f"{sl.name}.xh[{e + 1}]"] for e in range(n)]]
            else:
                z[d["y"]] = ex.bus[[ex.index[f"{sl.name}.y[{e + 1}]"] for e in range(len(d["y"]))]]
        pos = {f"{s.name}.{v}": ex.in_slices[s.name].start + k for s in slaves
               for k, v in enumerate(s.inputs)}
        for j, tname in enumerate(lay["targets"]):
            z[lay["inbus"][j]] = ex.inbus[pos[tname]]
            if j in lay["registers"]:
                z[lay["registers"][j]] = ex.inbus[pos[tname]]
        ex.run_until(steps * sm.steps)
        got = np.concatenate([sl.s for sl in slaves])
    zK = np.linalg.matrix_power(sm.M, steps) @ z
    want = np.concatenate([zK[lay["slaves"][sl.name]["state"]] for sl in slaves])
    return got, want


@pytest.mark.parametrize("st", [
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
], ids=["jacobi", "jacobi-noft", "jacobi-noft-recomputed", "gs", "gs-noft", "delays",
        "gs-delay", "multirate", "weights"])
def test_the_step_map_is_what_the_master_does(paper, st):
    got, want = _mirror(paper, 3e-3, 1.3, st)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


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
    runs = [orchestrator.run(_frozen(paper, c, x + dx), t_end=K * h, step=h, output_interval=h,
                             fmu_dir=fmu_dir, progress=False)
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
