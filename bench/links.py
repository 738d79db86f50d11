"""Benchmark: what each link model costs the master, against the same run with i.i.d. loss.

    python bench/links.py [--t-end 5] [--repeat 3] [--smoke]

The paper co-simulated (``bipcons.cosimulate``, the Python step: every run here has link
effects) with 10 % i.i.d. loss on every agent link (the original fast path) and with each link
model of ``docs/links.md`` on every agent link instead: a delay pmf, Gilbert-Elliott loss, a
schedule, a uniform quantizer. The runs alternate, ``--repeat`` times; the best wall time of each
is kept. Prints seconds per run and ``ratio_to_iid_loss`` per model. ``--smoke`` is the smallest
setting. Benchmarks are not tests: nothing here asserts.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import bipcons

ROOT = Path(__file__).resolve().parent.parent
CASES = {
    "iid_loss": dict(loss=0.1),
    "delay_pmf": dict(delay={"0": 0.7, "1": 0.2, "3": 0.1}),
    "gilbert_elliott": dict(loss={"model": "gilbert-elliott", "p_gb": 0.05, "p_bg": 0.25}),
    "schedule": dict(schedule={"period": 4, "deliver": [0, 1]}),
    "quantizer": dict(quantizer={"kind": "uniform", "step": 0.01}),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--smoke", action="store_true", help="the smallest setting (seconds)")
    a = ap.parse_args(argv)
    t_end, repeat = (0.05, 1) if a.smoke else (a.t_end, a.repeat)
    paper = bipcons.load(ROOT / "scenarios" / "paper.toml")
    bipcons.cosimulate(paper, t_end=0.01)                     # FMUs built and loaded once
    best = {k: float("inf") for k in CASES}
    for _ in range(repeat):
        for name, kw in CASES.items():
            t = time.perf_counter()
            bipcons.cosimulate(paper, t_end=t_end, **kw)
            best[name] = min(best[name], time.perf_counter() - t)
    print(f"paper, t_end = {t_end:g} s, h = 1 ms, best of {repeat}")
    for name, s in best.items():
        print(f"{name}: {s:.3f} s, ratio_to_iid_loss {s / best['iid_loss']:.3f}")


if __name__ == "__main__":
    main()
