"""Mean-square stability under lossy, bursty and scheduled links (bipcons.mss), each number
checked by a second route: p = 0 against today's rho, the affine formula against brute-force
enumeration of every delivery pattern, rho_ms and the second-moment operator against a
vectorised Monte Carlo of the linear map (maps taken from the real master one pattern at a
time), the hyper-period rho against a direct product, the JSR lower bound's schedule against
the growth it reproduces."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from bipcons import mss as Q
from bipcons import stability as S
from bipcons.linkmodels import GilbertElliott, Schedule
from bipcons.scenario import load

ACT = [f"follower{i}->plant{i}" for i in range(1, 5)]     # the paper's actuation links
H3, C3 = 3e-3, 1.5425531754645159                        # 0.9 c*(3 ms): loss there destabilises


@pytest.fixture(scope="module")
def paper(paper_scenario):
    return paper_scenario


@pytest.fixture(scope="module")
def six(root):
    return load(root / "tests" / "hosts" / "six.toml")


def _fresh_maps(ms, h, c):
    """Every delivery pattern's map straight from the master (no affine structure used)."""
    L = len(ms.links)
    bits = Q._bits(L)
    return bits, np.stack([ms._map(h, c, b) for b in bits])


def _mc_second_moment(bits, maps, probs, z0, steps, *, n_seq=100_000, seed=0, chain=None):
    """E||z_k||^2 at ``steps`` (k values) and its standard error, by simulation: each sequence
    draws its own delivery pattern per step (i.i.d. with ``probs`` per link, or from ``chain``:
    ``(links, P, loss per state)`` Gilbert-Elliott per link, stationary start, move then draw).
    Sequences are exchangeable, so each step sorts them by pattern and applies each pattern's
    map to one contiguous block."""
    rng = np.random.default_rng(seed)
    L = bits.shape[1]
    code_of = {int(np.sum(b.astype(np.int64) << np.arange(L))): j for j, b in enumerate(bits)}
    code = 1 << np.arange(L)
    Z = np.repeat(z0[None, :], n_seq, axis=0)
    state = None
    if chain is not None:
        idx, P, loss = chain
        stay_bad = np.array([Pj[1, 1] for Pj in P])[:, None]
        go_bad = np.array([Pj[0, 1] for Pj in P])[:, None]
        pi_bad = go_bad / (go_bad + 1 - stay_bad)
        state = rng.random((len(idx), n_seq)) < pi_bad          # True: bad
    out = {}
    for k in range(1, max(steps) + 1):
        deliv = rng.random((L, n_seq)) < probs[:, None]
        if chain is not None:
            u = rng.random(state.shape)
            state = np.where(state, u < stay_bad, u < go_bad)
            e = np.where(state, loss[:, 1:2], loss[:, 0:1])
            deliv[idx] = rng.random(state.shape) >= e
        pat = code @ deliv
        order = np.argsort(pat, kind="stable")
        Z, pat = Z[order], pat[order]
        if state is not None:
            state = state[:, order]
        starts = np.flatnonzero(np.r_[True, pat[1:] != pat[:-1]])
        for a, b in zip(starts, list(starts[1:]) + [n_seq]):
            Z[a:b] = Z[a:b] @ maps[code_of[int(pat[a])]].T
        if k in steps:
            v = np.einsum("ij,ij->i", Z, Z)
            out[k] = (float(v.mean()), float(v.std(ddof=1) / np.sqrt(n_seq)))
    return out


def _exact_second_moment(apply, z0, steps):
    P = np.outer(z0, z0)
    out = {}
    for k in range(1, max(steps) + 1):
        P = apply(P)
        if k in steps:
            out[k] = float(np.trace(P))
    return out


# --------------------------------------------------------------------------- p = 0
@pytest.mark.parametrize("scheme", ["jacobi", "gauss-seidel"])
def test_no_loss_gives_rho_squared(paper, scheme):
    st = S.LoopSettings.of(paper, scheme=scheme)
    ms = Q.MeanSquare(paper, Q.LinkLaws.of(paper, loss=0.5), st)
    rho = S.spectral_radius(paper, 1e-3, 1.0, st)
    r0 = ms.rho_ms(1e-3, 1.0, Q.LinkLaws.of(paper, loss=0.0).replace_loss(0.0, ms.links))
    assert abs(r0 - rho ** 2) <= 1e-12 * rho ** 2
    # and the loss-free analysis itself is untouched by the held-value cells
    assert S.spectral_radius(paper, 1e-3, 1.0, st) == rho


