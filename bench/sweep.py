"""Benchmark: an 8-point sweep on a LocalCluster of 2 workers against the serial path, in one run.

    python bench/sweep.py [--t-end 100] [--workers 2] [--scenario PATH]

The sweep is the paper scenario, both schemes x tau2 in {0.05, 0.1, 0.15, 0.2} at h = 1 ms
(eight co-simulations of ``--t-end`` seconds each). It runs twice into fresh folders: serially
in this process (``workers=0``), then on an embedded ``LocalCluster`` (``--workers`` processes,
one thread each, every point in a fresh child process of a worker). The distributed wall time
includes starting and stopping the cluster and shipping the FMUs. The rows of the two runs must
agree (except ``wall_s``). Also printed: the cluster's start + stop time, and the cost of the
child process per point (a 0.01 s point run in a child minus the same point in-process). On a
2-core machine the ideal speedup is 2; the target is >= 1.8. Last line ``speedup <x>``.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bipcons import sweep as W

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


def child_overhead(spec, tmp: Path) -> float:
    """Seconds a child process adds to one point (best of 3): a 0.01 s run both ways."""
    from bipcons.orchestrator import build_fmus
    short = W.loads(SWEEP_SHORT.format(scenario=spec.scenario_path), path=str(tmp / "short.toml"))
    fmu = tmp / "fmus"
    blob = {p.name: p.read_bytes() for p in build_fmus(short.scenarios[0], fmu).values()}
    inproc, child = [], []
    for k in range(3):
        t = time.perf_counter()
        W.run_point(short.scenarios[0], short.points[0], tmp / f"in{k}", fmu_dir=fmu)
        inproc.append(time.perf_counter() - t)
        t = time.perf_counter()
        row, _ = W._remote_point(W._task(short, 0), blob)
        assert row["status"] == "complete", row
        child.append(time.perf_counter() - t)
    return min(child) - min(inproc)


SWEEP_SHORT = """
scenario = "{scenario}"
[set]
"reference.t_end" = 0.01
"""


def cluster_start_stop(workers: int) -> float:
    import logging

    from distributed import Client, LocalCluster
    t = time.perf_counter()
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        client.submit(sum, [1, 2]).result()
    return time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=100.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bipcons_bench_sweep_") as tmp:
        tmp = Path(tmp)
        path = tmp / "bench-sweep.toml"
        path.write_text(SWEEP.format(scenario=Path(args.scenario).resolve(), t_end=args.t_end))
        spec = W.load(path)
        print(f"{len(spec.points)} points, T = {args.t_end:g} s each, h = 1 ms; "
              f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f} at the start")
        t = time.perf_counter()
        serial = W.run_sweep(spec, tmp / "serial", workers=0, figures=False)
        t_serial = time.perf_counter() - t
        t = time.perf_counter()
        dist = W.run_sweep(spec, tmp / "dist", workers=args.workers, figures=False)
        t_dist = time.perf_counter() - t
        assert _rows(serial.path) == _rows(dist.path), "serial and distributed rows differ"
        assert all(r["status"] == "complete" for r in serial), [r["status"] for r in serial]
        busy = sum(r["wall_s"] for r in serial)
        print(f"serial (in-process):        {t_serial:7.1f} s  (co-simulations {busy:.1f} s)")
        print(f"dask, {args.workers} workers:            {t_dist:7.1f} s  "
              f"(including cluster start/stop and shipping the FMUs)")
        print(f"rows identical except wall_s: yes ({len(serial)} points)")
        print(f"LocalCluster start + stop:  {cluster_start_stop(args.workers):7.2f} s")
        print(f"child process per point:    {child_overhead(spec, tmp):7.2f} s "
              "(child minus in-process, 0.01 s point)")
        print(f"load average {os.getloadavg()[0]:.2f} at the end (other processes share the CPU)")
        print(f"speedup {t_serial / t_dist:.2f}")


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    os._exit(0)  # FMUs were loaded in this process: skip teardown (PythonFMU#228)
