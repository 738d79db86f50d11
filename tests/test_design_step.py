"""Design for a step: `bipcons design SCENARIO --h H --write FILE` and bipcons.design(h=H)
write a scenario that `validate` and `run` accept; the designed paper runs at 5, 6 and 8 ms
(where the paper's gains diverge) are stable, settle and estimate the faults as well as the 1 ms
run; predictions from the run's own gains."""

from __future__ import annotations

import json

import numpy as np
import pytest

import bipcons
from bipcons import stability as S

# the 1 ms paper co-simulation over 100 s (README): fault MAE per follower
MAE_1MS = np.array([0.01377, 0.01596, 0.00306, 0.01058])


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus_design")


@pytest.mark.slow
def test_design_write_validate_run(root, tmp_path, cli_inprocess, fmu_dir):
    """The whole design for a step through the CLI (3-4 min: the observer search and the cap);
    the fast representative is test_design_observer.py's check of the committed 8 ms file."""
    out = tmp_path / "paper_h8ms.toml"
    code, err = cli_inprocess("design", root / "scenarios" / "paper.toml", "--h", "0.008",
                              "--write", out)
    assert code == 0 and err == [f"design: wrote {out}"], err
    s = bipcons.load(out)
    c_star = S.critical_gain(s, 8e-3)
    assert s.communication.h == 8e-3 and 1.0 < s.gains.c_max < c_star
    assert "gains.c_max" in s.unspecified and "gains.Lbar" in s.unspecified
    assert s.name == "paper_h8ms"
    committed = bipcons.load(root / "scenarios" / "paper_h8ms.toml")
    np.testing.assert_allclose(s.gains.Lbar, committed.gains.Lbar, rtol=1e-3)
    code, err = cli_inprocess("validate", out)
    assert code == 0 and err == []
    r = bipcons.cosimulate(s, t_end=20.0, fmu_dir=fmu_dir)
    m = r.metrics()
    assert r.status == "complete" and r.c.max() <= s.gains.c_max
    assert m["t_settle_0.05"] <= 10.0


@pytest.mark.slow
def test_design_json_reports_the_cap(root, capsys, monkeypatch):
    import sys

    import bipcons.cli as cli
    monkeypatch.setattr(cli, "leave", lambda code, **_: sys.exit(code))
    with pytest.raises(SystemExit) as e:
        cli.main(["design", str(root / "scenarios" / "paper.toml"), "--h", "0.006", "--json",
                  "--objective", "feasibility"])
    assert e.value.code == 0
    d = json.loads(capsys.readouterr().out)
    cap = d["cap"]
    assert cap["certificate"]["certified"] and cap["c_max"] < cap["c_region"] <= cap["c_star"]
    assert cap["c_star"] == pytest.approx(1.1309, abs=2e-4)     # with the Lbar chosen for 6 ms
    so = d["step_observer"]
    assert so["ratio"] < 1.0 and max(so["outside"]) < 1.0 and so["h"] == 0.006
    committed = bipcons.load(root / "scenarios" / "paper_h6ms.toml")
    np.testing.assert_allclose(so["Lbar"], committed.gains.Lbar, rtol=1e-3)
    assert d["controller"]["scalars"]["objective"] == "feasibility"


@pytest.mark.parametrize("argv, message", [
    (["--write", "x.toml"], "--write needs --h"),
    (["--scheme", "gauss-seidel"], "--scheme, --feedthrough, --sigma and --sigma-alt need --h"),
    pytest.param(["--h", "0.012"], "no cap of the adaptive gains is certified at h = 0.012 s: "
                 "not certified: at the vertex c = [1.0, 1.0, 1.0, 1.0] the spectrum leaves the disk",
                 marks=pytest.mark.slow),         # the observer search first: about 2.5 min
    (["--h", "0.012", "--observer", "scenario"], "no cap of the adaptive gains is certified at "
     "h = 0.012 s: not certified: at the vertex c = [1.0, 1.0, 1.0, 1.0] the spectrum leaves the disk"),
])
def test_design_errors_are_one_line(root, tmp_path, cli_inprocess, argv, message):
    code, err = cli_inprocess("design", root / "scenarios" / "paper.toml", *argv)
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "x.toml").exists()


def test_no_cap_below_c0_with_the_scenario_s_observer(paper_scenario):
    """At 12 ms the loop at c(0) = 1 is unstable with the paper's Lbar: no cap is certified
    (the observer search finds no gain that helps either: the slow case above)."""
    with pytest.raises(bipcons.errors.DesignError, match=r"no cap of the adaptive gains is "
                       r"certified at h = 0.012 s: not certified: at the vertex c = \[1.0, 1.0, "
                       r"1.0, 1.0\] the spectrum leaves the disk"):
        bipcons.design(paper_scenario, h=0.012, observer="scenario")
    with pytest.raises(bipcons.errors.DesignError, match="observer must be 'step' or 'scenario'"):
        bipcons.design(paper_scenario, h=0.008, observer="theorem1")


