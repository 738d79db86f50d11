"""Benchmark (a measurement, not timed by any test): the mean-square analysis at N followers.

    python bench/mss.py [--n 50] [--h 0.003] [--c 1.0] [--smoke]

The paper's agents and gains on a signed cycle of N followers (structurally balanced, the
leader pinned to follower 1), Jacobi with feedthrough, i.i.d. loss p = 0.3 on every actuation
link ``follower<i>->plant<i>`` (N links, affine in the deliveries). Prints the state size, the
essential coordinates, the wall time of the pattern maps (N + 2 passes of the master), of
``rho_ms`` (matrix-free, ARPACK with the Collatz-Wielandt bracket) and of ``p_star``, and the
loss-free ``rho^2`` beside ``rho_ms`` at p = 0.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import bipcons
from bipcons import mss as Q
from bipcons import stability as S
from bipcons.scenario import from_data

ROOT = Path(__file__).resolve().parents[1]


def cycle(n_followers: int):
    """The paper scenario's agents and gains on a signed cycle of N followers."""
    d = bipcons.load(ROOT / "scenarios" / "paper.toml").to_data()
    N = n_followers
    part = [1 if (k // 2) % 2 == 0 else -1 for k in range(N)]
    adj = np.zeros((N, N))
    for i in range(N):
        j = (i - 1) % N
        adj[i, j] = (1.0 + 0.5 * (i % 3)) * part[i] * part[j]
    d.update(name=f"cycle{N}", unspecified=[])
    d["graph"] = {"adjacency": adj.tolist(), "pinning": [1.0] + [0.0] * (N - 1)}
    d["gains"].pop("design", None)
    d["gains"]["varrho"] = "auto"
    d["gains"]["c0"] = 1.0
    d["faults"] = []
    d["initial"] = {"x": [[0.1 * (i % 5), -0.1 * (i % 3)] for i in range(N)]}
    return from_data(d, path=f"cycle{N}.toml")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--h", type=float, default=3e-3)
    ap.add_argument("--c", type=float, default=1.0)
    ap.add_argument("--smoke", action="store_true", help="N = 3, no p_star")
    a = ap.parse_args(argv)
    if a.smoke:
        a.n = 3
    s = cycle(a.n)
    act = [f"follower{i}->plant{i}" for i in range(1, a.n + 1)]
    t0 = time.perf_counter()
    ms = Q.MeanSquare(s, Q.LinkLaws.of(s, loss=0.3, links=act))
    pm = ms.maps(a.h, a.c)
    t1 = time.perf_counter()
    r = ms.rho_ms(a.h, a.c)
    t2 = time.perf_counter()
    r0 = ms.rho_ms(a.h, a.c, Q.LinkLaws.of(s, loss=0.0, links=act).replace_loss(0.0, act))
    t3 = time.perf_counter()
    rho = S.spectral_radius(s, a.h, a.c)
    ps = None if a.smoke else Q.critical_loss(s, a.h, a.c, links=act)
    t4 = time.perf_counter()
    print(f"N = {a.n}: {pm.n} states, {pm.dim} essential, {len(act)} lossy links "
          f"({'affine' if pm.affine else 'enumerated'})")
    print(f"  pattern maps {t1 - t0:.2f} s; rho_ms(p = 0.3) = {r:.8f} in {t2 - t1:.2f} s; "
          f"rho_ms(p = 0) = {r0:.10f} vs rho^2 = {rho ** 2:.10f} ({t3 - t2:.2f} s); "
          f"p_star = {ps} in {t4 - t3:.2f} s (h = {a.h:g} s, c = {a.c:g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
