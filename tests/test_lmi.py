"""Tests of bipcons.lmi: certificates (not raw gains), the paper check, errors, pickling."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from bipcons.errors import AssumptionError, BipconsError, DimensionError, InfeasibleError, InputError
from bipcons.lmi import (
    CheckResult,
    ControllerDesign,
    ObserverDesign,
    check_assumptions,
    check_matrices,
    design_controller,
    design_observer,
    observer_error_matrix,
)
from bipcons.lmi import _common as lmi_common

# the paper's example (SPEC section 7)
A = np.array([[-1.0, 2.0], [-2.0, -1.0]])
B = np.array([[1.0], [1.0]])
E = B.copy()
C = np.array([[1.0, 1.0], [0.0, 1.0]])
IOTA = 6.0
LBAR_PAPER = np.array([[60.2346, 3.6715], [21.2365, 30.5379]])
P1_PAPER = np.array([[5.3733, 0.3662], [0.3662, 0.9438]])
P2_PAPER = np.array([[4.5655, 0.7925], [0.7925, 1.9544]])


def omega(A, C, E, M, S, iota, gamma, beta, alpha=None):
    """Theorem 1's block matrix written out independently from SPEC section 6."""
    q = E.shape[1]
    a = 0.0 if alpha is None else alpha
    O11 = A.T @ M - C.T @ S.T + M @ A - S @ C + iota * (M @ E @ E.T + E @ E.T @ M) + 2 * a * M
    O12 = M @ E - iota * gamma * A.T @ E - iota**2 * gamma * E @ E.T @ E
    O22 = -2 * iota * gamma * E.T @ E + np.eye(q) / beta + 2 * a * gamma * np.eye(q)
    X = np.block([[O11, O12], [O12.T, O22]])
    return (X + X.T) / 2


def max_eig(X):
    return float(np.linalg.eigvalsh((X + X.T) / 2)[-1])


@pytest.fixture(scope="module")
def obs():
    return design_observer(A, C, E, IOTA)


@pytest.fixture(scope="module")
def obs_alpha():
    return design_observer(A, C, E, IOTA, alpha=1.0)


@pytest.fixture(scope="module")
def ctrl():
    return design_controller(A, B)


@pytest.fixture(scope="module")
def ctrl_alpha():
    return design_controller(A, B, alpha=0.5)


# ---------------------------------------------------------------------------------- assumptions


def test_paper_assumptions_hold():
    Ebar = check_assumptions(A, B, C, E)
    np.testing.assert_allclose(B @ Ebar, E, atol=1e-12)
    np.testing.assert_allclose(Ebar, [[1.0]], atol=1e-12)


def test_E_rank_deficient():
    Bm = np.eye(2)
    with pytest.raises(AssumptionError, match=r"Assumption 1: E .* not of full column rank: rank\(E\) = 1 < q = 2"):
        check_assumptions(A, Bm, np.eye(2), np.array([[1.0, 2.0], [1.0, 2.0]]))


def test_matching_condition_fails():
    with pytest.raises(AssumptionError, match=r"Assumption 2 .*B Ebar = E has no solution.*residual"):
        check_assumptions(A, np.array([[1.0], [0.0]]), C, np.array([[0.0], [1.0]]))


def test_rank_condition_rhp_zero():
    # C (sI - A)^-1 E = (s - 1) / (s^2 + 3 s + 2): invariant zero at s = 1
    A2 = np.array([[0.0, 1.0], [-2.0, -3.0]])
    E2 = np.array([[0.0], [1.0]])
    C2 = np.array([[-1.0, 1.0]])
    with pytest.raises(AssumptionError, match=r"Assumption 1 \(rank condition\).* at s = 1 \(Re >= 0\)"):
        check_assumptions(A2, E2, C2, E2)
    # the same plant with the zero mirrored to s = -1 passes
    check_assumptions(A2, E2, np.array([[1.0, 1.0]]), E2)


