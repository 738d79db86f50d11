"""Benchmark: FMPy's public FMI call wrappers against the raw ctypes functions it loads.

    python bench/fmpy_calls.py [--calls 200000]

The master (``orchestrator/slave.py``) binds ``fmi2GetReal``/``fmi2SetReal``/``fmi2DoStep`` once
per slave. FMPy's public methods (``FMU2Slave.fmi2GetReal``...) route every call through
``_call`` (a dict look-up, the call logger check, the status check that raises), which this
measures side by side with the raw function in one run, on a real bipcons plant FMU. Prints the
microseconds per call of each and, last, ``ratio_public_to_raw <x>``.
"""

from __future__ import annotations

import argparse
import ctypes
import tempfile
import time
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from bipcons.fmus.build import FMUSpec, build_fmu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=200_000)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = build_fmu(FMUSpec("plant", (2, 1, 2, 1)), Path(tmp))
        md = read_model_description(str(path))
        unzip = extract(str(path), unzipdir=str(Path(tmp) / "x"))
        s = FMU2Slave(guid=md.guid, unzipDirectory=unzip,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="p")
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
        vr = (ctypes.c_uint * len(outs))(*outs)
        buf = np.zeros(len(outs))
        ptr = buf.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        raw = s._functions["fmi2GetReal"]   # noqa: SLF001 - what is measured
        public = s.fmi2GetReal
        comp = s.component
        best = {}
        for _ in range(3):  # alternate, keep the best of each
            for name, f in (("raw", raw), ("public", public)):
                t = time.perf_counter()
                for _ in range(args.calls):
                    f(comp, vr, len(outs), ptr)
                dt = (time.perf_counter() - t) / args.calls * 1e6
                best[name] = min(best.get(name, dt), dt)
        s.terminate()
        s.freeInstance()
    print(f"fmi2GetReal of {len(outs)} outputs: raw {best['raw']:.3f} us/call, "
          f"public {best['public']:.3f} us/call")
    print(f"ratio_public_to_raw {best['public'] / best['raw']:.2f}")


if __name__ == "__main__":
    main()
