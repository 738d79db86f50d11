"""Benchmark: one FMI call at a time, FMI 2.0 (loader.c + pythonfmu) against FMI 3.0 (loader3.c + pythonfmu3).

    python bench/fmi3_calls.py [--calls 100000] [--n-in 4] [--n-out 6] [--n-ft 1] [--repeat 3]

The do-nothing FMU of the benchmark floor (:class:`~bipcons.fmus.runtime.slaves.Null`, built for
both versions from the same slave) stepped by a compiled loop that makes one kind of call
``--calls`` times through the function's address, as the master's compiled step does
(:mod:`bipcons.orchestrator.compiled`: the same intrinsics, the interpreter lock held): the
inputs set (``fmi2SetReal``/``fmi3SetFloat64``), the feedthrough outputs read after a set (the
first read after a set recomputes them; here each read follows a set: ``set+get_ft``), the
other outputs read, a step. Thread CPU time per call, the best of ``--repeat``, the two versions
alternating. The FMI 3.0 calls are those of bipcons' loader: past the guards, its gets and sets
(from initialization mode on) and its steps (past the first) call the core's ``get_real``/
``set_real``/``do_step`` themselves, as pythonfmu's wrapper does for the FMI 2.0 FMU, without
pythonfmu3's wrapper or the front's Python layer. Then the Python side alone (no C at all): the
FMI 3.0 front's ``get_float64``/``set_float64``/``do_step``
(:class:`~bipcons.fmus.runtime.fmi3.Front`) against its core's ``get_real``/``set_real``/
``do_step``: what a call that goes through pythonfmu3's wrapper pays on top (a list with the
independent variable, an FMU built without the loader). Prints microseconds per call and, last,
``ratio_fmi3_to_fmi2_<call>`` for each. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

from bipcons.fmus.build import FMUSpec, build_fmu, default_cache_dir
from bipcons.orchestrator import compiled as _c
from bipcons.orchestrator.slave import LoadedFMU, fmu_slave

_f2, _f3, _s2, _s3 = _c._fmi2_real, _c._fmi3_float64, _c._fmi2_do_step, _c._fmi3_do_step


@njit
def _loop(row, kind, n, k0=0):
    """``n`` calls of one kind (0 set, 1 get ft, 2 step, 3 get out, 4 set then get ft) on the
    slave table row ``row`` (columns of :data:`bipcons.orchestrator.compiled._COLUMNS`)."""
    st = 0
    for k in range(k0, k0 + n):
        if row[18] == 3:
            if kind == 0 or kind == 4:
                st |= _f3(row[2], row[0], row[10], row[11], row[12], row[15])  # type: ignore[call-arg]
            if kind == 1 or kind == 4:
                st |= _f3(row[1], row[0], row[7], row[8], row[9], row[14])  # type: ignore[call-arg]
            if kind == 2:
                st |= _s3(row[3], row[0], k * 1e-3, 1e-3, row[16], row[17])  # type: ignore[call-arg]
            if kind == 3:
                st |= _f3(row[1], row[0], row[4], row[5], row[6], row[13])  # type: ignore[call-arg]
        else:
            if kind == 0 or kind == 4:
                st |= _f2(row[2], row[0], row[10], row[11], row[12])  # type: ignore[call-arg]
            if kind == 1 or kind == 4:
                st |= _f2(row[1], row[0], row[7], row[8], row[9])  # type: ignore[call-arg]
            if kind == 2:
                st |= _s2(row[3], row[0], k * 1e-3, 1e-3)  # type: ignore[call-arg]
            if kind == 3:
                st |= _f2(row[1], row[0], row[4], row[5], row[6])  # type: ignore[call-arg]
    return st


KINDS = {"set": 0, "get_ft": 1, "step": 2, "get_out": 3, "set+get_ft": 4}


def _slave(spec: FMUSpec, fmi: int, tmp: Path, cache: Path, inst=None):
    path = build_fmu(spec.as_fmi(fmi), cache)
    fmu = LoadedFMU(path, Path(tempfile.mkdtemp(dir=tmp)) / spec.model_identifier())
    if inst is None:
        c = spec.dims
        ins = [f"in[{i + 1}]" for i in range(c[0])]
        outs = [f"ft[{i + 1}]" for i in range(c[2])] + [f"out[{i + 1}]" for i in range(c[1] - c[2])]
        s = fmu_slave("n", fmu, inputs=ins, outputs=outs)
    else:
        ins, outs = inst.inputs, inst.outputs
        s = fmu_slave(inst.name, fmu, inputs=ins, outputs=outs, parameters=inst.parameters)
    s.instantiate()
    s.enter_initialization(0.0)
    s.exit_initialization()
    # an instance of the paper is fed zeros: ones held for seconds drive a follower past its
    # divergence bound (status 3); the do-nothing FMU takes any value
    bus_out, bus_in = np.zeros(len(outs)), (np.ones if inst is None else np.zeros)(len(ins))
    s.bind(bus_out, bus_in)
    row = tuple(s.fmi_row())
    row = row + ((0, 0, 0, 0, 0, 2) if len(row) == 13 else (3,))
    return s, np.array(row, dtype=np.int64), (bus_out, bus_in)


def _python_side(spec: FMUSpec, calls: int) -> dict:
    """us per call of the FMI 3.0 front's methods and of its core's, in Python alone."""
    from bipcons.fmus.runtime import fmi3, slaves
    core_cls = type("Core", (slaves.Null,), {"CONFIG": {"n_in": spec.dims[0], "n_out": spec.dims[1],
                                                         "n_ft": spec.dims[2]}})
    front_cls = type("F", (fmi3.Front,), {"CORE": core_cls})
    f = front_cls(instance_name="n", resources=None, visible=False, logger=None)
    core = f._core
    f.enter_initialization_mode()
    f.exit_initialization_mode()
    vin, vft, vout = ([v.value_reference for v in f.vars.values() if v.name == n] for n in ("in", "ft", "out"))
    ein, eft, eout = (f._elements(v, "") for v in (vin, vft, vout))
    vals = [1.0] * len(ein)
    f.do_step(0.0, 1e-3)      # the first step takes the general path (the start time check)
    core.do_step(1e-3, 1e-3)
    out = {}
    t = [2e-3]

    def bench(fn, *args):
        c = time.thread_time()
        for _ in range(calls):
            fn(*args)
        return (time.thread_time() - c) / calls * 1e6
    out["set"] = (bench(core.set_real, ein, vals), bench(f.set_float64, vin, vals))
    out["get_ft"] = (bench(core.get_real, eft), bench(f.get_float64, vft))
    out["get_out"] = (bench(core.get_real, eout), bench(f.get_float64, vout))
    out["step"] = (bench(core.do_step, t[0], 1e-3), bench(f.do_step, t[0], 1e-3))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=100_000)
    ap.add_argument("--n-in", type=int, default=4)
    ap.add_argument("--n-out", type=int, default=6)
    ap.add_argument("--n-ft", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--instance", default=None,
                    help="an instance of the paper network (leader, plant_1, follower_4...) instead of the "
                         "do-nothing FMU; --n-* are then ignored and the Python side is skipped")
    args = ap.parse_args(argv)
    spec = FMUSpec("null", (args.n_in, args.n_out, args.n_ft))
    inst = None
    if args.instance:
        from bipcons import scenario
        from bipcons.orchestrator.network import network
        net = network(scenario.load(str(Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml")))
        inst = next(i for i in net.instances if i.name == args.instance)
        spec = inst.spec
    cache = default_cache_dir()
    best: dict = {}
    with tempfile.TemporaryDirectory(prefix="bipcons_calls_") as tmp_name:
        tmp = Path(tmp_name)
        slaves = {fmi: _slave(spec, fmi, tmp, cache, inst) for fmi in (2, 3)}
        for _, row, _ in slaves.values():
            _loop(row, 0, 1)          # compiled before anything is timed
        k0 = {2: 0, 3: 0}             # steps go on in time (a real FMU's grid follows them)
        for _ in range(args.repeat):
            for kind, code in KINDS.items():
                for fmi, (_, row, _) in slaves.items():
                    c = time.thread_time()
                    st = _loop(row, code, args.calls, k0[fmi])
                    k0[fmi] += args.calls if code == 2 else 0
                    us = (time.thread_time() - c) / args.calls * 1e6
                    if st > 1:
                        raise SystemExit(f"FMI {fmi} {kind}: status {st}")
                    best[kind, fmi] = min(best.get((kind, fmi), us), us)
        for s, _, _ in slaves.values():
            s.terminate()
            s.free()
    what = (f"the paper's {args.instance}" if inst else
            f"do-nothing FMU, {args.n_in} inputs, {args.n_out} outputs ({args.n_ft} feedthrough)")
    print(f"{what}; {args.calls} calls each, best of {args.repeat}, thread CPU")
    print(f"{'call':12s} {'fmi2 us':>8s} {'fmi3 us':>8s} {'ratio':>6s}")
    for kind in KINDS:
        a, b = best[kind, 2], best[kind, 3]
        print(f"{kind:12s} {a:8.3f} {b:8.3f} {b / a:6.3f}")
    py = {} if inst else _python_side(spec, args.calls)
    print(f"\nPython alone: {'core us':>8s} {'front us':>9s}  (front - core: what the FMI 3.0 front adds "
          "on pythonfmu3's path)")
    for kind, (a, b) in py.items():
        print(f"{kind:12s} {a:8.3f} {b:9.3f}  {b - a:+.3f}")
    print()
    for kind in KINDS:
        print(f"ratio_fmi3_to_fmi2_{kind.replace('+', '_')} {best[kind, 3] / best[kind, 2]:.3f}")


if __name__ == "__main__":
    main()