def test_rank_condition_needs_enough_outputs():
    E2 = np.eye(2)
    with pytest.raises(AssumptionError) as exc:
        check_assumptions(A, np.eye(2), np.array([[1.0, 0.0]]), E2)
    assert str(exc.value) == (
        "Assumption 1 (rank condition): [[A - sI, E], [C, 0]] has only n + p = 3 rows < n + q = 4: "
        "it needs at least as many outputs (p = 1) as faults (q = 2)"
    )


def test_rank_condition_normal_rank():
    # C (sI - A)^-1 E = 0 identically
    A2 = np.diag([-1.0, -2.0])
    with pytest.raises(AssumptionError, match=r"Assumption 1 \(rank condition\).*for every s"):
        check_assumptions(A2, np.array([[0.0], [1.0]]), np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]))


def test_not_stabilisable():
    A2 = np.diag([1.0, -1.0])
    B2 = np.array([[0.0], [1.0]])
    with pytest.raises(AssumptionError, match=r"\(A, B\) is not stabilisable: the mode s = 1 \(Re >= 0\) is uncontrollable"):
        check_assumptions(A2, B2, np.eye(2), B2)


def test_not_detectable():
    A2 = np.diag([1.0, -1.0])
    B2 = np.eye(2)
    E2 = np.array([[0.0], [1.0]])
    with pytest.raises(AssumptionError, match=r"\(A, C\) is not detectable: the mode s = 1 \(Re >= 0\) is unobservable"):
        check_assumptions(A2, B2, np.array([[0.0, 1.0]]), E2)


def test_shapes_are_named():
    with pytest.raises(DimensionError, match=r"^C has shape 2 x 3, expected \? x 2$") as exc:
        check_assumptions(A, B, np.ones((2, 3)), E)
    assert exc.value.argument == "C" and isinstance(exc.value, ValueError)
    with pytest.raises(DimensionError, match=r"^A has shape 2 x 3, expected n x n \(square\)$"):
        check_assumptions(np.ones((2, 3)), B, C, E)
    with pytest.raises(DimensionError, match=r"^E has shape 3 x 1, expected 2 x \?$"):
        design_observer(A, C, np.ones((3, 1)), IOTA)
    with pytest.raises(DimensionError, match=r"^Lbar has shape 2 x 1, expected 2 x 2$"):
        check_matrices(A, B, C, E, iota=IOTA, Lbar=np.ones((2, 1)))


@pytest.mark.parametrize("call, argument, message", [
    (lambda: design_controller(A, B, W1=-1.0), "W1",
     "W1 must be positive definite, but its smallest eigenvalue is -1"),
    (lambda: design_controller(A, np.eye(2), W1=[[1.0, 0.5], [0.4, 1.0]]), "W1",
     "W1 must be symmetric, but [0][1] = 0.5 and [1][0] = 0.4"),
    (lambda: design_controller(A, B, W1=np.eye(2)), "W1", "W1 has shape 2 x 2, expected 1 x 1"),
    (lambda: design_controller(A, B, eps=2.0), "eps",
     "eps must be < 1 (normalisation eps I <= Q <= I), got 2.0"),
    (lambda: design_controller(A, B, rho=0.0), "rho", "rho must be > 0, got 0.0"),
    (lambda: design_observer(A, C, E, 0.0), "iota", "iota must be > 0, got 0.0"),
    (lambda: design_observer(A, C, E, IOTA, alpha=-1.0), "alpha", "alpha must be >= 0, got -1.0"),
    (lambda: design_observer(A, C, E, IOTA, grid=[(1.0, "x")]), "beta (grid)",
     "beta (grid) must be a real number, got 'x'"),
    (lambda: design_observer(A, C, E, IOTA, objective="fast"), "objective",
     "objective must be 'feasibility' or 'min_gain', got 'fast'"),
    (lambda: check_assumptions([[1.0, np.nan], [0.0, 1.0]], B, C, E), "A", "A has non-finite entries"),
])
def test_bad_arguments_are_typed(call, argument, message):
    # InputError (DimensionError for shapes): a ValueError under BipconsError naming the argument
    with pytest.raises(InputError) as exc:
        call()
    assert str(exc.value) == message and exc.value.argument == argument
    assert isinstance(exc.value, ValueError) and isinstance(exc.value, BipconsError)


