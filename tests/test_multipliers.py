"""The small-gain certificate's LMI solved jointly in P and the multipliers (issue 25): a box of
the six-follower scenario beyond the frequency-grid route certified with pairwise full-block
multipliers, and every such certificate checked by independent routes: the P at all 2^N vertex
maps of the whole master (the vertex certificate's inequality), the spectrum at random gains of
the box, the multiplier's positivity at random points of the box (not only its vertices), and the
Lyapunov decrease at random states and gains."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bipcons import certificate as CE
from bipcons import scenario
from bipcons import stability as S

ROOT = Path(__file__).resolve().parent.parent


def _design_disk(step, n: int, h: float) -> tuple[float, float]:
    """``design_cap``'s disk: half the decay rate of the loop at c = 1, sigma_alt = 10 /s."""
    rho0 = float(np.abs(np.linalg.eigvals(step(np.ones(n))[0])).max())
    return math.exp(0.5 * math.log(rho0)), math.exp(-CE.SIGMA_ALT * h)


def _vertex_worst(step, P, lo, hi, a: float, r: float) -> float:
    """max over the 2^N vertex maps of lambda_max(M^T P M - r^2 P) (M = map - aI) on range(P),
    in the coordinates where P = I."""
    U = CE._basis(P)
    Li = np.linalg.inv(np.linalg.cholesky(U.T @ P @ U))
    worst = -math.inf
    for bits in itertools.product((False, True), repeat=len(lo)):
        M = step(np.where(bits, hi, lo))[0] - a * np.eye(P.shape[0])
        W = U.T @ (M.T @ P @ M - r ** 2 * P) @ U
        worst = max(worst, float(np.linalg.eigvalsh(Li @ W @ Li.T)[-1]))
    return worst


def _essential(step, lo, hi, gamma: float, beta: float):
    """``(A, Bu, Fu, rad, U)`` of the small-gain certificate for the box (its reduction, redone)."""
    free = CE._free(lo, hi)
    _c, M0, _s, B, F, rad, _b = CE._affine_parts(step, lo, hi, free)
    a, r = CE.disk(gamma, beta)
    U = CE._basis(np.hstack([M0, B]))
    Y = CE._basis(np.hstack([(U.T @ M0 @ U).T, (F @ U).T]))
    U = U @ Y
    k = U.shape[1]
    return (U.T @ M0 @ U - a * np.eye(k)) / r, U.T @ B / r, F @ U, rad, U


def test_pairwise_multipliers_certify_six_followers_beyond_the_grid_route():
    """n6 at 2 ms, the box [1, 7]: the grid route's best constant D-scaling has gain 1.025 > 1 (not
    certified, and no diagonal multiplier can: its SDP's margin is negative); the pairwise
    multipliers certify it, and the P they give passes the disk inequality at all 64 vertex
    maps of the whole master; the spectrum at random gains of the box is inside the disk."""
    h = 2e-3
    n6 = scenario.load(ROOT / "scenarios" / "n6.toml")
    step = S.gain_stepper(n6, h, S.LoopSettings.of(n6))
    gam, bet = _design_disk(step, 6, h)
    lo, hi = np.ones(6), np.full(6, 7.0)
    grid = CE.certify_box_small_gain(step, lo, hi, gamma=gam, beta=bet, multipliers="grid")
    assert not grid.certified and "D-scaled small-gain bound is 1.02" in grid.reason
    res = CE.certify_box_small_gain(step, lo, hi, gamma=gam, beta=bet)     # auto: pairwise at N = 6
    assert res.certified and "pairwise" in res.reason, res.reason
    # what design --h prints and writes names that class, not the grid route's
    assert CE.multiplier_words(res) == "full-block multipliers on every pair of followers"
    assert CE.multiplier_words(replace(res, reason=grid.reason)) == "one multiplier per follower"
    a, r = CE.disk(gam, bet)
    assert _vertex_worst(step, res.P, lo, hi, a, r) < 0
    rng = np.random.default_rng(1)
    for _ in range(12):
        c = rng.uniform(lo, hi)
        assert float(np.abs(np.linalg.eigvals(step(c)[0]) - a).max()) / r < 1.0


