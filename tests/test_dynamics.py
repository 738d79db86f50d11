"""The equations of SPEC sections 3-5 (bipcons.dynamics): closed forms and the jitted twins."""

import numpy as np
import pytest
from numba import njit

from bipcons import dynamics as dyn
from bipcons.graph import SignedDigraph

A = np.array([[-1.0, 2.0], [-2.0, -1.0]])
B = E = np.array([[1.0], [1.0]])
C = np.array([[1.0, 1.0], [0.0, 1.0]])
LBAR = np.array([[60.2346, 3.6715], [21.2365, 30.5379]])
P1 = np.array([[5.3733, 0.3662], [0.3662, 0.9438]])
P2 = np.array([[4.5655, 0.7925], [0.7925, 1.9544]])
GRAPH = SignedDigraph([[0, 2, 0, 0], [0, 0, -1, 0], [0, 0, 0, 2], [-1, 0, 3, 0]], [1, 0, 0, 0])


def params(sign="stable"):
    return dyn.make_params(A, B, C, E, LBAR, P1, P2, iota=6.0, varrho=GRAPH.varrho(), rho=0.1,
                           tau1=10.0, alpha1=0.01, tau2=0.1, observer_sign=sign)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_params_derived_quantities():
    p = params()
    np.testing.assert_allclose(p.Ebar, [[1.0]])              # B Ebar = E
    np.testing.assert_allclose(p.B @ p.Ebar, E)
    np.testing.assert_allclose(p.K, 6.0 * E.T)               # K = iota E^T
    np.testing.assert_allclose(p.K1, GRAPH.varrho() * B.T @ P1)
    with pytest.raises(ValueError, match="observer_sign must be 'stable' or 'paper'"):
        params("minus")


def test_observer_pi_form_is_equivalent(rng):
    """d/dt (zh + K xh) from the intermediate observer equals K Lbar (y - C xh) (SPEC 3)."""
    p = params()
    xh, zh = rng.normal(size=(5, 2)), rng.normal(size=(5, 1))
    u, y = rng.normal(size=(5, 1)), rng.normal(size=(5, 2))
    dxh, dzh = dyn.observer_rhs(p, xh, zh, u, y)
    np.testing.assert_allclose(dzh + dxh @ p.K.T, dyn.observer_pi_rhs(p, xh, y), rtol=1e-12, atol=1e-12)


def test_observer_error_dynamics(rng):
    """e_x' = (A - Lbar C) e_x + E e_f with e_f = f - fh (SPEC 3)."""
    p = params()
    x, xh, zh = rng.normal(size=(3, 2)), rng.normal(size=(3, 2)), rng.normal(size=(3, 1))
    u, f = rng.normal(size=(3, 1)), rng.normal(size=(3, 1))
    dx = dyn.plant_rhs(p, x, u, f)
    dxh, _ = dyn.observer_rhs(p, xh, zh, u, dyn.output(p, x))
    ef = f - dyn.fault_estimate(p, xh, zh)
    np.testing.assert_allclose(dx - dxh, (x - xh) @ (A - LBAR @ C).T + ef @ E.T, atol=1e-12)


def test_leader_observer_sign_option(rng):
    xh0, th = rng.normal(size=(2, 2)), rng.normal(size=(2, 2, 1))
    phi0, eps = np.array([0.3, -0.8]), rng.normal(size=(2, 2))
    stable, _ = dyn.leader_observer_rhs(params("stable"), xh0, th, phi0, eps)
    paper, _ = dyn.leader_observer_rhs(params("paper"), xh0, th, phi0, eps)
    drift = xh0 @ A.T + (np.einsum("irm,r->im", th, phi0)) @ B.T
    np.testing.assert_allclose(stable - drift, +0.1 * eps @ P2 @ B @ B.T, atol=1e-12)
    np.testing.assert_allclose(paper - drift, -0.1 * eps @ P2 @ B @ B.T, atol=1e-12)
    _, dth = dyn.leader_observer_rhs(params(), xh0, th, phi0, eps)
    s = eps @ P2 @ B  # (B^T P2 eps_i)^T per row
    np.testing.assert_allclose(dth, 10.0 * (phi0[None, :, None] * s[:, None, :] - 0.01 * th))