def test_check_mode_names_a_matrix_that_is_not_spd():
    res = check_matrices(A, B, C, E, iota=IOTA, P1=[[1.0, 2.0], [2.0, 1.0]], P2=[[1.0, 0.5], [0.4, 1.0]])
    notes = {r.name: r.note for r in res if r.form == "corrected" and r.name in ("(39)", "(40)")}
    assert notes == {
        "(39)": "cannot form Q = P1^-1: P1 must be positive definite, but its smallest eigenvalue is -1",
        "(40)": "cannot form Q = P2^-1: P2 must be symmetric, but [0][1] = 0.5 and [1][0] = 0.4",
    }


# ---------------------------------------------------------------------------------- Theorem 1


def test_observer_certificate(obs):
    assert isinstance(obs, ObserverDesign)
    assert obs.certified and obs.status == "optimal" and not obs.inaccurate
    eps = obs.scalars["eps"]
    # independent recomputation of the certificate
    Om = omega(A, C, E, obs.M, obs.S, IOTA, obs.scalars["gamma"], obs.scalars["beta"])
    assert max_eig(Om) <= -eps / 2
    assert np.linalg.eigvalsh(obs.M)[0] >= 1 - 1e-7
    np.testing.assert_allclose(obs.M @ obs.Lbar, obs.S, atol=1e-8 * np.abs(obs.S).max())
    np.testing.assert_allclose(obs.K, IOTA * E.T)
    Aug = np.block([[A - obs.Lbar @ C, E], [-IOTA * E.T @ obs.Lbar @ C, np.zeros((1, 1))]])
    np.testing.assert_allclose(Aug, observer_error_matrix(A, C, E, obs.Lbar, IOTA))
    eigs = np.linalg.eigvals(Aug)
    assert eigs.real.max() < 0
    np.testing.assert_allclose(np.sort_complex(eigs), np.sort_complex(obs.error_eigs), rtol=1e-9, atol=1e-9)


def test_observer_error_matrix_is_similar_to_proof_matrix(obs):
    # (e_x, e_zeta) coordinates of the proof of Theorem 1 (e_f = e_zeta + iota E^T e_x)
    L = obs.Lbar
    Az = np.block(
        [
            [A - L @ C + IOTA * E @ E.T, E],
            [-IOTA * E.T @ (A + IOTA * E @ E.T), -IOTA * E.T @ E],
        ]
    )
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(Az)), np.sort_complex(obs.error_eigs), rtol=1e-7, atol=1e-7
    )


def test_observer_decay_rate(obs_alpha):
    d = obs_alpha
    assert d.certified
    Om = omega(A, C, E, d.M, d.S, IOTA, d.scalars["gamma"], d.scalars["beta"], alpha=1.0)
    assert max_eig(Om) <= -d.scalars["eps"] / 2
    # V = e_x' M e_x + gamma e_zeta' e_zeta with V' <= -2 alpha V - (eps/2) |e|^2 implies
    # Re(lambda) <= -alpha - (eps/2) / (2 lambda_max(diag(M, gamma I)))
    lam = max(np.linalg.eigvalsh(d.M)[-1], d.scalars["gamma"])
    bound = -1.0 - (d.scalars["eps"] / 2) / (2 * lam)
    assert d.error_eigs.real.max() <= bound + 1e-9
    assert d.error_eigs.real.max() < -1.0
    assert d.decay_bound == pytest.approx(bound)


def test_observer_min_gain_objective():
    d = design_observer(A, C, E, IOTA, objective="min_gain")
    assert d.certified and d.error_eigs.real.max() < 0
    assert np.linalg.norm(d.Lbar) <= np.linalg.norm(d.S) + 1e-6  # M >= I


def test_observer_grid_falls_through_infeasible_pair():
    # beta = 0.01 makes O22 = -24 + 100 > 0: provably infeasible; the grid then tries (1, 1)
    d = design_observer(A, C, E, IOTA, gamma=1.0, beta=0.01, grid=[(1.0, 1.0)])
    assert d.certified
    assert d.scalars["beta"] == 1.0
    assert [a["status"] for a in d.provenance["attempts"]][0] == "infeasible"


