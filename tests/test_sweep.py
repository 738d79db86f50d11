"""Sweeps (bipcons.sweep): file validation, the Dask and serial engines, failures, resume, report."""

import csv
import json
import logging
import subprocess
import sys

import pytest

from bipcons import sweep as W
from bipcons.errors import Interrupted


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "bipcons.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600, check=False)

# Three points, 1 s each: two that complete (Jacobi 1 ms, Gauss-Seidel 2 ms) and one that
# diverges (Jacobi 5 ms diverges at t = 0.235 s).
THREE = """
name = "three"
scenario = "{base}"
output = {{ stability = false }}    # charts: test_stability_charts_of_a_sweep
[set]
"reference.t_end" = 1.0
[[sweep]]
label = "ok"
zip = {{ "communication.h" = [0.001, 0.002], "communication.scheme" = ["jacobi", "gauss-seidel"] }}
[[sweep]]
label = "too large"
points = [{{ "communication.h" = 0.005, "communication.scheme" = "jacobi" }}]
"""


@pytest.fixture
def three(tmp_path, root):
    path = tmp_path / "three.toml"
    path.write_text(THREE.format(base=root / "scenarios" / "paper.toml"))
    return path


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _without_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# --------------------------------------------------------------------------- expansion
def test_expansion_grid_zip_points_and_later_settings_win(tmp_path, root):
    path = tmp_path / "s.toml"
    path.write_text(f"""
scenario = "{root / 'scenarios' / 'paper.toml'}"
[set]
"gains.tau2" = 0.2
[[sweep]]
set = {{ gains.tau2 = 0.3 }}
grid.communication.scheme = ["jacobi", "gauss-seidel"]
grid."gains.c0" = [1.0, 2.0, 3.0]
[[sweep]]
points = [{{ "initial.x[0]" = [0.0, 0.0] }}, {{ "run.t_end" = 1.0 }}]
""")
    spec = W.load(path)
    assert len(spec.points) == 2 * 3 + 2
    first = spec.points[0].settings
    assert first == {"gains.tau2": 0.3, "communication.scheme": "jacobi", "gains.c0": 1.0}
    assert [p.settings["gains.c0"] for p in spec.points[:3]] == [1.0, 2.0, 3.0]  # last fastest
    assert spec.points[6].settings == {"gains.tau2": 0.2, "initial.x[0]": [0.0, 0.0]}
    assert spec.scenarios[6].initial.x[0].tolist() == [0.0, 0.0]
    assert spec.scenarios[6].initial.x[1].tolist() == [-1.5, 1.0]
    assert spec.scenarios[5].gains.tau2 == 0.3 and spec.scenarios[7].gains.tau2 == 0.2
    assert spec.scenarios[4].communication.scheme == "gauss-seidel"
    assert spec.points[7].run_settings == {"t_end": 1.0}
    # every swept path has its effective value at every point
    assert spec.points[7].values["gains.c0"] == 1.0 and spec.points[7].values["run.t_end"] == 1.0
    assert spec.points[0].values["run.t_end"] == 100.0
    assert len({p.key for p in spec.points}) == len(spec.points)


