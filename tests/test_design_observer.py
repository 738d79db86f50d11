"""The observer gain chosen for a step (bipcons.lmi.step_observer): its error model against the
RK4 reference, its search against its constraint, and the committed 8 ms design re-checked."""

from __future__ import annotations

import numpy as np
import pytest

import bipcons
from bipcons import certificate as CE
from bipcons import stability as S
from bipcons.lmi import step_observer as SO

# the 1 ms paper co-simulation over 100 s (README): fault MAE per follower
MAE_1MS = np.array([0.01377, 0.01596, 0.00306, 0.01058])


def _faults(s, dt=SO.DT):
    return SO.sample_faults(s.faults, s.t_end, q=s.agents.E.shape[1], dt=dt)


def test_error_response_is_the_reference_s_fault_error(paper_scenario, paper_reference):
    """e_f does not depend on u (SPEC 3): the linear response to the fault profiles and the
    initial errors is the fault-estimate error of the whole closed loop (RK4, dt = 1 ms)."""
    s, a, g = paper_scenario, paper_scenario.agents, paper_scenario.gains
    f = _faults(s)
    ef, ex = SO.fault_error_response(a.A, a.C, a.E, g.Lbar, g.iota, f,
                                     s.initial.x - s.initial.xh)
    ref = paper_reference
    assert ef.shape[1] == len(ref.t) and np.allclose(ref.t, np.arange(len(ref.t)) * SO.DT)
    scale = float(np.abs(ref.e_f).max())
    assert np.abs(np.moveaxis(ef, 0, 1) - ref.e_f).max() <= 1e-6 * scale
    assert np.abs(np.moveaxis(ex, 0, 1) - ref.e_x).max() <= 1e-6 * float(np.abs(ref.e_x).max())
    mae = SO.fault_mae(ef, f)
    np.testing.assert_allclose(mae, ref.metrics()["mae_f"], rtol=1e-4)


def test_search_respects_its_constraint_and_falls_back(paper_scenario):
    """A toy constraint (the norm of Lbar bounded): the search improves the objective inside
    it and never returns a gain outside; an impossible constraint returns the scenario's gain."""
    s, a, g = paper_scenario, paper_scenario.agents, paper_scenario.gains
    f = _faults(s, dt=0.05)
    ex0 = s.initial.x - s.initial.xh
    bound = 1.2 * np.linalg.norm(g.Lbar)

    def box(L, scale):
        return float(np.linalg.norm(L)) / bound * scale / 1.1

    d = SO.design_step_observer(a.A, a.C, a.E, g.Lbar, g.iota, f, ex0, h=1e-3, outside=box,
                                max_evaluations=120, dt=0.05)
    assert d.changed and d.ratio < 1.0 and max(d.outside) < 1.0
    ef, _ = SO.fault_error_response(a.A, a.C, a.E, d.Lbar, g.iota, f, ex0, dt=0.05)
    np.testing.assert_allclose(SO.fault_mae(ef, f), d.mae)
    assert d.ratio == pytest.approx(float(np.max(d.mae / d.mae0)))
    never = SO.design_step_observer(a.A, a.C, a.E, g.Lbar, g.iota, f, ex0, h=1e-3,
                                    outside=lambda L, sc: 2.0, max_evaluations=40, dt=0.05)
    assert not never.changed and np.array_equal(never.Lbar, g.Lbar)


def test_committed_8ms_design_is_certified_and_runs(root, paper_scenario, tmp_path):
    """scenarios/paper_h8ms.toml (written by `bipcons design --h 0.008 --write`): its Lbar is
    inside the cap's region at c(0) and predicts a smaller fault MAE than the paper's; its box
    [c(0), c_max] is certified at 8 ms (the numpy re-checks included); 20 s of co-simulation
    stay in the box and settle. The 100 s runs: the slow tests of test_design_step.py."""
    s = bipcons.load(root / "scenarios" / "paper_h8ms.toml")
    a, g = s.agents, s.gains
    assert s.communication.h == 8e-3 and "gains.Lbar" in s.unspecified
    assert not np.allclose(g.Lbar, paper_scenario.gains.Lbar)
    f = _faults(s)
    ex0 = s.initial.x - s.initial.xh
    ef, _ = SO.fault_error_response(a.A, a.C, a.E, g.Lbar, g.iota, f, ex0)
    ef0, _ = SO.fault_error_response(a.A, a.C, a.E, paper_scenario.gains.Lbar, g.iota, f, ex0)
    assert np.all(SO.fault_mae(ef, f) < 0.7 * SO.fault_mae(ef0, f))
    step = S.gain_stepper(s, 8e-3)
    # the paper's Lbar: the loop at c = 1.1 leaves the unit disk at 8 ms; this one stays inside
    assert S.spectral_radius(paper_scenario, 8e-3, np.full(4, 1.1)) > 1.0
    cert = CE.certify_box(step, s.initial.c, np.full(4, g.c_max), h=8e-3)
    assert cert.certified and cert.margin < 0, cert.reason
    r = bipcons.cosimulate(s, t_end=20.0, fmu_dir=tmp_path / "fmus")
    assert r.status == "complete" and r.c.max() <= g.c_max
    assert r.metrics()["t_settle_0.05"] <= 10.0
