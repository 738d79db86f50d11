"""Sweeps with no door left open (issue 14): points counted before they are expanded and
deduplicated, every bad value refused before anything runs, the output folder checked and
locked, the embedded Dask cluster reachable only from this process (127.0.0.1, TLS, no
dashboard), FMUs shipped with their hash into a private folder, ``--scheduler`` over TLS, and a
signal that stops a Dask sweep within 2 s with no orphan and no temporary folder left."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bipcons import sweep as W
from bipcons.outdir import SWEEP, OutputDir

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def _sweep(tmp_path, body: str, *, t_end: float = 0.05, name: str = "s.toml", stab=False) -> Path:
    path = tmp_path / name
    path.write_text(f'scenario = "{PAPER}"\noutput = {{ stability = {str(stab).lower()} }}\n'
                    f'[set]\n"run.t_end" = {t_end}\n{body}\n')
    return path


@pytest.fixture(scope="session")
def paper_fmus(tmp_path_factory):
    """The FMUs a sweep of the base paper scenario builds (points varying only run
    settings share them), built once; copied into a sweep's folder to save the build."""
    from bipcons.orchestrator.run import run_fmus
    from bipcons.scenario import load
    d = tmp_path_factory.mktemp("paper_fmus")
    run_fmus(load(PAPER), d)
    return d


def _seeded(tmp_path, paper_fmus, name: str = "o") -> Path:
    import shutil
    out = tmp_path / name
    out.mkdir()
    shutil.copytree(paper_fmus, out / "fmus")
    return out


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _cli(*args, env=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "bipcons.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, check=False,
                          env=env)


def _our_processes(tmp: Path) -> list[str]:
    """Processes still running from this test's TMPDIR (a point's child, a worker)."""
    return [f"{q.pid} {' '.join(q.info.get('cmdline') or [])[:120]}"
            for q in W.processes_under(tmp)]


# --------------------------------------------------------------------------- the points
def test_duplicate_points_run_once_and_say_so(tmp_path, paper_fmus):
    """The issue: ``points = [{step=0.002}, {step=0.002}, {step=0.001}]`` gave 2 rows and
    "ran 3"; resume then deleted the duplicates' folder while a row pointed at it."""
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "run.t_end" = 0.06 }, { "run.t_end" = 0.06 }, '
                            '{ "run.t_end" = 0.05 }]')
    spec = W.load(path)
    assert [p.settings["run.t_end"] for p in spec.points] == [0.06, 0.05]
    assert spec.duplicates_line() == (
        f"{path}: 1 point of the file repeats an earlier one and runs once (point 1 = point 0 "
        "(run.t_end = 0.06)); 2 distinct points")
    p = _cli("sweep", path, "--out", _seeded(tmp_path, paper_fmus), "--workers", "0",
             "--no-progress")
    assert p.returncode == 0, p.stderr
    assert p.stderr.splitlines()[:2] == [      # the first line: how the points run
        f"sweep {spec.name}: 2 of 2 points to run in this process, one after the other (--workers 0: "
        "no process per point)", spec.duplicates_line()]
    assert "2 points (2 complete); ran 2, skipped 0" in p.stdout
    rows = _csv(tmp_path / "o" / "sweep.csv")
    assert len(rows) == 2 and all((tmp_path / "o" / r["folder"] / "row.json").is_file()
                                  for r in rows)
    saved = json.loads((tmp_path / "o" / "sweep.json").read_text())
    assert saved["duplicates"] == [{"point": 1, "repeats": 0, "settings": "run.t_end = 0.06"}]
    again = _cli("sweep", path, "--out", tmp_path / "o", "--workers", "0", "--no-progress")
    assert "ran 0, skipped 2" in again.stdout
    assert all((tmp_path / "o" / r["folder"] / "row.json").is_file()
               for r in _csv(tmp_path / "o" / "sweep.csv"))


