"""The worst case over arbitrary delivery sequences, for ``bipcons stability --worst-case``.

The support is the link laws' analysed links (:attr:`bipcons.mss.LinkLaws.links`: those the
link options or the scenario make lossy, bursty or scheduled): each of them may deliver or hold
at every base step, in any sequence. The growth per base step of the worst sequence is the joint
spectral radius (JSR) of the pattern maps ``{A(theta)}``; :func:`bipcons.mss.worst_case`
brackets it (``lower`` from products, ``upper`` from a norm: a common quadratic Lyapunov
function when the SDP is small enough).

A hold-last-value link that never delivers holds its value for ever (an eigenvalue 1), so that
bracket's lower bound is always at least 1, from a schedule no scenario can run (the schema
refuses a link that never delivers). This module adds the lower bound over *runnable* schedules,
those in which every link of the support delivers at least once per period
(:func:`covering_lower`, ``worst_case``'s beam search over products, :func:`bipcons.mss.beam_products`), checks it by the
hyper-period analysis of the schedule itself (:meth:`bipcons.mss.MeanSquare.hyper_rho`, the
maps rebuilt from that schedule: an independent route), and writes it as a scenario file whose
co-simulation reproduces the growth. ``lower`` (written) is the larger of the two lower bounds.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from . import mss as Q
from . import stability as S
from .linkmodels import Schedule

__all__ = ["covering_lower", "analyse", "write_scenario", "MAX_POINTS", "MAX_LEN", "BEAM", "SDP_MAX"]

#: most (h, c) points of one --worst-case (each is a search over products and an SDP)
MAX_POINTS = 5
#: longest product searched, and the beam kept per length
MAX_LEN = 6
BEAM = 64
#: the SDP upper bound (a common quadratic Lyapunov function) when essential states x patterns <= this;
#: above, the numpy norm bounds only (the SDP of 24 states x 16 patterns takes about a minute here)
SDP_MAX = 400


def covering_lower(ms: Q.MeanSquare, h: float, c, *, max_len: int = MAX_LEN, beam: int = BEAM):
    """``(lower, schedule)``: the largest ``rho(A_{T-1} ... A_0)^(1/T)``, ``T <= max_len``, found
    by a beam search over products in which every analysed link delivers at least once, and the
    periodic schedule (link -> :class:`~bipcons.linkmodels.Schedule`, period ``T``) applying
    ``A_0`` at base step 0. ``(0.0, {})`` if no product of that length covers every link."""
    pm = ms.maps(h, c)
    bits, maps = pm.all_maps(reduced=True)
    L = len(pm.links)
    codes = [int(np.sum(b.astype(np.int64) << np.arange(L))) for b in bits]
    best, best_seq = Q.beam_products(maps, max_len=max_len, beam=beam, codes=codes, full=(1 << L) - 1)
    if not best_seq:
        return 0.0, {}
    return best, Q.schedule_of(best_seq, bits, pm.links)


def _check_support(laws: Q.LinkLaws) -> None:
    if laws.empty:
        raise ValueError("--worst-case needs a support: lossy, bursty or scheduled links (--loss, --burst, "
                         "--schedule or the scenario's [communication] links)")
    if laws.delays:
        raise ValueError("--worst-case: links with a delay pmf are not in the worst-case analysis (only "
                         "deliver/hold sequences)")


def analyse(scenario, laws: Q.LinkLaws, points, *, settings: S.LoopSettings | None = None,
            max_len: int = MAX_LEN, beam: int = BEAM, sdp_max: int = SDP_MAX) -> list[dict]:
    """The worst case at each ``(h, c)`` of ``points`` (``c`` uniform or per follower) over
    arbitrary deliver/hold sequences of ``laws``' analysed links (the probabilities do not
    matter, only which links may lose). One dict per point: ``lower`` / ``upper`` (the JSR
    bracket per base step), ``lower_any`` (:func:`bipcons.mss.worst_case`'s, schedules that
    may never deliver a link), ``lower_runnable`` and its ``schedule`` (every link delivers at
    least once per period; None if none was found), ``hyper_rho`` (that schedule's exact rho
    over its hyper-period, from maps rebuilt for the schedule), ``upper_from``."""
    _check_support(laws)
    points = list(points)
    if len(points) > MAX_POINTS:
        raise ValueError(f"--worst-case: {len(points)} (h, c) points; at most {MAX_POINTS} (each is a search "
                         "over products and an SDP): give --h and --c with fewer values")
    st = settings or S.LoopSettings.of(scenario)
    support = dataclasses.replace(laws, loss={n: 0.5 for n in laws.links}, bursts={}, schedules={})
    ms = Q.MeanSquare(scenario, support, st)
    out = []
    for h, c in points:
        t0 = time.perf_counter()
        wc = Q.worst_case(ms, h, c, max_len=max_len, beam=beam, sdp_max=sdp_max)
        lo_run, sched = covering_lower(ms, h, c, max_len=max_len, beam=beam)
        hyper = None
        if sched:
            hyper = Q.MeanSquare(scenario, Q.LinkLaws(schedules=sched), st).hyper_rho(h, c)
        lower = max(wc.lower, lo_run)
        upper = max(wc.upper, lower)
        cv = np.broadcast_to(np.asarray(c, dtype=float), (scenario.n_followers,))
        out.append({
            "h": float(h), "c": float(cv[0]) if np.all(cv == cv[0]) else cv.tolist(),
            "support": list(ms.links), "lower": lower, "upper": upper if math.isfinite(upper) else None,
            "upper_from": wc.upper_from if math.isfinite(upper) else "none finite", "lower_any": wc.lower,
            "any_schedule": {k: v.to_dict() for k, v in wc.schedule.items()},
            "lower_runnable": lo_run if sched else None,
            "schedule": {k: v.to_dict() for k, v in sched.items()} if sched else None,
            "hyper_rho": hyper, "product_length": next(iter(sched.values())).period if sched else None,
            "wall_s": time.perf_counter() - t0})
    return out


def write_scenario(scenario, point: dict, path) -> Path:
    """``scenario`` with the runnable destabilising schedule of ``point`` on its support (its
    other link settings kept), written as a complete scenario file at the point's step."""
    from .tomlfile import dumps
    sched = {k: Schedule(period=v["period"], deliver=tuple(v["deliver"]), offset=v["offset"])
             for k, v in point["schedule"].items()}
    wc = Q.WorstCase(lower=point["lower_runnable"], upper=math.inf if point["upper"] is None else point["upper"],
                     upper_from=point["upper_from"], schedule=sched,
                     product_length=int(point["product_length"]), n_maps=0, wall=0.0)
    from .scenario import from_data
    s = wc.scenario(scenario)
    c = point["c"]
    d = s.replace(name=f"{scenario.name}_worst_h{point['h'] * 1e3:g}ms",
                  communication=s.communication.replace(h=point["h"])).to_data()
    d["gains"]["tau2"] = 0.0             # the coupling gains frozen at the analysed c
    d["gains"]["c0"] = c
    d["gains"].pop("c_max", None)
    s = from_data(d, path=scenario.path)
    header = (f"Scenario {s.name!r} written by bipcons stability --worst-case from {scenario.path or 'a scenario'}:\n"
              f"the step h = {point['h']:g} s and a periodic delivery schedule (period {point['product_length']}) "
              f"on {', '.join(sched)}, the product with the largest growth found in which every link delivers:\n"
              f"rho over the hyper-period = {point['hyper_rho']:.9g} per base step with the coupling gains "
              f"frozen at c = {c} (gains.tau2 = 0, gains.c0 = c; JSR bracket [{point['lower']:.6g}, "
              f"{point['upper'] if point['upper'] is None else round(point['upper'], 6)}]). With the gains frozen "
              f"at c the consensus error of a co-simulation grows (or decays) at that rate. See docs/stability.md.")
    out = Path(path)
    out.write_text(dumps(s.to_data(), header=header))
    return out
