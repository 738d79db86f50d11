"""Benchmark (a measurement, not timed): mean-square stability under actuation loss, predicted
(bipcons.mss) and co-simulated with the real FMUs through the sweep engine, seeds as an axis.

    python bench/mss_cosim.py [--out bench/out/mss_cosim] [--seeds 5] [--t-end 3] [--workers 0]
                              [--smoke]

Per scenario (the paper; the six-follower scenario of tests/hosts/six.toml) the adaptive gains
are frozen (``tau2 = 0``, ``c0 = C``) so the co-simulated loop is the analysed one, with i.i.d.
loss ``p`` on every actuation link ``follower<i>->plant<i>``. For each step h it computes
``p_star(h, C)`` and co-simulates a grid of ``p`` around it, one run per seed (the
co-simulation of ``bipcons run``; the runs are serial, not through the sweep engine). A point
is *observed diverged* when some seed diverged (the master's divergence bound) or the mean over
seeds of the last recorded ``max_i |delta_i|^2`` exceeds that at a quarter of the horizon by
a factor of 100, else stable; it is *predicted* unstable when ``rho_ms >= 1``. Points within 2 %
(relative, in p) of p_star are reported, not counted. Prints one line per point and the
agreement count.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import bipcons
from bipcons import mss as Q
from bipcons.errors import SimulationError
from bipcons.orchestrator import run
from bipcons.scenario import from_data

ROOT = Path(__file__).resolve().parent.parent
C = 1.5
FACTORS = (0.5, 0.75, 0.9, 1.1, 1.3, 1.6)


def frozen(path: Path):
    d = bipcons.load(path).to_data()
    d["gains"]["tau2"] = 0.0
    d["gains"]["c0"] = C
    d["gains"].pop("design", None)
    d["unspecified"] = []
    return from_data(d, path=str(path))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "mss_cosim"))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--t-end", type=float, default=3.0)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--steps", default="2,3", help="h values in ms")
    ap.add_argument("--smoke", action="store_true", help="one scenario, one h, no p_star, three p, one seed, 0.1 s")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = [ROOT / "scenarios" / "paper.toml", ROOT / "tests" / "hosts" / "six.toml"]
    factors = FACTORS
    if a.smoke:
        cases, a.steps, a.seeds, a.t_end, factors = cases[:1], "3", 1, 0.1, (0.5, 1.5)
    agree = total = skipped = 0
    lines = []
    for path in cases:
        s = frozen(path)
        act = [f"follower{i}->plant{i}" for i in range(1, s.n_followers + 1)]
        for ms_ in [float(v) for v in a.steps.split(",")]:
            h = ms_ * 1e-3
            pstar = None if a.smoke else Q.critical_loss(s, h, C, links=act)   # smoke: a fixed grid
            ps = [min(0.97, f * pstar) for f in factors] if pstar is not None else [0.3, 0.6, 0.9]
            ana = Q.MeanSquare(s, Q.LinkLaws.of(s, loss=0.5, links=act))
            for p in ps:
                laws = Q.LinkLaws.of(s, loss=p, links=act)
                r = ana.rho_ms(h, C, laws)
                rows = []
                for seed in range(a.seeds):
                    comm = s.communication.replace(h=h, seed=seed, output_interval=h * max(1, round(0.01 / h)),
                                                   links={n: {"loss": p} for n in act})
                    try:
                        res = run(s, comm, t_end=a.t_end)
                    except SimulationError as e:
                        res = e.result
                    rows.append(res)
                div = any(r_.status == "diverged" for r_ in rows)
                if not div:
                    d2 = []
                    for r_ in rows:
                        dn = np.linalg.norm(r_.delta, axis=2).max(axis=1) ** 2
                        k4 = len(dn) // 4
                        d2.append((dn[k4], dn[-1]))
                    q1, q2 = np.mean([v[0] for v in d2]), np.mean([v[1] for v in d2])
                    div = bool(q2 > 100 * q1)
                near = pstar is not None and abs(p - pstar) <= 0.02 * pstar
                ok = (r >= 1.0) == div
                if near:
                    skipped += 1
                else:
                    total += 1
                    agree += ok
                line = (f"{s.name:6} h = {ms_:g} ms  p* = {pstar if pstar is None else round(pstar, 4)}  "
                        f"p = {p:.4f}  rho_ms = {r:.6f}  predicted {'unstable' if r >= 1 else 'stable'}, "
                        f"observed {'diverged' if div else 'stable'} over {a.seeds} seeds"
                        f"{'  (within 2 %: not counted)' if near else ('  agrees' if ok else '  DISAGREES')}")
                print(line, flush=True)
                lines.append(line)
    summary = f"agreement: {agree} of {total} points (>2 % from p*), {skipped} near p* not counted"
    print(summary)
    (out / "summary.json").write_text(json.dumps({"lines": lines, "summary": summary}, indent=1))
    return 0 if agree == total or a.smoke else 1


if __name__ == "__main__":
    raise SystemExit(main())