# --------------------------------------------------------------------------- structure
def test_affine_formula_against_every_pattern(paper):
    """Jacobi, loss on the four actuation links (one deliver call): E[A kron A] from
    Abar kron Abar + sum q(1-q) B kron B equals the sum over the 16 patterns' own maps."""
    laws = Q.LinkLaws.of(paper, loss=0.4, links=ACT)
    ms = Q.MeanSquare(paper, laws)
    pm = ms.maps(H3, C3)
    assert pm.affine and pm.stages == 1
    bits, maps = _fresh_maps(ms, H3, C3)
    q = np.array([0.6, 0.5, 0.8, 0.3])
    pi = np.prod(np.where(bits, q, 1 - q), axis=1)
    V = pm.V
    brute = sum(w * np.kron(V.T @ M @ V, V.T @ M @ V) for w, M in zip(pi, maps))
    assert np.abs(pm.kron(q) - brute).max() <= 1e-12 * np.abs(brute).max()


def test_gauss_seidel_is_multi_affine_and_enumerated(paper):
    st = S.LoopSettings.of(paper, scheme="gauss-seidel")
    ms = Q.MeanSquare(paper, Q.LinkLaws.of(paper, loss=0.3), st)
    pm = ms.maps(1e-3, 2.0)
    assert not pm.affine and pm.stages > 1
    assert pm.affine_error > 1e-8          # products of indicators along the sweep: not affine
    bits, maps = _fresh_maps(ms, 1e-3, 2.0)
    assert np.array_equal(pm.maps, maps)


# --------------------------------------------------------------------------- Monte Carlo
def test_iid_loss_against_monte_carlo_paper(paper):
    laws = Q.LinkLaws.of(paper, loss=0.6, links=ACT)
    ms = Q.MeanSquare(paper, laws)
    r = ms.rho_ms(H3, C3)
    assert r > 1.1 > S.spectral_radius(paper, H3, C3) ** 2       # loss destabilises here
    bits, maps = _fresh_maps(ms, H3, C3)
    z0 = np.random.default_rng(3).standard_normal(maps.shape[1])
    steps = (10, 30)
    mc = _mc_second_moment(bits, maps, np.full(4, 0.4), z0, steps)
    ex = _exact_second_moment(ms.maps(H3, C3).operator(np.full(4, 0.4), reduced=False), z0, steps)
    for k in steps:
        m, se = mc[k]
        assert abs(m - ex[k]) <= 4 * se, (k, m, ex[k], se)
    # the growth of the exact second moment is rho_ms (late steps)
    P = np.outer(z0, z0)
    op = ms.maps(H3, C3).operator(np.full(4, 0.4), reduced=False)
    tr = []
    for _ in range(400):
        P = op(P)
        P /= np.trace(P)
        tr.append(np.trace(op(P)))
    assert abs(tr[-1] - r) <= 1e-6 * r


@pytest.mark.slow
def test_iid_loss_against_monte_carlo_six(six):
    act = [f"follower{i}->plant{i}" for i in range(1, 7)][:3]
    laws = Q.LinkLaws.of(six, loss=0.5, links=act)
    ms = Q.MeanSquare(six, laws)
    h, c = 3e-3, 0.9 * S.critical_gain(six, 3e-3)
    bits, maps = _fresh_maps(ms, h, c)
    z0 = np.random.default_rng(4).standard_normal(maps.shape[1])
    steps = (10, 30)
    mc = _mc_second_moment(bits, maps, np.full(3, 0.5), z0, steps)
    ex = _exact_second_moment(ms.maps(h, c).operator(np.full(3, 0.5), reduced=False), z0, steps)
    for k in steps:
        m, se = mc[k]
        assert abs(m - ex[k]) <= 4 * se, (k, m, ex[k], se)
    assert ms.rho_ms(h, c) > 0


def test_gilbert_elliott_against_monte_carlo(paper):
    b = GilbertElliott(p_gb=0.2, p_bg=0.1, loss_good=0.05, loss_bad=1.0)     # long bursts: they destabilise
    laws = Q.LinkLaws(bursts={ACT[0]: b, ACT[1]: b})
    ms = Q.MeanSquare(paper, laws)
    r = ms.rho_ms(H3, C3)
    bits, maps = _fresh_maps(ms, H3, C3)
    z0 = np.random.default_rng(5).standard_normal(maps.shape[1])
    steps = (10, 30)
    mc = _mc_second_moment(bits, maps, np.ones(2), z0, steps,
                           chain=(np.array([0, 1]), [Q._transition(b)] * 2,
                                  np.array([[b.loss_good, b.loss_bad]] * 2)))
    # exact: the Markov jump system's second moments from the stationary joint state
    bl, Ps, Qs = ms._chain(laws)
    pm = ms.maps(H3, C3)
    ops = [pm.operator(q, reduced=False) for q in Qs]
    Pj = np.kron(Ps[1], Ps[0])      # joint state j: bit e = chain e bad (chain 0 = low bit)
    pi = np.kron(Q._stationary(b), Q._stationary(b))
    X = np.array([p * np.outer(z0, z0) for p in pi])
    ex = {}
    for k in range(1, max(steps) + 1):
        Y = np.einsum("st,sij->tij", Pj, X)
        X = np.array([op(Y[t]) for t, op in enumerate(ops)])
        if k in steps:
            ex[k] = float(sum(np.trace(x) for x in X))
    for k in steps:
        m, se = mc[k]
        assert abs(m - ex[k]) <= 4 * se, (k, m, ex[k], se)
    assert r > 1.05
    # the radius: growth of the exact recursion
    for _ in range(400):
        Y = np.einsum("st,sij->tij", Pj, X)
        X = np.array([op(Y[t]) for t, op in enumerate(ops)])
        X /= sum(np.trace(x) for x in X)
    Y = np.einsum("st,sij->tij", Pj, X)
    growth = sum(np.trace(op(Y[t])) for t, op in enumerate(ops))
    assert abs(growth - r) <= 1e-6 * r