def test_a_million_points_are_refused_at_once_with_the_count(tmp_path):
    """The issue: a 10^6-point grid printed nothing for 150 s while memory passed 1.1 GB."""
    grid = ", ".join(f'"gains.{k}" = [{", ".join(str(1 + i / 100) for i in range(100))}]'
                     for k in ("c0", "tau2", "alpha1"))
    path = _sweep(tmp_path, f"[[sweep]]\ngrid = {{ {grid} }}")
    t0 = time.monotonic()
    p = _cli("sweep", path, "--out", tmp_path / "o")
    assert time.monotonic() - t0 < 20
    assert (p.returncode, p.stderr) == (2, (
        f"bipcons: error: {path}: the sweep has 1,000,000 points (sweep[0]: grid 100 x 100 x "
        "100), more than the limit of 10,000: split it into several sweeps or raise "
        "--max-points\n"))
    assert not (tmp_path / "o").exists()


def test_max_points_is_an_option(tmp_path):
    path = _sweep(tmp_path, '[[sweep]]\ngrid = { "communication.h" = [0.001, 0.002] }\n'
                            '[[sweep]]\npoints = [{ "gains.c0" = 1.5 }]')
    with pytest.raises(W.SweepError) as e:
        W.load(path, max_points=2)
    assert str(e.value) == (f"{path}: the sweep has 3 points (sweep[0]: grid 2; sweep[1]: "
                            "points 1), more than the limit of 2: split it into several sweeps "
                            "or raise --max-points")
    assert len(W.load(path, max_points=3).points) == 3
    p = _cli("sweep", path, "--out", tmp_path / "o", "--max-points", "2")
    assert p.returncode == 2 and "more than the limit of 2" in p.stderr


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_the_base_scenario_goes_through_the_guarded_reader(kind, tmp_path):
    """The issue: a FIFO as base scenario blocked forever, /dev/zero ate memory."""
    base = tmp_path / "base.toml"
    if kind == "fifo":
        os.mkfifo(base)
    else:
        base = Path("/dev/zero")
    path = tmp_path / "s.toml"
    path.write_text(f'scenario = "{base}"\n')
    p = _cli("sweep", path, "--out", tmp_path / "o", timeout=60)
    what = "a FIFO (named pipe)" if kind == "fifo" else "a character device"
    assert (p.returncode, p.stderr) == (2, f"bipcons: error: {path}: scenario: {base}: is {what}, "
                                           "not a scenario file\n")


def test_a_bad_value_is_refused_before_anything_runs(tmp_path):
    """The issue: ``communication.delay = 2^63-1`` became an "error" row with exit 0."""
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "communication.h" = 0.002 }, '
                            '{ "communication.delay" = 9223372036854775807 }]')
    p = _cli("sweep", path, "--out", tmp_path / "o", "--workers", "0")
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.startswith(
        f"bipcons: error: {path}: point 1 (run.t_end = 0.05, communication.delay = "
        "9223372036854775807): communication.delay = 9223372036854775807 steps: the delayed "
        "links would need about 1.33e+09 TB of memory (18 connections x "
        "9,223,372,036,854,775,807 steps x 8 bytes) but about ")
    assert p.stderr.endswith(" is available; a delay counts whole communication steps\n")
    assert not (tmp_path / "o").exists()


def test_too_many_steps_in_a_point_is_refused_before_anything_runs(tmp_path):
    """A point's run setting (``run.t_end``) checked as the master will, at load time."""
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "communication.h" = 1e-6 }]',
                  t_end=2000.0)
    with pytest.raises(W.SweepError) as e:
        W.load(path)
    assert str(e.value) == (f"{path}: point 0 (run.t_end = 2000.0, communication.h = 1e-06): "
                            "t_end = 2000 s with the communication step h = 1e-06 s is 2e+09 "
                            "steps; at most 1e+09 are allowed: use a larger h or a shorter "
                            "horizon")


def test_a_long_sweep_announces_its_estimate(tmp_path):
    """Ten points of 1000 s at 1 ms: 1e6 steps x 9 FMUs x 14.1 us = 127 s each, plus 0.61 s
    to start each point's process, on 2 workers."""
    spec = W.load(_sweep(tmp_path, '[[sweep]]\ngrid = { "gains.c0" = [1.0, 1.1, 1.2, 1.3, '
                                   '1.4, 1.5, 1.6, 1.7, 1.8, 1.9] }', t_end=1000.0))
    lines = []
    W._announce(spec, list(range(10)), 2, lines.append)
    assert lines == ["sweep: estimated 11 min on 2 workers for 10 points (21 min of "
                     "co-simulation from bench/cosim.py's cost per FMU-step, 0.61 s per point "
                     "to start its process)"]
    lines.clear()
    W._announce(spec, [0, 1], 2, lines.append)             # 2.4 minutes: nothing to say
    assert lines == []


