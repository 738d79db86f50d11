"""Networks of 12 to 200 followers (issue 25): the decomposed spectrum against the whole step
map, the small-gain certificate against the vertex inequalities, the memory guard, and the
50-follower scenario through validate, stability and a short co-simulation."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from bipcons import agentmap, budget, scenario
from bipcons import certificate as CE
from bipcons import stability as S

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def n12():
    return scenario.load(ROOT / "scenarios" / "n12.toml")


@pytest.fixture(scope="module")
def n50():
    return scenario.load(ROOT / "scenarios" / "n50.toml")


def test_the_generated_files_are_what_the_generator_writes():
    from bipcons.networks import network_text
    for n in (6, 12, 50, 200):
        assert (ROOT / "scenarios" / f"n{n}.toml").read_text() == network_text(n, seed=0, pinned=2)


@pytest.mark.parametrize("h", [1e-3, 4e-3])
def test_the_decomposed_spectrum_is_the_whole_maps(n12, h):
    """Independent route: eigenvalues of the whole master's step map (N = 12, 100+ states)."""
    st = S.LoopSettings.of(n12)
    rng = np.random.default_rng(3)
    for c in (1.0, 2.5, rng.uniform(1.0, 3.0, 12)):
        full = np.linalg.eigvals(S.step_map(n12, h, c, st).M)
        part = agentmap.spectrum(n12, h, c, st)
        assert abs(np.abs(full).max() - np.abs(part).max()) < 1e-12
        # every nonzero eigenvalue of the whole map is one of the union's (and back)
        big = full[np.abs(full) > 1e-6]
        assert np.abs(big[:, None] - part[None, :]).min(axis=1).max() < 1e-6
        mine = part[np.abs(part) > 1e-6]
        assert np.abs(mine[:, None] - full[None, :]).min(axis=1).max() < 1e-6


def test_the_decomposition_of_a_scenario_with_link_tables_naming_other_followers(n12):
    """A scenario's own link table on follower2's actuation link names an instance the
    one-follower probe has not: it was refused as 'no link follower2->plant2 in this scenario'.
    The loss-free maps do not depend on it."""
    from bipcons.scenario import Link
    comm = n12.communication.replace(links={"follower2->plant2": Link(loss=0.1)})
    lossy = n12.replace(communication=comm)
    st = S.LoopSettings.of(n12)
    a, b = agentmap.agent_map(n12, 2e-3, st), agentmap.agent_map(lossy, 2e-3, st)
    assert np.array_equal(a.Phi, b.Phi) and np.array_equal(a.Gamma, b.Gamma)


def test_the_decomposition_is_refused_where_the_master_reads_late(n12):
    assert agentmap.exact_for(n12, S.LoopSettings(feedthrough=False)) is not None
    assert agentmap.exact_for(n12, S.LoopSettings(scheme="gauss-seidel")) is not None
    with pytest.raises(ValueError, match="no Kronecker form"):
        agentmap.agent_map(n12, 1e-3, S.LoopSettings(delays={"follower2->follower1": 1}))


def test_the_critical_gain_of_a_large_network_agrees_with_the_whole_map(n12):
    st = S.LoopSettings.of(n12)
    fast = S.critical_gain(n12, 4e-3, settings=st)          # N > 8: decomposed
    f = lambda c: S.step_map(n12, 4e-3, c, st).rho  # noqa: E731
    assert fast is not None
    assert f(fast * (1 - 1e-3)) < 1.0 <= f(fast * (1 + 1e-3))