def test_observer_infeasible_O22():
    with pytest.raises(InfeasibleError, match=r"Theorem 1 \(observer LMI\).*iota = 6.*beta = 0\.01") as exc:
        design_observer(A, C, E, IOTA, beta=0.01)
    assert exc.value.inequality == "Theorem 1 (observer LMI)"
    assert exc.value.scalars["beta"] == 0.01 and exc.value.scalars["iota"] == 6.0
    assert exc.value.status == "infeasible"


def test_observer_infeasible_without_output():
    # C = 0, A = I: O11 = M X + X M with X = I + iota E E^T > 0, trace 2 tr(M X) > 0: infeasible
    with pytest.raises(InfeasibleError, match=r"Theorem 1 \(observer LMI\)"):
        design_observer(np.eye(2), np.zeros((2, 2)), E, IOTA)


def test_observer_inaccurate_is_recorded(monkeypatch):
    real = lmi_common._solve

    def inaccurate(problem):
        _status, dt = real(problem)
        return "optimal_inaccurate", dt

    monkeypatch.setattr(lmi_common, "_solve", inaccurate)
    d = design_observer(A, C, E, IOTA)
    assert d.inaccurate and d.status == "optimal_inaccurate" and d.certified
    assert d.provenance["accepted_inaccurate"] is True


def test_observer_inaccurate_failing_recheck_raises(monkeypatch):
    real = lmi_common._solve

    def garbage(problem):
        _status, dt = real(problem)
        for v in problem.variables():
            v.value = np.zeros(v.shape)
        return "optimal_inaccurate", dt

    monkeypatch.setattr(lmi_common, "_solve", garbage)
    with pytest.raises(InfeasibleError, match=r"Theorem 1.*optimal_inaccurate.*re-check failed"):
        design_observer(A, C, E, IOTA)


# ---------------------------------------------------------------------------------- Theorem 2


def _check_controller(c: ControllerDesign, alpha=None):
    a = 0.0 if alpha is None else alpha
    eps = c.scalars["eps"]
    rho, b1 = c.scalars["rho"], c.scalars["beta1"]
    W1 = np.array(c.scalars["W1"])
    for P, Q in ((c.P1, c.Q1), (c.P2, c.Q2)):
        assert np.linalg.eigvalsh(P)[0] > 0
        qe = np.linalg.eigvalsh(Q)
        assert qe[0] >= eps - 1e-7 and qe[-1] <= 1 + 1e-7
        np.testing.assert_allclose(P @ Q, np.eye(2), atol=1e-8)
    Q1, Q2 = c.Q1, c.Q2
    X39 = A @ Q1 + Q1 @ A.T - 2 * c.scalars["c_n"] * B @ B.T + B @ W1 @ B.T / b1 + 2 * a * Q1
    X40 = A @ Q2 + Q2 @ A.T + B @ (b1 * rho**2 * np.linalg.inv(W1) - 2 * rho * np.eye(1)) @ B.T + 2 * a * Q2
    assert max_eig(X39) <= -eps / 2
    assert max_eig(X40) <= -eps / 2
    # (40) => A - rho B B^T P2 has Re < -alpha;  (39) => A - c_n B B^T P1 has Re < -alpha
    lead = np.linalg.eigvals(A - rho * B @ B.T @ c.P2)
    assert lead.real.max() < -a
    np.testing.assert_allclose(np.sort_complex(lead), np.sort_complex(c.leader_error_eigs))
    assert np.linalg.eigvals(A - c.scalars["c_n"] * B @ B.T @ c.P1).real.max() < -a


def test_controller_certificate(ctrl):
    assert ctrl.certified
    assert ctrl.lmi39.status == "optimal" and ctrl.lmi40.status == "optimal"
    _check_controller(ctrl)


def test_controller_decay_rate(ctrl_alpha):
    assert ctrl_alpha.certified
    _check_controller(ctrl_alpha, alpha=0.5)