# --------------------------------------------------------------------------- the designed runs
@pytest.mark.slow
@pytest.mark.parametrize("h", [5e-3, 6e-3, 8e-3])
def test_designed_paper_runs_are_stable_and_settle(root, paper_scenario, fmu_dir, h):
    """The paper's gains diverge at these steps (README); the design for the step (the API,
    the same as the committed scenarios/paper_h<ms>ms.toml: the observer gain chosen for h and
    the cap certified for it) runs 100 s: stable, in the 0.05 band within 10 s, residual
    <= 0.02 over the last 20 s, every fault MAE within 20 % of the paper's 1 ms run (measured:
    25-91 % below it). With the paper's Lbar f3's missed it (+32 / +42 / +63 %,
    docs/stability.md)."""
    d = bipcons.design(paper_scenario, h=h)
    committed = bipcons.load(root / "scenarios" / f"paper_h{h * 1e3:g}ms.toml")
    np.testing.assert_allclose(d.scenario.gains.Lbar, committed.gains.Lbar, rtol=1e-3)
    assert committed.gains.c_max == pytest.approx(d.scenario.gains.c_max, rel=1e-3)
    assert d.step_observer is not None and d.step_observer.changed
    r = bipcons.cosimulate(d.scenario, fmu_dir=fmu_dir)
    m = r.metrics()
    assert r.status == "complete" and r.c.max() <= d.scenario.gains.c_max
    assert m["t_settle_0.05"] <= 10.0 and m["delta_max_last20s"] <= 0.02
    ratio = np.array(m["mae_f"]) / MAE_1MS
    assert np.all(ratio <= 1.2), ratio


@pytest.mark.slow
def test_the_paper_s_observer_gain_misses_f3(paper_scenario, fmu_dir):
    """The design with the paper's Lbar kept (observer="scenario"): stable at 8 ms, but f3's
    MAE is +63 % over the 1 ms run: the held y in the observer (docs/stability.md)."""
    d = bipcons.design(paper_scenario, h=8e-3, observer="scenario")
    assert d.step_observer is None
    np.testing.assert_array_equal(d.scenario.gains.Lbar, paper_scenario.gains.Lbar)
    r = bipcons.cosimulate(d.scenario, fmu_dir=fmu_dir)
    ratio = np.array(r.metrics()["mae_f"]) / MAE_1MS
    assert r.status == "complete" and ratio[2] > 1.5 and np.all(ratio[[0, 1, 3]] <= 1.2), ratio


# --------------------------------------------------------------------------- predictions
def test_predictions_use_the_run_s_own_gains(paper_scenario, fmu_dir):
    """Gauss-Seidel at 8 ms: max c reaches 2.23 > c*(8 ms) = 1.46, and the run is stable; the
    box [c(0), max_t c(t)] of its own gains is certified. Jacobi at 5 ms diverges at 0.235 s,
    predicted from the frozen map at its own gains before that."""
    s = paper_scenario.replace(t_end=40.0)
    gs = bipcons.cosimulate(s, h=8e-3, scheme="gauss-seidel", fmu_dir=fmu_dir)
    p = S.predict(gs, s)
    assert p["c_max_end"] > p["c_star"]                   # the old max-c rule said unstable
    assert p["predicted"] == "stable" and p["basis"] == "certified box" and p["agrees"]
    assert p["rho_max"] < 1.0
    with pytest.raises(bipcons.SimulationError) as e:
        bipcons.cosimulate(s, h=5e-3, fmu_dir=fmu_dir)
    q = S.predict(e.value.result, s)
    assert q["predicted"] == "unstable" and q["observed"] == "diverged" and q["agrees"]
    assert q["t_cross_predicted"] < q["t_diverged"] == pytest.approx(0.235)


def test_the_printed_cap_names_the_observer_gain_it_was_certified_for():
    """``design --h`` prints which Lbar the cap holds for: the one chosen for the step, or the
    scenario's (``--observer scenario``)."""
    from types import SimpleNamespace as NS

    from bipcons.console import cap_lines
    ct = NS(n_vertices=16, dim=84, reduced_dim=20, reduced_margin=1e-3, margin=1e-4, settings={})
    cap = NS(certificate=ct, h=8e-3, c_star=1.1491, c_max=1.1106, sigma=1.0, sigma0=2.0,
             sigma_alt=10.0, tried=[1, 2], wall=3.0)
    designed = NS(communication=NS(scheme="jacobi", feedthrough=True), gains=NS(c_max=1.11063))
    so = NS(changed=True, Lbar=np.array([[83.79, 13.66], [-46.24, -4.53]]), ratio=0.75,
            evaluations=300, wall=12.0)
    chosen = cap_lines(cap, designed, so)
    assert chosen[0].startswith("Observer gain for h = 8 ms: Lbar = [[ 83.79,  13.66],")
    assert "at most 0.75 x the scenario's Lbar's" in chosen[0]
    assert chosen[1].endswith("feedthrough honoured), that Lbar and the scenario's P1, P2:")
    kept = cap_lines(cap, designed, None)
    assert kept[0].endswith("feedthrough honoured), the scenario's Lbar, P1, P2:")
    assert kept[1:] == chosen[2:]
