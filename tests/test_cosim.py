"""The paper scenario as a real co-simulation: agreement with the monolithic reference,
convergence as h -> 0, failures with partial results, the written results."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import bipcons
from bipcons import metrics, orchestrator, scenario
from bipcons.errors import DivergenceError, Interrupted, ScenarioError, SimulationError
from bipcons.results import SimResult

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


@pytest.fixture(scope="module")
def paper():
    return scenario.load(PAPER)


@pytest.fixture(scope="module")
def pair(paper, fmu_dir):
    """Reference and co-simulation (h = 1 ms, Jacobi) over 30 s: the window of the
    last-20 s metrics then starts after the initial transient."""
    ref = bipcons.simulate(paper, t_end=30.0)
    co = bipcons.cosimulate(paper, t_end=30.0, fmu_dir=fmu_dir)
    return ref, co


def test_agrees_with_the_reference_at_h_1ms(pair):
    ref, co = pair
    mr, mc = metrics.compute(ref), metrics.compute(co)
    assert co.status == "complete" and not mc["diverged"]
    for key in ("t_settle_0.05", "t_settle_0.01"):
        assert mc[key] is not None and abs(mc[key] - mr[key]) <= 0.3, key
    assert mc["delta_max_last20s"] == pytest.approx(mr["delta_max_last20s"], rel=0.2)
    for i in (1, 2):   # f2 from t = 10 s, f3 from t = 15 s (SPEC 7's MAE columns)
        assert mc["mae_f"][i] == pytest.approx(mr["mae_f"][i], rel=0.2)
    np.testing.assert_allclose(co.x0, ref.x0, atol=1e-7)      # the leader is exact (FOH)
    np.testing.assert_allclose(co.theta_hat[-1], ref.theta_hat[-1], atol=1e-2)
    np.testing.assert_allclose(co.c[-1], ref.c[-1], rtol=1e-2)


def test_result_shape_and_meta(pair, paper):
    _, co = pair
    K, N = 3001, paper.n_followers
    assert co.t.shape == (K,) and co.t[-1] == pytest.approx(30.0)
    assert co.x.shape == (K, N, 2) and co.theta_hat.shape == (K, N, 2, 1) and co.c.shape == (K, N)
    np.testing.assert_allclose(co.t, np.arange(K) * 0.01)
    assert co.meta["engine"] == "cosim" and co.meta["scheme"] == "jacobi"
    assert co.meta["h"] == 1e-3 and co.meta["fmus"]["follower4"].startswith(
        "bipcons_follower_n2m1p2q1r2_k2_central_")
    np.testing.assert_allclose(co.f[:, 0, 0], np.sin(0.2 * co.t), atol=1e-12)   # f(t_k) at t_k
    json.dumps(co.full_meta())


def test_converges_to_the_reference_as_h_shrinks(paper, fmu_dir):
    ref = bipcons.simulate(paper, t_end=2.0, dt=2.5e-4, output_interval=0.01)
    errs = []
    for h in (2e-3, 1e-3, 5e-4):
        co = bipcons.cosimulate(paper, t_end=2.0, h=h, fmu_dir=fmu_dir)
        errs.append(max(np.abs(co.x - ref.x).max(), np.abs(co.xh - ref.xh).max()))
    assert errs[0] > errs[1] > errs[2]
    assert errs[0] / errs[1] > 1.6 and errs[1] / errs[2] > 1.6     # first order in h


def test_gauss_seidel_runs_and_stays_close(paper, fmu_dir):
    ref = bipcons.simulate(paper, t_end=5.0)
    co = bipcons.cosimulate(paper, t_end=5.0, scheme="gauss-seidel", fmu_dir=fmu_dir)
    assert co.meta["scheme"] == "gauss-seidel"
    assert co.meta["order"][:3] == ["leader", "follower1", "plant1"]
    assert np.abs(co.x - ref.x).max() < 0.1
    assert metrics.compute(co)["t_settle_0.05"] == pytest.approx(
        metrics.compute(ref)["t_settle_0.05"], abs=0.3)


def test_distributed_leader_observer(fmu_dir):
    sc = scenario.load(ROOT / "scenarios" / "paper_distributed.toml")
    ref = bipcons.simulate(sc, t_end=5.0)
    co = bipcons.cosimulate(sc, t_end=5.0, fmu_dir=fmu_dir)
    assert co.meta["leader_observer"] == "distributed"
    assert np.abs(co.x - ref.x).max() < 0.1
    # the neighbours' xh0 are held over a step: an O(h) error, amplified around the cycle
    assert np.abs(co.xh0 - ref.xh0).max() < 0.05


def test_a_large_step_diverges_with_a_clear_message_and_partial_results(paper, fmu_dir,
                                                                        tmp_path):
    with pytest.raises(DivergenceError) as e:
        bipcons.cosimulate(paper, t_end=5.0, h=5e-3, fmu_dir=fmu_dir)
    msg = str(e.value)
    assert msg.startswith("t = ") and "exceeds the divergence bound 1e+06" in msg
    assert any(f"{kind}{i}." in msg for kind in ("plant", "follower") for i in range(1, 5))
    part = e.value.result
    assert isinstance(part, SimResult) and part.status == "diverged" and part.message == msg
    assert 0 < len(part.t) < 501 and np.all(np.isfinite(part.x))
    assert metrics.compute(part)["diverged"] is True
    part.write(tmp_path)
    assert (tmp_path / "timeseries.parquet").is_file()
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["status"] == "diverged"


def test_an_invalid_scenario_is_refused_when_built(paper):
    with pytest.raises(bipcons.ScenarioError, match=r"gains.observer_sign: expected \"stable\" "
                                                    r"or \"paper\", got string \"bogus\""):
        paper.replace(gains=dataclasses.replace(paper.gains, observer_sign="bogus"))


def test_an_fmu_error_stops_the_run_naming_the_fmu(paper, fmu_dir, monkeypatch):
    import importlib
    run_module = importlib.import_module("bipcons.orchestrator.run")
    real = run_module.network

    def bad_network(sc):  # a parameter the FMU refuses (the scenario itself is valid)
        net = real(sc)
        net.instances[1].parameters["observer_sign"] = "bogus"
        return net
    monkeypatch.setattr(run_module, "network", bad_network)
    with pytest.raises(SimulationError, match=r"t = 0.000 s: follower1 \(fmi2GetReal\) returned "
                                              r"fmi2Fatal: .*observer_sign must be 'stable' or 'paper'") as e:
        bipcons.cosimulate(paper, t_end=1.0, fmu_dir=fmu_dir)
    assert e.value.instance == "follower1" and e.value.time == 0.0


def test_ctrl_c_keeps_the_results(paper, fmu_dir, tmp_path, monkeypatch):
    from bipcons.orchestrator import manipulators
    real = manipulators.ProfileSignals.apply

    def apply(self, k, t):
        if k == 300:
            raise KeyboardInterrupt
        real(self, k, t)
    monkeypatch.setattr(manipulators.ProfileSignals, "apply", apply)
    with pytest.raises(Interrupted) as e:
        bipcons.cosimulate(paper, t_end=2.0, fmu_dir=fmu_dir)
    part = e.value.result
    assert part.status == "interrupted" and part.message == "interrupted at t = 0.300 s"
    assert e.value.time == pytest.approx(0.3)
    part.write(tmp_path)
    assert part.meta["t_reached"] == pytest.approx(0.3)
    assert len(part.t) == 30 and part.t[-1] == pytest.approx(0.29)   # samples before the stop
    assert SimResult.read(tmp_path / "timeseries.parquet").t[-1] == pytest.approx(0.29)


def test_results_round_trip_as_csv(paper, fmu_dir, tmp_path):
    co = bipcons.cosimulate(paper, t_end=0.5, fmu_dir=fmu_dir)
    co.write(tmp_path, fmt="csv")
    back = SimResult.read(tmp_path / "timeseries.csv")
    np.testing.assert_allclose(back.x, co.x)
    np.testing.assert_allclose(back.theta_hat, co.theta_hat)
    assert json.loads((tmp_path / "meta.json").read_text())["engine"] == "cosim"


def test_settings_are_checked(paper, fmu_dir):
    with pytest.raises(ScenarioError, match="communication.periods.plant9: not an instance"):
        bipcons.cosimulate(paper, t_end=1.0, periods={"plant9": 2}, fmu_dir=fmu_dir)
    with pytest.raises(ScenarioError, match="communication.links.follower1->follower2: no link "
                                            "'follower1->follower2' in this scenario"):
        bipcons.cosimulate(paper, t_end=1.0, links={"follower1->follower2": {"delay": 1}},
                           fmu_dir=fmu_dir)
    with pytest.raises(ScenarioError, match='communication.scheme: expected "jacobi" or '
                                            '"gauss-seidel", got string "rk4"'):
        bipcons.cosimulate(paper, t_end=1.0, scheme="rk4", fmu_dir=fmu_dir)


def test_build_fmus_names_every_instance(paper, tmp_path):
    paths = orchestrator.build_fmus(paper, tmp_path)
    assert sorted(paths) == sorted(["leader"] + [f"{k}{i}" for k in ("plant", "follower")
                                                 for i in range(1, 5)])
    assert all(p.is_file() and p.parent == tmp_path for p in paths.values())
    assert len(set(paths.values())) == 4      # leader, plant, follower k=1, follower k=2


@pytest.mark.slow
def test_full_paper_horizon_agrees(paper, fmu_dir):
    ref = bipcons.simulate(paper)
    co = bipcons.cosimulate(paper, fmu_dir=fmu_dir)
    mr, mc = metrics.compute(ref), metrics.compute(co)
    for key in ("t_settle_0.05", "t_settle_0.01"):
        assert abs(mc[key] - mr[key]) <= 0.3
    assert mc["delta_max_last20s"] == pytest.approx(mr["delta_max_last20s"], rel=0.2)
    for i in (1, 2):
        assert mc["mae_f"][i] == pytest.approx(mr["mae_f"][i], rel=0.2)
    assert not mc["diverged"]


@pytest.mark.parametrize("w, tol_x, tol_c", [(-2.0, 0.0, 0.0), (3.0, 2e-4, 2e-3),
                                           (0.0, 2e-4, 2e-3)])
def test_a_weight_event_at_t0_equals_the_changed_graph(paper, fmu_dir, w, tol_x, tol_c):
    """An event that sets a_12 = w at t = 0 (applied in the connection) against a scenario
    whose adjacency says w (same varrho and partition). A sign flip is exact; a new magnitude
    is exact in u at every communication point, and only the adaptive gain's quadrature inside
    a step sees the receiver's own correction term held from t_k (O(h): at h = 1 ms
    |dc| ~ 1e-3, |dx| ~ 7e-5 over the first 0.3 s)."""
    from bipcons.graph import SignedDigraph
    adj = np.array(paper.graph.adj)
    adj[0, 1] = w
    with scenario.unchecked():  # a flipped sign need not leave the graph balanced
        changed = paper.replace(graph=SignedDigraph(adj, paper.graph.g))
    ev = [{"t": 0.0, "link": "follower2->follower1", "weight": w}]
    a = bipcons.cosimulate(paper, t_end=0.3, events=ev, fmu_dir=fmu_dir)
    b = bipcons.cosimulate(changed, t_end=0.3, fmu_dir=fmu_dir)
    assert a.meta["events"] == [{"t": 0.0, "link": "follower2->follower1", "weight": w,
                                 "from_t": 0.0}]
    assert np.abs(a.x - b.x).max() <= tol_x and np.abs(a.c - b.c).max() <= tol_c
    plain = bipcons.cosimulate(paper, t_end=0.3, fmu_dir=fmu_dir)
    assert np.abs(plain.x - a.x).max() > 10 * tol_x + 1e-3   # the event did change the run


def test_link_effects_are_recorded_and_reproducible(paper, fmu_dir):
    kw = dict(t_end=0.2, loss=0.2, seed=5, links={"follower1->plant1": {"delay": 2}},
              periods={"plant2": 2}, fmu_dir=fmu_dir)
    a = bipcons.cosimulate(paper, **kw)
    b = bipcons.cosimulate(paper, **kw)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.meta["links"]["follower1->plant1"] == {"delay": 2, "loss": 0.0}
    assert a.meta["links"]["follower2->follower1"] == {"delay": 0, "loss": 0.2}
    assert a.meta["periods"] == {"plant2": 2} and a.meta["loss_seed"] == 5
    assert 0 < a.meta["samples_lost"]
    c = bipcons.cosimulate(paper, **dict(kw, seed=6))
    assert not np.array_equal(a.x, c.x)


@pytest.mark.parametrize("interval, every", [(1e-320, 1), (1e308, 200)])
def test_any_output_interval_is_rounded_to_the_grid(paper, fmu_dir, interval, every):
    """An output interval below h records every step; one beyond the horizon records t0 and
    t_end only (the rule is stated in meta.json)."""
    co = bipcons.cosimulate(paper, t_end=0.2, output_interval=interval, fmu_dir=fmu_dir)
    assert co.meta["record_every"] == every
    assert co.t[0] == 0.0 and co.t[-1] == pytest.approx(0.2)
    assert len(co.t) == 200 // every + 1