def test_controller_unstable_plant():
    A2 = np.array([[0.5, 1.0], [0.0, 0.2]])
    B2 = np.array([[0.0], [1.0]])
    c = design_controller(A2, B2, rho=1.0, c_n=1.0, beta1=1.0)
    assert c.certified
    assert np.linalg.eigvals(A2 - 1.0 * B2 @ B2.T @ c.P2).real.max() < 0
    assert np.linalg.eigvals(A2 - B2 @ B2.T @ c.P1).real.max() < 0


def test_controller_40_infeasible():
    # beta1 rho^2 / W1 - 2 rho = 9 - 6 = 3 > 0 and A = I: A Q + Q A^T + 3 B B^T = 2 Q + 3 B B^T > 0.
    # B = I so that (39), 2 Q - I <= -eps I, stays feasible and (40) is the only failure.
    with pytest.raises(InfeasibleError, match=r"^\(40\) corrected.*rho = 3.*infeasible") as exc:
        design_controller(np.eye(2), np.eye(2), rho=3.0)
    assert exc.value.inequality == "(40) corrected"
    assert "(39)" not in str(exc.value)
    assert exc.value.scalars["rho"] == 3.0 and exc.value.scalars["beta1"] == 1.0


def test_controller_39_infeasible():
    # -2 c_n + 1/beta1 = 0.8 > 0 and A = I
    with pytest.raises(InfeasibleError, match=r"^\(39\).*c_n = 0\.1") as exc:
        design_controller(np.eye(2), np.eye(2), c_n=0.1)
    assert exc.value.inequality == "(39)"
    assert "(40)" not in str(exc.value)


def test_controller_both_infeasible_named():
    # single input and A = I: not stabilisable, so (39) and (40) both fail; both are named
    with pytest.raises(InfeasibleError, match=r"\(39\).*\(40\) corrected") as exc:
        design_controller(np.eye(2), B, rho=3.0)
    assert exc.value.inequality == "(39)"


def test_infeasible_error_pickles():
    with pytest.raises(InfeasibleError) as exc:
        design_controller(np.eye(2), np.eye(2), rho=3.0)
    e2 = pickle.loads(pickle.dumps(exc.value))
    assert e2.inequality == exc.value.inequality and e2.scalars == exc.value.scalars


# ---------------------------------------------------------------------------------- check mode


@pytest.fixture(scope="module")
def paper_check():
    res = check_matrices(A, B, C, E, iota=IOTA, Lbar=LBAR_PAPER, P1=P1_PAPER, P2=P2_PAPER, rho=0.1, c_n=1.0, beta1=1.0, W1=1.0)
    return {(r.name, r.form): r for r in res}


def test_paper_printed_40_fails_corrected_holds(paper_check):
    printed = paper_check[("(40)", "printed")]
    corrected = paper_check[("(40)", "corrected")]
    assert not printed.satisfied and printed.max_eig > 0
    assert corrected.satisfied and corrected.max_eig < 0
    assert printed.max_eig == pytest.approx(37.6258, abs=1e-3)
    assert corrected.max_eig == pytest.approx(-0.34177, abs=1e-4)


def test_printed_40_fails_for_every_scalar_choice():
    # P2 A + A^T P2 is indefinite for the paper's P2 and the printed added terms are PSD
    assert max_eig(P2_PAPER @ A + A.T @ P2_PAPER) > 0
    for b1 in (1e-3, 1.0, 10.0):
        for w in (1e-2, 1.0, 100.0):
            for rho in (0.0, 0.1, 1.0):
                res = check_matrices(A, B, C, E, iota=IOTA, P2=P2_PAPER, rho=rho, beta1=b1, W1=w)
                pr = [r for r in res if r.name == "(40)" and r.form == "printed"][0]
                assert not pr.satisfied


def test_paper_other_checks(paper_check):
    assert not paper_check[("(39)", "printed")].satisfied
    assert paper_check[("(39)", "corrected")].satisfied
    assert paper_check[("Theorem 1", "corrected")].satisfied
    assert paper_check[("observer error matrix", "corrected")].satisfied
    assert paper_check[("observer error matrix", "corrected")].max_eig == pytest.approx(-13.6173, abs=1e-3)
    assert paper_check[("leader observer error matrix", "corrected")].satisfied
    for r in paper_check.values():
        assert isinstance(r, CheckResult) and r.form in ("printed", "corrected")