def test_the_small_gain_certificate_holds_at_every_vertex_of_the_paper(paper_scenario):
    """The box [1, 0.999 c_region] at 5 ms: certified, and the P it returns satisfies the disk
    inequality at all 16 vertex maps (the vertex certificate's condition, checked directly)."""
    h = 5e-3
    step = S.gain_stepper(paper_scenario, h)
    M0, _ = step(np.ones(4))
    sigma = 0.5 * -math.log(float(np.abs(np.linalg.eigvals(M0)).max())) / h
    gam, bet = math.exp(-sigma * h), math.exp(-CE.SIGMA_ALT * h)
    creg = CE.uniform_limit(step, 4, gamma=gam, beta=bet)
    top = 0.999 * creg
    res = CE.certify_box(step, np.ones(4), np.full(4, top), gamma=gam, beta=bet, method="small-gain")
    assert res.certified, res.reason
    a, r = CE.disk(gam, bet)
    U = CE._basis(res.P)
    Li = np.linalg.inv(np.linalg.cholesky(U.T @ res.P @ U))
    for bits in itertools.product((False, True), repeat=4):
        M = step(np.where(bits, top, 1.0))[0] - a * np.eye(res.P.shape[0])
        W = U.T @ (M.T @ res.P @ M - r ** 2 * res.P) @ U
        assert np.linalg.eigvalsh(Li @ W @ Li.T)[-1] < 0
    # beyond the uniform limit the top corner leaves the disk: never certified
    assert not CE.certify_box_small_gain(step, np.ones(4), np.full(4, 1.01 * creg), gamma=gam,
                                         beta=bet).certified


def test_the_small_gain_certificate_at_twelve_followers(n12):
    """A box at N = 12 (4096 vertices): certified by the small-gain condition; the disk
    inequality checked at 24 random vertices and the top corner."""
    h = 2e-3
    st = S.LoopSettings.of(n12)
    step = S.gain_stepper(n12, h, st)
    rho0 = S.spectral_radius(n12, h, 1.0, st)
    gam, bet = math.exp(0.5 * math.log(rho0)), math.exp(-CE.SIGMA_ALT * h)   # design's disk
    a, r = CE.disk(gam, bet)
    res = CE.certify_box_small_gain(step, np.ones(12), np.full(12, 1.3), gamma=gam, beta=bet)
    assert res.certified, res.reason
    rng = np.random.default_rng(0)
    U = CE._basis(res.P)
    Li = np.linalg.inv(np.linalg.cholesky(U.T @ res.P @ U))
    for k in range(25):
        bits = np.ones(12, bool) if k == 0 else rng.random(12) < 0.5
        M = step(np.where(bits, 1.3, 1.0))[0] - a * np.eye(res.P.shape[0])
        W = U.T @ (M.T @ res.P @ M - r ** 2 * res.P) @ U
        assert np.linalg.eigvalsh(Li @ W @ Li.T)[-1] < 0


def test_the_guard_refuses_an_oversized_problem_with_the_estimate():
    with pytest.raises(budget.BudgetError, match=r"3 matrix inequalities of 400 x 400.*B of memory.*more than available.*: use"):
        budget.guard_sdp([400] * 3, what="the LMI", advice="use the small-gain method")
    with pytest.raises(budget.BudgetError, match=r"100,000 x 100,000 dense"):
        budget.guard_dense(100_000, what="the step map's eigenvalues")
    budget.set_max_memory("1MB")
    try:
        with pytest.raises(budget.BudgetError, match=r"the limit \(--max-memory\) \(1 MB\)"):
            budget.guard_dense(1000, what="x")
    finally:
        budget.set_max_memory(None)
    assert budget.guard_dense(10, what="x") >= 0.0
    with pytest.raises(Exception, match="--max-memory: expected a memory size"):
        budget.parse_bytes("lots")


def test_the_cli_refuses_a_bad_max_memory(tmp_path):
    from click.testing import CliRunner

    from bipcons.cli import cli
    r = CliRunner().invoke(cli, ["--max-memory", "lots", "validate", str(ROOT / "scenarios" / "n6.toml")])
    assert r.exit_code != 0 and "--max-memory" in r.output


def test_fifty_followers_validate_and_stability_at_one_step(n50):
    assert n50.n_followers == 50
    res = S.analyse(n50, h=[1e-3], c=[1.0, 4.0, 8.0])
    assert res.rho.shape == (1, 3) and res.rho[0, 0] < 1.0
    assert res.c_star[0] is not None and 4.0 < res.c_star[0] < 8.0


def test_fifty_followers_cosimulate_for_a_tenth_of_a_second(n50):
    from bipcons import cosimulate
    r = cosimulate(n50, t_end=0.1)
    assert r.status == "complete" and np.all(np.isfinite(r.x))
    _figures_of_many_followers_name_groups(r)