# --------------------------------------------------------------------------- the output folder
def test_a_folder_of_the_users_files_is_refused_and_kept(tmp_path):
    """The issue: a user's sweep.csv and figures/ were overwritten."""
    out = tmp_path / "o"
    (out / "figures").mkdir(parents=True)
    (out / "sweep.csv").write_text("my,own,table\n1,2,3\n")
    (out / "figures" / "mine.png").write_bytes(b"png")
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "communication.h" = 0.002 }]')
    p = _cli("sweep", path, "--out", out, "--workers", "0")
    assert (p.returncode, p.stderr) == (2, (
        f"bipcons: error: --out {out}: holds files bipcons did not write (figures, sweep.csv "
        "without sweep.json); bipcons sweep writes only its own files there: choose a new or "
        "empty folder\n"))
    assert (out / "sweep.csv").read_text() == "my,own,table\n1,2,3\n"
    assert sorted(p.name for p in out.rglob("*")) == ["figures", "mine.png", "sweep.csv"]


def test_a_second_sweep_on_the_same_folder_fails_at_once(tmp_path):
    """The issue: two sweeps on one --out both exited 0, 6 points ran twice."""
    out = tmp_path / "o"
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "communication.h" = 0.002 }]')
    with OutputDir(out, SWEEP):                 # the first sweep holds the folder
        p = _cli("sweep", path, "--out", out, "--workers", "0")
    assert (p.returncode, p.stderr) == (2, (
        f"bipcons: error: --out {out}: another bipcons process is writing there (it holds "
        f"{tmp_path / '.o.lock'}); wait for it or choose another folder\n"))


def test_resume_with_a_damaged_row_is_one_line(tmp_path, paper_fmus):
    """The issue: resume with a row.json holding [] ended in AttributeError."""
    out = _seeded(tmp_path, paper_fmus)
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "run.t_end" = 0.05 }]')
    assert _cli("sweep", path, "--out", out, "--workers", "0").returncode == 0
    [row] = list(out.glob("points/*/row.json"))
    row.write_text("[]")
    p = _cli("sweep", path, "--out", out, "--workers", "0")
    assert (p.returncode, p.stderr) == (2, (
        f"bipcons: error: {row}: an array, expected the JSON object of a bipcons sweep row; "
        f"remove {row.parent} to run that point again\n"))


# --------------------------------------------------------------------------- Dask without open doors
def _listening(pids: set[int]) -> list[str]:
    import psutil
    return sorted(f"{c.laddr.ip}:{c.laddr.port}" for c in psutil.net_connections(kind="tcp")
                  if c.status == psutil.CONN_LISTEN and c.pid in pids)


def _tree() -> set[int]:
    import psutil
    me = psutil.Process()
    return {me.pid, *(p.pid for p in me.children(recursive=True))}


@pytest.mark.parametrize("dashboard", [False, True])
def test_the_embedded_cluster_answers_only_this_process_on_127_0_0_1(dashboard):
    """The issue: the dashboard listened on 0.0.0.0 and any local process could connect to
    the scheduler and run code in a worker."""
    import urllib.error
    import urllib.request

    from distributed import Client
    lines = []
    with W.engine.dask_client(workers=1, scheduler=None, security=None, dashboard=dashboard,
                   notice=lines.append) as (client, engine, alive, local):
        address = client.scheduler.address
        sockets = _listening(_tree())
        assert address.startswith("tls://127.0.0.1:") and local and alive()
        assert sockets and all(s.startswith("127.0.0.1:") for s in sockets), sockets
        http = client.scheduler_info()["services"]["dashboard"]
        url = f"http://127.0.0.1:{http}"
        assert urllib.request.urlopen(f"{url}/health", timeout=10).read() == b"ok"
        if dashboard:
            assert engine["dashboard"].startswith("http://127.0.0.1:")
            assert lines == [f"sweep: the Dask dashboard is at {engine['dashboard']} (this "
                             "host only)"]
            assert urllib.request.urlopen(f"{url}/status", timeout=10).status == 200
        else:
            assert "dashboard" not in engine and lines == []
            for route in ("/status", "/info/main/workers.html", "/json/counts.json"):
                with pytest.raises(urllib.error.HTTPError) as e:
                    urllib.request.urlopen(f"{url}{route}", timeout=10)
                assert e.value.code == 404
        with pytest.raises(Exception):     # noqa: B017 - no credentials: no connection
            Client(address.replace("tls://", "tcp://"), timeout="3s")
        with pytest.raises(Exception):     # noqa: B017
            Client(address, timeout="3s")


