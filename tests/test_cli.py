"""The command line: exit codes, one-line errors without tracebacks, files written."""

import json
import subprocess
import sys

import pytest


def bipcons(*args, cwd):
    return subprocess.run([sys.executable, "-m", "bipcons.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


def paper_variant(root, tmp_path, old, new):
    """A copy of scenarios/paper.toml with one line changed (asserting the change happened)."""
    path = tmp_path / "variant.toml"
    text = (root / "scenarios" / "paper.toml").read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    return path


def test_validate_ok(root):
    p = bipcons("validate", "scenarios/paper.toml", cwd=root)
    assert p.returncode == 0, p.stderr
    assert "partition V_p = [1, 2], V_q = [3, 4]; varrho = 11.81" in p.stdout


def test_bad_scenario_is_one_line_exit_2(root, tmp_path):
    bad = paper_variant(root, tmp_path, "pinning = [1.0, 0.0, 0.0, 0.0]", "pinning = [1.0, -1.0, 0.0, 0.0]")
    for cmd in ("validate", "design", "reference"):
        args = [cmd, str(bad)] + (["--out", str(tmp_path / "o")] if cmd == "reference" else [])
        p = bipcons(*args, cwd=root)
        assert p.returncode == 2
        assert "Traceback" not in p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"bipcons: error: {bad}: graph.pinning")


def test_bad_design_setting_is_one_line_exit_2(root, tmp_path):
    # [gains.design] is read by `bipcons design` even when the file gives the gains (issue 7)
    bad = paper_variant(root, tmp_path, "\n[leader]\n", "\n[gains.design]\nW1 = -1.0\n\n[leader]\n")
    p = bipcons("design", str(bad), cwd=root)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == (f"bipcons: error: {bad}: gains.design.W1: must be positive definite, "
                                "but its smallest eigenvalue is -1")


def test_missing_file_and_bad_option(root, tmp_path):
    p = bipcons("validate", str(tmp_path / "nope.toml"), cwd=root)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "nope.toml" in p.stderr
    p = bipcons("run", "scenarios/paper.toml", "--out", str(tmp_path), "--scheme", "zigzag", cwd=root)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "zigzag" in p.stderr


def test_reference_writes_results_metrics_and_plots(root, tmp_path):
    out = tmp_path / "ref"
    p = bipcons("reference", "scenarios/paper.toml", "--out", str(out), "--t-end", "10", "--format", "csv",
                cwd=root)
    assert p.returncode == 0, p.stderr
    assert (out / "timeseries.csv").exists() and (out / "meta.json").exists()
    m = json.loads((out / "metrics.json").read_text())
    assert m["t_end"] == 10.0 and m["t_settle_0.05"] == pytest.approx(3.69, abs=0.011)
    for name in ("fig2_states", "fig3_faults", "fig4_leader_estimates", "fig5_e_x0", "fig6_e_x", "fig7_r"):
        assert (out / "plots" / f"{name}.png").stat().st_size > 10_000
    assert "settling" in p.stdout


def test_diverging_reference_keeps_partial_results(root, tmp_path):
    sc = paper_variant(root, tmp_path, 'observer_sign = "stable"', 'observer_sign = "paper"')
    out = tmp_path / "div"
    p = bipcons("reference", str(sc), "--out", str(out), "--no-plots", cwd=root)
    assert p.returncode == 1
    assert "Traceback" not in p.stderr
    assert "the reference diverged" in p.stderr and "results up to t = 49." in p.stderr
    m = json.loads((out / "metrics.json").read_text())  # strict JSON: no NaN
    assert m["diverged"] is True and 49 < m["t_end"] < 50


def test_design_check_paper_json(root):
    p = bipcons("design", "scenarios/paper.toml", "--check-paper", "--json", cwd=root)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    checks = {(c["name"], c["form"]): c for c in out["check"]}
    printed = next(c for (n, f), c in checks.items() if "(40)" in n and f == "printed")
    corrected = next(c for (n, f), c in checks.items() if "(40)" in n and f == "corrected")
    assert printed["satisfied"] is False and printed["max_eig"] > 0
    assert corrected["satisfied"] is True and corrected["max_eig"] < 0
    assert out["observer"]["certified"] is True


def test_version_and_help(root):
    import importlib.metadata as md
    p = bipcons("--version", cwd=root)
    assert p.returncode == 0 and p.stdout.startswith("bipcons ")
    printed = dict(ln.split() for ln in p.stdout.splitlines()[1:])
    # the numerical stack a result rests on, as installed (issue 22)
    for name in ("numpy", "scipy", "cvxpy", "clarabel", "fmpy", "pythonfmu", "numba"):
        assert printed[name] == md.version(name), (name, printed)
    p = bipcons("--help", cwd=root)
    assert p.returncode == 0 and "reference" in p.stdout and "run" in p.stdout


def test_run_cosimulation_writes_everything(root, tmp_path):
    out = tmp_path / "run"
    p = bipcons("run", "scenarios/paper.toml", "--out", str(out), "--t-end", "5", "--fmu-dir",
                str(tmp_path / "fmus"), cwd=root)
    assert p.returncode == 0, p.stderr
    meta = json.loads((out / "meta.json").read_text())
    from bipcons.version import STACK, versions
    assert set(STACK) <= set(meta["versions"]) and meta["versions"] == versions()
    m = json.loads((out / "metrics.json").read_text())
    assert m["t_settle_0.05"] == pytest.approx(3.69, abs=0.3) and m["diverged"] is False
    meta = json.loads((out / "meta.json").read_text())
    assert meta["engine"] == "cosim" and meta["scheme"] == "jacobi" and meta["h"] == 1e-3
    assert (out / "timeseries.parquet").exists() and (out / "plots" / "fig3_faults.png").exists()


def test_run_that_diverges_exits_1_with_partial_results(root, tmp_path):
    out = tmp_path / "div"
    p = bipcons("run", "scenarios/paper.toml", "--out", str(out), "--t-end", "2", "--h", "0.005",
                "--no-plots", "--fmu-dir", str(tmp_path / "fmus"), cwd=root)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert "exceeds the divergence bound" in p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] is True and m["t_end"] < 2.0


