"""Benchmark: the paper scenario co-simulated, against a do-nothing floor, in one run.

    python bench/cosim.py [--t-end 100] [--step 1e-3] [--scheme jacobi] [--scenario PATH]

The *floor* has the same instances (one do-nothing pythonfmu FMU per leader, plant and
follower), each with the same number of inputs, outputs and feedthrough outputs, the same
connections and fault signals, the same observers (recorder, divergence monitor) and the same
master code path (``bipcons.orchestrator.run.execute``); its FMUs share the slave base class (value
store, get/set) of the real ones and only their ``do_step`` is empty. So the ratio measures what
the bipcons FMUs' own work costs on top of the FMI/pythonfmu plumbing. The two runs alternate
``--repeat`` times and the best of each is reported. Prints both wall times, microseconds per
FMU-step and, as the last line, ``ratio_to_floor <x>``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bipcons import scenario as _scenario
from bipcons.fmus.build import FMUSpec, build_fmu
from bipcons.fmus.runtime.base import element_names
from bipcons.orchestrator import algorithm as _alg
from bipcons.orchestrator.network import Instance, Network, network
from bipcons.orchestrator.observers import DivergenceMonitor, Recorder
from bipcons.orchestrator.run import execute

ROOT = Path(__file__).resolve().parent.parent


def floor_network(net: Network, feedthrough: dict) -> Network:
    """The same wiring with do-nothing FMUs: inputs ``in[k]``, outputs ``ft[k]``/``out[k]``."""
    rename, ins = {}, []
    for inst in net.instances:
        ft = [v for v in inst.outputs if v in feedthrough[inst.name]]
        other = [v for v in inst.outputs if v not in feedthrough[inst.name]]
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


def main(argv=None) -> float:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--t-end", type=float, default=100.0)
    ap.add_argument("--step", type=float, default=1e-3)
    ap.add_argument("--scheme", default="jacobi")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--fmu-dir", default=None, help="FMU cache (default: a temporary folder)")
    args = ap.parse_args(argv)

    sc = _scenario.load(args.scenario)
    h = args.step
    k_end = round(args.t_end / h)
    every = max(1, round(sc.communication.output_interval / h))
    with tempfile.TemporaryDirectory(prefix="bipcons_bench_") as tmp:
        cache = Path(args.fmu_dir) if args.fmu_dir else Path(tmp) / "fmus"
        real = network(sc)
        paths = {i.spec: build_fmu(i.spec, cache) for i in real.instances}
        from bipcons.orchestrator.slave import LoadedFMU
        ft = {}
        for i in real.instances:
            lf = LoadedFMU(paths[i.spec], Path(tmp) / "probe" / i.name)
            ft[i.name] = lf.feedthrough()
        floor = floor_network(real, ft)
        fpaths = {i.spec: build_fmu(i.spec, cache) for i in floor.instances}

        def once(net, fmu_paths):
            cols = [c for v in net.record.values() for c in v]
            rec = Recorder(cols, every=every, capacity=k_end // every + 1)
            mon = DivergenceMonitor(sc.communication.divergence_bound)
            return execute(net, fmu_paths, step=h, k_end=k_end,
                           algorithm=_alg.make(args.scheme), observers=[mon, rec])

        walls = {"cosim": [], "floor": []}
        for _ in range(args.repeat):
            walls["floor"].append(once(floor, fpaths))
            walls["cosim"].append(once(real, paths))
    n_fmu = len(real.instances)
    best = {k: min(v) for k, v in walls.items()}
    print(f"scenario {sc.name}: {n_fmu} FMUs, {k_end} steps of h = {h:g} s, {args.scheme}")
    for k in ("cosim", "floor"):
        us = best[k] / (n_fmu * k_end) * 1e6
        print(f"{k:6s} wall {best[k]:8.2f} s   {us:6.2f} us per FMU-step")
    ratio = best["cosim"] / best["floor"]
    print(f"ratio_to_floor {ratio:.3f}")
    return ratio


if __name__ == "__main__":
    main()
