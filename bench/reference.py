"""Benchmark of the reference simulator (numba RK4), side by side with plain numpy.

    python bench/reference.py [--numpy-horizon 2] [--repeat 3] [--sizes 64 256] [--breakdown]
    python bench/reference.py --quick      # the smallest setting (seconds, with a warm cache)

Prints, in one run:

* ``cold_compile_s``: a fresh Python process with an empty numba cache directory (a new
  temporary ``NUMBA_CACHE_DIR``) imports ``bipcons.reference`` and simulates 0.01 s of the paper
  scenario: the wall time from its start to the answer, i.e. what the first run on a new machine
  waits, with the child's CPU time beside it (the two differ when other work shares the cores),
  at the LLVM optimisation level the ``bipcons`` command sets (``NUMBA_OPT=1`` unless the
  environment says otherwise);
  ``--breakdown`` adds the compile time of each numba function, inclusive of what it calls;
* the start-up time of a second process that loads the compiled code from that cache, and the
  cache load of this process;
* the wall time of the paper scenario (SPEC section 7, T = 100 s, dt = 1 ms) and of random balanced
  digraphs with N = 64 and 256 followers (the paper's agent matrices and gains, varrho from the
  graph, random initial states, the paper's faults f1..f4 cycled, T = 100 s, dt = 1 ms, recorded
  every 0.1 s); they share the paper's compiled loop (one per agent dimensions and
  leader-observer form; N is a run-time value);
* for each, the wall time of a plain-numpy RK4 over the *same* ``closed_loop_rhs`` (the dynamics
  functions called as numpy, not jitted) over a short horizon, extrapolated to T, the ratio, and how
  far the two agree at the end of the short horizon.

``--quick`` keeps the normal numba cache (so the first-call line is a cache load once the cache is
warm, and is printed as ``first_call_s`` instead of ``cold_compile_s``), one N = 16 case, one
repeat and a 0.05 s numpy horizon. The last line is ``paper_wall_s <seconds>``. Benchmarks are
not tests: nothing here asserts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"

# run in a child process: import, first call (compile or cache load), optional numba compile events
_FIRST_CALL = r"""
import json, sys, time
t0 = time.perf_counter()
sys.path.insert(0, {root!r})
events = []
if {breakdown!r}:
    from numba.core import event

    class _Timer(event.Listener):
        def __init__(self):
            self.open = []

        def on_start(self, ev):
            self.open.append(time.perf_counter())

        def on_end(self, ev):
            d = ev.data or {{}}
            fn = getattr(d.get("dispatcher"), "py_func", None)
            events.append((getattr(fn, "__qualname__", "?"), time.perf_counter() - self.open.pop(),
                           len(self.open)))

    event.register("numba:compile", _Timer())
from bipcons import reference
from bipcons.scenario import load
t_import = time.perf_counter() - t0
paper = load({paper!r})
t = time.perf_counter()
reference.simulate(paper, t_end=0.01)
t_first = time.perf_counter() - t
hits = sum(sum(loop.stats.cache_hits.values()) for loop in reference._LOOPS.values())
print(json.dumps({{"import": t_import, "first": t_first, "cpu": time.process_time(),
                  "cache_hits": hits, "events": events}}))
"""


def first_call(cache_dir: str | None, *, breakdown: bool = False) -> dict:
    """A fresh process: import + first call of the reference, with ``NUMBA_CACHE_DIR=cache_dir``
    (``None``: numba's normal cache). Adds ``wall``, the child's whole life as seen from here."""
    env = dict(os.environ)
    env.setdefault("NUMBA_OPT", "1")   # what the bipcons command runs with (its main sets it)
    if cache_dir is None:
        env.pop("NUMBA_CACHE_DIR", None)
    else:
        env["NUMBA_CACHE_DIR"] = cache_dir
    code = _FIRST_CALL.format(root=str(ROOT), paper=str(PAPER), breakdown=breakdown)
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env=env).stdout
    res = json.loads(out.strip().splitlines()[-1])
    res["wall"] = time.perf_counter() - t
    return res


def print_breakdown(events: list) -> None:
    """Inclusive compile seconds per numba function (top level first), as recorded by numba's
    ``numba:compile`` events; nested entries are part of their caller's time."""
    totals: dict = {}
    for name, seconds, depth in events:
        n, s, d = totals.get(name, (0, 0.0, depth))
        totals[name] = (n + 1, s + seconds, min(d, depth))
    print(f"\n{'numba function (inclusive compile time)':48s} {'calls':>5s} {'s':>7s}")
    for name, (n, s, _d) in sorted(totals.items(), key=lambda kv: -kv[1][1])[:25]:
        if s >= 0.05:
            print(f"  {name[:46]:46s} {n:5d} {s:7.2f}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--numpy-horizon", type=float, default=2.0,
                    help="simulated seconds of the plain-numpy run (extrapolated to T)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs of each case (best is kept)")
    ap.add_argument("--sizes", type=int, nargs="*", default=[64, 256],
                    help="follower counts of the random-graph cases")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep-cache", action="store_true",
                    help="use the normal numba cache (the first call is then a cache load)")
    ap.add_argument("--breakdown", action="store_true",
                    help="print the compile time of each numba function of the cold compile")
    ap.add_argument("--quick", action="store_true",
                    help="smallest setting: --keep-cache --sizes 16 --repeat 1 --numpy-horizon 0.05")
    args = ap.parse_args(argv)
    if args.quick:
        args.keep_cache, args.sizes, args.repeat, args.numpy_horizon = True, [16], 1, 0.05

    cache = None
    if not args.keep_cache:
        cache = tempfile.TemporaryDirectory(prefix="bipcons-bench-numba-")
    cold = first_call(cache and cache.name, breakdown=args.breakdown)
    compiled = not cold["cache_hits"]
    print(f"fresh process: import {cold['import']:6.2f} s, first call {cold['first']:6.2f} s "
          f"({'compile' if compiled else 'cache load'}), whole process {cold['wall']:6.2f} s wall, "
          f"{cold['cpu']:6.2f} s CPU")
    if args.breakdown:
        print_breakdown(cold["events"])
    if cache is not None:
        warm = first_call(cache.name)
        print(f"second process, cached start   {warm['wall']:8.2f} s"
              "   (python start + import + cache load + first call)")
        os.environ["NUMBA_CACHE_DIR"] = cache.name  # before numba is imported: load from it
    sys.path.insert(0, str(ROOT))

    from bipcons import reference
    from bipcons.scenario import load

    paper = load(PAPER)
    t = time.perf_counter()
    reference.simulate(paper, t_end=0.01)
    print(f"this process, first call       {time.perf_counter() - t:8.2f} s   (cache load)")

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
    print(f"{'cold_compile_s' if compiled else 'first_call_s'} {cold['wall']:.2f}")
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


if __name__ == "__main__":
    main()