# --------------------------------------------------------------------------- validation
BAD = [
    ('scenari = "{base}"',
     ("s.toml: scenario: missing (required); scenari: unknown key; did you mean scenario? "
     "(allowed: name, description, scenario, set, sweep, output)")),
    ('scenario = "{base}"\n[[sweep]]\ngird = {{ "communication.h" = [0.001] }}',
     ("s.toml: sweep[0].gird: unknown key; did you mean grid? (allowed: label, set, grid, zip, "
     "points)")),
    ('scenario = "{base}"\n[output]\nformat = "xlsx"',
     "s.toml: output.format: expected \"parquet\" or \"csv\", got string \"xlsx\""),
    ('scenario = "{base}"\n[output]\nstability = "yes"',
     "s.toml: output.stability: expected true or false, got string \"yes\""),
    ('scenario = "{base}"\n[[sweep]]\ngrid = {{ "communication.h" = 0.001 }}',
     "s.toml: sweep[0].grid.\"communication.h\": expected a non-empty array of values, got 0.001"),
    ('scenario = "{base}"\n[[sweep]]\nzip = {{ "gains.c0" = [1.0, 2.0], "gains.tau2" = [0.1] }}',
     "s.toml: sweep[0].zip: arrays of different lengths (gains.c0: 2, gains.tau2: 1)"),
    ('scenario = "{base}"\n[[sweep]]\ngrid = {{ "communication.schme" = ["jacobi"] }}',
     ("s.toml: point 0 (communication.schme = \"jacobi\"): {base}: communication.schme: unknown "
     "key; did you mean scheme? (allowed: h, scheme, ...")),
    ('scenario = "{base}"\n[[sweep]]\ngrid = {{ "gains.tau2" = [0.1, -1.0] }}',
     "s.toml: point 1 (gains.tau2 = -1.0): {base}: gains.tau2: must be >= 0, got -1.0"),
    ('scenario = "{base}"\n[[sweep]]\ngrid = {{ "communication.scheme" = ["jacobi", "gs"] }}',
     ("s.toml: point 1 (communication.scheme = \"gs\"): {base}: communication.scheme: expected "
     "\"jacobi\" or \"gauss-seidel\", got string \"gs\"")),
    ('scenario = "{base}"\n[set]\n"initial.x[9]" = [0.0, 0.0]',
     ("s.toml: set.\"initial.x[9]\": initial.x[9] is not a setting of {base}: index 9 is out of "
     "range (4 entries)")),
    ('scenario = "{base}"\n[set]\n"run.tend" = 1.0',
     ("s.toml: set.\"run.tend\": unknown run setting run.tend (allowed: run.t_end, "
     "run.output_interval)")),
    ('scenario = "{base}"\n[set]\n"run.t_end" = -1.0',
     "s.toml: point 0 (run.t_end = -1.0): run.t_end: must be > 0, got -1.0"),
    ('scenario = "nowhere.toml"',
     "s.toml: scenario: {dir}/nowhere.toml: cannot read the file: No such file or directory"),
    ('scenario = "{base}"\n[[sweep]\n',
     "s.toml: line 2, column 8: invalid TOML: Expected ']]' at the end of an array declaration"),
]


@pytest.mark.parametrize("text,message", BAD)
def test_bad_sweep_files_one_clear_line(tmp_path, root, text, message):
    base = root / "scenarios" / "paper.toml"
    path = tmp_path / "s.toml"
    path.write_text(text.format(base=base))
    expected = message.format(base=base, dir=tmp_path)
    with pytest.raises(W.SweepError) as e:
        W.load(path)
    if expected.endswith("..."):   # the scenario's list of keys grows
        assert str(e.value).startswith(f"{tmp_path}/{expected[:-3]}")
    else:
        assert str(e.value) == f"{tmp_path}/{expected}"


