"""Solve times of the sampled-loop certificate against the number of followers N (2^N vertices).

A scalar agent (n = 1) on a signed cycle of N followers (structurally balanced), Jacobi at
h = 20 ms, the box c_i in [1, 1 + 0.5 (c*(h) - 1)] (certified for every N here), and the paper
(N = 4, n = 2) at 5 ms. Prints, per case: vertices, essential states, LMI solves, solve time
and wall time of bipcons.certificate.certify_box; the last line is the largest N whose box was
certified within the time budget.

    python bench/certificate.py [--max-n 8] [--budget 300] [--smoke]

``--smoke``: the smallest case only (N = 2), to check that the script runs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import bipcons
from bipcons import certificate as CE
from bipcons import stability as S
from bipcons.scenario import from_data

ROOT = Path(__file__).resolve().parents[1]


def cycle(n_followers: int):
    """The paper scenario's data with a scalar agent on a signed cycle of N followers."""
    d = bipcons.load(ROOT / "scenarios" / "paper.toml").to_data()
    N = n_followers
    part = [1 if (k // 2) % 2 == 0 else -1 for k in range(N)]
    adj = np.zeros((N, N))
    for i in range(N):
        j = (i - 1) % N
        adj[i, j] = (1.0 + 0.5 * (i % 3)) * part[i] * part[j]
    d.update(name=f"cycle{N}", unspecified=[])
    d["agents"] = {"A": [[-1.0]], "B": [[1.0]], "C": [[1.0]], "E": [[1.0]]}
    d["graph"] = {"adjacency": adj.tolist(), "pinning": [1.0] + [0.0] * (N - 1)}
    d["gains"].update(Lbar=[[4.0]], P1=[[1.0]], P2=[[1.0]], c0=1.0, varrho="auto")
    d["gains"].pop("design")
    d["leader"].update(x0=[1.0], theta0=[0.5, 0.0])
    d["faults"] = []
    d["initial"] = {"x": [[float((-1) ** k)] for k in range(N)]}
    return from_data(d, path=f"cycle{N}.toml")


def case(label, scenario, h, frac):
    step = S.gain_stepper(scenario, h)
    c_star = S.critical_gain(scenario, h)
    N = scenario.n_followers
    t0 = time.perf_counter()
    res = CE.certify_box(step, np.ones(N), np.full(N, 1 + frac * (c_star - 1)),
                         max_gains=N)
    wall = time.perf_counter() - t0
    print(f"{label:<22} N = {N}  vertices {res.n_vertices:4d}  essential states "
          f"{res.reduced_dim:3d}  certified {res.certified!s:5}  solve {res.solve_time:7.1f} s  "
          f"wall {wall:7.1f} s  [{res.status}]", flush=True)
    return res.certified, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-n", type=int, default=8)
    ap.add_argument("--budget", type=float, default=300.0, help="stop once a case takes longer [s]")
    ap.add_argument("--smoke", action="store_true", help="the smallest case only (N = 2)")
    args = ap.parse_args()
    if not args.smoke:
        case("paper, 5 ms", bipcons.load(ROOT / "scenarios" / "paper.toml"), 5e-3, 0.9)
    largest = None
    for N in range(2, 2 + 1 if args.smoke else args.max_n + 1):
        ok, wall = case("scalar cycle, 20 ms", cycle(N), 0.02, 0.5)
        if ok and wall <= args.budget:
            largest = N
        if wall > args.budget:
            break
    print(f"largest_n_within_budget {largest}")


if __name__ == "__main__":
    main()