# ---------------------------------------------------------------------------------- serialisation


def test_pickle_round_trip(obs, ctrl, paper_check):
    for obj in (obs, ctrl, next(iter(paper_check.values()))):
        back = pickle.loads(pickle.dumps(obj))
        assert type(back) is type(obj)
        assert back.to_dict() == obj.to_dict()
    back = pickle.loads(pickle.dumps(obs))
    np.testing.assert_array_equal(back.Lbar, obs.Lbar)
    np.testing.assert_array_equal(back.error_eigs, obs.error_eigs)


def test_to_dict_is_json(obs, ctrl, paper_check):
    d = json.loads(json.dumps(obs.to_dict(), allow_nan=False))
    assert len(d["error_eigs"]) == 3 and all(len(z) == 2 for z in d["error_eigs"])
    assert np.array(d["Lbar"]).shape == (2, 2)
    d = json.loads(json.dumps(ctrl.to_dict(), allow_nan=False))
    assert d["lmi40"]["name"] == "(40) corrected"
    json.dumps([r.to_dict() for r in paper_check.values()], allow_nan=False)


def test_results_are_frozen(obs):
    with pytest.raises(AttributeError):
        obs.Lbar = None


# ---------------------------------------------------------------------------------- decay objective


def test_the_decay_objective_gives_the_largest_rate_of_each_inequality():
    """(39)/(40) shifted by 2 alpha Q: the design's closed loops decay faster than alpha, and a
    rate 1 % above the one found is infeasible (the bisection found the edge)."""
    d = design_controller(A, B, objective="decay")
    a39, a40 = d.scalars["alpha39"], d.scalars["alpha40"]
    assert d.certified and a39 > 1.0 and a40 > 1.0 and d.scalars["objective"] == "decay"
    assert np.linalg.eigvals(A - d.scalars["c_n"] * B @ B.T @ d.P1).real.max() < -a39
    assert np.linalg.eigvals(A - d.scalars["rho"] * B @ B.T @ d.P2).real.max() < -a40
    _check_controller(dataclass_replace_alpha(d, None))      # the plain inequalities hold too
    with pytest.raises(InfeasibleError, match=r"\(39\)"):
        design_controller(A, B, alpha=1.01 * a39)
    with pytest.raises(InfeasibleError, match=r"\(40\) corrected"):
        design_controller(A, B, alpha=1.01 * a40)
    # the plain problem returns the trivial point for this A (A + A^T < 0): P1 = P2 = I
    plain = design_controller(A, B)
    np.testing.assert_allclose(plain.P1, np.eye(2), atol=1e-6)
    with pytest.raises(InputError, match="objective must be 'feasibility' or 'decay'"):
        design_controller(A, B, objective="fast")


def dataclass_replace_alpha(d, alpha):
    import dataclasses
    return dataclasses.replace(d, scalars={**d.scalars, "alpha": alpha})


def test_three_state_agent_reaches_the_band_with_the_decay_design(root):
    """A 3-state, 2-input agent with 4 followers (scenarios/three_state.toml): with the decay
    design the reference settles into the 0.01 band within 7 s (6.44 s measured); with the
    plain problem's P1 = P2 = I it never does in 60 s (residual 0.083 over the last 20 s)."""
    import dataclasses

    import bipcons
    s = bipcons.load(root / "scenarios" / "three_state.toml")
    assert s.gains.source["P1"]["scalars"]["objective"] == "decay"
    m = bipcons.simulate(s).metrics()
    assert m["t_settle_0.01"] is not None and m["t_settle_0.01"] <= 7.0
    weak = s.replace(gains=dataclasses.replace(s.gains, P1=np.eye(3), P2=np.eye(3)))
    np.testing.assert_allclose(design_controller(s.agents.A, s.agents.B, eps=0.01).P1, np.eye(3),
                               atol=1e-6)                 # what the plain problem returns
    mw = bipcons.simulate(weak).metrics()
    assert mw["t_settle_0.01"] is None and mw["delta_max_last20s"] > 0.05
