"""Validated loaders (issue 14): ``bipcons report`` (and a sweep's resume, ``stability
--run``) read results through :mod:`bipcons.results`' loaders, so a damaged file is one line
naming it, exit 2 — never a JSONDecodeError, ArrowInvalid, AttributeError, TypeError or
UnicodeDecodeError traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from bipcons.results import META, ResultFileError, SimResult, read_csv_rows, read_json

ROOT = Path(__file__).resolve().parents[1]
P = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A short co-simulation's results (no plots: the report draws them from the table)."""
    import os
    import subprocess
    import sys
    out = tmp_path_factory.mktemp("run") / "r"
    subprocess.run([sys.executable, "-m", "bipcons.cli", "run", str(P), "--out", str(out),
                    "--t-end", "0.3", "--no-plots", "--no-progress"], cwd=ROOT, check=True,
                   capture_output=True, env=dict(os.environ))
    return out


@pytest.fixture()
def bipcons(cli_inprocess, monkeypatch):
    monkeypatch.chdir(ROOT)
    return cli_inprocess


def _copy(run_folder, tmp_path) -> Path:
    d = tmp_path / "r"
    shutil.copytree(run_folder, d)
    return d


def _only(d: Path, files: dict) -> Path:
    """``d`` holding nothing but ``files`` (name -> bytes or text)."""
    for p in list(d.iterdir()):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    for name, data in files.items():
        (d / name).write_bytes(data if isinstance(data, bytes) else data.encode())
    return d


SWEEP_JSON = '{"name": "x", "settings": [], "points": []}'


# (id, how the folder is damaged, the expected line after "bipcons: error: " with {d})
CASES = [
    ("truncated meta.json", lambda d: (d / "meta.json").write_text((d / "meta.json").read_text()[:50]),
     "{d}/meta.json: not valid JSON (Expecting ':' delimiter: line 4 column 6 (char 50)): "
     "damaged or not written by bipcons"),
    ("list meta.json", lambda d: (d / "meta.json").write_text("[]"),
     "{d}/meta.json: an array, expected the JSON object of a bipcons meta.json"),
    ("meta.json without status", lambda d: (d / "meta.json").write_text('{"engine": "cosim"}'),
     "{d}/meta.json: no 'status': not a bipcons meta.json"),
    ("binary metrics.json", lambda d: (d / "metrics.json").write_bytes(b"\x89PNG\x00\xff"),
     "{d}/metrics.json: not UTF-8 text (invalid start byte at byte 0): damaged or not written "
     "by bipcons"),
    ("metrics.json with a string", lambda d: (d / "metrics.json").write_text('{"mae_f": "low"}'),
     "{d}/metrics.json: mae_f: expected an array of numbers or nulls, got a string"),
    ("NaN in metrics.json", lambda d: (d / "metrics.json").write_text('{"t_end": NaN}'),
     "{d}/metrics.json: not valid JSON (NaN is not a number bipcons writes): damaged or not "
     "written by bipcons"),
    ("truncated parquet", lambda d: (d / "timeseries.parquet").write_bytes(
        (d / "timeseries.parquet").read_bytes()[:300]),
     "{d}/timeseries.parquet: cannot be read as a Parquet table (Could not open Parquet input "
     "source '{d}/timeseries.parquet': Parquet magic bytes not found in footer. Either the file "
     "is corrupted or this is not a parquet file.)"),
    ("wrong types in stability.json", lambda d: _only(d, {"stability.json": json.dumps(
        {"h": "fast", "c": 3, "rho": [], "c_star": {}, "predictions": 7})}),
     "{d}/stability.json: h: expected an array of numbers, got a string"),
    ("stability.json of the wrong shape", lambda d: _only(d, {"stability.json": json.dumps(
        {"h": [0.001, 0.002], "c": [1.0], "rho": [[0.5]], "c_star": [None, None]})}),
     "{d}/stability.json: rho is not 2 x 1 or c_star not 2 long, as its h and c grids say"),
    ("garbage sweep.csv", lambda d: _only(d, {"sweep.json": SWEEP_JSON,
                                              "sweep.csv": 'point,status\n"unclosed,\n1,2,3,4\n'}),
     "{d}/sweep.csv: not a well-formed CSV table (unexpected end of data)"),
    ("sweep.csv with a short row", lambda d: _only(d, {"sweep.json": SWEEP_JSON,
                                                        "sweep.csv": "point,status,h\n0,complete\n"}),
     "{d}/sweep.csv: line 2 has 2 fields, the header 3"),
    ("sweep.csv with a word for a point", lambda d: _only(d, {
        "sweep.json": SWEEP_JSON, "sweep.csv": "point,status,h\nfirst,complete,0.001\n"}),
     "{d}/sweep.csv: line 2: point = 'first' is not a point number"),
    ("sweep.csv with a word for a metric", lambda d: _only(d, {
        "sweep.json": SWEEP_JSON, "sweep.csv": "point,status,h,c_max\n0,complete,0.001,big\n"}),
     "{d}/sweep.csv: line 2: c_max = 'big' is not a number"),
    ("binary sweep.csv", lambda d: _only(d, {"sweep.json": SWEEP_JSON,
                                             "sweep.csv": bytes(range(256)) * 4}),
     "{d}/sweep.csv: not UTF-8 text (invalid start byte at byte 128): damaged or not written by "
     "bipcons"),
    ("sweep.json a list", lambda d: _only(d, {"sweep.json": "[1, 2]", "sweep.csv": "point,status\n"}),
     "{d}/sweep.json: an array, expected the JSON object of a bipcons sweep.json"),
]


