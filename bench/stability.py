"""Benchmark (a measurement, not timed): the paper scenario's stability limit, predicted and
co-simulated.

    python bench/stability.py [--t-end 5] [--steps 1,2,3,4,5,6,8] [--out bench/out/stability]
                              [--scheme jacobi] [--no-feedthrough] [--chart docs/img/stability_chart.png]
                              [--smoke]

For each communication step h (ms) it co-simulates the scenario (real FMUs, fmpy master,
recording every step), then computes the stability chart of the frozen-c loop
(:func:`bipcons.stability.analyse`) with every run on it, and prints per h: c*(h), max_i c_i
reached, the predicted time of instability (:func:`bipcons.stability.predict`: the first time
the frozen map at the run's own gains c(t) has rho >= 1), the time the run diverged, the basis
of a "stable" prediction (the run's gain box certified, or the frozen gains) and whether
prediction and outcome agree. The chart goes to ``--chart``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from bipcons import orchestrator, stability
from bipcons import scenario as _scenario
from bipcons.errors import SimulationError

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--t-end", type=float, default=5.0)
    ap.add_argument("--steps", default="1,2,3,4,5,6,8", help="h values in ms")
    ap.add_argument("--scheme", default=None)
    ap.add_argument("--no-feedthrough", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "stability"))
    ap.add_argument("--chart", default=str(ROOT / "docs" / "img" / "stability_chart.png"))
    ap.add_argument("--fmu-dir", default=None)
    ap.add_argument("--smoke", action="store_true",
                    help="the smallest setting (one 50 ms run at h = 5 ms, a 1 x 2 grid, no chart "
                         "copied), to check that the script runs")
    a = ap.parse_args(argv)
    grid = {}
    if a.smoke:
        a.steps, a.t_end, a.chart, grid = "5", 0.05, "", {"h": [5e-3], "c": [1.0, 2.0]}
    s = _scenario.load(a.scenario)
    out = Path(a.out)
    ft = False if a.no_feedthrough else None
    runs = []
    for ms in [float(v) for v in a.steps.split(",")]:
        h = ms * 1e-3
        try:
            r = orchestrator.run(s, h=h, t_end=a.t_end, output_interval=h, scheme=a.scheme,
                                 feedthrough=ft, fmu_dir=a.fmu_dir)
        except SimulationError as e:
            r = e.result
        runs.append(r)
        print(f"ran h = {ms:g} ms: {r.status} {r.message}", flush=True)
    res = stability.analyse(s, scheme=a.scheme, feedthrough=ft, runs=runs, **grid)
    res.write(out)
    if a.chart:
        Path(a.chart).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "stability_chart.png", a.chart)
    print(f"\n{'h [ms]':>7} {'c*(h)':>7} {'max c':>9} {'t_cross':>9} {'t_div':>8}  outcome")
    ok = True
    for p in res.predictions:
        def f(v, fmt):
            return "-" if v is None else fmt.format(v)
        print(f"{p['h'] * 1e3:7.3g} {f(p['c_star'], '{:7.4f}')} {p['c_max_end']:9.4g} "
              f"{f(p['t_cross_predicted'], '{:9.4f}')} {f(p['t_diverged'], '{:8.4f}')}  "
              f"predicted {p['predicted']}{' (' + p['basis'] + ')' if p['basis'] else ''}, "
              f"observed {p['observed']}: "
              f"{'agrees' if p['agrees'] else 'DISAGREES'}")
        ok &= p["agrees"]
    print(f"\nall agree: {ok}; chart: {a.chart}; json: {out / 'stability.json'}")
    return 0 if ok or a.smoke else 1   # a 50 ms smoke run predicts nothing worth checking


if __name__ == "__main__":
    sys.exit(main())