def test_memoryless_burst_is_iid_loss(paper):
    laws = Q.LinkLaws.of(paper, loss=0.35, links=ACT[:2])
    iid = Q.MeanSquare(paper, laws).rho_ms(H3, C3)
    b = GilbertElliott(p_gb=0.3, p_bg=0.7, loss_good=0.35, loss_bad=0.35)
    ge = Q.MeanSquare(paper, Q.LinkLaws(bursts={ACT[0]: b, ACT[1]: b})).rho_ms(H3, C3)
    assert abs(ge - iid) <= 1e-8 * iid


# --------------------------------------------------------------------------- schedules, worst case
def test_hyper_period_rho_against_direct_product(paper):
    laws = Q.LinkLaws(schedules={ACT[0]: Schedule(3, (0,)), ACT[2]: Schedule(2, (1,), offset=1)})
    ms = Q.MeanSquare(paper, laws)
    r = ms.hyper_rho(H3, C3)
    names = list(ms.links)
    M = np.eye(ms.maps(H3, C3).n)
    for k in range(6):
        d = np.array([bool(laws.schedules[n].open(k)) for n in names])
        M = ms._map(H3, C3, d) @ M
    assert abs(r - np.abs(np.linalg.eigvals(M)).max() ** (1 / 6)) <= 1e-12
    assert abs(ms.rho_ms(H3, C3) - r ** 2) <= 1e-9 * r ** 2


def test_worst_case_bracket_and_its_schedule(paper):
    laws = Q.LinkLaws.of(paper, loss=0.5, links=ACT[:2])
    ms = Q.MeanSquare(paper, laws)
    wc = Q.worst_case(ms, H3, C3, max_len=3, beam=8, sdp_max=0)     # numpy norm bounds only
    assert wc.lower <= wc.upper + 1e-12
    assert wc.lower >= S.spectral_radius(paper, H3, C3) - 1e-12     # the all-delivered product
    sched = Q.MeanSquare(paper, Q.LinkLaws(schedules=wc.schedule))
    # written as a scenario, its link settings are that schedule
    try:
        written = wc.scenario(paper)
    except Exception as e:  # noqa: BLE001 - the schema's word on a schedule that never delivers
        # a link the schedule never delivers cannot be a scenario (the schema refuses it)
        assert "never deliver" in str(e) and not all(sc.deliver for sc in wc.schedule.values()), e
    else:
        assert Q.LinkLaws.of(written).schedules == wc.schedule
    import dataclasses
    other = dataclasses.replace(wc, schedule={ACT[0]: Schedule(2, (0,)), ACT[1]: Schedule(3, (1, 2))})
    assert Q.LinkLaws.of(other.scenario(paper)).schedules == other.schedule
    # (held values never decay: losing a link for ever is marginal, rho = 1, a defective
    # eigenvalue whose rounding differs between the full and the reduced maps by ~1e-8)
    assert abs(sched.hyper_rho(H3, C3) - wc.lower) <= 1e-6 * wc.lower
    # and the schedule, run on the master's maps from the product's top eigenvector, grows at
    # that rate period after period
    pm = ms.maps(H3, C3)
    T = wc.product_length
    M = np.eye(pm.n)
    for k in range(T):
        M = pm.at([bool(wc.schedule[n].open(k)) for n in ms.links]) @ M
    w, V = np.linalg.eig(M)
    z = V[:, int(np.argmax(np.abs(w)))]
    z0 = np.linalg.norm(z)
    for k in range(T * 100):
        z = pm.at([bool(wc.schedule[n].open(k)) for n in ms.links]) @ z
    assert abs((np.linalg.norm(z) / z0) ** (1 / (T * 100)) - wc.lower) <= 1e-6


def test_bad_laws_are_refused():
    with pytest.raises(ValueError, match="probability in"):
        Q.LinkLaws(loss={"follower2->follower1": 1.5})
    with pytest.raises(ValueError, match="p_gb"):
        Q.LinkLaws(bursts={"follower2->follower1": GilbertElliott(p_gb=-0.1, p_bg=0.2)})
    with pytest.raises(ValueError, match="deliver must lie"):
        Q.LinkLaws(schedules={"follower2->follower1": Schedule(3, (3,))})