@pytest.mark.parametrize("group", [0, 2, 3])
def test_the_multiplier_sdp_on_the_paper_by_independent_checks(paper_scenario, group):
    """The paper at 5 ms, the box [1, 0.999 c_region]: the SDP's P and multipliers (diagonal,
    pairwise, triples) checked directly: the multiplier Q + S Delta + Delta S^T + Delta R Delta >= 0 at all
    16 vertices and at 200 random points of the box; e+^T P e+ < e^T P e for e+ = (A + Bu Delta
    Fu) e at random e and Delta; P at the 16 vertex maps of the whole master."""
    h = 5e-3
    step = S.gain_stepper(paper_scenario, h)
    gam, bet = _design_disk(step, 4, h)
    top = 0.999 * CE.uniform_limit(step, 4, gamma=gam, beta=bet)
    lo, hi = np.ones(4), np.full(4, top)
    A, Bu, Fu, rad, U = _essential(step, lo, hi, gam, bet)
    P, (Q, S_, R), red, status, _dt, _d = CE._multiplier_sdp(A, Bu, Fu, rad, group=group)
    assert P is not None and red <= -CE.RECHECK_RTOL, status
    if not group:
        assert np.count_nonzero(S_) == 0 and np.count_nonzero(Q - np.diag(np.diag(Q))) == 0
    rng = np.random.default_rng(0)
    points = [np.asarray(s) * rad for s in itertools.product((-1.0, 1.0), repeat=4)]
    points += [rng.uniform(-rad, rad) for _ in range(200)]
    for delta in points:
        Dl = np.diag(delta)
        Z = Q + S_ @ Dl + Dl @ S_.T + Dl @ R @ Dl
        assert np.linalg.eigvalsh(0.5 * (Z + Z.T))[0] >= -1e-12 * max(1.0, np.abs(Q).max())
    Lc = np.linalg.cholesky(P)
    for _ in range(200):
        e = rng.normal(size=A.shape[0])
        Acl = A + Bu @ np.diag(rng.uniform(-rad, rad)) @ Fu
        assert np.linalg.norm(Lc.T @ (Acl @ e)) < np.linalg.norm(Lc.T @ e)
    # lifted to the whole state as certify_box_small_gain does: the vertex certificate's inequality
    a, r = CE.disk(gam, bet)
    assert _vertex_worst(step, U @ P @ U.T, lo, hi, a, r) < 0
    # where the grid route certifies, the SDP is not tried: the same bits as multipliers="grid"
    grid = CE.certify_box_small_gain(step, lo, hi, gamma=gam, beta=bet, multipliers="grid")
    auto = CE.certify_box_small_gain(step, lo, hi, gamma=gam, beta=bet, multipliers="pairwise")
    assert grid.certified and np.array_equal(auto.P, grid.P) and auto.reason == grid.reason


def test_a_box_whose_top_corner_leaves_the_disk_is_refused_before_any_sdp(paper_scenario):
    h = 5e-3
    step = S.gain_stepper(paper_scenario, h)
    gam, bet = _design_disk(step, 4, h)
    top = 1.01 * CE.uniform_limit(step, 4, gamma=gam, beta=bet)
    res = CE.certify_box_small_gain(step, np.ones(4), np.full(4, top), gamma=gam, beta=bet,
                                    multipliers="pairwise")
    assert not res.certified and "top corner" in res.reason and "SDP" not in res.reason


def test_an_unknown_multiplier_class_is_refused():
    with pytest.raises(ValueError, match="multipliers must be one of 'auto', 'grid', 'diagonal', 'pairwise', 'triples'"):
        CE.certify_box_small_gain(lambda c: (np.eye(1), 1), [1.0], [2.0], multipliers="full")