def test_local_error_closed_form(rng):
    """phi_i = sum_j |a_ij| (xh_i - sgn(a_ij) xh_j) + g_i (xh_i - d_i xh0_i), term by term."""
    ptr, idx, w = GRAPH.csr()
    d = GRAPH.partition().astype(float)
    xh, xh0 = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    phi = dyn.local_error(ptr, idx, w, GRAPH.g, d, xh, xh, xh0)
    a = GRAPH.adj
    for i in range(4):
        ref = sum(abs(a[i, j]) * (xh[i] - np.sign(a[i, j]) * xh[j]) for j in range(4))
        ref = ref + GRAPH.g[i] * (xh[i] - d[i] * xh0[i])
        np.testing.assert_allclose(phi[i], ref, atol=1e-12)
    # stacked form: phi = (L_G kron I) xh - (G D kron I) xh0
    np.testing.assert_allclose(phi, GRAPH.laplacian_g @ xh - (GRAPH.g * d)[:, None] * xh0, atol=1e-12)


def test_distributed_leader_error_closed_form(rng):
    ptr, idx, w = GRAPH.csr()
    x0, xh0 = rng.normal(size=2), rng.normal(size=(4, 2))
    eps = dyn.leader_error_distributed(ptr, idx, w, GRAPH.g, x0, xh0, xh0)
    absL = np.diag(np.abs(GRAPH.adj).sum(1)) - np.abs(GRAPH.adj)
    np.testing.assert_allclose(eps, -(absL + np.diag(GRAPH.g)) @ xh0 + GRAPH.g[:, None] * x0, atol=1e-12)


def test_control_law_and_adaptive_gain(rng):
    p = params()
    c, phi, fh = rng.uniform(1, 2, 4), rng.normal(size=(4, 2)), rng.normal(size=(4, 1))
    d, th, phi0 = np.array([1.0, 1, -1, -1]), rng.normal(size=(4, 2, 1)), np.array([0.5, 0.1])
    u = dyn.control_law(p, c, phi, fh, d, th, phi0)
    for i in range(4):
        ref = -c[i] * p.K1 @ phi[i] - p.Ebar @ fh[i] + d[i] * th[i].T @ phi0
        np.testing.assert_allclose(u[i], ref, atol=1e-12)
    dc = dyn.adaptive_gain_rhs(p, phi)
    np.testing.assert_allclose(dc, [0.1 * phi[i] @ P1 @ B @ B.T @ P1 @ phi[i] for i in range(4)])
    assert np.all(dc >= 0)


def test_jitted_kernels_agree_with_numpy(rng):
    """bipcons._jit replaces the small kernels with loops: both forms must agree exactly."""
    from bipcons import _jit  # noqa: F401

    ptr, idx, w = GRAPH.csr()
    p = params()
    xh, zh, u, y = (rng.normal(size=s) for s in ((4, 2), (4, 1), (4, 1), (4, 2)))
    th, phi0, xh0 = rng.normal(size=(4, 2, 1)), np.array([0.2, -0.4]), rng.normal(size=(4, 2))
    d, c = np.array([1.0, 1, -1, -1]), rng.uniform(1, 2, 4)

    @njit
    def run(p, ptr, idx, w, g, d, xh, zh, u, y, th, phi0, xh0, c):
        dxh, dzh = dyn.observer_rhs(p, xh, zh, u, y)
        phi = dyn.local_error(ptr, idx, w, g, d, xh, xh, xh0)
        uu = dyn.control_law(p, c, phi, dyn.fault_estimate(p, xh, zh), d, th, phi0)
        eps = dyn.leader_error_distributed(ptr, idx, w, g, xh0[0], xh0, xh0)
        dxh0, dth = dyn.leader_observer_rhs(p, xh0, th, phi0, eps)
        return dxh, dzh, phi, uu, dxh0, dth, dyn.adaptive_gain_rhs(p, phi)

    got = run(p, ptr, idx, w, GRAPH.g, d, xh, zh, u, y, th, phi0, xh0, c)
    dxh, dzh = dyn.observer_rhs(p, xh, zh, u, y)
    phi = dyn.local_error(ptr, idx, w, GRAPH.g, d, xh, xh, xh0)
    uu = dyn.control_law(p, c, phi, dyn.fault_estimate(p, xh, zh), d, th, phi0)
    eps = dyn.leader_error_distributed(ptr, idx, w, GRAPH.g, xh0[0], xh0, xh0)
    dxh0, dth = dyn.leader_observer_rhs(p, xh0, th, phi0, eps)
    want = (dxh, dzh, phi, uu, dxh0, dth, dyn.adaptive_gain_rhs(p, phi))
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)


def test_consensus_errors_broadcast_over_time(rng):
    x, x0, d = rng.normal(size=(6, 4, 2)), rng.normal(size=(6, 2)), np.array([1.0, 1, -1, -1])
    delta = dyn.consensus_error(x, d, x0)
    for k in range(6):
        np.testing.assert_allclose(delta[k], x[k] - d[:, None] * x0[k])
