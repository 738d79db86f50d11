"""The jitted reference against a plain-numpy RK4 of the same closed loop, for shapes other than
the paper's (n = 3 states, m = 2 inputs, p = 3 outputs, q = 2 faults, r = 3 regressors), so the
general (non-unrolled) branches of the numba kernels in bipcons._jit are exercised."""

import dataclasses

import numpy as np
import pytest

from bipcons import profiles as P
from bipcons import reference
from bipcons.graph import random_balanced
from bipcons.scenario import Agents, Gains, Initial, Leader


@pytest.mark.parametrize("observer", ["central", "distributed"])
def test_general_shapes_match_plain_numpy(paper_scenario, observer):
    rng = np.random.default_rng(3)
    n, m, p, q, r, N = 3, 2, 3, 2, 3, 5
    graph = random_balanced(N, rng=rng, p_edge=0.8)
    A = -np.eye(n) + 0.3 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    E = B @ rng.normal(size=(m, q))  # matched faults: B Ebar = E
    C = np.eye(p, n) + 0.1 * rng.normal(size=(p, n))
    spd = lambda: (lambda X: X @ X.T + n * np.eye(n))(rng.normal(size=(n, n)))  # noqa: E731
    gains = Gains(Lbar=rng.normal(size=(n, p)), P1=spd(), P2=spd(), iota=2.0, rho=0.3, tau1=2.0,
                  alpha1=0.05, tau2=0.05, varrho=graph.varrho(), leader_observer=observer)
    leader = Leader(x0=rng.normal(size=n), theta0=rng.normal(size=(r, m)),
                    phi=(P.Sinusoid(1.0, 1.0), P.Cosine(0.5, 2.0), P.Constant(0.3)))
    faults = tuple((P.Sinusoid(0.5, 0.7 + i), P.Step(0.05, 1.0)) for i in range(N))
    ini = Initial(x=rng.normal(size=(N, n)), xh=rng.normal(size=(N, n)), zh=rng.normal(size=(N, q)),
                  xh0=rng.normal(size=(N, n)), theta_hat=rng.normal(size=(N, r, m)), c=np.full(N, 1.0))
    s = dataclasses.replace(paper_scenario, graph=graph, d=graph.validate(), agents=Agents(A, B, C, E),
                            gains=gains, leader=leader, faults=faults, initial=ini, dt=1e-3)
    n_steps = 100
    res = reference.simulate(s, t_end=n_steps * s.dt, output_interval=n_steps * s.dt)
    y = reference.rk4_numpy(s, n_steps)
    fh = y[3] + y[2] @ s.params().K.T
    for got, want in ((res.x0[-1], y[0]), (res.x[-1], y[1]), (res.xh[-1], y[2]), (res.fh[-1], fh),
                      (res.xh0[-1], y[4]), (res.theta_hat[-1], y[5]), (res.c[-1], y[6])):
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11)
