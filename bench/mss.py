"""Benchmark (a measurement, not timed by any test): the mean-square analysis at N followers.

    python bench/mss.py [--scenario scenarios/n50.toml] [--h 0.003] [--c 1.0]
                        [--cases all,act,burst,delay,pstar,pstar-all] [--maps-only] [--smoke]

``scenarios/n50.toml`` (bipcons.networks: 50 followers, a random structurally balanced signed
digraph; loss-free rho^2 = 0.98646 at h = 3 ms, c = 1), Jacobi with feedthrough. Each case
prints the state size, the essential coordinates, the wall time of the pattern maps and of
``rho_ms`` (or ``p_star``):

* ``all``: i.i.d. loss 0.3 on every agent link (``follower<j>->follower<i>``);
* ``act``: i.i.d. loss 0.3 on every actuation link ``follower<i>->plant<i>``;
* ``burst``: Gilbert-Elliott loss (p_gb 0.05, p_bg 0.25) on three actuation links (8 joint states);
* ``delay``: the delay pmf {0: 0.7, 1: 0.2, 3: 0.1} with i.i.d. loss 0.1 on one actuation link;
  ``burst`` and ``delay`` (Markov jump systems) at 100 essential coordinates and more print the
  certified bracket ``rho_ms_bracket`` of ``bipcons.mss._markov_bracket`` (the value only when it
  is within 1e-9);
* ``pstar``: the critical i.i.d. loss on the actuation links;
* ``pstar-all``: the critical i.i.d. loss on every agent link (``bipcons.mss.critical_loss``
  with no ``links``, the default of ``bipcons stability --critical-loss``): the 115
  ``follower<j>->follower<i>`` links (:class:`bipcons.mss.LinkLaws` drops the leader's, whose
  outputs are exogenous). When there is none below 0.999, the check below is at every point of the scan.

Above 100 essential coordinates ``rho_ms`` and the decisions of ``p_star`` go by the
Stein-Woodbury route (``bipcons.mss._Stein``): the case prints its counts (Stein solves, GMRES
iterations) and a check that does not trust it: a Collatz-Wielandt upper bound from the ``P`` of
``mu P - L(P) = I`` with ``L`` applied by ``PatternMaps.operator`` (``rho(Abar)^2`` is the lower
bound), and for ``p_star`` that bound below 1 at ``0.999 p_star``. Time it with
``OPENBLAS_NUM_THREADS=1`` on a shared machine; it prints the load and the CPU time.

``--maps-only``: the pattern maps alone (two passes of the master and the essential
coordinates, instead of one pass per link). ``--smoke``: scenarios/paper.toml, every case but
``pstar`` (seconds; ``pstar-all`` there by the dense decisions, below the Stein route's size).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import bipcons
from bipcons import mss as Q
from bipcons.linkmodels import DelayPMF, GilbertElliott
from bipcons.orchestrator.network import link_names

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "n50.toml"))
    ap.add_argument("--h", type=float, default=3e-3)
    ap.add_argument("--c", type=float, default=1.0)
    ap.add_argument("--cases", default="all,act,burst,delay,pstar,pstar-all")
    ap.add_argument("--maps-only", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="scenarios/paper.toml, every case but pstar (seconds)")
    a = ap.parse_args(argv)
    if a.smoke:
        a.scenario = str(ROOT / "scenarios" / "paper.toml")
        a.cases = "all,act,burst,delay,pstar-all"
    s = bipcons.load(a.scenario)
    N = s.n_followers
    act = [f"follower{i}->plant{i}" for i in range(1, N + 1)]
    agent = sorted(n for n, is_agent in link_names(s.graph, s.gains.leader_observer).items() if is_agent)
    ge = GilbertElliott(p_gb=0.05, p_bg=0.25)
    laws = {"all": Q.LinkLaws.of(s, loss=0.3), "act": Q.LinkLaws.of(s, loss=0.3, links=act),
            "burst": Q.LinkLaws(bursts={n: ge for n in act[:3]}),
            "delay": Q.LinkLaws(delays={act[0]: DelayPMF(((0, 0.7), (1, 0.2), (3, 0.1)))}, loss={act[0]: 0.1}),
            "pstar": Q.LinkLaws.of(s, loss=0.5, links=act), "pstar-all": Q.LinkLaws().replace_loss(0.5, agent)}
    print(f"{s.name}: {N} followers, h = {a.h:g} s, c = {a.c:g}; load {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    for case in a.cases.split(","):
        t0 = time.perf_counter()
        ms = Q.MeanSquare(s, laws[case])
        pm = ms.maps(a.h, a.c)
        t1 = time.perf_counter()
        head = (f"  {case:9s}: {len(ms.links)} links, {pm.n} states, {pm.dim} essential "
                f"({'affine' if pm.affine else 'enumerated'}); pattern maps {t1 - t0:.2f} s")
        if a.maps_only:
            print(head, flush=True)
            continue
        c1 = time.process_time()
        if case.startswith("pstar"):
            on = act if case == "pstar" else agent
            v = Q.critical_loss(s, a.h, a.c, links=None if case == "pstar-all" else act, stats=(st := {}))
            wall, cpu = time.perf_counter() - t1, time.process_time() - c1
            how = ""
            if v is not None and pm.maps is None and pm.dim >= Q.STEIN_MIN:
                # below p_star, a certificate that does not trust the route: Collatz-Wielandt from
                # the P of P - L(P) = I with L applied by PatternMaps.operator; above, rho_ms itself
                lo = ms.stein(pm, ms.q_static(Q.LinkLaws().replace_loss(v * (1 - 1e-3), on))).upper(1.0)
                hi = ms.stein(pm, ms.q_static(Q.LinkLaws().replace_loss(v * (1 + 1e-3), on))).radius()
                how = (f"; checked: rho_ms(0.999 p_star) <= 1 - {1 - lo:.3g} (Collatz-Wielandt), "
                       f"rho_ms(1.001 p_star) = {hi:.6f}")
            elif v is None and pm.maps is None and pm.dim >= Q.STEIN_MIN:
                # none on the scan: the same bound below 1 at every point of it
                c2 = time.process_time()
                up = max(ms.stein(pm, ms.q_static(Q.LinkLaws().replace_loss(float(p), on))).upper(1.0)
                         for p in Q.P_SCAN)
                how = (f"; checked: rho_ms <= 1 - {1 - up:.3g} at every point of the scan (Collatz-Wielandt "
                       f"from the P of P - L(P) = I, L applied by PatternMaps.operator; "
                       f"{time.process_time() - c2:.2f} s CPU)")
            print(f"{head}; p_star = {v} in {wall:.2f} s ({cpu:.2f} s CPU; "
                  f"{st.get('decisions', 0)} decisions, {st.get('solves', 0)} Stein solves{how}); "
                  f"load {os.getloadavg()[0]:.1f}", flush=True)
        else:
            v = ms.rho_ms(a.h, a.c)
            wall, cpu = time.perf_counter() - t1, time.process_time() - c1
            how = ""
            if ms.last_stein is not None:
                sv = ms.last_stein
                how = (f"; Stein-Woodbury: rtol {sv.delta:.0e}, m = {sv.m}, {sv.solves} Stein solves, "
                       f"GMRES iterations {sum(sv.gmres_its)} over {len(sv.gmres_its)} decisions")
                c2 = time.process_time()
                up = min(sv.upper(max(v, sv.rho_S) * (1 + d)) for d in (1e-8, 1e-7, 1e-6, 1e-5, 1e-4))
                how += (f"; checked: rho(Abar)^2 <= rho_ms <= {up:.10f} (Collatz-Wielandt from the P of "
                        f"mu P - L(P) = I, L applied by PatternMaps.operator; {time.process_time() - c2:.2f} s CPU)")
            if ms.last_markov is not None:
                b = ms.last_markov
                print(f"{head}; rho_ms_bracket [{b.lo:.12f}, {b.up:.10f}] (relative width {b.width:.2g}"
                      f"{', exact' if b.exact else ', a bracket, not the value'}) in {wall:.2f} s ({cpu:.2f} s CPU; "
                      f"lower bound rho(first moment)^2 {b.lo_s:.2f} s; upper: Collatz-Wielandt from the GMRES "
                      f"solution of mu X - L(X) = I at mu = {b.mu:.10f}, {b.steps} GMRES iterations); "
                      f"load {os.getloadavg()[0]:.1f}", flush=True)
                continue
            print(f"{head}; rho_ms = {v:.10f} in {wall:.2f} s ({cpu:.2f} s CPU{how}); "
                  f"load {os.getloadavg()[0]:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
