"""The Python front door: load, Scenario validated when built, design, simulate/cosimulate
with the same keywords, SimResult's methods, errors with declared fields."""

from __future__ import annotations

import dataclasses
import inspect
import pickle
from pathlib import Path

import numpy as np
import pytest

import bipcons

PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def paper():
    return bipcons.load(PAPER)


def test_both_engines_take_the_same_keywords():
    """... and one name per quantity: h is the communication step, dt the RK4 step."""
    common = {"t_end", "output_interval", "progress"}
    for f, own in ((bipcons.simulate, "dt"), (bipcons.cosimulate, "h")):
        params = inspect.signature(f).parameters
        assert common | {own} <= set(params) and "step" not in params
        assert all(params[k].kind is inspect.Parameter.KEYWORD_ONLY for k in common | {own})
    assert "h" in inspect.signature(bipcons.design).parameters


def test_an_old_keyword_is_accepted_with_a_deprecation_warning(paper):
    from bipcons.scenario import Communication
    with pytest.warns(DeprecationWarning, match=r"^Communication\(step=...\) is deprecated: use h=$"):
        c = Communication(step=2e-3)
    assert c.to_dict() == Communication(h=2e-3).to_dict()
    with pytest.warns(DeprecationWarning, match=r"replace\(step=...\) is deprecated: use h="):
        assert c.replace(step=4e-3).h == 4e-3
    with pytest.warns(DeprecationWarning, match="Communication.step is deprecated: use Communication.h"):
        assert c.step == 2e-3
    with pytest.raises(bipcons.errors.InputError, match=r"give h= only \(step= is its old name\)"):
        Communication(step=1e-3, h=1e-3)
    with pytest.warns(DeprecationWarning, match=r"^simulate\(step=...\) is deprecated: use dt=$"):
        ref = bipcons.simulate(paper, t_end=0.02, step=1e-3)
    assert np.array_equal(ref.x, bipcons.simulate(paper, t_end=0.02, dt=1e-3).x)
    # the master's engine too: step= arrives as h= (without k_end= it then asks for both)
    from bipcons.orchestrator.run import execute
    with pytest.warns(DeprecationWarning, match=r"^execute\(step=...\) is deprecated: use h=$"), \
            pytest.raises(TypeError, match=r"give plan=, or h= and k_end="):
        execute(None, {}, step=1e-3, algorithm=None, observers=[])


def test_a_renamed_scenario_key_is_read_with_a_warning_naming_the_new_one():
    text = PAPER.read_text()
    assert "\nh = 1e-3\n" in text and "\nth =" not in text
    old = text.replace("\nh = 1e-3\n", "\nstep = 2e-3\n").replace(
        "[initial]\n", "[initial]\nth = [[0.1, 0.2], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]\n")
    with pytest.warns(bipcons.errors.RenamedKeyWarning) as got:
        s = bipcons.loads(old, path="old.toml")
    assert [str(w.message) for w in got] == [
        "old.toml: communication.step: renamed communication.h; read as communication.h "
        "(write communication.h = ...)",
        "old.toml: initial.th: renamed initial.theta_hat; read as initial.theta_hat "
        "(write initial.theta_hat = ...)"]
    assert s.communication.h == 2e-3 and s.initial.theta_hat[0].ravel().tolist() == [0.1, 0.2]
    with pytest.raises(bipcons.ScenarioError) as e:
        bipcons.loads(text.replace("\nh = 1e-3\n", "\nh = 1e-3\nstep = 2e-3\n"), path="both.toml")
    assert str(e.value) == ("both.toml: communication.step: renamed communication.h, which is "
                            "given too: keep only communication.h")


def test_a_misspelt_scenario_key_is_refused_with_did_you_mean():
    text = PAPER.read_text().replace("\nh = 1e-3\n", "\nhh = 1e-3\n")
    with pytest.raises(bipcons.ScenarioError, match=r"^bad.toml: communication.hh: unknown key; "
                                                    r"did you mean h\? \(allowed: h, scheme, "):
        bipcons.loads(text, path="bad.toml")


def test_a_scenario_built_in_python_is_validated_like_a_file(paper):
    with pytest.raises(bipcons.ScenarioError) as e:
        paper.replace(gains=dataclasses.replace(paper.gains, rho=-5.0, tau2=-1.0))
    assert str(e.value) == ("<scenario 'paper'>: gains.rho: must be > 0, got -5.0; "
                            "gains.tau2: must be >= 0, got -1.0")
    assert [p for _, p in e.value.problems] == ["gains.rho: must be > 0, got -5.0",
                                                "gains.tau2: must be >= 0, got -1.0"]
    with pytest.raises(bipcons.ScenarioError, match=r"initial.x: expected shape \(4, 2\)"):
        paper.replace(initial=dataclasses.replace(paper.initial, x=np.zeros((3, 2))))
    ok = paper.replace(t_end=5.0)
    assert ok.t_end == 5.0 and ok.dims == paper.dims