def test_the_shipped_fmus_go_into_a_private_folder_checked_by_hash(tmp_path):
    spec = W.load(_sweep(tmp_path, '[[sweep]]\npoints = [{ "communication.h" = 0.002 }]'))
    blob = {"bipcons_leader_x.fmu": b"fmu bytes"}
    row, files = W.remote_point(W.engine.point_task(spec, 0), blob, {"bipcons_leader_x.fmu": "0" * 64})
    assert files == {} and row["status"] == "error"
    assert row["message"] == ("the FMU bipcons_leader_x.fmu shipped to the worker has SHA-256 "
                              f"{hashlib.sha256(b'fmu bytes').hexdigest()[:12]}, the task expects 000000000000")
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    assert W.engine.private_fmus(shared, blob, {}) == (f"the temporary folder {shared} is not private "
                                                f"(owner {os.getuid()}, mode 777)")


def test_the_sweeps_fmus_come_from_the_users_cache_checked_by_hash(tmp_path, paper_fmus, monkeypatch):
    """A sweep copies the FMUs from the user's FMU cache (BIPCONS_FMU_CACHE) into DIR/fmus with
    the hash of the bytes copied, instead of building them in every folder; a damaged copy in
    DIR/fmus is replaced, a good one (a resumed sweep) kept; the cache's own damaged FMU would
    be rebuilt by build_fmu, never copied (its sidecar is checked first)."""
    import shutil

    from bipcons.fmus.build import verify
    cache = tmp_path / "cache"
    shutil.copytree(paper_fmus, cache)
    monkeypatch.setenv("BIPCONS_FMU_CACHE", str(cache))
    spec = W.load(_sweep(tmp_path, '[[sweep]]\npoints = [{ "run.t_end" = 0.02 }]'))
    with OutputDir(tmp_path / "o", SWEEP) as od:
        paths = W._build_fmus(spec, [0], od)
        assert sorted(paths) == sorted(p.name for p in cache.glob("*.fmu")) and len(paths) == 4
        for name, path in paths.items():
            assert path == tmp_path / "o" / "fmus" / name and verify(path) == ""
            assert path.read_bytes() == (cache / name).read_bytes()
        first = sorted(paths)[0]
        (tmp_path / "o" / "fmus" / first).write_bytes(b"damaged")       # its sidecar no longer matches
        kept = {n: p.stat().st_mtime_ns for n, p in paths.items() if n != first}
        again = W._build_fmus(spec, [0], od)
        assert verify(again[first]) == "" and again[first].read_bytes() == (cache / first).read_bytes()
        assert {n: again[n].stat().st_mtime_ns for n in kept} == kept   # not rewritten


def test_a_zombie_counts_as_ended_when_a_sweep_stops():
    """Stopping the embedded cluster waited 1 s for the worker's templates: killed, they are
    zombies their (killed) worker never reaps, which psutil.wait_procs waits on until its
    timeout. A zombie is dead: the wait ends at once."""
    import psutil
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    q = psutil.Process(p.pid)
    deadline = time.monotonic() + 30
    while q.status() != psutil.STATUS_ZOMBIE:         # exited, not reaped
        assert time.monotonic() < deadline
        time.sleep(0.01)
    t0 = time.monotonic()
    W.engine._wait_dead([q], timeout=5.0)
    assert time.monotonic() - t0 < 1.0
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    t0 = time.monotonic()
    W.engine._wait_dead([psutil.Process(live.pid)], timeout=0.3)     # a live one: the timeout
    assert time.monotonic() - t0 >= 0.3
    live.kill()
    live.wait()
    p.wait()