def _figures_of_many_followers_name_groups(r):
    """Above plot.LEGEND_FOLLOWERS the legends name the two groups (d = +1 / -1, with their sizes
    counted from r.d), not 50 followers, and Figure 3 lays its 50 panels out in a grid; every
    follower is still drawn."""
    import matplotlib
    matplotlib.use("Agg")
    from bipcons import plot
    d = np.asarray(r.d)
    fig = plot.states(r)
    a = fig.axes[0]
    assert len(a.lines) == 2 + 50
    labels = [t.get_text() for t in a.get_legend().get_texts()]
    assert labels == ["$x_0$", "$-x_0$", f"$x_i$, d = +1 ({int((d == 1).sum())} followers)",
                      f"$x_i$, d = -1 ({int((d == -1).sum())} followers)"]
    fig3 = plot.faults(r)
    shown = [a for a in fig3.axes if a.get_visible()]
    assert len(shown) == 50 and len({round(a.get_position().x0, 3) for a in shown}) == plot.GRID_COLUMNS
    assert sum(a.get_legend() is not None for a in shown) == 1
    fig5 = plot.leader_errors(r)
    assert [t.get_text() for t in fig5.axes[0].get_legend().get_texts()] == ["$e_{x0,i}$, i = 1..50"]
    plot.pyplot().close("all")


@pytest.mark.slow
def test_two_hundred_followers_stability_and_cosimulation():
    s = scenario.load(ROOT / "scenarios" / "n200.toml")
    res = S.analyse(s, h=[1e-3, 2e-3], c=[1.0, 2.0])
    assert np.all(res.rho < 1.0)
    from bipcons import cosimulate
    assert cosimulate(s, t_end=0.05).status == "complete"


