"""Benchmark of the reference simulator (numba RK4), side by side with plain numpy.

    python bench/reference.py [--numpy-horizon 2] [--repeat 3] [--sizes 64 256] [--keep-cache]

Prints, in one run:

* the cold compile time of the jitted RK4 loop (this process uses a fresh, empty numba cache
  directory unless ``--keep-cache``) and the start-up time of a second process that loads the
  compiled code from that cache;
* the wall time of the paper scenario (SPEC section 7, T = 100 s, dt = 1 ms) and of random balanced
  digraphs with N = 64 and 256 followers (the paper's agent matrices and gains, varrho from the
  graph, random initial states, the paper's faults f1..f4 cycled, T = 100 s, dt = 1 ms, recorded
  every 0.1 s);
* for each, the wall time of a plain-numpy RK4 over the *same* ``closed_loop_rhs`` (the dynamics
  functions called as numpy, not jitted) over a short horizon, extrapolated to T, the ratio, and how
  far the two agree at the end of the short horizon.

The last line is ``paper_wall_s <seconds>``. Benchmarks are not tests: nothing here asserts.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--numpy-horizon", type=float, default=2.0,
                    help="simulated seconds of the plain-numpy run (extrapolated to T)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs of each case (best is kept)")
    ap.add_argument("--sizes", type=int, nargs="*", default=[64, 256],
                    help="follower counts of the random-graph cases")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep-cache", action="store_true",
                    help="use the normal numba cache (the compile time is then a cache load)")
    args = ap.parse_args(argv)

    cache = None
    if not args.keep_cache:
        cache = tempfile.TemporaryDirectory(prefix="bipcons-bench-numba-")
        os.environ["NUMBA_CACHE_DIR"] = cache.name  # before numba is imported
    sys.path.insert(0, str(ROOT))

    t = time.perf_counter()

    from bipcons import reference
    from bipcons.scenario import load
    t_import = time.perf_counter() - t

    paper = load(ROOT / "scenarios" / "paper.toml")
    t = time.perf_counter()
    reference.simulate(paper, t_end=0.01)
    t_first = time.perf_counter() - t
    hits = sum(reference._rk4_chunk.stats.cache_hits.values())
    print(f"import bipcons.reference        {t_import:8.2f} s")
    print(f"first call ({'cache load' if hits else 'cold compile'})    {t_first:8.2f} s"
          + ("" if hits else "   <- compile time"))
    if cache is not None:
        print(f"second process, cached start   {_cached_start(cache.name):8.2f} s"
              "   (python start + import + cache load + first call)")

    cases = [("paper", paper)] + [(f"N={n}", random_case(paper, n, args.seed)) for n in args.sizes]
    walls = {}
    print(f"\n{'case':8s} {'N':>4s} {'jit wall':>9s} {'numpy (extrap.)':>16s} {'ratio':>7s} "
          f"{'agree':>8s}  status")
    for name, s in cases:
        ts = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            try:
                res = reference.simulate(s)
                status = res.status
            except reference.DivergenceError as err:
                status = "diverged: " + str(err).split(":")[0]
            ts.append(time.perf_counter() - t)
        wall = min(ts)
        walls[name] = wall
        t_np, agree = numpy_rk4_time(s, args.numpy_horizon)
        t_np_full = t_np * s.t_end / args.numpy_horizon
        print(f"{name:8s} {s.n_followers:4d} {wall:8.3f}s {t_np_full:15.1f}s "
              f"{t_np_full / wall:6.0f}x {agree:8.1e}  {status}")
    print(f"\n(numpy: {args.numpy_horizon:g} s simulated, extrapolated to T; agree = max |state| "
          "difference jit vs numpy at its end; jit: best of "
          f"{args.repeat}; T = 100 s, dt = 1 ms; {os.cpu_count()} cores)")
    print(f"paper_wall_s {walls['paper']:.3f}")


def random_case(paper, n: int, seed: int):
    """The paper's agents and gains on a random balanced digraph with ``n`` followers."""
    import numpy as np

    from bipcons.graph import random_balanced
    from bipcons.scenario import Initial

    rng = np.random.default_rng(seed)
    graph = random_balanced(n, rng=rng)
    d = graph.validate()
    ini = paper.initial
    nx, q = ini.x.shape[1], ini.zh.shape[1]
    r, m = ini.theta_hat.shape[1:]
    initial = Initial(x=rng.uniform(-2, 2, (n, nx)), xh=np.zeros((n, nx)), zh=np.zeros((n, q)),
                      xh0=np.zeros((n, nx)), theta_hat=np.zeros((n, r, m)), c=np.ones(n))
    return dataclasses.replace(
        paper, name=f"random{n}", path="<bench>", graph=graph, d=d, initial=initial,
        gains=dataclasses.replace(paper.gains, varrho=graph.varrho()),
        faults=tuple(paper.faults[i % len(paper.faults)] for i in range(n)),
        communication=dataclasses.replace(paper.communication, output_interval=0.1))


def numpy_rk4_time(s, horizon: float) -> tuple[float, float]:
    """Plain-numpy RK4 over ``reference.closed_loop_rhs`` for ``horizon`` seconds: (wall, max
    |state difference| against the jitted reference at ``horizon``)."""
    import numpy as np

    from bipcons import reference

    dt = s.dt
    n_steps = round(horizon / dt)
    t = time.perf_counter()
    y = reference.rk4_numpy(s, n_steps)
    wall = time.perf_counter() - t

    ref = reference.simulate(s, t_end=n_steps * dt, output_interval=n_steps * dt)
    jit = (ref.x0[-1], ref.x[-1], ref.xh[-1], ref.xh0[-1], ref.theta_hat[-1], ref.c[-1])
    mine = (y[0], y[1], y[2], y[4], y[5], y[6])
    return wall, max(float(np.max(np.abs(a - b))) for a, b in zip(jit, mine))


def _cached_start(cache_dir: str) -> float:
    code = ("import time; t = time.perf_counter(); import sys; sys.path.insert(0, %r); "
            "from bipcons import reference; from bipcons.scenario import load; "
            "reference.simulate(load(%r), t_end=0.01); print(time.perf_counter() - t)"
            % (str(ROOT), str(ROOT / "scenarios" / "paper.toml")))
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                   env={**os.environ, "NUMBA_CACHE_DIR": cache_dir})
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