def test_cli_bad_sweep_file_exit_2_one_line(tmp_path, root):
    path = tmp_path / "s.toml"
    path.write_text(f'scenario = "{root / "scenarios" / "paper.toml"}"\n[[sweep]]\n'
                    'grid = {{ "gains.tau2" = [0.1, -1.0] }}\n'.replace("{{", "{").replace("}}", "}"))
    p = _cli("sweep", path, "--out", tmp_path / "o", "--workers", "0")
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr == (f"bipcons: error: {path}: point 1 (gains.tau2 = -1.0): "
                        f"{root / 'scenarios' / 'paper.toml'}: gains.tau2: must be >= 0, got -1.0\n")
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- engines
def test_cluster_and_serial_give_the_same_rows(three, tmp_path, capfd, caplog):
    """A 3-point sweep 2 points at a time (each forked from the sweep's template), on a
    LocalCluster of 2 workers, then the serial path: the same rows (except the wall time); the
    diverging point is a row. The cluster's stop says nothing (it once logged that the shipped
    FMUs were lost, an ERROR line after a good sweep). The first line says how the points run."""
    lines: list[str] = []
    dist = W.run_sweep(three, tmp_path / "dist", workers=2, notice=lines.append)
    assert dist.engine["engine"] == "local" and dist.engine["workers"] == 2
    assert lines[0] == ("sweep three: 3 of 3 points to run 2 at a time on this machine, each in a "
                        "process forked from the sweep's template (no cluster)")
    phases = dist.engine["timing"]["points"]     # engine.json: each point's phases, in seconds
    assert [p["point"] for p in phases] == [0, 1, 2]
    for p in phases:
        assert set(p) == {"point", "worker", "start", "queued", "fmus", "fork", "run", "cpu", "exit", "collect",
                          "return", "store", "end"}
        assert all(p[k] >= 0 for k in p) and p["run"] > 0 and p["cpu"] > 0
        assert p["end"] >= p["start"] + p["fmus"] + p["fork"] + p["run"]
    assert json.loads((tmp_path / "dist" / "engine.json").read_text())["timing"]["points"] == phases
    dask = W.run_sweep(three, tmp_path / "dask", workers=2, engine="dask", figures=False)
    assert dask.engine["engine"] == "dask" and dask.engine["workers"] == 2
    assert dask.engine["path"].startswith("on 2 local Dask workers (a LocalCluster on 127.0.0.1 over TLS)")
    err = capfd.readouterr().err + "".join(r.getMessage() for r in caplog.records
                                            if r.levelno >= logging.ERROR)
    assert "ERROR" not in err and "scattered" not in err, err
    serial = W.run_sweep(three, tmp_path / "serial", workers=0)
    assert serial.engine["engine"] == "serial"
    a, b = _csv(tmp_path / "dist" / "sweep.csv"), _csv(tmp_path / "serial" / "sweep.csv")
    assert len(a) == 3 and _without_wall(a) == _without_wall(b)
    assert _without_wall(_csv(tmp_path / "dask" / "sweep.csv")) == _without_wall(b)
    assert [r["status"] for r in a] == ["complete", "complete", "diverged"]
    assert [r["communication.scheme"] for r in a] == ["jacobi", "gauss-seidel", "jacobi"]
    assert a[2]["diverged"] == "true" and float(a[2]["t_diverged"]) == pytest.approx(0.235)
    assert "follower4.c" in a[2]["message"]
    assert float(a[0]["c_max"]) > 1.0 and a[0]["t_settle_0.05"] == ""  # 1 s: not settled yet
    assert float(a[0]["t_reached"]) == 1.0 and float(a[2]["t_reached"]) < 0.25
    for r in a:   # each point's outputs in its own folder, shipped back from the workers
        folder = tmp_path / "dist" / r["folder"]
        assert {"timeseries.parquet", "meta.json", "metrics.json", "row.json"} <= \
            {p.name for p in folder.iterdir()}
        assert json.loads((folder / "meta.json").read_text())["h"] == float(r["h"])
    assert "nan" not in (tmp_path / "dist" / "sweep.csv").read_text().lower()
    figs = {p.name for p in (tmp_path / "dist" / "figures").iterdir()}
    assert {"residual_vs_h.png", "settling_vs_h.png", "largest_stable_h.png"} <= figs
    summ = W.stability_summary(dist.rows, W.load(three))
    assert summ == [{"setting": "scheme=jacobi", "largest_stable_h": 0.001,
                     "first_diverged_h": 0.005, "points": 2},
                    {"setting": "scheme=gauss-seidel", "largest_stable_h": 0.002,
                     "first_diverged_h": None, "points": 1}]


