"""Send a signal at a random moment of a ``bipcons`` command, many times; check what is left.

    python bench/interrupts.py [--trials 20] [--signal INT|TERM|HUP] [--max-delay 15] \
        [--] run scenarios/paper.toml --no-plots
    python bench/interrupts.py --sweep [--trials 20] [--workers 2] [--engine local|dask] [--max-delay 15]
    python bench/interrupts.py --smoke      # one trial into a reference run: does it run

``--sweep``: one sweep of the paper scenario (40 points of 2 s, 2 at a time, ``--engine``
local: forked from the sweep's template, the default, or dask: an embedded LocalCluster; its
FMUs built into the output folder first, so that the moments fall in the sweep itself: the
points being checked, the template or the cluster starting, points running, points being stored), started again and again
(each time resuming it) and interrupted at a random moment each time. Each trial checks: exit
128 + signal within 2 s of the signal; no process left from the trial (a point's child or a
worker, found by the trial's own TMPDIR); nothing left in that TMPDIR. At the end the same
command, run once more, must finish with every point exactly once in ``sweep.csv``, all
complete. Prints one line per trial, then the counts and the stop times.

Each trial runs the command with ``--out`` a fresh folder, sends the signal after a uniformly
random delay in [min-delay, max-delay] s, waits, and checks: the exit status is 128 + signal;
``meta.json`` says ``status = "interrupted"``; the table opens and its last time equals
``meta.json``'s ``t_reached`` (and its sample count ``n_samples``); no ``bipcons_run_*`` folder
is left in TMPDIR. A run that finished before the signal came (exit 0), or whose signal came
after the last step while the complete results were written (exit 128 + signal, status
complete), is counted apart. Prints one line
per trial, then ``ok <k>/<n>``. Not a test (it takes minutes); the tests send signals too.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _default_signals() -> None:
    """In the child: SIGINT/SIGHUP as a terminal's process gets them, even when this benchmark
    runs as a background job (which starts with them ignored, and a command keeps a signal it
    was started ignoring)."""
    for s in (signal.SIGINT, signal.SIGHUP):
        signal.signal(s, signal.SIG_DFL)


def check(out: Path, code: int, signum: int, tmpdir: Path) -> str:
    """'' if the folder is consistent with an interrupted run, else what is wrong."""
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq
    if code != 128 + signum:
        return f"exit status {code}"
    if not (out / "meta.json").is_file():
        return "no meta.json"
    meta = json.loads((out / "meta.json").read_text())
    table = out / "timeseries.parquet"
    t = (pq.read_table(table) if table.exists() else
         pcsv.read_csv(out / "timeseries.csv")).column("time").to_numpy()
    if meta["status"] == "complete" and len(t) == meta["n_samples"]:
        return "complete"      # the signal came after the last step, while writing
    if meta["status"] != "interrupted":
        return f"status {meta['status']!r}"
    if len(t) != meta["n_samples"]:
        return f"{len(t)} rows but n_samples = {meta['n_samples']}"
    if not len(t) or abs(t[-1] - meta["t_reached"]) > 1e-9:
        return f"last time {t[-1] if len(t) else None} but t_reached = {meta['t_reached']}"
    left = list(tmpdir.glob("bipcons_run_*"))
    if left:
        return f"left {left[0]}"
    return ""


SWEEP = """name = "bench-interrupts"
scenario = "{paper}"
output = {{ stability = false }}
[[sweep]]
grid = {{ "run.t_end" = [{t_ends}] }}
"""


def _left_processes(tmpdir: Path) -> list[str]:
    """Processes started from a trial (their TMPDIR, or a path in it on the command line)."""
    from bipcons.sweep import processes_under
    return [f"{q.pid} {' '.join(q.info.get('cmdline') or [])[:80]}"
            for q in processes_under(tmpdir)]


def sweep_trials(a) -> None:
    """One sweep, interrupted ``a.trials`` times at random moments and resumed each
    time; then resumed to its end, which must hold every point exactly once."""
    import csv
    import shutil
    import statistics

    from bipcons.orchestrator import build_fmus
    from bipcons.scenario import load
    signum = getattr(signal, f"SIG{a.signal.upper().removeprefix('SIG')}")
    rng = random.Random(a.seed)
    n_points = a.points
    ok = late = left_procs = left_files = finished = 0
    stops = []
    with tempfile.TemporaryDirectory(prefix="bipcons_sig_") as work:
        work = Path(work)
        out, path = work / "out", work / "sweep.toml"
        out.mkdir()
        build_fmus(load(ROOT / "scenarios" / "paper.toml"), out / "fmus")   # not timed
        path.write_text(SWEEP.format(paper=ROOT / "scenarios" / "paper.toml", t_ends=", ".join(
            f"{a.point_t_end + k / 1000:g}" for k in range(n_points))))
        argv = [sys.executable, "-m", "bipcons.cli", "sweep", str(path), "--out", str(out),
                "--workers", str(a.workers), "--engine", a.engine, "--no-progress"]
        for k in range(a.trials):
            tmpdir = work / f"tmp{k}"
            tmpdir.mkdir()
            delay = rng.uniform(a.min_delay, a.max_delay)
            p = subprocess.Popen(argv, cwd=ROOT, env=dict(os.environ, TMPDIR=str(tmpdir)),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                 preexec_fn=_default_signals)
            try:
                p.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                p.send_signal(signum)
            t0 = time.monotonic()
            err = p.communicate()[1].strip().splitlines()
            took = time.monotonic() - t0
            if p.returncode == 0:
                finished += 1
                print(f"trial {k + 1}: the sweep finished before the signal ({delay:.2f} s)")
                break
            time.sleep(0.5)      # a point's child would end within 0.2 s of its worker
            procs = _left_processes(tmpdir)
            files = sorted(q.name for q in tmpdir.iterdir())
            good = p.returncode == 128 + signum and took <= 2.0
            ok += good
            late += p.returncode == 128 + signum and took > 2.0
            left_procs += len(procs)
            left_files += len(files)
            stops.append(took)
            done = 0
            if (out / "sweep.csv").is_file():
                with open(out / "sweep.csv", newline="") as fh:
                    done = len(list(csv.DictReader(fh)))
            print(f"trial {k + 1}: signal after {delay:.2f} s, exit {p.returncode} {took:.2f} s "
                  f"after it; processes left {len(procs)}, TMPDIR left {files}; {done} of "
                  f"{n_points} points done; {err[-1][16:110] if err else ''}", flush=True)
            shutil.rmtree(tmpdir, ignore_errors=True)
        tmpdir = work / "tmp-final"
        tmpdir.mkdir()
        again = subprocess.run(argv, cwd=ROOT, env=dict(os.environ, TMPDIR=str(tmpdir)),
                               capture_output=True, text=True)
        with open(out / "sweep.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        once = (again.returncode == 0 and sorted(int(r["point"]) for r in rows)
                == list(range(n_points)) and {r["status"] for r in rows} == {"complete"})
        print(f"final resume: exit {again.returncode}; {len(rows)} rows, "
              f"{'every point exactly once, all complete' if once else 'NOT every point once'}"
              f"; {again.stdout.strip().splitlines()[0] if again.stdout.strip() else again.stderr[-200:]}")
    n = len(stops)
    print(f"exits {128 + signum} within 2 s: {ok}/{n} (later: {late}); processes left: "
          f"{left_procs}; temporary leftovers: {left_files}; resume with every point once: "
          f"{'yes' if once else 'no'}; finished before a signal: {finished}")
    if stops:
        print(f"stop time after the signal: median {statistics.median(stops):.2f} s, max "
              f"{max(stops):.2f} s")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sweep", action="store_true", help="signals into a sweep")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--engine", choices=("local", "dask"), default="local", help="--sweep: the sweep's engine")
    ap.add_argument("--points", type=int, default=40, help="--sweep: points of the sweep")
    ap.add_argument("--point-t-end", type=float, default=2.0,
                    help="--sweep: horizon of each point [s]")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--signal", default="INT")
    ap.add_argument("--min-delay", type=float, default=1.0)
    ap.add_argument("--max-delay", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--smoke", action="store_true",
                    help="one trial, a signal after 1 s into a short reference run, to check "
                         "that the script runs")
    ap.add_argument("command", nargs="*", default=["run", "scenarios/paper.toml", "--no-plots"])
    a = ap.parse_args(argv)
    if a.smoke:
        a.sweep, a.trials, a.min_delay, a.max_delay = False, 1, 1.0, 1.0
        a.command = ["reference", "scenarios/paper.toml", "--no-plots", "--no-progress"]
    if a.sweep:
        return sweep_trials(a)
    signum = getattr(signal, f"SIG{a.signal.upper().removeprefix('SIG')}")
    rng = random.Random(a.seed)
    ok = finished = 0
    with tempfile.TemporaryDirectory(prefix="bipcons_sig_") as work:
        work = Path(work)
        tmpdir = work / "tmp"
        tmpdir.mkdir()
        env = dict(os.environ, TMPDIR=str(tmpdir))
        for k in range(a.trials):
            out = work / f"out{k}"
            delay = rng.uniform(a.min_delay, a.max_delay)
            argv = [sys.executable, "-m", "bipcons.cli", *a.command, "--out", str(out)]
            if a.command[0] == "run":
                argv += ["--fmu-dir", str(work / "fmus")]
            p = subprocess.Popen(argv,
                                 cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals)
            t0 = time.monotonic()
            try:
                p.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                p.send_signal(signum)
            err = p.communicate()[1].strip().splitlines()
            wall = time.monotonic() - t0
            if p.returncode == 0:
                finished += 1
                print(f"trial {k + 1}: finished before the signal ({delay:.2f} s)")
                continue
            why = check(out, p.returncode, signum, tmpdir)
            if why == "complete":
                finished += 1
                print(f"trial {k + 1}: signal after {delay:.2f} s came while writing: exit "
                      f"{p.returncode}, the complete results written")
                continue
            ok += not why
            print(f"trial {k + 1}: signal after {delay:.2f} s, exit {p.returncode} after "
                  f"{wall:.2f} s: {why or 'ok'}; {err[-1] if err else ''}")
    print(f"ok {ok}/{a.trials - finished} (finished before the signal, or signal while writing "
          f"the complete results: {finished})")


if __name__ == "__main__":
    main()