def test_a_planted_shared_fmu_folder_is_never_read(tmp_path, paper_fmus):
    """The issue: workers took FMUs from ``$TMPDIR/bipcons-sweep-fmus-<uid>``, whoever made
    it; an altered FMU with a matching ``.sha256`` there ran inside a root sweep. Now each
    task writes the shipped bytes into its own private folder and checks them by the hash
    sent with the task; the planted folder is not even looked at."""
    spec = W.load(_sweep(tmp_path, '[[sweep]]\npoints = [{ "run.t_end" = 0.05 }]'))
    blob = {p.name: p.read_bytes() for p in paper_fmus.glob("*.fmu")}
    tmp = tmp_path / "tmp"
    planted = tmp / f"bipcons-sweep-fmus-{os.getuid()}"
    planted.mkdir(parents=True)
    os.chmod(planted, 0o777)
    for name in blob:
        (planted / name).write_bytes(b"an altered FMU")
        (planted / f"{name}.sha256").write_text(f"{hashlib.sha256(b'an altered FMU').hexdigest()}  {name}\n")
    before = {p.name: p.read_bytes() for p in planted.iterdir()}
    code = ("import pickle, sys; from bipcons import sweep as W; "
            "task, blob = pickle.loads(sys.stdin.buffer.read()); "
            "row, files = W.remote_point(task, blob); "
            "print(row['status'], sorted(files)[:2])")
    import pickle
    p = subprocess.run([sys.executable, "-c", code], input=pickle.dumps((W.engine.point_task(spec, 0), blob)),
                       capture_output=True, cwd=ROOT, env=dict(os.environ, TMPDIR=str(tmp)),
                       timeout=300)
    assert p.returncode == 0, p.stderr.decode()
    assert p.stdout.decode().split()[0] == "complete"
    assert {q.name: q.read_bytes() for q in planted.iterdir()} == before
    assert sorted(q.name for q in tmp.iterdir()) == [planted.name]   # the task's folder: gone


def _pem_files(folder: Path, security) -> dict:
    out = {}
    for name, pem in (("ca", security.tls_ca_file), ("cert", security.tls_client_cert),
                      ("key", security.tls_client_key)):
        (folder / f"{name}.pem").write_text(pem)
        out[name] = folder / f"{name}.pem"
    return out


def test_scheduler_over_tls(tmp_path, paper_fmus):
    """``--scheduler tls://...`` with the cluster's CA, certificate and key (generated here
    with ``Security.temporary()``, i.e. the ``cryptography`` package); without them the
    scheduler cannot be reached."""
    import logging

    from distributed import LocalCluster
    from distributed.security import Security
    sec = Security.temporary()
    pem = _pem_files(tmp_path, sec)
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "run.t_end" = 0.05 }, { "run.t_end" = 0.06 }]')
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, security=sec,
                      silence_logs=logging.ERROR) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tls://")
        p = _cli("sweep", path, "--out", _seeded(tmp_path, paper_fmus), "--scheduler", address,
                 "--tls-ca-file",
                 pem["ca"], "--tls-cert", pem["cert"], "--tls-key", pem["key"], "--no-progress")
        assert p.returncode == 0, p.stderr
        assert f"2 points (2 complete); ran 2, skipped 0 already finished; dask {address}" in p.stdout
        table = W.run_sweep(path, _seeded(tmp_path, paper_fmus, "api"), scheduler=address,
                            security=sec, figures=False)
        assert [r["status"] for r in table] == ["complete", "complete"]
    p = _cli("sweep", path, "--out", tmp_path / "x", "--tls-cert", pem["cert"])
    assert (p.returncode, p.stderr) == (2, "bipcons: error: --tls-ca-file, --tls-cert and "
                                           "--tls-key go with --scheduler tls://...; the embedded "
                                           "cluster always uses TLS with temporary credentials\n")