@pytest.mark.parametrize("args, clash", [
    (["--engine", "local", "--workers", "0"], "--workers 0 (the points run in this process)"),
    (["--engine", "dask", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler (the scheduler's workers run the points)"),
    (["--engine", "local", "--dashboard"], "--dashboard (the dashboard is the Dask cluster's)")])
def test_an_engine_that_does_not_go_with_the_other_options_is_one_line(three, tmp_path, cli_inprocess, args,
                                                                       clash):
    code, lines = cli_inprocess("sweep", three, "--out", tmp_path / "o", *args)
    assert (code, lines) == (2, [f"bipcons: error: --engine {args[1]} does not go with {clash}; --engine says "
                                 "how the points run on this machine: local (forked from one template) or dask "
                                 "(a LocalCluster)"])
    assert not (tmp_path / "o").exists()


def test_existing_scheduler_by_address(three, tmp_path):
    import logging

    from distributed import LocalCluster
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster:
        table = W.run_sweep(three, tmp_path / "o", scheduler=cluster.scheduler_address,
                            figures=False)
    assert table.engine["scheduler"] == cluster.scheduler_address
    assert [r["status"] for r in table] == ["complete", "complete", "diverged"]


def test_failing_point_does_not_lose_the_others(three, tmp_path, monkeypatch):
    import importlib
    O = importlib.import_module("bipcons.orchestrator.run")   # the module cosimulate calls
    real = O.run

    def flaky(scenario, **kw):
        if scenario.communication.scheme == "gauss-seidel":
            raise RuntimeError("the FMU fell over")
        return real(scenario, **kw)
    monkeypatch.setattr(O, "run", flaky)
    table = W.run_sweep(three, tmp_path / "o", workers=0)
    assert [r["status"] for r in table] == ["complete", "error", "diverged"]
    assert table.rows[1]["message"] == "RuntimeError: the FMU fell over"
    assert len(_csv(tmp_path / "o" / "sweep.csv")) == 3
    # an error row (the engine lost the point) is run again on resume; the others are not
    monkeypatch.setattr(O, "run", real)
    again = W.run_sweep(three, tmp_path / "o", workers=0)
    assert again.engine["points_run"] == 1
    assert [r["status"] for r in again] == ["complete", "complete", "diverged"]


def test_a_crashed_child_process_is_an_error_row(three, tmp_path, monkeypatch):
    spec = W.load(three)
    from bipcons.sweep import pointproc
    monkeypatch.setenv(pointproc.MODE_VARIABLE, "exec")
    monkeypatch.setattr(pointproc, "EXEC", [sys.executable, "-c",
                                            "import sys; print('boom', file=sys.stderr); sys.exit(3)"])
    row, files = W.remote_point(W.engine.point_task(spec, 1), {})
    assert row["status"] == "error" and files == {}
    assert row["message"] == "the child process exited with status 3: boom"
    assert row["point"] == 1 and row["communication.scheme"] == "gauss-seidel"


def test_resume_does_not_redo_finished_points(three, tmp_path, monkeypatch):
    calls = []
    real = W.run_point

    def counting(scenario, point, out_dir, **kw):
        calls.append(point.index)
        if point.index == 1 and len(calls) == 2:
            raise KeyboardInterrupt      # the sweep is interrupted during its second point
        return real(scenario, point, out_dir, **kw)
    monkeypatch.setattr(W.engine, "run_point", counting)
    out = tmp_path / "o"
    with pytest.raises(Interrupted):   # a KeyboardInterrupt becomes the sweep's Interrupted
        W.run_sweep(three, out, workers=0)
    assert [r["point"] for r in _csv(out / "sweep.csv")] == ["0"]   # on disk as it finished
    first = (out / "points" / W.load(three).points[0].folder / "row.json").read_text()
    table = W.run_sweep(three, out, workers=0)
    assert calls == [0, 1, 1, 2]
    assert table.engine["points_run"] == 2 and table.engine["points_skipped"] == 1
    assert (out / "points" / W.load(three).points[0].folder / "row.json").read_text() == first
    W.run_sweep(three, out, workers=0)
    assert calls == [0, 1, 1, 2]                                   # nothing left to do
    assert len(_csv(out / "sweep.csv")) == 3


def test_resume_follows_points_by_key_when_the_file_changes(three, tmp_path, root):
    out = tmp_path / "o"
    W.run_sweep(three, out, workers=0, figures=False)
    text = three.read_text().replace('label = "ok"', 'label = "ok"\nset = { "gains.tau2" = 0.1 }')
    three.write_text(text.replace("[[sweep]]\nlabel = \"too large\"",
                                  "[[sweep]]\npoints = [{ \"gains.c0\" = 1.5 }]\n"
                                  "[[sweep]]\nlabel = \"too large\""))
    table = W.run_sweep(three, out, workers=0, figures=False)
    # tau2 = 0.1 is the base value but an explicit setting: a new key for points 0, 1
    assert table.engine["points_run"] == 3 and table.engine["points_skipped"] == 1
    assert table.rows[3]["status"] == "diverged" and table.rows[3]["point"] == 3
    assert (out / table.rows[3]["folder"] / "row.json").is_file()


# --------------------------------------------------------------------------- CLI and report
def test_cli_sweep_and_report(three, tmp_path):
    out = tmp_path / "o"
    p = _cli("sweep", three, "--out", out, "--workers", "0", "--no-progress")
    assert p.returncode == 0, p.stderr
    assert "3 points (2 complete, 1 diverged)" in p.stdout
    assert "scheme=jacobi: stable up to h = 1 ms, first diverged at h = 5 ms" in p.stdout
    p = _cli("report", out)
    assert p.returncode == 0, p.stderr
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 3
    assert "within 25 s" in page and "class='diverged'" in page
    assert page.count("<tr class=") == 3
    # a run folder of the sweep (written without plots): figures drawn from its time series
    p = _cli("report", out / "points" / W.load(three).points[0].folder, "--out",
             tmp_path / "run.html")
    assert p.returncode == 0, p.stderr
    page = (tmp_path / "run.html").read_text()
    assert page.count("data:image/png;base64,") == 7 and "0.05" in page


def test_report_stability_folder_and_unknown_folder(tmp_path):
    from bipcons.report import render
    d = tmp_path / "st"
    d.mkdir()
    (d / "stability.json").write_text(json.dumps(
        {"scenario": "paper", "h": [0.001, 0.005], "c": [1.0, 2.0], "rho": [[0.5, 0.9], [1.1, 1.2]],
         "c_star": [3.0, None], "h_star": [0.004, 0.003],
         "predictions": [{"run": "a", "h": 0.005, "t_cross": 0.05}]}))
    page = render(d)
    assert "c*(h)" in page and "<td class=num>3</td>" in page and "t_cross" in page
    p = _cli("report", tmp_path)
    assert p.returncode == 2
    assert p.stderr == (f"bipcons: error: {tmp_path}: not a run (meta.json + metrics.json), a "
                        "stability analysis (stability.json) or a sweep (sweep.json) folder\n")


def test_stability_charts_of_a_sweep(three, tmp_path):
    """One chart per group of loop settings, every point's trajectory on it, and the
    prediction per point: Jacobi 5 ms crosses c*(h) and diverges."""
    out = tmp_path / "o"
    table = W.run_sweep(three, out, workers=0, figures=False)
    spec = W.load(three)
    preds = W.write_stability(table.rows, spec, out, h=[0.001, 0.002, 0.005], c=[0.5, 1.0, 2.0])
    assert set(preds) == {0, 1, 2}
    assert preds[0]["chart"] == preds[2]["chart"] == "stability/jacobi"
    assert preds[1]["chart"] == "stability/gauss-seidel"
    assert preds[2]["predicted"] == "unstable" and preds[2]["prediction_agrees"] is True
    assert 1.0 < preds[2]["c_star"] < 1.25 and preds[2]["t_cross_predicted"] < 0.235
    assert preds[0]["predicted"] == "stable" and preds[0]["c_star"] > 1.1
    st = json.loads((out / "stability" / "jacobi" / "stability.json").read_text())
    assert st["h"] == [0.001, 0.002, 0.005] and len(st["predictions"]) == 2
    assert (out / "figures" / "stability_jacobi.png").is_file()
    assert (out / "figures" / "stability_gauss-seidel.png").is_file()


# the Dask sweep's signals: test_sweep_safety (its exit within 2 s, nothing left, the resume)
@pytest.mark.parametrize("workers", ["0", pytest.param("2", marks=pytest.mark.slow)])
def test_a_signal_stops_the_sweep_between_points_and_resume_finishes_it(three, tmp_path,
                                                                          workers):
    """SIGINT during `bipcons sweep`: exit 130, the finished points stay in sweep.csv, a point
    cut short is not counted as finished, and the same command then runs only what is left."""
    import signal
    import time
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "bipcons.cli", "sweep", str(three), "--out",
                             str(out), "--workers", workers, "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "sweep.csv").is_file() and len(_csv(out / "sweep.csv")) >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "sweep interrupted by SIGINT" in err and "Traceback" not in err
    done = [r for r in _csv(out / "sweep.csv") if r["status"] not in W.RERUN]
    assert 1 <= len(done) < 3
    again = _cli("sweep", three, "--out", out, "--workers", "0", "--no-progress")
    assert again.returncode == 0, again.stderr
    assert f"skipped {len(done)} already finished" in again.stdout
    rows = _csv(out / "sweep.csv")
    assert [r["status"] for r in rows] == ["complete", "complete", "diverged"]


def test_a_fifo_as_sweep_file_is_refused_not_read(tmp_path):
    import os
    fifo = tmp_path / "s.toml"
    os.mkfifo(fifo)
    r = _cli("sweep", fifo, "--out", tmp_path / "o")
    assert (r.returncode, r.stderr.strip()) == (
        2, f"bipcons: error: {fifo}: is a FIFO (named pipe), not a sweep file")
