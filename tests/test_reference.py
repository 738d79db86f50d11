"""The reference simulator against SPEC section 7 (an independent implementation's numbers)."""

import dataclasses
import pickle

import numpy as np
import pytest

from bipcons import metrics
from bipcons.errors import DivergenceError, SimulationError
from bipcons.reference import simulate


def test_paper_metrics_match_spec_table(paper_reference):
    m = metrics.compute(paper_reference)
    # SPEC 7: "a correct implementation reproduces them to about 2 significant digits";
    # settling times are sampled every 10 ms, so they agree to the sample.
    assert m["t_settle_0.05"] == pytest.approx(3.69, abs=0.011)
    assert m["t_settle_0.01"] == pytest.approx(6.42, abs=0.011)
    assert m["delta_max_last20s"] == pytest.approx(0.0042, rel=0.02)
    assert m["mae_f"][1] == pytest.approx(0.0159, rel=0.01)   # f2 from t = 10
    assert m["mae_f"][2] == pytest.approx(0.0029, rel=0.02)   # f3 from t = 15
    assert m["fault_onset"][1:3] == [10.0, 15.0]
    for th in m["theta_hat_final"]:
        assert th == pytest.approx([0.720, 0.015], abs=1e-3)
    assert m["c_final"] == pytest.approx([1.023, 1.010, 1.045, 1.093], abs=1e-3)
    assert m["x0_final"] == pytest.approx([-0.3085, 0.2165], abs=1e-4)
    assert m["diverged"] is False and m["t_end"] == 100.0


def test_bipartite_consensus_signs(paper_reference):
    r = paper_reference
    # x_i(100) ~ d_i x_0(100): V_p = {1, 2} follow x_0, V_q = {3, 4} follow -x_0
    np.testing.assert_allclose(r.x[-1], r.d[:, None] * r.x0[-1][None, :], atol=5e-3)
    assert list(r.d) == [1, 1, -1, -1]


def test_leader_is_exact(paper_reference):
    """x_0' = A x_0 + B 0.7 sin t has a closed form; RK4 at 1 ms is good to ~1e-10."""
    r = paper_reference
    A, b = np.array([[-1.0, 2.0], [-2.0, -1.0]]), np.array([0.7, 0.7])
    # particular solution a sin t + c cos t: A a + c = 0 ... solve (A^2 + I) v = ... directly
    # x_p = Re(v e^{jt}) with (jI - A) v = b / j  (sin t = Im e^{jt}) -> use complex form
    v = np.linalg.solve(1j * np.eye(2) - A, b)
    xp = lambda t: np.imag(np.exp(1j * t)[:, None] * v[None, :])  # noqa: E731
    x00 = np.array([1.0, -1.0]) - xp(np.array([0.0]))[0]
    w, V = np.linalg.eig(A)
    hom = np.real(V @ (np.exp(np.outer(r.t, w)) * np.linalg.solve(V, x00)).T).T
    np.testing.assert_allclose(r.x0, hom + xp(r.t), atol=1e-9)


def test_dt_limit_is_enforced(paper_scenario):
    with pytest.raises(SimulationError, match=r"reference dt = 0.005 is too large: fixed-step RK4 "
                       r"needs dt <= 0.002 \(the consensus loop is about 475 rad/s\)"):
        simulate(paper_scenario, dt=5e-3, t_end=1.0)
    with pytest.raises(SimulationError, match="is not a positive integer multiple of dt"):
        simulate(paper_scenario, t_end=1.0005)


def test_printed_sign_diverges_and_keeps_partial_results(paper_scenario):
    s = paper_scenario.replace(gains=dataclasses.replace(paper_scenario.gains, observer_sign="paper"))
    with pytest.raises(DivergenceError, match=r"^t = 49\.\d+ s: the reference diverged: "
                       r"(leader|plant\d|follower\d)\.\w+(\[[\d,]+\])? = \S+ (exceeds the divergence "
                       r"bound 1e\+06|is not finite); results up to t = 49\.\d+ s kept$") as err:
        simulate(s)
    part = err.value.result
    assert part.status == "diverged" and 49.0 < part.t[-1] < 50.0
    assert np.all(np.isfinite(part.x)) and np.all(np.isfinite(part.c))
    m = metrics.compute(part)
    assert m["diverged"] is True and m["t_end"] == part.t[-1]


def test_distributed_observer_reaches_consensus(paper_scenario):
    s = paper_scenario.replace(
        gains=dataclasses.replace(paper_scenario.gains, leader_observer="distributed"))
    m = metrics.compute(simulate(s, t_end=60.0))
    assert m["t_settle_0.05"] is not None and m["t_settle_0.05"] < 10.0
    assert m["delta_max_last20s"] < 0.05


def test_result_pickles_and_round_trips(paper_scenario, tmp_path):
    r = simulate(paper_scenario, t_end=2.0)
    r2 = pickle.loads(pickle.dumps(r))
    np.testing.assert_array_equal(r2.x, r.x)
    for fmt in ("parquet", "csv"):
        path = r.write(tmp_path / fmt, fmt=fmt)
        back = type(r).read(path)
        for name in ("t", "x0", "x", "xh", "fh", "f", "xh0", "theta_hat", "c", "u"):
            np.testing.assert_allclose(getattr(back, name), getattr(r, name), rtol=1e-15)
        assert back.meta["engine"] == "reference" and back.status == "complete"
