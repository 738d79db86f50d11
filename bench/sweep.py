"""Benchmark: an 8-point sweep on a LocalCluster of 2 workers against the serial path, in one run.

    python bench/sweep.py [--t-end 100] [--workers 2] [--repeat 2] [--scenario PATH] [--smoke]

The sweep is the paper scenario, both schemes x tau2 in {0.05, 0.1, 0.15, 0.2} at h = 1 ms
(eight co-simulations of ``--t-end`` seconds each). Into fresh folders, alternating
``--repeat`` times: serially in this process (``workers=0``), then on an embedded
``LocalCluster`` (``--workers`` processes, one thread each, every point in a fresh child process
of a worker); the best of each is compared. The distributed wall time includes starting and
stopping the cluster and shipping the FMUs. Each round also prints the CPU seconds used and the
share of the machine that they represent (other processes on a shared machine take the rest).
The rows of the two runs must agree (except ``wall_s``). Also printed: the cluster's start + stop
time, and the cost of the child process per point (a 0.01 s point run in a child minus the same
point in-process), forked from the worker's template and as a new interpreter. On a
2-core machine the ideal speedup is 2; the target is >= 1.8. Last line ``speedup <x>``.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from bipcons import sweep as W

ROOT = Path(__file__).resolve().parent.parent

SWEEP = """
name = "bench-sweep"
scenario = "{scenario}"
[set]
"reference.t_end" = {t_end}
[[sweep]]
grid = {{ "communication.scheme" = ["jacobi", "gauss-seidel"], "gains.tau2" = [0.05, 0.1, 0.15, 0.2] }}
"""


def _rows(path):
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(fh)]


def child_overhead(spec, tmp: Path, mode: str = "fork") -> float:
    """Seconds a point's process adds to one point (best of 3): a 0.01 s run in it and in this
    process. ``mode``: forked from the worker's template, or ``exec`` (a new interpreter)."""
    from bipcons.orchestrator.run import run_fmus
    from bipcons.sweep import pointproc
    os.environ[pointproc.MODE_VARIABLE] = mode
    tmp.mkdir(exist_ok=True)
    short = W.loads(SWEEP_SHORT.format(scenario=spec.scenario_path), path=str(tmp / "short.toml"))
    fmu = tmp / "fmus"
    blob = {n: p.read_bytes() for n, p in run_fmus(short.scenarios[0], fmu).items()}
    inproc, child = [], []
    for k in range(3):
        t = time.perf_counter()
        W.run_point(short.scenarios[0], short.points[0], tmp / f"in{k}", fmu_dir=fmu)
        inproc.append(time.perf_counter() - t)
        t = time.perf_counter()
        row, _ = W.remote_point(W.engine.point_task(short, 0), blob)
        assert row["status"] == "complete", row
        child.append(time.perf_counter() - t)
    return min(child) - min(inproc)


SWEEP_SHORT = """
scenario = "{scenario}"
[set]
"reference.t_end" = 0.01
"""


def cluster_start_stop(workers: int) -> float:
    """Start and stop the sweep's own embedded cluster (TLS, its worker processes)."""
    t = time.perf_counter()
    with W.engine.dask_client(workers=workers, scheduler=None, security=None, dashboard=False,
                   notice=None) as (client, *_):
        client.submit(sum, [1, 2]).result()
    return time.perf_counter() - t


def _cpu() -> float:
    """CPU seconds of this process and of its waited-for children (the cluster's workers,
    joined when it closes, and through them every point's child process)."""
    import resource
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=100.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2, help="alternate serial/dask this many times")
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--smoke", action="store_true",
                    help="the smallest setting (2 points of 20 ms, one round, one worker, no "
                         "overhead measurements), to check that the script runs")
    args = ap.parse_args(argv)
    if args.smoke:
        args.t_end, args.repeat, args.workers = 0.02, 1, 1
    with tempfile.TemporaryDirectory(prefix="bipcons_bench_sweep_") as tmp:
        tmp = Path(tmp)
        path = tmp / "bench-sweep.toml"
        text = SWEEP.format(scenario=Path(args.scenario).resolve(), t_end=args.t_end)
        if args.smoke:   # two points: one per scheme
            text = text.replace('"gains.tau2" = [0.05, 0.1, 0.15, 0.2]', '"gains.tau2" = [0.1]')
        path.write_text(text)
        spec = W.load(path)
        print(f"{len(spec.points)} points, T = {args.t_end:g} s each, h = 1 ms; "
              f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f} at the start")
        best = {"serial": math.inf, "dask": math.inf}
        for k in range(args.repeat):
            for name, workers in (("serial", 0), ("dask", args.workers)):
                cpu, t = _cpu(), time.perf_counter()
                table = W.run_sweep(spec, tmp / f"{name}{k}", workers=workers, figures=False)
                wall, cpu = time.perf_counter() - t, _cpu() - cpu
                best[name] = min(best[name], wall)
                print(f"round {k + 1}, {name:6s}: {wall:7.1f} s wall, {cpu:7.1f} s CPU "
                      f"(CPU obtained {cpu / wall:.2f} of {os.cpu_count()} cores)", flush=True)
                assert all(r["status"] == "complete" for r in table), table["status"]
        assert _rows(tmp / "serial0" / "sweep.csv") == _rows(tmp / "dask0" / "sweep.csv"), \
            "serial and distributed rows differ"
        print(f"rows identical except wall_s: yes ({len(spec.points)} points)")
        print(f"best serial (in-process):  {best['serial']:7.1f} s")
        print(f"best dask, {args.workers} workers:      {best['dask']:7.1f} s  (including cluster "
              "start/stop and shipping the FMUs)")
        if not args.smoke:
            print(f"LocalCluster start + stop: {cluster_start_stop(args.workers):7.2f} s")
            fork, exec_ = (child_overhead(spec, tmp / m, m) for m in ("fork", "exec"))
            print(f"child process per point:   {fork:7.2f} s forked from the template, {exec_:.2f} s "
                  f"as a new interpreter (x{exec_ / max(fork, 1e-3):.1f}; child minus in-process, "
                  "0.01 s point)")
        print(f"load average {os.getloadavg()[0]:.2f} at the end (other processes share the CPU)")
        print(f"speedup {best['serial'] / best['dask']:.2f}")


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    os._exit(0)  # FMUs were loaded in this process: skip teardown (PythonFMU#228)
