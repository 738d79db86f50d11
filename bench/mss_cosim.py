"""Benchmark (a measurement, not timed): mean-square stability under actuation loss, predicted
(bipcons.mss) and measured on the real FMUs by a Monte Carlo over seeds through the sweep engine
on Dask (``bipcons sweep`` with ``communication.seed`` as a grid axis).

    python bench/mss_cosim.py [--out bench/out/mss_cosim] [--seeds 64] [--t-end 0.45]
                              [--workers 2] [--engine dask|local] [--steps 2,3] [--factors 0.5,...]
                              [--tail] [--smoke]

**The loop measured.** Per scenario (the paper; the six-follower scenario of tests/hosts/six.toml)
the adaptive gains are frozen (``tau2 = 0``, ``c0 = C``), the leader is at rest (``x0 = 0``,
``theta0 = 0``, ``phi = 0``) and the faults removed, so the co-simulated consensus error is
exactly ``delta_k = Cd z_k`` of the switched linear step map the analysis builds (checked: the
loss-free co-simulation against ``A^k z0``, ``z0`` the plants' initial states and their outputs
on the bus, to 1e-9), with i.i.d. loss ``p`` on every actuation link ``follower<i>->plant<i>``.

**Why not "some seed diverged".** Mean-square instability (``rho_ms > 1``) is not almost-sure
instability: near ``p_star`` the second moment is carried by rare long runs of losses while the
typical path decays with the slow local mode, so a few seeds over a long horizon see decay. The
observable is the empirical second moment ``m_k = mean over seeds |delta_k|^2``, its growth per
step over a window (least-squares log-slope, ``g = exp(slope)``), against the exact prediction of
the same window (``E|delta_k|^2`` from the second-moment recursion ``P <- E[A P A^T]`` started at
``z0 z0^T``) and ``rho_ms``. The window ``[K0, k1]`` is as long as ``N`` seeds measure ``m_k``:
``k1`` is the last step (of the horizon) where the model's relative standard error of the mean of
``N`` values, estimated from a Monte Carlo of the linear map, is at most :data:`REL_SE`. A point is
*observed unstable* iff ``g > 1``; the 95 % interval of ``g`` is a bootstrap over seeds. The heavy
tail is quantified by the linear map itself: ``R`` groups of ``N`` paths give the distribution of
the ``N``-seed estimate (its median, and the probability that it says ``g > 1``).
Points within 2 % (relative, in p) of p_star are reported, not counted.

``--tail``: the same estimator over a long horizon (3 s at 3 ms, the paper at 1.1 p_star) on the
linear map only, with 64 and 6400 paths: how far below ``rho_ms`` the sample mean's growth falls.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import bipcons
from bipcons import mss as Q
from bipcons.orchestrator import run
from bipcons.results import SimResult
from bipcons.scenario import from_data
from bipcons.tomlfile import dumps

ROOT = Path(__file__).resolve().parent.parent
C = 1.5
FACTORS = (0.5, 0.75, 0.9, 1.1, 1.3, 1.6)
K0 = 5            # first step of the fitted window (skips the first exchange's transient)
REL_SE = 0.5      # the window ends where the model's relative standard error of m_k exceeds this
GROUPS = 200      # linear-map groups of N paths (the N-seed estimator's distribution)
BOOT = 400        # bootstrap resamples over seeds


def measurement_scenario(path: Path):
    """The scenario with frozen gains, the leader at rest and no faults (see the docstring)."""
    d = bipcons.load(path).to_data()
    d["gains"]["tau2"] = 0.0
    d["gains"]["c0"] = C
    d["gains"].pop("design", None)
    d["unspecified"] = []
    n = len(d["leader"]["x0"])
    d["leader"]["x0"] = [0.0] * n
    d["leader"]["phi"] = [{"type": "constant", "value": 0.0} for _ in d["leader"]["phi"]]
    d["leader"]["theta0"] = np.zeros(np.shape(d["leader"]["theta0"])).tolist()
    d["faults"] = []
    d["name"] = f"{d['name']}_at_rest"
    return from_data(d, path=str(path)), d


def initial_state(s, names) -> tuple[np.ndarray, list]:
    """``z0`` of the step map for the scenario's initial plant states (the estimates start at 0;
    the bus holds the plants' outputs), and the indices of the plant states (``delta``: the leader
    is at rest)."""
    z0 = np.zeros(len(names))
    x = np.atleast_2d(np.asarray(s.initial.x, dtype=float))
    Cm = np.asarray(s.agents.C, dtype=float)
    ix = []
    for i in range(s.n_followers):
        for j in range(x.shape[1]):
            ix.append(names.index(f"plant{i + 1}:x[{j + 1}]"))
            z0[ix[-1]] = x[i, j]
        for j, y in enumerate(Cm @ x[i]):
            z0[names.index(f"bus:plant{i + 1}.y[{j + 1}]")] = y
    return z0, ix


def exact_curve(pm, q, z0, ix, K: int) -> np.ndarray:
    """``E|delta_k|^2``, k = 0..K, from the second-moment recursion (full coordinates)."""
    op = pm.operator(np.asarray(q, dtype=float), reduced=False)
    P = np.outer(z0, z0)
    out = np.empty(K + 1)
    for k in range(K + 1):
        out[k] = float(np.trace(P[np.ix_(ix, ix)]))
        P = op(P)
    return out


def linear_paths(pm, q, z0, ix, K: int, paths: int, rng) -> np.ndarray:
    """``|delta_k|^2`` of ``paths`` Monte Carlo paths of the switched linear map ``(K + 1, paths)``
    (deliveries i.i.d. with probabilities ``q``; ``B_e`` applied in its low-rank form)."""
    if pm.B is None:     # the affine maps as factors B_e = C[:, cols_e] R[cols_e] (bipcons.mss)
        FG = [(pm.C[:, c], pm.R[c].T) for c in pm.cols]
    else:
        FG = [Q._lowrank(B) for B in pm.B]
    A0T = pm.A0.T.copy()
    Z = np.tile(z0, (paths, 1))
    out = np.empty((K + 1, paths))
    for k in range(K + 1):
        out[k] = (Z[:, ix] ** 2).sum(axis=1)
        th = rng.random((paths, len(q))) < q
        Zn = Z @ A0T
        for e, (F, G) in enumerate(FG):
            Zn += th[:, e:e + 1] * ((Z @ G) @ F.T)
        Z = Zn
    return out


def growth(m: np.ndarray, k0: int, k1: int) -> float:
    """``exp`` of the least-squares slope of ``log m_k`` over ``k0..k1`` (growth per step)."""
    k = np.arange(k0, k1 + 1)
    return float(math.exp(np.polyfit(k, np.log(np.maximum(m[k0:k1 + 1], 1e-300)), 1)[0]))


def check_exact(s, pm, names, h: float) -> float:
    """The loss-free co-simulation of the real FMUs against ``A^k z0``: the largest error of delta."""
    z0, ix = initial_state(s, names)
    steps = 40
    res = run(s, s.communication.replace(h=h, seed=0, output_interval=h), t_end=steps * h)
    A = pm.at(np.ones(len(pm.links), bool))
    z, err = z0.copy(), 0.0
    for k in range(min(steps, len(res.t))):
        err = max(err, float(np.abs(res.delta[k].reshape(-1) - z[ix]).max()))
        z = A @ z
    return err


def sweep_file(out: Path, name: str, data: dict, act: list, cases: list, seeds: int, t_end: float) -> Path:
    """A sweep of the scenario ``data``: one block per step h, the loss p zipped over the actuation
    links, ``communication.seed`` a grid axis."""
    (out / f"{name}.toml").write_text(dumps(data, header=f"bench/mss_cosim.py: {name}"))
    lines = [f'name = "{name}"', f'scenario = "{name}.toml"', "", "[set]",
             f'"run.t_end" = {t_end!r}', "", "[output]", 'format = "csv"', "stability = false", ""]
    for h, ps in cases:
        lines += ["[[sweep]]", f'label = "h{h * 1e3:g}ms"',
                  f'set = {{ "communication.h" = {h!r}, "run.output_interval" = {h!r} }}',
                  f'grid = {{ "communication.seed" = {list(range(seeds))} }}',
                  "zip = { " + ", ".join(f'"communication.links.\\"{n}\\".loss" = {[float(p) for p in ps]}'
                                        for n in act) + " }", ""]
    path = out / f"{name}_sweep.toml"
    path.write_text("\n".join(lines))
    return path


def run_sweep(path: Path, out: Path, workers: int, engine: str = "dask") -> float:
    """``bipcons sweep PATH --out OUT --workers N --engine E`` (the command a user runs); its wall
    time. The engine is Dask by default (the measurement of docs/stability.md ran on Dask)."""
    exe = Path(sys.executable).with_name("bipcons")
    t0 = time.perf_counter()
    cmd = [str(exe), "sweep", str(path), "--out", str(out), "--workers", str(workers), "--no-progress"]
    if workers > 0:
        cmd += ["--engine", engine]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"bipcons sweep {path}: exit {p.returncode}\n{p.stderr[-3000:]}")
    print(p.stderr.strip().splitlines()[-1] if p.stderr.strip() else "", flush=True)
    return time.perf_counter() - t0


def read_points(out: Path, act: list) -> dict:
    """``(h, p) -> (seeds, K + 1)`` of ``|delta_k|^2`` (NaN after a divergence) from the sweep."""
    import csv
    with open(out / "sweep.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    got: dict = {}
    for r in rows:
        res = SimResult.read(out / r["folder"] / "timeseries.csv")
        d2 = (np.asarray(res.delta) ** 2).sum(axis=(1, 2))
        key = (round(float(r["h"]), 9), round(float(r[f'communication.links."{act[0]}".loss']), 9))
        got.setdefault(key, []).append((int(r["communication.seed"]), d2))
    return {k: sorted(v, key=lambda t: t[0]) for k, v in got.items()}


def tail_demo(s, act, h: float = 0.003, paths=(64, 6400), steps: int = 1000) -> list:
    """The sample mean's growth over a long horizon (the estimator near p_star), linear map only."""
    pst = Q.critical_loss(s, h, C, links=act)
    assert pst is not None
    p = 1.1 * pst
    ms = Q.MeanSquare(s, Q.LinkLaws.of(s, loss=0.5, links=act))
    pm = ms.maps(h, C)
    z0, ix = initial_state(s, ms.names)
    q = np.full(len(act), 1 - p)
    r = ms.rho_ms(h, C, Q.LinkLaws.of(s, loss=p, links=act))
    exact = exact_curve(pm, q, z0, ix, steps)
    rng = np.random.default_rng(1)
    m = linear_paths(pm, q, z0, ix, steps, max(paths), rng)
    k0 = steps // 4
    lines = [f"tail: {s.name} h = {h * 1e3:g} ms, p = 1.1 p* = {p:.4f}, rho_ms = {r:.6f}, exact growth over "
             f"steps {k0}..{steps}: {growth(exact, k0, steps):.6f}"]
    for n in paths:
        groups = m[:, : (max(paths) // n) * n].reshape(steps + 1, -1, n).mean(axis=2)
        g = np.array([growth(groups[:, j], k0, steps) for j in range(groups.shape[1])])
        lines.append(f"  {n} paths: growth of the sample mean median {np.median(g):.6f}"
                     + (f", 5-95 % [{np.percentile(g, 5):.6f}, {np.percentile(g, 95):.6f}], "
                        f"P(> 1) = {np.mean(g > 1):.2f} over {len(g)} groups" if len(g) > 1 else ""))
    single = np.array([growth(m[:, j], k0, steps) for j in range(min(200, m.shape[1]))])
    lines.append(f"  one path: median growth {np.median(single):.6f} (the typical path)")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "mss_cosim"))
    ap.add_argument("--seeds", type=int, default=64)
    ap.add_argument("--t-end", type=float, default=0.45)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--engine", choices=("dask", "local"), default="dask", help="the sweep's engine (bipcons sweep --engine)")
    ap.add_argument("--steps", default="2,3", help="h values in ms")
    ap.add_argument("--factors", default=",".join(map(str, FACTORS)), help="p / p_star")
    ap.add_argument("--tail", action="store_true", help="only the long-horizon estimator demo (linear map)")
    ap.add_argument("--smoke", action="store_true",
                    help="the paper at 3 ms, p = 0.3 and 0.6 (no p_star), 2 seeds, 0.06 s, serial")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = [ROOT / "scenarios" / "paper.toml", ROOT / "tests" / "hosts" / "six.toml"]
    factors = tuple(float(f) for f in a.factors.split(","))
    if a.tail:
        s, _ = measurement_scenario(cases[0])
        for line in tail_demo(s, [f"follower{i}->plant{i}" for i in range(1, s.n_followers + 1)]):
            print(line, flush=True)
        return 0
    if a.smoke:
        cases, a.steps, a.seeds, a.t_end, a.workers = cases[:1], "3", 2, 0.06, 0
    agree = total = skipped = 0
    lines, points = [], []
    rng = np.random.default_rng(2026)
    for path in cases:
        s, data = measurement_scenario(path)
        act = [f"follower{i}->plant{i}" for i in range(1, s.n_followers + 1)]
        ms = Q.MeanSquare(s, Q.LinkLaws.of(s, loss=0.5, links=act))
        plan = []
        for ms_ in [float(v) for v in a.steps.split(",")]:
            h = ms_ * 1e-3
            pstar = None if a.smoke else Q.critical_loss(s, h, C, links=act)
            ps = [min(0.97, f * pstar) for f in factors] if pstar is not None else [0.3, 0.6]
            ps = list(dict.fromkeys(ps))          # factors capped at 0.97 are one point
            plan.append((h, pstar, [round(p, 9) for p in ps]))
            err = check_exact(s, ms.maps(h, C), ms.names, h)
            print(f"{s.name:14} h = {ms_:g} ms: loss-free co-simulation against A^k z0: max |error| = "
                  f"{err:.2g}", flush=True)
            if not err < 1e-9:
                raise SystemExit("the co-simulation is not the analysed map: the measurement would mean nothing")
        sw = sweep_file(out, s.name, data, act, [(h, ps) for h, _, ps in plan], a.seeds, a.t_end)
        wall = run_sweep(sw, out / f"{s.name}_sweep", a.workers, a.engine)
        got = read_points(out / f"{s.name}_sweep", act)
        for h, pstar, ps in plan:
            pm = ms.maps(h, C)
            z0, ix = initial_state(s, ms.names)
            for p in ps:
                rows = got[(round(h, 9), round(p, 9))]
                K = min(len(d2) for _, d2 in rows) - 1
                E = np.stack([d2[:K + 1] for _, d2 in rows], axis=1)        # (K + 1, seeds)
                N = E.shape[1]
                q = np.full(len(act), 1.0 - p)
                r = ms.rho_ms(h, C, Q.LinkLaws.of(s, loss=p, links=act))
                exact = exact_curve(pm, q, z0, ix, K)
                lin = linear_paths(pm, q, z0, ix, K, GROUPS * N, rng)
                rel = lin.std(axis=1) / (math.sqrt(N) * lin.mean(axis=1))
                bad = np.nonzero(rel[K0:] > REL_SE)[0]
                k1 = K if len(bad) == 0 else max(K0 + 20, K0 + int(bad[0]) - 1)
                k1 = min(k1, K)
                m = E.mean(axis=1)
                g = growth(m, K0, k1)
                boot = np.array([growth(E[:, rng.integers(0, N, N)].mean(axis=1), K0, k1) for _ in range(BOOT)])
                lo, hi = np.percentile(boot, [2.5, 97.5])
                gm = np.array([growth(lin[:, j * N:(j + 1) * N].mean(axis=1), K0, k1) for j in range(GROUPS)])
                g_exact = growth(exact, K0, k1)
                observed = g > 1.0
                near = pstar is not None and abs(p - pstar) <= 0.02 * pstar
                ok = (r >= 1.0) == observed
                if near:
                    skipped += 1
                else:
                    total += 1
                    agree += ok
                pt = {"scenario": s.name, "h": h, "p_star": pstar, "p": p, "rho_ms": r, "seeds": N,
                      "window": [K0, k1], "g_emp": g, "g_emp_ci95": [float(lo), float(hi)], "g_exact": g_exact,
                      "g_model_N_median": float(np.median(gm)), "p_model_N_says_unstable": float(np.mean(gm > 1)),
                      "m_emp_over_exact_at_k1": float(m[k1] / exact[k1]), "predicted_unstable": bool(r >= 1),
                      "observed_unstable": bool(observed), "agrees": bool(ok), "near": bool(near)}
                points.append(pt)
                line = (f"{s.name:14} h = {h * 1e3:g} ms  p* = {pstar if pstar is None else round(pstar, 4)}  "
                        f"p = {p:.4f}  rho_ms = {r:.6f}  steps {K0}..{k1}: growth exact {g_exact:.6f}, "
                        f"co-sim {g:.6f} [{lo:.6f}, {hi:.6f}] ({N} seeds; model, {N} paths: median "
                        f"{np.median(gm):.6f}, P(> 1) {np.mean(gm > 1):.2f}); m/E at k1 {m[k1] / exact[k1]:.3f}; "
                        f"predicted {'unstable' if r >= 1 else 'stable'}, observed "
                        f"{'unstable' if observed else 'stable'}"
                        f"{'  (within 2 %: not counted)' if near else ('  agrees' if ok else '  DISAGREES')}")
                print(line, flush=True)
                lines.append(line)
        lines.append(f"{s.name}: sweep of {sum(len(v) for v in got.values())} co-simulations, {wall:.0f} s")
        print(lines[-1], flush=True)
    summary = f"agreement: {agree} of {total} points (>2 % from p*), {skipped} near p* not counted"
    print(summary)
    (out / "summary.json").write_text(json.dumps({"lines": lines, "points": points, "summary": summary,
                                                  "seeds": a.seeds, "t_end": a.t_end}, indent=1))
    return 0 if agree == total or a.smoke else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
