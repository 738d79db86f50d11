"""Conservatism of the small-gain certificate against the vertex certificate (issue 25).

For a scenario and a step h, the cap c_max of ``bipcons.certificate.design_cap`` (the design's
disk: half the decay rate of the loop at c(0), sigma_alt = 10 /s) by the small-gain certificate
with each multiplier class, and optionally by the vertex certificate (2^N LMIs: minutes per box
at N = 6). Prints one line per certificate: c_max, the boxes tried, the wall time, the load.

    python bench/conservatism.py scenarios/n6.toml --h 0.002 [--classes grid,diagonal,pairwise]
        [--vertex] [--rtol 0.01]
"""

from __future__ import annotations

import argparse
import os
import time

from bipcons import certificate as CE
from bipcons import scenario as SC
from bipcons import stability as S


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--h", type=float, required=True)
    ap.add_argument("--classes", default="grid,diagonal,pairwise")
    ap.add_argument("--vertex", action="store_true", help="the vertex certificate too (slow)")
    ap.add_argument("--rtol", type=float, default=1e-2, help="the bisection's relative resolution")
    a = ap.parse_args()
    sc = SC.load(a.scenario)
    st = S.LoopSettings.of(sc)
    step = S.gain_stepper(sc, a.h, st)
    runs = [("small-gain", m) for m in a.classes.split(",") if m] + ([("vertex", "auto")] if a.vertex else [])
    for method, mult in runs:
        t0 = time.perf_counter()
        cap = CE.design_cap(step, sc.initial.c, h=a.h, rtol=a.rtol, method=method, multipliers=mult)
        wall = time.perf_counter() - t0
        label = method if method == "vertex" else f"small-gain/{mult}"
        good = sum(1 for _, ok, _ in cap.tried if ok)
        print(f"{sc.name} h = {a.h:g}  {label:<20} c_max {cap.c_max!s:<20} c_region {cap.c_region:.6g}  "
              f"boxes {len(cap.tried)} ({good} certified)  wall {wall:.1f} s  load {os.getloadavg()[0]:.1f}  "
              f"{time.strftime('%d %b %Y %H:%M')}", flush=True)
        for top, ok, why in cap.tried:
            print(f"    {top:.6g} {'certified' if ok else 'no'}  {why[:160]}", flush=True)


if __name__ == "__main__":
    main()