# --------------------------------------------------------------------------- signals
FOUR = '[[sweep]]\ngrid = { "run.t_end" = [3.0, 3.1, 3.2, 3.3] }'


def _signal_sweep(tmp_path, path, out, *, workers: str, when, sig=signal.SIGINT,
                  group: bool = False, engine: str = "local"):
    """Run ``bipcons sweep`` with its own TMPDIR, send ``sig`` when ``when(out)`` holds;
    return (exit status, seconds from the signal to the exit, stderr)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir(exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "bipcons.cli", "sweep", str(path), "--out",
                             str(out), "--workers", workers, "--engine", engine, "--no-progress"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, TMPDIR=str(tmp)), start_new_session=group)
    deadline = time.monotonic() + 300
    while proc.poll() is None and not when(out):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()
    t0 = time.monotonic()
    os.killpg(proc.pid, sig) if group else proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, time.monotonic() - t0, err, tmp


def _rows(out) -> int:
    return len(_csv(out / "sweep.csv")) if (out / "sweep.csv").is_file() else 0


def _running_points(tmp: Path) -> bool:
    """A point's task folder: on an embedded Dask worker, or in a local sweep's folder."""
    return any(True for pattern in ("bipcons_dask_*/tmp/bipcons_point_*/task.pkl",
                                    "bipcons_sweep_*/bipcons_point_*/task.pkl") for _ in tmp.glob(pattern))


@pytest.mark.parametrize("group,engine", [(False, "local"), (False, "dask"),
                                          pytest.param(True, "local", marks=pytest.mark.slow),
                                          pytest.param(True, "dask", marks=pytest.mark.slow)],
                         ids=["kill", "kill-dask", "terminal", "terminal-dask"])
def test_sigint_stops_a_dask_sweep_within_2_s_cleanly_and_resume_runs_the_rest(tmp_path, group,
                                                                               engine, paper_fmus):
    """The issue: SIGINT into a Dask sweep exited 130 or 1, 3.6-6 s after the signal, left an
    orphan point process (PPID 1) and bipcons_point_* folders. Now: the signal while points
    run (``terminal``: to the whole process group, as Ctrl-C does) exits 130 within 2 s (3 s
    allowed here on a shared machine; ``bench/interrupts.py --sweep`` measures it), no
    process and no temporary folder is left, and the same command finishes every point once;
    on the default engine (the points forked from the sweep's template) and on Dask."""
    out = _seeded(tmp_path, paper_fmus)
    path = _sweep(tmp_path, FOUR)
    code, took, err, tmp = _signal_sweep(tmp_path, path, out, workers="2",
                                         when=lambda o: _running_points(tmp_path / "tmp"),
                                         group=group, engine=engine)
    assert code == 130, err
    assert took < 3.0, took
    assert err.strip().splitlines()[-1].startswith("bipcons: error: sweep interrupted by SIGINT")
    assert "Traceback" not in err
    time.sleep(0.5)
    assert _our_processes(tmp) == []
    assert list(tmp.iterdir()) == []
    done = _rows(out)
    again = _cli("sweep", path, "--out", out, "--workers", "2", "--no-progress",
                 env=dict(os.environ, TMPDIR=str(tmp)))
    assert again.returncode == 0, again.stderr
    assert f"ran {4 - done}, skipped {done} already finished" in again.stdout
    rows = _csv(out / "sweep.csv")
    assert sorted(int(r["point"]) for r in rows) == list(range(4))
    assert {r["status"] for r in rows} == {"complete"}
    assert list(tmp.iterdir()) == []


def test_a_killed_worker_leaves_no_orphan_and_no_folder(tmp_path, paper_fmus):
    """A point's child watches its worker: when the worker dies (SIGKILL), the child ends
    and removes the task's temporary folder within a second."""
    spec = W.load(_sweep(tmp_path, '[[sweep]]\npoints = [{ "run.t_end" = 60.0 }]'))
    blob = {p.name: p.read_bytes() for p in paper_fmus.glob("*.fmu")}
    import pickle
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    code = ("import pickle, sys; from bipcons import sweep as W; "
            "task, blob = pickle.loads(sys.stdin.buffer.read()); W.remote_point(task, blob)")
    worker = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, cwd=ROOT,
                              env=dict(os.environ, TMPDIR=str(tmp)))
    worker.stdin.write(pickle.dumps((W.engine.point_task(spec, 0), blob)))
    worker.stdin.close()
    deadline = time.monotonic() + 120
    while not list(tmp.glob("bipcons_point_*/out")):
        assert time.monotonic() < deadline and worker.poll() is None
        time.sleep(0.05)
    time.sleep(1.0)                                  # the child is stepping now
    import psutil
    kids = psutil.Process(worker.pid).children(recursive=True)
    assert any(os.getsid(k.pid) == k.pid for k in kids)     # the point, in its own session
    worker.kill()
    worker.wait()
    deadline = time.monotonic() + 3
    while (_our_processes(tmp) or list(tmp.iterdir())) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _our_processes(tmp) == [] and list(tmp.iterdir()) == []