@pytest.mark.parametrize("damage, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_report_on_a_damaged_folder_is_one_line(damage, message, run_folder, tmp_path, bipcons):
    """The issue: report on a damaged folder ended in JSONDecodeError, ArrowInvalid,
    AttributeError, TypeError or UnicodeDecodeError."""
    d = _copy(run_folder, tmp_path)
    damage(d)
    before = {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()}
    code, lines = bipcons("report", d)
    assert (code, lines) == (2, [f"bipcons: error: {message.format(d=d)}"])
    assert {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()} == before


def test_the_good_folder_still_reports(run_folder, tmp_path, bipcons):
    d = _copy(run_folder, tmp_path)
    assert bipcons("report", d)[0] == 0
    page = (d / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "<meta name='generator' content='bipcons" in page
    assert page.count("data:image/png;base64,") == 7


def test_stability_run_folders_are_read_before_any_work(run_folder, tmp_path, bipcons,
                                                       monkeypatch):
    import bipcons.stability as S
    monkeypatch.setattr(S, "analyse", lambda *a, **k: pytest.fail("computed"))
    d = _copy(run_folder, tmp_path)
    (d / "meta.json").write_text("{")
    code, lines = bipcons("stability", P, "--out", tmp_path / "st", "--run", d)
    assert (code, lines) == (2, [f"bipcons: error: {d}/meta.json: not valid JSON (Expecting "
                                 "property name enclosed in double quotes: line 1 column 2 (char "
                                 "1)): damaged or not written by bipcons"])
    assert not (tmp_path / "st").exists()


def test_simresult_read_checks_rows_against_meta(run_folder, tmp_path):
    d = _copy(run_folder, tmp_path)
    meta = json.loads((d / "meta.json").read_text())
    meta["n_samples"] += 1
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ResultFileError) as e:
        SimResult.read(d / "timeseries.parquet")
    assert str(e.value) == (f"{d}/timeseries.parquet: {meta['n_samples'] - 1} rows, but "
                            f"{d}/meta.json says n_samples = {meta['n_samples']}")
    back = SimResult.read(run_folder / "timeseries.parquet")     # the good one, bit for bit
    import numpy as np
    import pyarrow.parquet as pq
    t = pq.read_table(run_folder / "timeseries.parquet").column("time").to_numpy()
    assert np.array_equal(back.t, t)


def test_read_json_and_read_csv_rows_refuse_what_is_not_a_file(tmp_path):
    with pytest.raises(ResultFileError) as e:
        read_json(tmp_path, META, what="meta.json")
    assert str(e.value) == f"{tmp_path}: is a directory, not a results file"
    (tmp_path / "t.csv").write_text("")
    with pytest.raises(ResultFileError) as e:
        read_csv_rows(tmp_path / "t.csv")
    assert str(e.value) == f"{tmp_path / 't.csv'}: empty, expected a header line"


# --------------------------------------------------------------------------- issue 26
# Every file bipcons reads back goes through the guarded reader: regular files only (a FIFO or
# /dev/zero under its name is refused at once, never read), a size cap, a JSON nesting cap
# (64), integer literals of at most 20 digits; shapes checked against the table before any
# column name is made. Each case: one line naming the file, exit 2, in well under a second.
def _fifo(p: Path):
    import os
    p.unlink(missing_ok=True)
    os.mkfifo(p)


def _zero(p: Path):
    p.unlink(missing_ok=True)
    p.symlink_to("/dev/zero")


def _meta(folder: Path, **changes):
    d = folder
    meta = json.loads((d / "meta.json").read_text())
    for k, v in changes.items():
        if "." in k:
            a, b = k.split(".")
            meta[a][b] = v
        else:
            meta[k] = v
    (d / "meta.json").write_text(json.dumps(meta))


DEEP = "[" * 100_000 + "]" * 100_000
READ_CASES = [
    ("fifo meta.json", lambda d: _fifo(d / "meta.json"),
     "{d}/meta.json: is a FIFO (named pipe), not a results file"),
    ("/dev/zero meta.json", lambda d: _zero(d / "meta.json"),
     "{d}/meta.json: is a character device, not a results file"),
    ("fifo png", lambda d: ((d / "plots").mkdir(), _fifo(d / "plots" / "x.png")),
     "{d}/plots/x.png: is a FIFO (named pipe), not a figure"),
    ("/dev/zero png", lambda d: ((d / "plots").mkdir(), _zero(d / "plots" / "x.png")),
     "{d}/plots/x.png: is a character device, not a figure"),
    ("fifo chart", lambda d: (_only(d, {"stability.json": json.dumps(
        {"h": [0.001], "c": [1.0], "rho": [[0.5]], "c_star": [None]})}),
        _fifo(d / "stability_chart.png")),
     "{d}/stability_chart.png: is a FIFO (named pipe), not a figure"),
    ("fifo table", lambda d: _fifo(d / "timeseries.parquet"),
     "{d}/timeseries.parquet: is a FIFO (named pipe), not a results file"),
    ("deep meta.json", lambda d: (d / "meta.json").write_text(DEEP),
     "{d}/meta.json: arrays or objects nested more than 64 levels deep: damaged or not "
     "written by bipcons"),
    ("long integer in metrics.json", lambda d: (d / "metrics.json").write_text(
        '{"t_end": 1' + "0" * 5000 + "}"),
     "{d}/metrics.json: an integer literal of 5001 digits (at most 20): damaged or not "
     "written by bipcons"),
    ("absurd shape", lambda d: _meta(d, **{"shapes.x": [4, 10**8]}),
     "{d}/meta.json: shapes.x = [4, 100000000] asks for 400,000,000 columns but "
     "{d}/timeseries.parquet has 51"),
    ("empty shape", lambda d: _meta(d, **{"shapes.x0": []}),
     "{d}/meta.json: shapes.x0: expected a non-empty array of positive integers"),
    ("fifo stability.json", lambda d: (_only(d, {}), _fifo(d / "stability.json")),
     "{d}/stability.json: is a FIFO (named pipe), not a results file"),
    ("fifo sweep.json", lambda d: (_only(d, {"sweep.csv": "point,status\n"}), _fifo(d / "sweep.json")),
     "{d}/sweep.json: is a FIFO (named pipe), not a results file"),
    ("deep sweep.json", lambda d: _only(d, {"sweep.json": DEEP, "sweep.csv": "point,status\n"}),
     "{d}/sweep.json: arrays or objects nested more than 64 levels deep: damaged or not "
     "written by bipcons"),
]


@pytest.mark.parametrize("damage, message", [c[1:] for c in READ_CASES], ids=[c[0] for c in READ_CASES])
def test_report_reads_back_through_the_guarded_reader(damage, message, run_folder, tmp_path, bipcons):
    import time
    d = _copy(run_folder, tmp_path)
    damage(d)
    t0 = time.perf_counter()
    code, lines = bipcons("report", d)
    assert (code, lines) == (2, [f"bipcons: error: {message.format(d=d)}"])
    assert time.perf_counter() - t0 < 5


def _nan_gain(d: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    t = pq.read_table(d / "timeseries.parquet")
    k = t.column_names.index("follower2.c")
    col = t.column(k).to_numpy().copy()
    col[3] = float("nan")
    pq.write_table(t.set_column(k, "follower2.c", pa.array(col)), d / "timeseries.parquet")


def _no_sample(d: Path):
    import pyarrow.parquet as pq
    t = pq.read_table(d / "timeseries.parquet")
    pq.write_table(t.slice(0, 0), d / "timeseries.parquet")
    _meta(d, n_samples=0)


RUN_CASES = [
    ("another scenario", lambda d: _meta(d, scenario="three_state"),
     "--run {d}: meta.json: scenario: a run of scenario 'three_state', not 'paper'"),
    ("another partition", lambda d: _meta(d, d=[1, -1, -1, -1]),
     "--run {d}: meta.json: d: the partition [1, -1, -1, -1] is not the scenario's [1, 1, -1, -1]"),
    ("another network", lambda d: _meta(d, links={"follower2->follower1": {"delay": 1, "loss": 0.0},
                                                  "follower1->follower2": {"delay": 1, "loss": 0.0}}),
     "--run {d}: meta.json: links: another network: follower1->follower2 not in the scenario's graph"),
    ("a word for h", lambda d: _meta(d, h="fast"),
     "--run {d}: meta.json: h: expected a finite number > 0 (the communication step), got 'fast'"),
    ("a bogus scheme", lambda d: _meta(d, scheme="warp"),
     "--run {d}: meta.json: scheme: expected 'jacobi' or 'gauss-seidel', got 'warp'"),
    ("a word for a delay", lambda d: _meta(d, links={"leader->follower1": {"delay": "x"}}),
     "--run {d}: meta.json: links.leader->follower1.delay: expected a whole number of steps in "
     "[0, 1e6], got 'x'"),
    ("a delay distribution", lambda d: _meta(d, links={"leader->follower1": {"delay": {"0": 0.5, "1": 0.5}}}),
     "--run {d}: meta.json: links.leader->follower1.delay: a delay distribution; the chart "
     "predicts runs whose links have fixed delays"),
    ("NaN gains", _nan_gain,
     "--run {d}: the gain follower2.c is nan at t = 0.03 s; the gains of a run must be finite to "
     "predict it"),
    ("no sample", _no_sample,
     "--run {d}: meta.json: n_samples: 0: a run without a sample cannot be predicted"),
]


@pytest.mark.parametrize("damage, message", [c[1:] for c in RUN_CASES], ids=[c[0] for c in RUN_CASES])
def test_stability_refuses_a_run_that_is_not_the_scenarios(damage, message, run_folder, tmp_path,
                                                          bipcons, monkeypatch):
    """Issue 26: a run of another scenario (or network, partition) was predicted, exit 0; a bad
    field of its meta.json gave a message naming neither the folder nor the field."""
    import bipcons.stability as S
    monkeypatch.setattr(S, "analyse", lambda *a, **k: pytest.fail("computed"))
    d = _copy(run_folder, tmp_path)
    damage(d)
    code, lines = bipcons("stability", P, "--out", tmp_path / "st", "--run", d)
    assert (code, lines) == (2, [f"bipcons: error: {message.format(d=d)}"])
    assert not (tmp_path / "st").exists()


def test_a_run_of_the_scenario_at_another_step_is_accepted(run_folder, tmp_path):
    """Leniency (documented): a run at another step of the same scenario is what --run is for
    (each run is predicted at its own step: README, `--run results/h5`)."""
    from bipcons.scenario import load
    from bipcons.stability import check_run
    d = _copy(run_folder, tmp_path)
    _meta(d, h=0.005)
    check_run(str(d), SimResult.read(d / "timeseries.parquet"), load(P))