def test_the_loader_reports_every_semantic_problem(tmp_path):
    text = PAPER.read_text()
    text = text.replace("pinning = [1.0, 0.0, 0.0, 0.0]", "pinning = [1.0, 0.0, 0.0]")
    text = text.replace("x0 = [1.0, -1.0]", "x0 = [1.0, -1.0, 3.0]")
    bad = tmp_path / "two.toml"
    bad.write_text(text)
    with pytest.raises(bipcons.ScenarioError) as e:
        bipcons.load(bad)
    fields = [f for f, _ in e.value.problems]
    assert fields == ["graph.pinning", "leader.x0"], str(e.value)


def test_design_returns_certified_gains_and_applies_them(paper):
    d = bipcons.design(paper)
    assert d.observer.certified and d.controller.lmi39.certified
    designed = d.apply(paper)
    np.testing.assert_allclose(designed.gains.Lbar, d.observer.Lbar)


def test_simresult_methods(paper, tmp_path):
    r = bipcons.simulate(paper, t_end=1.0)
    m = r.metrics()
    assert m["status"] == "complete" and m["t_end"] == pytest.approx(1.0)
    import matplotlib
    matplotlib.use("Agg")
    fig = r.plot("states")
    assert len(fig.axes) == 2
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()][2:] == \
        [f"$x_{{{i + 1}}}$ (d={d:+d})" for i, d in enumerate(r.d)]     # four followers: one entry each
    with pytest.raises(ValueError, match="unknown figure 'nope'"):
        r.plot("nope")
    path = r.write(tmp_path)
    back = bipcons.SimResult.read(path)
    np.testing.assert_array_equal(back.theta_hat, r.theta_hat)
    assert "reference" in repr(r)


def test_plot_draws_into_the_axes_it_is_given(paper):
    """SimResult.plot and the stability chart take ``ax``: they draw there and return its
    figure; the wrong number of axes for a figure's panels is refused by name."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bipcons import plot
    r = bipcons.simulate(paper, t_end=0.5)
    fig, (a, b) = plt.subplots(2, 1)
    assert r.plot("consensus", ax=a) is fig and len(a.lines) > 0 and len(b.lines) == 0
    assert r.plot("states", ax=[a, b]) is fig and len(b.lines) > 0   # one axes per component
    with pytest.raises(bipcons.errors.InputError, match="ax: this figure has 2 panels, got 1 axes"):
        r.plot("states", ax=a)
    stab = bipcons.analyse_stability(paper, h=[2e-3, 4e-3], c=[1.0, 2.0])
    fig2, ax = plt.subplots()
    assert plot.stability_chart(stab, ax=ax) is fig2 and ax.get_title()
    plt.close("all")


def test_library_code_leaves_the_matplotlib_backend_to_the_caller():
    root = PAPER.parent.parent
    users = [str(p.relative_to(root)) for d in ("bipcons", "orchestrator", "fmus")
             for p in (root / d).rglob("*.py") if "matplotlib.use(" in p.read_text()]
    assert users == []


def test_simulation_errors_carry_declared_fields_through_pickle(paper):
    bad = paper.replace(gains=dataclasses.replace(paper.gains, observer_sign="paper"),
                        t_end=60.0)
    with pytest.raises(bipcons.DivergenceError) as e:
        bipcons.simulate(bad)
    err = pickle.loads(pickle.dumps(e.value))
    assert isinstance(err, bipcons.DivergenceError) and str(err) == str(e.value)
    assert err.time == pytest.approx(49.505, abs=1e-3)
    assert err.result.status == "diverged" and err.result.t[-1] == pytest.approx(49.5)
    for cls in (bipcons.ScenarioError, bipcons.BuildError, bipcons.SimulationError):
        assert issubclass(cls, bipcons.BipconsError)
    from bipcons.errors import ProfileSpecError, SlaveFailure, StructureError
    assert all(issubclass(c, bipcons.BipconsError)
               for c in (ProfileSpecError, SlaveFailure, StructureError))


def test_progress_is_a_callback(paper):
    calls = []
    bipcons.simulate(paper, t_end=0.5, progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1] == (500, 500)
