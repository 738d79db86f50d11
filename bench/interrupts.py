"""Send a signal at a random moment of a ``bipcons`` command, many times; check what is left.

    python bench/interrupts.py [--trials 20] [--signal INT|TERM|HUP] [--max-delay 15] \
        [--] run scenarios/paper.toml --no-plots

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


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--signal", default="INT")
    ap.add_argument("--min-delay", type=float, default=1.0)
    ap.add_argument("--max-delay", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("command", nargs="*", default=["run", "scenarios/paper.toml", "--no-plots"])
    a = ap.parse_args(argv)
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
                                 stderr=subprocess.PIPE, text=True)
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
