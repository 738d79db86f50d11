"""The sampled-loop certificate (bipcons.certificate) against brute force.

The step map is multi-affine in the gains (affine in each c_i; jointly for Jacobi) with every
master the analysis models but multi-rate periods; a certified box is checked against the
spectral radius at its vertices and at random gain vectors inside it, and against random
switching sequences of its vertex maps over 10^4 steps, for N = 4 (the paper) and N = 6."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from bipcons import certificate as CE
from bipcons import stability as S
from bipcons.scenario import from_data


@pytest.fixture(scope="module")
def paper(paper_scenario):
    return paper_scenario


@pytest.fixture(scope="module")
def six(paper_scenario):
    """N = 6 followers on a signed cycle (partition +,+,-,-,+,+), a scalar agent."""
    d = paper_scenario.to_data()
    adj = np.zeros((6, 6))
    for i, j, w in [(1, 0, 1.0), (2, 1, -1.5), (3, 2, 1.0), (4, 3, -2.0), (5, 4, 1.0), (0, 5, 1.0)]:
        adj[i, j] = w
    d.update(name="six", unspecified=[])
    d["agents"] = {"A": [[-1.0]], "B": [[1.0]], "C": [[1.0]], "E": [[1.0]]}
    d["graph"] = {"adjacency": adj.tolist(), "pinning": [1.0, 0, 0, 0, 0, 0]}
    d["gains"].update(Lbar=[[4.0]], P1=[[1.0]], P2=[[1.0]], c0=1.0, varrho="auto")
    d["gains"].pop("design")
    d["leader"].update(x0=[1.0], theta0=[0.5, 0.0])
    d["faults"] = [{"follower": 2, "profiles": [{"type": "sinusoid", "omega": 0.3}]}]
    d["initial"] = {"x": [[1.0], [-1.0], [0.5], [2.0], [-0.5], [1.5]]}
    return from_data(d, path="six.toml")


MASTERS = {
    "jacobi": S.LoopSettings(),
    "jacobi, no feedthrough": S.LoopSettings(feedthrough=False),
    "gauss-seidel": S.LoopSettings(scheme="gauss-seidel"),
    "gauss-seidel, no feedthrough": S.LoopSettings(scheme="gauss-seidel", feedthrough=False),
    "delays": S.LoopSettings(delays={"follower2->follower1": 2, "follower1->plant1": 1,
                                     "plant3->follower3": 1}),
}


# --------------------------------------------------------------------------- multi-affine
@pytest.mark.parametrize("name", list(MASTERS))
def test_the_step_map_is_affine_in_each_gain(paper, name):
    st = MASTERS[name]
    rng = np.random.default_rng(1)
    M = lambda c: S.step_map(paper, 4e-3, c, st).M  # noqa: E731
    for i in range(4):
        c = rng.uniform(0.8, 2.0, 4)
        a, b = c.copy(), c.copy()
        a[i], b[i] = 0.9, 1.7
        lam = rng.uniform()
        mid = c.copy()
        mid[i] = lam * a[i] + (1 - lam) * b[i]
        Ma, Mb = M(a), M(b)
        scale = max(np.abs(Ma).max(), 1.0)
        assert np.abs(M(mid) - (lam * Ma + (1 - lam) * Mb)).max() <= 1e-12 * scale
    # and multi-affine as a whole: the multilinear interpolation of the 16 vertices
    step = S.gain_stepper(paper, 4e-3, st)
    assert CE.multiaffine_error(step, [1.0] * 4, [1.3, 1.1, 1.6, 1.2], points=3) <= 1e-12


def test_jacobi_is_jointly_affine_and_gauss_seidel_is_not(paper):
    a, b, lam = np.array([1.0, 1.2, 0.9, 1.5]), np.array([1.4, 0.8, 1.3, 1.0]), 0.3
    for st, joint in ((MASTERS["jacobi"], True), (MASTERS["gauss-seidel"], False)):
        M = lambda c, st=st: S.step_map(paper, 5e-3, c, st).M  # noqa: E731
        err = np.abs(M(lam * a + (1 - lam) * b) - (lam * M(a) + (1 - lam) * M(b))).max()
        assert (err <= 1e-12 * np.abs(M(a)).max()) == joint


def test_multi_rate_maps_are_not_multi_affine_and_not_certified(paper):
    st = S.LoopSettings(periods={"follower2": 2})
    step = S.gain_stepper(paper, 2e-3, st)
    assert CE.multiaffine_error(step, [1.0] * 4, [1.3] * 4) > 1e-6
    res = CE.certify_box(step, [1.0] * 4, [1.05] * 4)
    assert not res.certified and "not multi-affine" in res.reason


# --------------------------------------------------------------------------- brute force
def _brute_force(step, lo, hi, cert, *, n_random=40, n_steps=10_000, seed=0):
    """The certificate's claims, tested without it (and its P with them)."""
    rng = np.random.default_rng(seed)
    verts, maps, _ = CE.vertex_maps(step, lo, hi)
    g = max(cert.gamma, cert.beta)
    rho = lambda M: float(np.abs(np.linalg.eigvals(M)).max())  # noqa: E731
    assert max(rho(M) for M in maps) < g
    for _ in range(n_random):
        c = rng.uniform(lo, hi)
        assert rho(step(c)[0]) < g
    # random switching among the vertex maps: V(z) = z^T P z falls by g^2 at every step from
    # the first on, and the state goes to zero
    P = cert.P
    z = maps[0] @ rng.standard_normal(maps[0].shape[0])
    z = z / np.linalg.norm(z)
    log_norm = 0.0
    for k in rng.integers(len(maps), size=n_steps):
        z_next = maps[k] @ z
        v, v_next = z @ P @ z, z_next @ P @ z_next
        assert v_next <= g**2 * v * (1 + 1e-9) + 1e-300
        s = np.linalg.norm(z_next)
        log_norm += np.log(s)
        z = z_next / s
    assert log_norm / n_steps <= np.log(g) + 1e-9 and log_norm < np.log(1e-3)
    return maps