def test_a_stability_request_past_the_memory_limit_is_refused_in_one_line(tmp_path):
    """The whole map of 50 followers without the feedthrough (no decomposition): 2614 cells
    whose rows would need 219 MB, refused under --max-memory 2MB before they are built."""
    import subprocess
    import sys
    p = subprocess.run([str(Path(sys.executable).with_name("bipcons")), "--max-memory", "2MB", "stability",
                        str(ROOT / "scenarios" / "n50.toml"), "--h", "0.001", "--c", "1",
                        "--no-feedthrough", "--no-plots", "--out", str(tmp_path / "st")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert "the step map" in line and "dense" in line and "--max-memory" in line and "MB of memory" in line
    assert "Traceback" not in p.stderr


def test_design_for_a_step_at_twelve_followers_uses_the_small_gain_certificate(n12):
    """``design --h`` at N = 12 (above the vertex certificate's 8): certified by the small-gain
    route; the top corner c_max (1, ..., 1) of the box, a vertex, has its whole map's spectrum
    inside the disk (independent: eigenvalues of the master's map)."""
    from bipcons import api
    cap = api.design_cap(n12, 4e-3)
    assert cap.certified and cap.certificate.settings["method"] == "small-gain"
    assert 1.0 < cap.c_max < cap.c_region <= cap.c_star
    M = S.step_map(n12, 4e-3, cap.c_max).M
    a, r = CE.disk(cap.gamma, cap.beta)
    assert float(np.abs(np.linalg.eigvals(M) - a).max()) / r < 1.0


def test_the_lyapunov_solver_with_its_schur_form_kept_is_scipys_to_the_bit():
    """``certificate._Lyapunov`` (the Schur form of ``a`` computed once for many right-hand
    sides) against ``scipy.linalg.solve_discrete_lyapunov`` (the same bits, below and above
    scipy's switch to the bilinear method at 10 states) and against the equation itself."""
    import scipy.linalg
    rng = np.random.default_rng(5)
    for k in (4, 10, 37):
        A = rng.normal(size=(k, k))
        A /= 1.1 * np.abs(np.linalg.eigvals(A)).max()
        lyap = CE._Lyapunov(A.T)
        for _ in range(3):
            Q = rng.normal(size=(k, k))
            Q = Q @ Q.T + np.eye(k)
            P = lyap.solve(Q)
            assert np.array_equal(P, scipy.linalg.solve_discrete_lyapunov(A.T, Q))
            assert np.abs(A.T @ P @ A - P + Q).max() < 1e-9 * np.abs(P).max()


def test_the_derivatives_reused_across_boxes_are_those_of_a_fresh_box(n12):
    """Above 8 followers ``dM/dc_i`` is kept from one box to the next (the map is affine): the
    factors of a second box equal those computed afresh at its own centre (cache emptied), and
    ``M0 + B Delta F`` is the whole master's map at a random gain vector of the box."""
    h = 2e-3
    step = S.gain_stepper(n12, h, S.LoopSettings.of(n12))
    lo, hi = np.ones(12), np.full(12, 1.6)
    free = CE._free(lo, hi)
    CE._DERIVATIVES.clear()
    CE._affine_parts(step, lo, np.full(12, 1.2), free)          # the first box fills the cache
    assert CE._DERIVATIVES["step"][0] is step and len(CE._DERIVATIVES["step"][1]) == 12
    centre, M0, _, B, F, rad, blocks = CE._affine_parts(step, lo, hi, free)
    CE._DERIVATIVES.clear()
    fresh = CE._affine_parts(step, lo, hi, free)
    assert np.abs(B @ F - fresh[3] @ fresh[4]).max() < 1e-10 * np.abs(M0).max()
    c = lo + np.random.default_rng(2).uniform(size=12) * (hi - lo)
    assert np.abs(step(c)[0] - (M0 + (B * (c - centre)[blocks]) @ F)).max() < 1e-10 * np.abs(M0).max()


def test_the_modal_fault_rows_are_the_loops(n12):
    """``states=False`` (the fault rows only, what the observer search needs) against the sample
    loop (independent route) on the 12-follower scenario's own faults and initial states."""
    from bipcons.lmi import step_observer as so
    a, g = n12.agents, n12.gains
    f = so.sample_faults(n12.faults, 5.0, q=a.E.shape[1])
    ex0 = n12.initial.x - n12.initial.xh
    loop, _ = so.fault_error_response(a.A, a.C, a.E, g.Lbar, g.iota, f, ex0)
    rows, ex = so.fault_error_response(a.A, a.C, a.E, g.Lbar, g.iota, f, ex0, modal=True, states=False)
    assert ex is None and rows.shape == loop.shape
    assert np.abs(rows - loop).max() < 1e-10 * max(np.abs(loop).max(), 1.0)


#: the get/set functions of the OpenBLAS builds numpy and scipy load (each wheel bundles one): the
#: test's own view of the thread counts, beside threadpoolctl's that budget.blas_threads uses
_OPENBLAS_NAMES = ("scipy_openblas_{}64_", "scipy_openblas_{}", "openblas_{}")


def _openblas_libraries() -> list:
    """``(get, set)`` of every OpenBLAS loaded in this process (none found: an empty list)."""
    import ctypes
    try:
        paths = sorted({line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines()
                        if "openblas" in line.rsplit("/", 1)[-1].lower() and line.split()[-1].startswith("/")})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pattern in _OPENBLAS_NAMES:
            get = getattr(lib, pattern.format("get_num_threads"), None)
            put = getattr(lib, pattern.format("set_num_threads"), None)
            if get is not None and put is not None:
                get.restype = ctypes.c_int
                put.argtypes = [ctypes.c_int]
                out.append((get, put))
                break
    return out


def test_blas_threads_sets_and_restores_the_openblas_thread_count():
    """Inside the block every OpenBLAS loaded (numpy's and scipy's) reports one thread; after it,
    the count it had; a product computed inside equals numpy's outside (to rounding)."""
    import scipy.linalg  # noqa: F401  (scipy's OpenBLAS loaded)
    libs = _openblas_libraries()
    if not libs:
        pytest.skip("no OpenBLAS loaded (another BLAS)")
    before = [int(get()) for get, _ in libs]
    A = np.random.default_rng(0).normal(size=(300, 300))
    with budget.blas_threads(1):
        assert [int(get()) for get, _ in libs] == [1] * len(libs)
        inside = A @ A
    assert [int(get()) for get, _ in libs] == before
    assert np.allclose(inside, A @ A, rtol=1e-12, atol=1e-10)