@pytest.mark.slow
def test_worst_case_sdp_bound_is_an_upper_bound(paper):
    ms = Q.MeanSquare(paper, Q.LinkLaws.of(paper, loss=0.5, links=ACT[:2]))
    wc = Q.worst_case(ms, 1e-3, 1.0, max_len=3, beam=8)
    assert wc.lower <= wc.upper
    assert wc.lower >= 1.0 - 1e-6        # losing a link for ever holds its value: marginal


# --------------------------------------------------------------------------- the commands
def _bipcons(*args, cwd):
    import subprocess
    import sys
    return subprocess.run([sys.executable, "-m", "bipcons.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.parametrize("critical", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_stability_command_writes_rho_ms_beside_rho(root, tmp_path, critical):
    import json
    out = tmp_path / "st"
    r = _bipcons("stability", str(root / "scenarios" / "paper.toml"), "--out", str(out), "--h", "0.003",
                 "--c", "1,1.5", "--loss", "0.5", "--no-plots", *(["--critical-loss"] if critical else []),
                 cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    d = json.loads((out / "stability.json").read_text())
    assert np.shape(d["rho_ms"]) == np.shape(d["rho"]) == (1, 2)
    paper = load(root / "scenarios" / "paper.toml")
    assert d["rho"][0][1] == S.spectral_radius(paper, 3e-3, 1.5)        # rho: loss-free, unchanged
    assert d["rho_ms"][0][1] >= d["rho"][0][1] ** 2 - 1e-12
    if critical:
        assert "p* = none below 0.999" in r.stdout
        assert d["mss"]["p_star"] == [None]         # agent-link loss never destabilises this loop
        assert len(d["mss"]["rho_ms_ph"][0]) == len(Q.P_CHART)
    assert "NaN" not in (out / "stability.json").read_text()


def test_stability_command_refuses_bad_link_options(root, tmp_path):
    r = _bipcons("stability", str(root / "scenarios" / "paper.toml"), "--out", str(tmp_path / "x"),
                 "--loss", "0.2", "--burst", "0.1,0.3", cwd=tmp_path)
    assert r.returncode == 2
    assert "--loss and --burst both set" in r.stderr and "Traceback" not in r.stderr
    r = _bipcons("design", str(root / "scenarios" / "paper.toml"), "--loss", "0.2", cwd=tmp_path)
    assert r.returncode == 2 and "--loss needs --h" in r.stderr


def test_design_for_loss_writes_only_where_design_may(root, tmp_path, paper):
    """``design --h --loss --write`` goes through the same OutputFile as ``design --write``: its
    own scenario and a file bipcons did not write are refused before any work (the file left as it
    was), and the text it writes carries the header that lets a later design replace it."""
    import shutil

    from bipcons.api import written_by_design
    src = tmp_path / "paper.toml"
    shutil.copy(root / "scenarios" / "paper.toml", src)
    foreign = tmp_path / "notes.toml"
    foreign.write_text("mine\n")
    for target, why in ((src, "is the scenario file"), (foreign, "bipcons did not write it")):
        before = target.read_bytes()
        r = _bipcons("design", str(src), "--h", "0.003", "--loss", "0.3", "--write", str(target), cwd=tmp_path)
        assert r.returncode == 2 and why in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert target.read_bytes() == before
    laws = Q.LinkLaws.of(paper, loss=0.3)
    text = Q.design_text(paper, {"c_max": 1.9765123, "h": 3e-3, "laws": laws.to_dict()})
    written = tmp_path / "designed.toml"
    written.write_text(text)
    assert written_by_design(written) == ""
    back = load(written)
    assert back.gains.c_max == 1.97651 and back.communication.h == 3e-3
    assert {n: back.communication.links[n].loss for n in laws.to_dict()["loss"]} == laws.to_dict()["loss"]


def test_mean_square_certificate_at_one_vertex(paper):
    """One gain vertex: certified where rho_ms < 1 (an SDP, re-checked in numpy)."""
    c0 = np.full(4, C3)
    lo = Q.MeanSquare(paper, Q.LinkLaws.of(paper, loss=0.2, links=ACT[:2]))
    assert lo.rho_ms(H3, C3) < 1
    ok, why, m = Q.certify_box_ms(lo, H3, c0, c0)
    assert ok and m < 0, why


def test_mean_square_certificate_refuses_an_unstable_vertex(paper):
    c0 = np.full(4, C3)
    hi = Q.MeanSquare(paper, Q.LinkLaws.of(paper, loss=0.95, links=ACT[:2]))
    assert hi.rho_ms(H3, C3) > 1
    ok, why, _ = Q.certify_box_ms(hi, H3, c0, c0)
    assert not ok and "not mean-square stable" in why


@pytest.mark.parametrize("loss", [0.0, 0.4])
def test_delay_pmf_against_monte_carlo_of_the_freshest_sample_rule(paper, loss):
    """A delay pmf on one actuation link (with i.i.d. loss of its samples: a lost sample never
    arrives): the exact second moments of the Markov jump system over the freshest-sample chain
    against 1e5 sequences that draw a delay (and a loss) per sample and apply the rule itself
    (the freshest arrived sample is used; older late ones are discarded)."""
    from bipcons.linkmodels import DelayPMF
    pmf = DelayPMF(((0, 0.3), (1, 0.2), (3, 0.5)))
    ms = Q.MeanSquare(paper, Q.LinkLaws(delays={ACT[0]: pmf}, loss={ACT[0]: loss} if loss else {}))
    h, c = H3, C3
    D = pmf.max
    maps = {m: ms.mode_map(h, c, [m]) for m in range(-1, D + 1)}
    n = maps[0].shape[0]
    z0 = np.random.default_rng(6).standard_normal(n)
    steps = (10, 30)
    # Monte Carlo of the rule
    rng = np.random.default_rng(7)
    n_seq = 100_000
    Z = np.repeat(z0[None, :], n_seq, axis=0)
    arrive = np.full((n_seq, D + 1), -10**9)        # arrival step of sample j at slot j % (D + 1)
    fresh = np.full(n_seq, -1)                       # the freshest sample arrived
    mc = {}
    for k in range(max(steps)):
        arrive[:, k % (D + 1)] = np.where(rng.random(n_seq) < loss, -10**9, k + pmf.draw(rng, n_seq)) \
            if loss else k + pmf.draw(rng, n_seq)
        js = k - np.arange(D + 1)                   # samples k - D .. k (their slots)
        got = np.where(arrive[:, js % (D + 1)] == k, js[None, :], -1).max(axis=1)
        mode = np.where(got > fresh, k - got, -1)
        fresh = np.maximum(fresh, got)
        order = np.argsort(mode, kind="stable")
        Z, mode, arrive, fresh = Z[order], mode[order], arrive[order], fresh[order]
        starts = np.flatnonzero(np.r_[True, mode[1:] != mode[:-1]])
        for a, b in zip(starts, list(starts[1:]) + [n_seq]):
            Z[a:b] = Z[a:b] @ maps[int(mode[a])].T
        if k + 1 in steps:
            v = np.einsum("ij,ij->i", Z, Z)
            mc[k + 1] = (float(v.mean()), float(v.std(ddof=1) / np.sqrt(n_seq)))
    # the exact recursion over the chain, from its start state
    P, modes = ms.delay_chain()
    A = [maps[int(m[0])] for m in modes]
    X = np.zeros((len(P), n, n))
    X[0] = np.outer(z0, z0)
    for k in range(1, max(steps) + 1):
        Y = np.einsum("st,sij->tij", P, X)
        X = np.stack([At @ Y[t] @ At.T for t, At in enumerate(A)])
        if k in steps:
            m, se = mc[k]
            assert abs(m - np.trace(X.sum(axis=0))) <= 4 * se, (k, m, np.trace(X.sum(axis=0)), se)
    # rho_ms is the growth rate of that recursion (late steps: the mean log-growth over a window)
    logs = []
    for _ in range(3000):
        Y = np.einsum("st,sij->tij", P, X)
        X = np.stack([At @ Y[t] @ At.T for t, At in enumerate(A)])
        tr = np.trace(X.sum(axis=0))
        logs.append(np.log(tr))
        X /= tr
    growth = float(np.exp(np.mean(logs[-1000:])))
    assert abs(ms.rho_ms(h, c) - growth) <= 1e-4 * growth     # (a cluster of slow local modes: slow)
    if loss:
        # pmf {0: 1} with loss p is i.i.d. loss p on that link (the same law of the modes)
        one = Q.MeanSquare(paper, Q.LinkLaws(delays={ACT[0]: DelayPMF(((0, 1.0),))}, loss={ACT[0]: loss}))
        iid = Q.MeanSquare(paper, Q.LinkLaws(loss={ACT[0]: loss}))
        assert abs(one.rho_ms(h, c) - iid.rho_ms(h, c)) <= 1e-9 * iid.rho_ms(h, c)
    else:
        # pmf {0: 1} is no delay: rho_ms = rho^2
        one = Q.MeanSquare(paper, Q.LinkLaws(delays={ACT[0]: DelayPMF(((0, 1.0),))}))
        assert abs(one.rho_ms(h, c) - S.spectral_radius(paper, h, c) ** 2) <= 1e-12
    assert ms.rho_ms(h, c) > 0


def test_pattern_maps_too_large_are_refused_with_the_estimate(paper):
    """The pattern maps are estimated before they are built (bipcons.budget): over the limit,
    one BudgetError naming their count, size and need; under it, the same number as before."""
    from bipcons import budget
    got = Q.rho_ms(paper, 3e-3, 1.5, loss=0.3)
    budget.set_max_memory(64 * 1024)
    try:
        with pytest.raises(budget.BudgetError, match=r"the mean-square analysis' pattern maps \(\d+ step maps "
                                                     r"of [\d,]+ x [\d,]+( and [\d,]+ delivery columns)?\) would need about .* "
                                                     r"more than the limit"):
            Q.rho_ms(paper, 3e-3, 1.5, loss=0.3)
    finally:
        budget.set_max_memory(None)
    assert Q.rho_ms(paper, 3e-3, 1.5, loss=0.3) == got


# --------------------------------------------------------------------------- the Stein-Woodbury route
def _dense_rho_ms(pm, q):
    """rho(E[A kron A]) from the Kronecker matrix itself (on the symmetric matrices, vech)."""
    Ks, _ = Q._vech(pm.kron(q), pm.dim)
    return float(np.abs(np.linalg.eigvals(Ks)).max())


@pytest.mark.parametrize("links, p, c", [(ACT, 0.6, C3), (ACT, 0.3, 1.0), (None, 0.3, 1.0), (ACT[:2], 0.8, C3)],
                         ids=["act-0.6-lifted", "act-0.3", "agent-0.3", "two-act-0.8"])
def test_stein_route_against_the_dense_kronecker_paper(paper, links, p, c):
    """The large-N route (Schur of Abar, Bartels-Stewart resolvent, Woodbury in the links'
    m coordinates) against the eigenvalues of the formed E[A kron A]: lifted above rho(Abar)^2
    (the first case: rho_ms = 1.16740 > rho(Abar)^2 = 1.15215) and equal to it (others)."""
    h = H3
    laws = Q.LinkLaws.of(paper, loss=p, links=links)
    ms = Q.MeanSquare(paper, laws)
    pm = ms.maps(h, c)
    q = ms.q_static()
    st = ms.stein(pm, q)
    got, ref = st.radius(), _dense_rho_ms(pm, q)
    assert abs(got - ref) <= 2e-10 * ref, (got, ref, st.rho_S)
    assert got >= st.rho_S * (1 - 1e-14)
    assert st.solves > 0 and st.m >= len(ms.links)
    # the Collatz-Wielandt bound the benchmark reports at N = 50 (from P, with L applied by
    # PatternMaps.operator) is an upper bound, and a tight one a little above rho_ms
    mu = ref * (1 + 1e-4)
    assert ref * (1 - 1e-12) <= st.upper(mu) < mu
    # the decision at 1 agrees with the dense LU of P - L(P) = I (MeanSquare.unstable at this size)
    assert (not st.below(1.0)[0]) == ms.unstable(h, c) == (ref >= 1.0)


@pytest.mark.parametrize("agent", [True, False], ids=["agent-links", "act-links"])
def test_stein_route_against_the_dense_kronecker_six(six, agent):
    """Six followers at 0.9 c*(3 ms): loss 0.3 on every agent link (width 2: the m coordinates
    of a link of width k are its k (k + 1) / 2 symmetric entries) or 0.5 on three actuation links."""
    h, c = 3e-3, 0.9 * S.critical_gain(six, 3e-3)
    act = [f"follower{i}->plant{i}" for i in range(1, 4)]
    laws = Q.LinkLaws.of(six, loss=0.3) if agent else Q.LinkLaws.of(six, loss=0.5, links=act)
    ms = Q.MeanSquare(six, laws)
    pm = ms.maps(h, c)
    q = ms.q_static()
    st = ms.stein(pm, q)
    assert (st.m > len(ms.links)) == agent
    got, ref = st.radius(), _dense_rho_ms(pm, q)
    assert abs(got - ref) <= 2e-10 * ref, (got, ref, st.rho_S)


@pytest.mark.parametrize("case", ["paper-act-0.6-lifted", "six-agent-0.3"])
def test_recursive_stein_solves_against_the_dense_kronecker(paper, six, monkeypatch, case):
    """The Stein route with the recursion of _lyap_tri at every level (``LYAP_BASE`` = 3: the
    paper's 24 and six's coordinates in blocks of at most 3, as N = 50's 300-480 in blocks of
    48) against the eigenvalues of the formed E[A kron A], lifted above rho(Abar)^2 (paper) and
    on links of width 2 (six)."""
    monkeypatch.setattr(Q, "LYAP_BASE", 3)
    if case.startswith("paper"):
        s, h, c, laws = paper, H3, C3, Q.LinkLaws.of(paper, loss=0.6, links=ACT)
    else:
        s, h, c = six, 3e-3, 0.9 * S.critical_gain(six, 3e-3)
        laws = Q.LinkLaws.of(six, loss=0.3)
    ms = Q.MeanSquare(s, laws)
    pm = ms.maps(h, c)
    q = ms.q_static()
    st = ms.stein(pm, q)
    got, ref = st.radius(), _dense_rho_ms(pm, q)
    assert pm.dim > 4 * Q.LYAP_BASE
    assert abs(got - ref) <= 2e-10 * ref, (got, ref, st.rho_S)
    if case.startswith("paper"):
        assert got > st.rho_S * (1 + 1e-3)
    # M formed from its rank-2 columns equals M applied (GMRES's product) to the unit vectors
    mu = 1.01 * got
    M = st.M(mu)
    by_products = np.column_stack([st._W(st._R_of(mu, z, False)) for z in np.eye(st.m)])
    assert np.abs(M - by_products).max() <= 1e-9 * np.abs(M).max()     # (measured 1.4e-11 on the paper)
    assert (float(np.abs(np.linalg.eigvals(M)).max()) < 1) == st.below(mu)[0] is True


def test_links_solve_preconditioned_by_an_earlier_M(six):
    """Near rho_ms (six followers at 0.9 c*(3 ms), loss 0.95 on every agent link: lifted above
    rho(Abar)^2, m = 24) the links' system (I - M(mu)) z = e by GMRES right-preconditioned with
    the LU of I - M(mu0) formed at a neighbouring mu0, against the LU of I - M(mu) itself: to
    GMRES's tolerance away from rho_ms, and close to it, where no solve reaches the tolerance,
    either kept at the resolvent's error floor (M not formed again) or M formed; the decisions
    of below() follow the dense Kronecker eigenvalue on both sides, and so does radius()."""
    h, c = 3e-3, 0.9 * S.critical_gain(six, 3e-3)
    ms = Q.MeanSquare(six, Q.LinkLaws.of(six, loss=0.95))
    pm = ms.maps(h, c)
    q = ms.q_static()
    ref = _dense_rho_ms(pm, q)
    st = ms.stein(pm, q)
    assert st.m == 24 and ref > st.rho_S * (1 + 1e-4)
    e = (st._ia == st._ib).astype(float)
    pre = st._pre = scipy.linalg.lu_factor(np.eye(st.m) - st.M(ref * (1 + 1e-3)))
    z, info = st._links_solve(ref * (1 + 1e-2), e, 1e-10, 200)
    exact = np.linalg.solve(np.eye(st.m) - st.M(ref * (1 + 1e-2)), e)
    assert info == 0 and st._pre is pre and np.linalg.norm(z - exact) <= 1e-9 * np.linalg.norm(exact)
    kept = 0
    for mu in (ref * (1 + 1e-6), ref * (1 - 1e-6), ref * (1 + 1e-4), ref * (1 - 1e-4)):
        st._pre = pre
        z, info = st._links_solve(mu, e, 1e-10, 200)
        exact = np.linalg.solve(np.eye(st.m) - st.M(mu), e)
        assert np.linalg.norm(z - exact) <= 1e-6 * np.linalg.norm(exact)
        kept += info != 0 and st._pre is pre
        assert st.below(mu)[0] == (mu > ref)
    assert kept >= 1                      # the floor's path was taken (measured: all four)
    st._pre = None
    assert abs(st.radius() - ref) <= 2e-10 * ref


def test_stein_route_refuses_an_enumerated_family(paper):
    st = S.LoopSettings.of(paper, scheme="gauss-seidel")
    ms = Q.MeanSquare(paper, Q.LinkLaws.of(paper, loss=0.3), st)
    pm = ms.maps(1e-3, 2.0)
    with pytest.raises(ValueError, match="affine family"):
        ms.stein(pm, ms.q_static())


@pytest.mark.parametrize("base", [None, 3], ids=["dtrsyl-blocks", "recursive-blocks"])
def test_stein_route_inside_mean_square_and_p_star(paper, monkeypatch, base):
    """With the size thresholds lowered, MeanSquare.rho_ms and unstable go by the Stein route on
    the paper: the same rho_ms as the dense eigenvalues, and the same p_star (h = 3 ms, c = 1,
    actuation links) as the dense LU decisions of before; with the paper's 24 coordinates one
    dtrsyl block (as at every size before) or, ``LYAP_BASE`` = 3, blocks of at most 3 (the
    recursion of _lyap_tri at every level, as at N = 50)."""
    before = Q.critical_loss(paper, H3, 1.0, links=ACT)
    laws = Q.LinkLaws.of(paper, loss=0.3, links=ACT)
    dense = Q.MeanSquare(paper, laws).rho_ms(H3, C3)
    monkeypatch.setattr(Q, "STEIN_MIN", 0)
    monkeypatch.setattr(Q, "DENSE_MAX", 0)
    if base is not None:
        monkeypatch.setattr(Q, "LYAP_BASE", base)
    ms = Q.MeanSquare(paper, laws)
    assert abs(ms.rho_ms(H3, C3) - dense) <= 2e-10 * dense
    assert ms.last_stein is not None
    stats: dict = {}
    after = Q.critical_loss(paper, H3, 1.0, links=ACT, stats=stats)
    assert stats["solves"] > 0 and stats["decisions"] >= 10
    assert before is not None and abs(after - before) <= 1e-4 * before, (before, after)
    assert abs(before - 0.7164) <= 1e-4      # docs/stability.md: p_star = 0.7164 at 3 ms, c = 1


def _quasi_triangular(n, seed, shift=0.0):
    """The real Schur form of a random matrix (2x2 blocks for its complex pairs), shifted."""
    T = scipy.linalg.schur(np.random.default_rng(seed).standard_normal((n, n)), output="real")[0]
    return T + shift * np.eye(n)


@pytest.mark.parametrize("n, base", [(1, 48), (2, 1), (37, 48), (130, 48), (130, 7), (61, 2)])
def test_recursive_lyapunov_against_dtrsyl_and_its_residual(n, base):
    """_lyap_tri (recursive blocks, BLAS-3 updates, dtrsyl on blocks of at most ``base``) against
    dtrsyl on the whole (the solver of before) and against its own residual B X + X B^T - C
    formed in numpy; the splits never cut one of the Schur form's 2x2 blocks (there are some at
    every size here but 1) and the result is symmetric."""
    B = _quasi_triangular(n, n + base, shift=3.0)         # eigenvalues with Re > 0: solvable
    if n > 2:
        assert np.count_nonzero(np.diag(B, -1)) > 0
    C = np.random.default_rng(1).standard_normal((n, n))
    C = C + C.T
    X = Q._lyap_tri(B, C, base)
    ref = Q._trsyl(B, B, C)
    scale = float(np.abs(ref).max())
    assert np.array_equal(X, X.T)
    assert float(np.abs(X - ref).max()) <= 1e-11 * scale
    res = B @ X + X @ B.T - C
    assert float(np.abs(res).max()) <= 1e-13 * float(np.abs(B).max()) * scale * n
    # a wrong split (one that cuts a 2x2 block) is what _cut prevents: it would leave a residual
    ks = [k for k in range(1, n) if B[k, k - 1] != 0.0]
    if ks:
        assert Q._cut(B, ks[0]) == ks[0] + 1 and Q._cut(B, ks[0] - 1) == ks[0] - 1


@pytest.mark.parametrize("m, n, base", [(70, 130, 16), (130, 70, 16), (5, 90, 4)])
def test_recursive_sylvester_against_its_residual(m, n, base):
    A, B = _quasi_triangular(m, m, shift=2.0), _quasi_triangular(n, n + 1, shift=2.5)
    C = np.random.default_rng(2).standard_normal((m, n))
    X = Q._sylv_tri(A, B, C, base)
    ref = Q._trsyl(A, B, C)
    assert float(np.abs(X - ref).max()) <= 1e-11 * float(np.abs(ref).max())
    assert float(np.abs(A @ X + X @ B.T - C).max()) <= 1e-12 * float(np.abs(C).max())


@pytest.mark.slow
def test_n50_stein_route_as_before_on_the_actuation_links(root, monkeypatch):
    """N = 50 (scenarios/n50.toml, 300 essential coordinates), loss on the 50 actuation links at
    h = 3 ms, c = 1: rho_ms (lifted above rho(Abar)^2 at p = 0.75, and not at 0.3) and p_star by
    the recursive solver equal those of dtrsyl on the whole (the route of before, substituted):
    rho_ms to 1e-10, p_star to 1e-4 (the crossing's tolerance is 1e-6); p_star = 0.697765 as in
    docs/stability.md. 90-150 s at a load of 4-5."""
    s = load(root / "scenarios" / "n50.toml")
    act = [f"follower{i}->plant{i}" for i in range(1, 51)]
    ms = Q.MeanSquare(s, Q.LinkLaws.of(s, loss=0.5, links=act))
    pm = ms.maps(H3, 1.0)
    assert pm.dim >= Q.STEIN_MIN and pm.dim > Q.LYAP_BASE
    laws = {p: Q.LinkLaws().replace_loss(p, act) for p in (0.3, 0.75)}
    new = {p: ms.rho_ms(H3, 1.0, lw) for p, lw in laws.items()}
    p_new = Q.critical_loss(s, H3, 1.0, links=act)
    with monkeypatch.context() as mp:
        mp.setattr(Q, "_lyap_tri", lambda B, C, base=None: Q._trsyl(B, B, C))
        old = {p: ms.rho_ms(H3, 1.0, lw) for p, lw in laws.items()}
        p_old = Q.critical_loss(s, H3, 1.0, links=act)
    rs = ms.stein(pm, ms.q_static(laws[0.75])).rho_S
    assert new[0.75] > rs * (1 + 1e-6)                     # lifted: the links' loop decides it
    for p in laws:
        assert abs(new[p] - old[p]) <= 1e-10 * old[p], (p, new[p], old[p])
    assert p_old is not None and abs(p_new - p_old) <= 1e-4 * p_old, (p_new, p_old)
    assert abs(p_new - 0.697765) <= 1e-6


def test_small_cases_keep_the_routes_of_before(paper):
    """Below STEIN_MIN essential coordinates the Stein route is not taken (the pinned numbers
    above come from the dense eigenvalues and ARPACK as before)."""
    ms = Q.MeanSquare(paper, Q.LinkLaws.of(paper, loss=0.3))
    assert ms.maps(H3, 1.0).dim < Q.STEIN_MIN
    ms.rho_ms(H3, 1.0)
    ms.unstable(H3, 1.0)
    assert ms.last_stein is None