def test_a_certified_box_holds_against_brute_force_n4(paper):
    h = 5e-3
    step = S.gain_stepper(paper, h)
    lo, hi = np.ones(4), np.array([1.15, 1.18, 1.12, 1.19])
    cert = CE.certify_box(step, lo, hi)
    assert cert.certified, cert.reason
    assert cert.n_vertices == 16 and cert.reduced_dim < cert.dim and cert.margin < 0
    _brute_force(step, lo, hi, cert)


@pytest.mark.slow
def test_a_certified_box_holds_against_brute_force_n6(six):
    h = 0.02
    step = S.gain_stepper(six, h)
    c_star = S.critical_gain(six, h)
    lo, hi = np.ones(6), np.full(6, 1 + 0.5 * (c_star - 1))
    cert = CE.certify_box(step, lo, hi)
    assert cert.certified, cert.reason
    assert cert.n_vertices == 64
    _brute_force(step, lo, hi, cert, n_random=20)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gauss-seidel", "jacobi, no feedthrough", "delays"])
def test_certified_boxes_with_other_masters(paper, name):
    st = MASTERS[name]
    h = 3e-3
    step = S.gain_stepper(paper, h, st)
    top = CE.uniform_limit(step, 4, c_from=1.0)
    hi = np.array([1.0, 0.9, 0.95, 0.85]) * (1 + 0.6 * (top - 1))
    cert = CE.certify_box(step, np.ones(4), np.maximum(hi, 1.0))
    assert cert.certified, cert.reason
    _brute_force(step, np.ones(4), np.maximum(hi, 1.0), cert, n_random=10, n_steps=2000)


def test_a_box_beyond_the_uniform_critical_gain_is_refused_quickly(paper):
    h = 5e-3
    step = S.gain_stepper(paper, h)
    c_star = S.critical_gain(paper, h)
    res = CE.certify_box(step, np.ones(4), np.full(4, 1.01 * c_star))
    assert not res.certified and res.P is None
    assert "leaves the disk" in res.reason and res.vertex_rho >= 1.0


def test_too_many_gains_is_not_certified_with_the_reason():
    step = lambda c: (np.zeros((3, 3)), 1)  # noqa: E731
    res = CE.certify_box(step, np.ones(7), np.full(7, 2.0), max_gains=6)
    assert not res.certified and "2^7 vertex LMIs" in res.reason


def test_a_degenerate_box_is_one_map(paper):
    step = S.gain_stepper(paper, 5e-3)
    res = CE.certify_box(step, np.ones(4), np.ones(4))
    assert res.certified and res.n_vertices == 1


# --------------------------------------------------------------------------- the designed cap
@pytest.mark.slow
def test_design_cap_is_certified_and_below_the_uniform_bounds(paper):
    h = 6e-3
    step = S.gain_stepper(paper, h)
    c_star = S.critical_gain(paper, h)
    d = CE.design_cap(step, paper.initial.c, h=h, c_star=c_star)
    assert d.certified and d.certificate.certified
    assert 1.0 < d.c_max < d.c_region <= c_star
    assert d.sigma == pytest.approx(0.5 * d.sigma0) and d.beta == pytest.approx(np.exp(-10 * h))
    # the box at the cap: every vertex inside the disk [-beta, gamma]; just above the region
    # bound the top corner leaves it, so no larger cap can be certified
    a, r = CE.disk(d.gamma, d.beta)
    for c in itertools.product([1.0, d.c_max], repeat=4):
        assert np.abs(np.linalg.eigvals(step(np.array(c))[0]) - a).max() < r
    above = CE.certify_box(step, np.ones(4), np.full(4, d.c_region * 1.001), gamma=d.gamma,
                           beta=d.beta)
    assert not above.certified
    assert d.to_dict()["certificate"]["certified"] is True