def test_build_fmus_lists_every_instance(root, tmp_path):
    p = bipcons("build-fmus", "scenarios/paper.toml", "--out", str(tmp_path), cwd=root)
    assert p.returncode == 0, p.stderr
    names = [ln.split(":")[0] for ln in p.stdout.splitlines()]
    assert names[0] == "leader" and sorted(names[1:]) == sorted(
        [f"plant{i}" for i in range(1, 5)] + [f"follower{i}" for i in range(1, 5)])
    assert all(ln.split(": ")[1].endswith(".fmu") for ln in p.stdout.splitlines())


def test_bad_run_settings_are_a_usage_error(root, tmp_path):
    p = bipcons("run", "scenarios/paper.toml", "--out", str(tmp_path / "o"), "--t-end", "0.1",
                "--loss", "1.5", "--fmu-dir", str(tmp_path / "fmus"), cwd=root)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--loss" in p.stderr
    p = bipcons("reference", "scenarios/paper.toml", "--out", str(tmp_path / "r"), "--dt", "0.005", cwd=root)
    assert p.returncode == 2 and "fixed-step RK4 needs dt <= 0.002" in p.stderr


def test_run_accepts_any_step(root, tmp_path):
    """--h 0.003 with the scenario's 0.01 s output interval and a horizon that is not a
    multiple of h: recorded every 3 steps, one shorter last step, both stated in meta.json."""
    out = tmp_path / "o"
    p = bipcons("run", "scenarios/paper.toml", "--out", str(out), "--t-end", "0.1", "--h",
                "0.003", "--no-plots", "--fmu-dir", str(tmp_path / "fmus"), cwd=root)
    assert p.returncode == 0, p.stderr
    meta = json.loads((out / "meta.json").read_text())
    assert meta["h"] == 0.003 and meta["record_every"] == 3 and meta["n_steps"] == 34
    assert meta["output_interval"] == pytest.approx(0.009)
    assert meta["output_interval_requested"] == 0.01
    assert meta["last_step"] == pytest.approx(0.001)
    assert meta["feedthrough"] is True and "recording_rule" in meta


@pytest.mark.parametrize("value", ["inf", "nan", "0", "-1", "abc"])
def test_time_options_must_be_finite_and_positive(root, tmp_path, value):
    p = bipcons("reference", "scenarios/paper.toml", "--out", str(tmp_path), "--t-end", value, cwd=root)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--t-end" in p.stderr


def test_validate_shows_the_communication_effects(root, tmp_path):
    v = paper_variant(root, tmp_path, "\nh = 1e-3", '\nh = 3e-3\ndelay = 2\nperiods = {plant1 = 2}\n'
                      'events = [{t = 20.0, link = "follower2->follower1", weight = -2.0}]')
    p = bipcons("validate", str(v), cwd=root)
    assert p.returncode == 0, p.stderr
    assert "recording every 3 steps = 0.009 s (requested 0.01 s); 33334 steps, the last one 0.001 s" in p.stdout
    assert "follower2->follower1 delay 2 steps" in p.stdout
    assert "periods: plant1 every 2 steps (0.006 s)" in p.stdout
    assert "event: at t = 20 s (from 20.001 s) follower2->follower1 weight -> -2" in p.stdout


def test_stability_writes_the_json_and_refuses_a_bad_grid(root, tmp_path):
    p = bipcons("stability", "scenarios/paper.toml", "--out", str(tmp_path / "s"), "--h",
                "0.004,0.005", "--c", "1,1.3,2", "--no-plots", cwd=root)
    assert p.returncode == 0, p.stderr
    data = json.loads((tmp_path / "s" / "stability.json").read_text())
    assert set(data) >= {"h", "c", "rho", "c_star", "h_star", "predictions"}
    assert 1.3 < data["c_star"][0] < 1.5 and 1.0 < data["c_star"][1] < 1.3
    assert data["h_star"][0] is None                 # c = 1: stable at both steps
    assert "h =   4.000 ms: c* = 1.393" in p.stdout
    p = bipcons("stability", "scenarios/paper.toml", "--out", str(tmp_path / "s"), "--h", "0,-1",
                cwd=root)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--h" in p.stderr


def test_old_names_work_with_a_warning_line(root, tmp_path, cli_inprocess):
    """A renamed scenario key and the old --step: one warning line each, then the work."""
    old = paper_variant(root, tmp_path, "\nh = 1e-3\n", "\nstep = 2e-3\n")
    code, err = cli_inprocess("validate", old)
    assert code == 0
    assert err == [f"bipcons: warning: {old}: communication.step: renamed communication.h; read "
                   "as communication.h (write communication.h = ...)"]
    code, err = cli_inprocess("run", root / "scenarios" / "paper.toml", "--out", tmp_path / "o",
                              "--step", "1e-320")
    assert code == 2 and err[0] == "bipcons: warning: --step is deprecated: use --h"
    assert err[1].startswith("bipcons: error: --h 1e-320: t_end = 100 s with the communication step h = ")
    code, err = cli_inprocess("run", root / "scenarios" / "paper.toml", "--out", tmp_path / "o",
                              "--step", "1e-3", "--h", "1e-3")
    assert (code, err) == (2, ["bipcons: error: give --h only (--step is its old name)"])
