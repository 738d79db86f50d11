"""Benchmark: the paper scenario co-simulated, against two floors, in one run; and its scaling.

    python bench/cosim.py [--t-end 20] [--h 1e-3] [--scheme jacobi] [--repeat 1]
                          [--sizes 4 16 50] [--scaling-t-end 1] [--pairs 20] [--segment 100000]
                          [--smoke] [--fmi 2|3]

Measured side by side, alternating, ``--repeat`` times (the best of each is kept), as thread
CPU time of the stepping loop (from the observation at k = 0 to the last one; what other work
on the machine does to the wall clock is left out) and wall time:

* ``cosim``: the paper co-simulation as ``bipcons run`` makes it (``run.execute``: the master's
  compiled step, the recorder and the divergence monitor, the fault signals);
* ``cosim_python``: the same with the master's Python step (FMPy's ctypes functions one by
  one), for comparison;
* ``floor``: the same instances, connections, signals, observers and master code path, on
  do-nothing FMUs (:class:`~bipcons.fmus.runtime.slaves.Null`: the slave base class of the real
  FMUs, its value store and get/set, an empty ``do_step``), each with the same numbers of
  inputs, outputs and feedthrough outputs;
* ``physical_floor``: those do-nothing FMUs stepped by the compiled step alone, all steps in
  one compiled loop (no observer, no signal, no Python between steps): the FMI calls the
  paper network makes per step (``calls_per_step``), through pythonfmu, and nothing else.
  What this design cannot go below.

Prints microseconds per FMU-step of each, then ``us_per_fmu_step`` (cosim),
``ratio_to_physical_floor`` (cosim / physical_floor), ``ratio_to_floor`` (cosim / floor, the
earlier figure, kept for continuity: it rises when the shared plumbing gets cheaper) and
``ratio_python_to_compiled`` (cosim_python / cosim). Then the scaling: random balanced digraphs
with N followers (the paper's agents and gains, :func:`reference.random_case`), cosim and
physical floor per FMU-step (``--generated``: the networks of :mod:`bipcons.networks`, stable at
1 ms up to N = 200, instead). The sizes alternate within each repeat, and each runs the same
number of FMU-steps: the largest ``--scaling-t-end``, a smaller one proportionally longer (N = 4
beside N = 200: 44.6 times the steps), so every window lasts about as long and sees the machine
alike (a best of windows of a few ms against a best of windows of seconds, taken a minute
apart, measured the machine's moods, not the sizes). Printed: the best and the median per
FMU-step of each size, then ``ratio_n<N>_to_n<first>``, best over best, with the ratio of
each repeat's pair and their median. Then the same sizes *interleaved* (``--pairs``, default
20; 0 skips it): every size's co-simulation alive in one process, stepped in turns of about
``--segment`` FMU-steps (a whole number of the followers' 256-step table blocks: N = 200 256
steps, N = 4 11 008), the order reversed every round, the first round a warm-up. A pair of
turns lies within a second or two, so a change of the machine's speed falls on both sizes; and
every kept turn is steady state (a whole run of N = 200 is 500 steps from the instances'
start; the warm-up turn's cost and page faults are printed apart). Printed: the median,
quartiles and best per size, the page faults, then ``ratio_n<N>_to_n<first>_interleaved``:
the median of the pairs' ratios, their quartiles, best over best and how many pairs are within
1.5 (the target of the 200-follower run). ``--smoke`` is the smallest setting (seconds).
``--fmi 3``: the same four measurements on the FMI 3.0 FMUs (pythonfmu3, stepped through fmpy.fmi3) too, each
repeat alternating the two versions, then ``ratio_fmi3_to_fmi2`` (cosim, thread CPU). Benchmarks
are not tests: nothing here asserts.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bipcons import scenario as _scenario
from bipcons.fmus.build import FMUSpec, build_fmu, default_cache_dir
from bipcons.fmus.runtime.base import element_names
from bipcons.fmus.runtime.slaves import BLOCK
from bipcons.orchestrator import algorithm as _alg
from bipcons.orchestrator.network import Instance, Network, network
from bipcons.orchestrator.observers import DivergenceMonitor, Recorder
from bipcons.orchestrator.run import execute, instantiated
from bipcons.plan import Plan

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from reference import random_case  # noqa: E402  (bench/reference.py)


def floor_network(net: Network, feedthrough: dict) -> Network:
    """The same wiring with do-nothing FMUs: inputs ``in[k]``, outputs ``ft[k]``/``out[k]``."""
    rename, ins = {}, []
    for inst in net.instances:
        fts = feedthrough[inst.name]            # output names (FMI 2.0) or arrays (FMI 3.0)
        ft = [v for v in inst.outputs if v in fts or _base(v) in fts]
        other = [v for v in inst.outputs if not (v in fts or _base(v) in fts)]
        new_in = element_names("in", (len(inst.inputs),))
        new_ft = element_names("ft", (len(ft),)) if ft else []
        new_out = element_names("out", (len(other),)) if other else []
        for a, b in zip(inst.inputs, new_in):
            rename[f"{inst.name}.{a}"] = f"{inst.name}.{b}"
        for a, b in zip(ft + other, new_ft + new_out):
            rename[f"{inst.name}.{a}"] = f"{inst.name}.{b}"
        spec = FMUSpec("null", (len(inst.inputs), len(inst.outputs), len(ft)))
        ins.append(Instance(inst.name, spec, {}, new_in, new_ft + new_out))
    conns = [(rename.get(a, a), rename[b]) for a, b in net.connections]
    record = {k: [rename.get(c, c) for c in v] for k, v in net.record.items()}
    return Network(instances=ins, connections=conns, signals=net.signals, record=record)


class _Clock:
    """An observer that reads the thread CPU clock and the wall clock at k = 0 and at the end."""

    def __init__(self, k_end: int):
        self.every = k_end
        self.marks = []

    def setup(self, view):
        self.marks = []

    def observe(self, k, t):
        self.marks.append((time.thread_time(), time.perf_counter()))

    def spans(self) -> tuple[float, float]:
        (c0, w0), (c1, w1) = self.marks[0], self.marks[-1]
        return c1 - c0, w1 - w0


def _slaves(net, fmu_paths, tmp: Path):
    from bipcons.orchestrator.slave import LoadedFMU, fmu_slave
    loaded = {spec: LoadedFMU(path, tmp / spec.model_identifier())
              for spec, path in fmu_paths.items()}
    return [fmu_slave(i.name, loaded[i.spec], inputs=i.inputs, outputs=i.outputs,
                      parameters=i.parameters) for i in net.instances]


def physical_floor(net, fmu_paths, *, h: float, k_end: int, scheme: str,
                   tmp: Path) -> tuple[float, float, int]:
    """(thread CPU s, wall s, FMI calls per step) of ``k_end`` steps of the compiled step alone."""
    from bipcons.orchestrator.execution import Connection, Execution
    from bipcons.orchestrator.manipulators import ProfileSignals
    # a new folder each time: extracting over a library loaded before crashes the process
    tmp = Path(tempfile.mkdtemp(dir=tmp))
    ex = Execution(_slaves(net, fmu_paths, tmp), [Connection(a, b) for a, b in net.connections],
                   h=h, algorithm=_alg.make(scheme, compiled=True),
                   manipulators=[ProfileSignals(net.signals)])   # signals held at t0
    try:
        ex.initialize()
        step = ex.algorithm.step
        calls = int(sum(op != 0 for op in step._ops[:, 0]))
        step.run_steps(0.0, h, 0)            # compiled (or loaded from the cache) now
        c, w = time.thread_time(), time.perf_counter()
        step.run_steps(0.0, h, k_end)
        return time.thread_time() - c, time.perf_counter() - w, calls
    finally:
        ex.close()


def _observers(net, *, sc, h, k_end) -> list:
    """What ``bipcons run`` observes a run with: the divergence monitor and the recorder."""
    every = max(1, round(sc.communication.output_interval / h))
    cols = [c for v in net.record.values() for c in v]
    return [DivergenceMonitor(sc.communication.divergence_bound),
            Recorder(cols, every=every, capacity=k_end // every + 1)]


def _run(net, fmu_paths, *, sc, h, k_end, scheme, compiled):
    clock = _Clock(k_end)
    execute(net, fmu_paths, h=h, k_end=k_end, observers=[*_observers(net, sc=sc, h=h, k_end=k_end), clock],
            algorithm=_alg.make(scheme, compiled=compiled))
    return clock.spans()


def _setup(sc, cache: Path, tmp: Path, fmi: int = 2):
    """The real network and its do-nothing twin, with their FMU files (FMI version ``fmi``)."""
    from bipcons.orchestrator.slave import LoadedFMU
    real = network(sc)
    paths = {i.spec: build_fmu(i.spec.as_fmi(fmi), cache) for i in real.instances}
    ft, probed = {}, {}
    for i in real.instances:
        if i.spec not in probed:
            probed[i.spec] = LoadedFMU(paths[i.spec], tmp / "probe" / i.spec.model_identifier())
        ft[i.name] = probed[i.spec].feedthrough()
    floor = floor_network(real, ft)
    fpaths = {i.spec: build_fmu(i.spec.as_fmi(fmi), cache) for i in floor.instances}
    return real, paths, floor, fpaths


def _base(name: str) -> str:
    return name.split("[", 1)[0]


def measure(sc, *, h, k_end, scheme, repeat, cache, tmp, kinds, fmi: int = 2) -> tuple[dict, int, int]:
    """Best thread CPU and wall seconds of each kind, the number of FMUs, FMI calls per step."""
    case = prepare(sc, h=h, scheme=scheme, cache=cache, tmp=tmp, fmi=fmi)
    best: dict = {}
    for _ in range(repeat):
        for kind in kinds:
            cpu, wall = measure_once(case, kind, k_end=k_end)
            c0, w0 = best.get(kind, (cpu, wall))
            best[kind] = (min(c0, cpu), min(w0, wall))
    return best, len(case["real"].instances), case["calls"]


def prepare(sc, *, h, scheme, cache, tmp, fmi: int = 2) -> dict:
    """The real and do-nothing networks of ``sc`` with their FMUs, the compiled step warm."""
    tmp.mkdir(parents=True, exist_ok=True)
    real, paths, floor, fpaths = _setup(sc, cache, tmp, fmi)
    # warm-up: the compiled step compiled or loaded from numba's cache before anything is timed
    _, _, calls = physical_floor(floor, fpaths, h=h, k_end=1, scheme=scheme, tmp=tmp)
    return dict(sc=sc, h=h, scheme=scheme, tmp=tmp, real=real, paths=paths, floor=floor,
                fpaths=fpaths, calls=calls)


def measure_once(case: dict, kind: str, *, k_end: int) -> tuple[float, float]:
    """(thread CPU s, wall s) of one run of ``kind`` over ``k_end`` steps."""
    h, scheme = case["h"], case["scheme"]
    if kind == "physical_floor":
        cpu, wall, _ = physical_floor(case["floor"], case["fpaths"], h=h, k_end=k_end, scheme=scheme,
                                      tmp=case["tmp"])
        return cpu, wall
    net, p = (case["floor"], case["fpaths"]) if kind == "floor" else (case["real"], case["paths"])
    return _run(net, p, sc=case["sc"], h=h, k_end=k_end, scheme=scheme,
                compiled=kind != "cosim_python")


def scaling_runs(cases: list, *, repeat: int) -> list:
    """Every size's cosim and physical floor, the sizes alternating within each repeat (so a
    change of the machine's speed over the minutes of the run falls on all of them alike).
    ``cases``: ``(n, case, k_end)``. Returns ``(n, FMUs, calls, k_end, runs)`` with ``runs[kind]``
    the list of (thread CPU s, wall s), one per repeat."""
    runs: dict = {n: {"cosim": [], "physical_floor": []} for n, _, _ in cases}
    for _ in range(repeat):
        for n, case, kk in cases:
            for kind in ("physical_floor", "cosim"):
                runs[n][kind].append(measure_once(case, kind, k_end=kk))
    return [(n, len(case["real"].instances), case["calls"], kk, runs[n]) for n, case, kk in cases]


def interleaved(cases: list, *, pairs: int, segment: int) -> list:
    """Every size's co-simulation (as :func:`_run`: compiled step, recorder, monitor) alive in
    one process, stepped in turns of about ``segment`` FMU-steps each (the order reversed every
    round), so the sizes compared in one pair ran within a second or two of each other. A turn
    is a whole number of the followers' table blocks (:data:`~bipcons.fmus.runtime.slaves.BLOCK`
    steps, each begun by tabulating the block's step maps), so every turn carries its share of
    that work. The first round warms up. ``cases``: ``(n, case)``. Returns ``(n, FMUs, steps
    per turn, [(thread CPU s, minor page faults of the process) of each turn, the warm-up
    first])``."""
    turns = []
    with contextlib.ExitStack() as stack:
        for n, case in cases:
            sc, net, h = case["sc"], case["real"], case["h"]
            nf = len(net.instances)
            kk = BLOCK * max(1, round(segment / (nf * BLOCK)))
            k_end = kk * (pairs + 1)
            ex = stack.enter_context(instantiated(
                net, case["paths"], plan=Plan.grid(h, k_end * h),
                observers=_observers(net, sc=sc, h=h, k_end=k_end),
                algorithm=_alg.make(case["scheme"], compiled=True)))
            turns.append((n, nf, kk, ex, []))
        for r in range(pairs + 1):
            for _n, _nf, kk, ex, cpu in (turns if r % 2 == 0 else turns[::-1]):
                t, faults = time.thread_time(), resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                ex.run_until(ex.k + kk)
                cpu.append((time.thread_time() - t, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults))
    return [(n, nf, kk, cpu) for n, nf, kk, _, cpu in turns]


def main(argv=None) -> float:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--t-end", type=float, default=20.0)
    ap.add_argument("--h", "--step", dest="h", type=float, default=1e-3,
                    help="the communication step [s] (--step: its old name)")
    ap.add_argument("--scheme", default="jacobi")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--sizes", type=int, nargs="*", default=[4, 16, 50],
                    help="follower counts of the scaling cases (none: skip)")
    ap.add_argument("--scaling-t-end", type=float, default=1.0,
                    help="run length of the largest scaling case [s]; smaller ones run as many FMU-steps")
    ap.add_argument("--generated", action="store_true",
                    help="scaling cases from bipcons.networks (what bench/make_network.py writes: spanning "
                         "tree from follower 1, 2 pinned, seed 0) instead of reference.random_case, whose "
                         "200-follower case diverges at h = 1 ms")
    ap.add_argument("--pairs", type=int, default=20,
                    help="turns of each size in the interleaved scaling measurement (0: skip it)")
    ap.add_argument("--segment", type=int, default=100_000,
                    help="FMU-steps per turn in the interleaved measurement, rounded to whole blocks "
                         "of 256 steps (N = 200: 256 steps, N = 4: 11008)")
    ap.add_argument("--smoke", action="store_true",
                    help="smallest setting: --t-end 0.05 --sizes 4 6 --scaling-t-end 0.02 --repeat 2 "
                         "--pairs 4 --segment 500")
    ap.add_argument("--fmu-dir", default=None,
                    help="FMU cache (default: the one bipcons run uses)")
    ap.add_argument("--fmi", type=int, choices=(2, 3), default=2,
                    help="3: measure the FMI 3.0 FMUs beside the FMI 2.0 ones (ratio_fmi3_to_fmi2)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.t_end, args.sizes, args.scaling_t_end, args.repeat = 0.05, [4, 6], 0.02, 2
        args.pairs, args.segment = 4, 500

    sc = _scenario.load(args.scenario)
    h = args.h
    k_end = round(args.t_end / h)
    kinds = ("physical_floor", "floor", "cosim", "cosim_python")
    with tempfile.TemporaryDirectory(prefix="bipcons_bench_") as tmp:
        tmp = Path(tmp)
        cache = Path(args.fmu_dir) if args.fmu_dir else default_cache_dir()
        best, n_fmu, calls = measure(sc, h=h, k_end=k_end, scheme=args.scheme,
                                     repeat=args.repeat, cache=cache, tmp=tmp, kinds=kinds)
        best3: dict = {}
        if args.fmi == 3:         # the two versions alternating, the best of each kept
            for r in range(args.repeat):
                b3, _, calls3 = measure(sc, h=h, k_end=k_end, scheme=args.scheme, repeat=1,
                                        cache=cache, tmp=tmp / f"fmi3_{r}", kinds=kinds, fmi=3)
                for k, (c, w) in b3.items():
                    c0, w0 = best3.get(k, (c, w))
                    best3[k] = (min(c0, c), min(w0, w))
                if r + 1 < args.repeat:
                    b2, _, _ = measure(sc, h=h, k_end=k_end, scheme=args.scheme, repeat=1,
                                       cache=cache, tmp=tmp / f"fmi2_{r}", kinds=kinds)
                    best = {k: (min(best[k][0], b2[k][0]), min(best[k][1], b2[k][1])) for k in best}
        cases = []
        for n in args.sizes:
            if args.generated:
                from bipcons.networks import network_data
                sc_n = _scenario.from_data(network_data(n, seed=0, pinned=2), path=f"<n{n}>")
            else:
                sc_n = random_case(sc, n, 1)
            cases.append((n, prepare(sc_n, h=h, scheme=args.scheme, cache=cache, tmp=tmp / f"n{n}")))
        scaling = []
        if cases:
            # the largest network runs --scaling-t-end; a smaller one runs as many FMU-steps
            # (longer), so every window lasts about as long: a best-of-R over windows of a few
            # ms would otherwise be compared with one over windows of seconds
            work = max(len(c["real"].instances) for _, c in cases) * max(1, round(args.scaling_t_end / h))
            scaling = scaling_runs([(n, c, max(1, round(work / len(c["real"].instances))))
                                    for n, c in cases], repeat=args.repeat)
        inter = interleaved(cases, pairs=args.pairs, segment=args.segment) if cases and args.pairs > 0 else []

    def us(seconds, nf, kk):
        return seconds / (nf * kk) * 1e6
    print(f"scenario {sc.name}: {n_fmu} FMUs, {k_end} steps of h = {h:g} s, {args.scheme}, "
          f"{calls} FMI calls per step; best of {args.repeat}; load {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores")
    for k in kinds:
        cpu, wall = best[k]
        print(f"{k:15s} cpu {cpu:8.3f} s  wall {wall:8.3f} s   {us(cpu, n_fmu, k_end):6.2f} us "
              f"per FMU-step (cpu)")
    for k in kinds if best3 else ():
        cpu, wall = best3[k]
        print(f"{k + ' fmi3':15s} cpu {cpu:8.3f} s  wall {wall:8.3f} s   {us(cpu, n_fmu, k_end):6.2f} us "
              f"per FMU-step (cpu)")
    if scaling:
        print(f"\n{'N':>4s} {'FMUs':>5s} {'calls/step':>10s} {'steps':>6s} {'cosim us':>9s} "
              f"{'median':>7s} {'physical us':>11s} {'ratio':>6s}   (per FMU-step, thread CPU; "
              f"best and median of {args.repeat}, sizes alternating)")
        for n, nf, nc, kk, r in scaling:
            cs = [cpu for cpu, _ in r["cosim"]]
            c, p = us(min(cs), nf, kk), us(min(cpu for cpu, _ in r["physical_floor"]), nf, kk)
            print(f"{n:4d} {nf:5d} {nc:10d} {kk:6d} {c:9.2f} {us(statistics.median(cs), nf, kk):7.2f} "
                  f"{p:11.2f} {c / p:6.2f}")
        n0, nf0, _, kk0, r0 = scaling[0]
        for n, nf, _, kk, r in scaling[1:]:
            pairs = [us(a[0], nf, kk) / us(b[0], nf0, kk0) for a, b in zip(r["cosim"], r0["cosim"])]
            best_ratio = us(min(c for c, _ in r["cosim"]), nf, kk) / us(min(c for c, _ in r0["cosim"]), nf0, kk0)
            print(f"ratio_n{n}_to_n{n0} {best_ratio:.3f} (best over best); the {len(pairs)} repeats: "
                  + " ".join(f"{x:.2f}" for x in pairs) + f"; median {statistics.median(pairs):.3f}")
    if inter:
        print(f"\ninterleaved: the sizes alive in one process, in turns of about {args.segment} FMU-steps, "
              f"{args.pairs} turns each (per FMU-step, thread CPU)")
        per = {n: [us(c, nf, kk) for c, _ in cpu[1:]] for n, nf, kk, cpu in inter}
        for n, nf, kk, cpu in inter:
            q1, q2, q3 = statistics.quantiles(per[n], n=4) if len(per[n]) > 1 else per[n] * 3
            faults = statistics.median(f for _, f in cpu[1:]) / (nf * kk)
            print(f"{n:4d} {nf:5d} FMUs {kk:6d} steps a turn: median {q2:6.2f} us (quartiles {q1:.2f}..{q3:.2f}), "
                  f"best {min(per[n]):6.2f} us, {faults:.3f} page faults per FMU-step; the warm-up turn "
                  f"{us(cpu[0][0], nf, kk):.2f} us, {cpu[0][1] / (nf * kk):.3f} page faults")
        n0 = inter[0][0]
        for n, *_ in inter[1:]:
            rs = [b / a for a, b in zip(per[n0], per[n])]
            q1, q2, q3 = statistics.quantiles(rs, n=4) if len(rs) > 1 else rs * 3
            print(f"ratio_n{n}_to_n{n0}_interleaved {q2:.3f} (median of the {len(rs)} pairs; quartiles "
                  f"{q1:.3f}..{q3:.3f}); best over best {min(per[n]) / min(per[n0]):.3f}; pairs <= 1.5: "
                  f"{sum(r <= 1.5 for r in rs)} of {len(rs)}")
    cosim = best["cosim"][0]
    print(f"\nus_per_fmu_step {us(cosim, n_fmu, k_end):.2f}")
    print(f"ratio_python_to_compiled {best['cosim_python'][0] / cosim:.3f}")
    print(f"ratio_to_physical_floor {cosim / best['physical_floor'][0]:.3f}")
    ratio = cosim / best["floor"][0]
    print(f"ratio_to_floor {ratio:.3f}")
    if best3:
        print(f"us_per_fmu_step_fmi3 {us(best3['cosim'][0], n_fmu, k_end):.2f}")
        print(f"ratio_fmi3_to_fmi2 {best3['cosim'][0] / cosim:.3f}")
        print(f"ratio_fmi3_to_fmi2_python {best3['cosim_python'][0] / best['cosim_python'][0]:.3f}")
        print(f"ratio_fmi3_to_fmi2_physical_floor {best3['physical_floor'][0] / best['physical_floor'][0]:.3f}")
    return ratio


if __name__ == "__main__":
    main()
