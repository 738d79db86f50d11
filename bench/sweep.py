"""Benchmark: an 8-point sweep run 2 points at a time against the serial path, in one run.

    python bench/sweep.py [--t-end 100] [--workers 2] [--repeat 2] [--engine local|dask]
                          [--scenario PATH] [--smoke]

The sweep is the paper scenario, both schemes x tau2 in {0.05, 0.1, 0.15, 0.2} at h = 1 ms
(eight co-simulations of ``--t-end`` seconds each). Into fresh folders, alternating
``--repeat`` times: serially in this process (``workers=0``), then ``--workers`` points at a
time, each in a process of its own: by default as ``bipcons sweep`` runs them on one machine
(``--engine local``: one template process, a fork of it per point, no cluster), or on the
embedded Dask ``LocalCluster`` (``--engine dask``: TLS, a worker process and a template per
worker, the FMUs shipped). The best of each is compared; the parallel wall time includes
starting the template (or the cluster) and ending it. The FMUs come from the user's cache,
filled first (a sweep copies them into its folder; the build is printed apart).

Each round prints the path the sweep chose (its first line), its wall time, the CPU seconds
used and the share of the machine they represent (other processes on a shared machine take
the rest), and for the parallel round each point's phases from ``engine.json``'s ``timing``
(queued, FMUs written, fork, run and the point's own CPU, exit, files back, stored) and which
worker ran which point when, so idle workers or a serialising step show. The rows of the two
runs must agree (except ``wall_s``). Also printed: the Dask cluster's start + stop time, and
the cost of the child process per point (a 0.01 s point run in a child minus the same point
in-process), forked from the template and as a new interpreter, and the CPU seconds a point
took in the best serial round and in the best parallel one (its own process's: with
``--workers 1`` what the process costs, with 2 what running side by side adds; less noisy on a
shared machine than the wall times). On a 2-core machine the
ideal speedup is 2; the targets are >= 1.8 (100 s points) and >= 1.5 (``--t-end 20``).
Last line ``speedup <x>``.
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


PHASES = ("queued", "fmus", "fork", "run", "exit", "collect", "return", "store")


def phases(engine: dict, wall: float) -> float:
    """Print the Dask round's fixed costs and each point's phases (``engine.json``'s
    ``timing``): where the wall time went and how busy the workers were. Returns the points'
    own CPU seconds (their processes are the templates' children, and a template is not
    reaped by its killed worker, so ``RUSAGE_CHILDREN`` does not see them)."""
    tm = engine.get("timing") or {}
    pts = tm.get("points") or []
    if not pts:
        return 0.0
    fixed = (f"cluster start {tm['cluster_start_s']:.2f} s, FMUs shipped {tm['ship_fmus_s']:.2f} s"
             if engine.get("engine") == "dask" else
             "the template started before the points were loaded (its imports: the first points' fork)")
    print(f"  {fixed}; per point, mean/max [s]: " + ", ".join(
              f"{k} {sum(p[k] for p in pts) / len(pts):.3f}/{max(p[k] for p in pts):.3f}" for k in PHASES))
    cpu = sum(p["cpu"] for p in pts)
    runs = sum(p["run"] for p in pts)
    first, last = min(p["start"] for p in pts), max(p["end"] for p in pts)
    workers = sorted({p["worker"] for p in pts})
    busy = sum(p["end"] - p["start"] for p in pts)
    print(f"  points' own CPU {cpu:.1f} s in {runs:.1f} s of running (each obtained {cpu / max(runs, 1e-9):.2f} "
          f"of a core); workers busy {busy / max(engine.get('workers', len(workers)) * (last - first), 1e-9):.0%} "
          f"of the time from the "
          f"first point's start ({first:.2f} s) to the last one's store ({last:.2f} s of {wall:.1f} s)")
    for w in workers:
        mine = sorted((p for p in pts if p["worker"] == w), key=lambda p: p["start"])
        print(f"  worker {w}: point@start-stored " + " ".join(
            f"{p['point']}@{p['start']:.1f}-{p['end']:.1f}" for p in mine))
    return cpu


def _cpu(*, children: bool = True) -> float:
    """CPU seconds of this process and (``children``) of its waited-for children: the
    cluster's workers, joined when it closes, the FMU builds' compilers; not the points and
    their templates (:func:`phases` adds the points)."""
    import resource
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + ((b.ru_utime + b.ru_stime) if children else 0.0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=100.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2, help="alternate serial/parallel this many times")
    ap.add_argument("--engine", choices=("local", "dask"), default="local",
                    help="the parallel round: the sweep's default (local: one template, a fork per point) "
                         "or the embedded Dask LocalCluster")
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
        from bipcons.orchestrator.run import run_fmus
        t = time.perf_counter()
        run_fmus(spec.scenarios[0])     # the user's FMU cache, as after any earlier command
        print(f"FMUs in the user's cache: {time.perf_counter() - t:.2f} s (built if missing; each round copies them)")
        best = {"serial": math.inf, args.engine: math.inf}
        per_point = {"serial": math.nan, args.engine: math.nan}    # CPU a point in the best round of each
        for k in range(args.repeat):
            for name, workers in (("serial", 0), (args.engine, args.workers)):
                cpu, own, t = _cpu(), _cpu(children=False), time.perf_counter()
                table = W.run_sweep(spec, tmp / f"{name}{k}", workers=workers, figures=False,
                                    engine=None if name == "serial" else name)
                wall, cpu, own = time.perf_counter() - t, _cpu() - cpu, _cpu(children=False) - own
                print(f"round {k + 1}, {name:6s}: {wall:7.1f} s wall: {table.engine['path']}", flush=True)
                assert all(r["status"] == "complete" for r in table), table["status"]
                points = phases(table.engine, wall)
                if wall < best[name]:   # serial: the round's CPU (the points, in this process); else the points' own
                    best[name], per_point[name] = wall, (points if name != "serial" else cpu) / len(spec.points)
                if name == "dask":      # its templates are not reaped: their points' CPU is not in RUSAGE_CHILDREN
                    cpu += points
                print(f"  {cpu:.1f} s CPU (CPU obtained {cpu / wall:.2f} of {os.cpu_count()} cores; this process "
                      f"{own:.1f} s{'' if name != 'dask' else ', with the scheduler and the client; the templates not counted'})",
                      flush=True)
        assert _rows(tmp / "serial0" / "sweep.csv") == _rows(tmp / f"{args.engine}0" / "sweep.csv"), \
            "serial and parallel rows differ"
        print(f"rows identical except wall_s: yes ({len(spec.points)} points)")
        print(f"best serial (in-process):  {best['serial']:7.1f} s")
        print(f"best {args.engine}, {args.workers} workers:     {best[args.engine]:7.1f} s  (including "
              + ("the template's start" if args.engine == "local" else "cluster start/stop and shipping the FMUs") + ")")
        print(f"CPU a point (best rounds): serial {per_point['serial']:.2f} s, {args.engine} "
              f"{per_point[args.engine]:.2f} s ({per_point[args.engine] / per_point['serial'] - 1:+.1%}: the "
              f"point's process, {args.workers} at a time)")
        if not args.smoke:
            print(f"LocalCluster start + stop: {cluster_start_stop(args.workers):7.2f} s")
            fork, exec_ = (child_overhead(spec, tmp / m, m) for m in ("fork", "exec"))
            print(f"child process per point:   {fork:7.2f} s forked from the template, {exec_:.2f} s "
                  f"as a new interpreter (x{exec_ / max(fork, 1e-3):.1f}; child minus in-process, "
                  "0.01 s point)")
        print(f"load average {os.getloadavg()[0]:.2f} at the end (other processes share the CPU)")
        print(f"speedup {best['serial'] / best[args.engine]:.2f}")


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    os._exit(0)  # FMUs were loaded in this process: skip teardown (PythonFMU#228)