def _patched_sweep(tmp_path, target: str, argv: list, *, sleep: bool):
    """``bipcons sweep ARGV`` in a child in which ``target`` (``module:function`` or
    ``module:Class.method``) first touches a file, then (``sleep``) sleeps or runs: the test
    signals the sweep there. Returns (exit status, seconds from the signal, stderr)."""
    ready = tmp_path / "ready"
    module, attr = target.split(":")
    owner, _, name = attr.rpartition(".")
    code = "\n".join([
        "import importlib, pathlib, time",
        f"M = importlib.import_module({module!r})",
        f"O = getattr(M, {owner!r}) if {owner!r} else M",
        f"real = getattr(O, {name!r})",
        "def patched(*a, **k):",
        f"    pathlib.Path({str(ready)!r}).touch()",
        "    time.sleep(60)" if sleep else "    pass",
        "    return real(*a, **k)",
        f"setattr(O, {name!r}, patched)",
        "from bipcons.cli import main",
        f"main({['sweep', *map(str, argv), '--no-progress']!r})"])
    p = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not ready.exists():
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.02)
    time.sleep(0.2)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    return p.returncode, time.monotonic() - t0, err


def test_sigint_during_a_serial_sweeps_charts_stops_it(tmp_path, paper_fmus):
    """The issue: a serial sweep ignored SIGINT while it computed the stability charts (91 s
    more, exit 0)."""
    out = _seeded(tmp_path, paper_fmus)
    path = _sweep(tmp_path, '[[sweep]]\ngrid = { "run.t_end" = [0.3, 0.4] }', stab=True)
    code, took, err = _patched_sweep(tmp_path, "bipcons.stability:analyse",
                                     [path, "--out", out, "--workers", "0"], sleep=True)
    assert code == 130 and took < 3.0, (took, err)
    assert err.strip().splitlines()[-1] == (
        "bipcons: error: sweep interrupted by SIGINT; run the same command again to resume; "
        f"finished points are in {out / 'sweep.csv'}")
    assert _rows(out) == 2 and not (out / "stability").exists()
    assert sorted(p.name for p in out.iterdir()) == ["engine.json", "fmus", "points", "sweep.csv",
                                                     "sweep.json"]


def test_sigint_in_the_last_point_of_a_serial_sweep_is_not_exit_0(tmp_path, paper_fmus):
    """The issue: a serial sweep exited 0 when the signal landed in its last point. The
    signal comes while the co-simulation steps (it stops at the next communication point)."""
    out = _seeded(tmp_path, paper_fmus)
    path = _sweep(tmp_path, '[[sweep]]\npoints = [{ "run.t_end" = 30.0 }]')
    code, took, err = _patched_sweep(
        tmp_path, "bipcons.orchestrator.execution:Execution.run_until",
        [path, "--out", out, "--workers", "0"], sleep=False)
    assert code == 130 and took < 3.0, (took, err)
    assert err.strip().splitlines()[-1] == (
        "bipcons: error: sweep interrupted by SIGINT after 1 of 1 points to run; run the same "
        f"command again to resume; finished points are in {out / 'sweep.csv'}")
    [row] = _csv(out / "sweep.csv")
    assert row["status"] == "interrupted" and float(row["t_reached"]) < 30   # runs again
