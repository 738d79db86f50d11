"""The certified bracket of the Markov jump operators (Gilbert-Elliott links, delay pmfs) that
bipcons.mss uses at 100 essential coordinates and more (``_markov_bracket``: lower
``rho(first moment)^2``, upper Collatz-Wielandt from a preconditioned solve of
``mu X - L(X) = I``), checked against the exact route of smaller cases (ARPACK on the same
operator, itself checked against Monte Carlo in tests/test_mss.py) by forcing the bracket there."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from bipcons import mss as Q
from bipcons.linkmodels import DelayPMF, GilbertElliott
from bipcons.scenario import load

H, C = 3e-3, 1.0
GE = GilbertElliott(p_gb=0.05, p_bg=0.25)                      # bench/mss.py's burst
LONG = GilbertElliott(p_gb=0.2, p_bg=0.1, loss_good=0.05, loss_bad=1.0)   # long bursts: they lift rho_ms
PMF = DelayPMF(((0, 0.7), (1, 0.2), (3, 0.1)))


def _act(s):
    return [f"follower{i}->plant{i}" for i in range(1, s.n_followers + 1)]


def _laws(s, case):
    act = _act(s)
    if case == "burst":
        return Q.LinkLaws(bursts={n: GE for n in act[:3]})
    if case == "long":
        return Q.LinkLaws(bursts={n: LONG for n in act[:2]})
    return Q.LinkLaws(delays={act[0]: PMF}, loss={act[0]: 0.1})


@pytest.fixture(scope="module")
def n6(root):
    return load(root / "scenarios" / "n6.toml")


@pytest.mark.parametrize("which,case", [("paper", "burst"), ("paper", "delay"), ("paper", "long"),
                                        ("n6", "burst"), ("n6", "delay")])
def test_bracket_holds_the_exact_route(which, case, paper_scenario, n6, monkeypatch):
    s = paper_scenario if which == "paper" else n6
    laws = _laws(s, case)
    exact_ms = Q.MeanSquare(s, laws)
    exact = exact_ms.rho_ms(H, C)
    assert exact_ms.last_markov is None                # below MARKOV_BRACKET_MIN: the route of before
    monkeypatch.setattr(Q, "MARKOV_BRACKET_MIN", 1)
    ms = Q.MeanSquare(s, laws)
    got = ms.rho_ms(H, C)
    b = ms.last_markov
    assert b is not None and got == (0.5 * (b.lo + b.up) if b.exact else b.up)
    # the exact route's tolerance (ARPACK 1e-9) is the slack
    assert b.lo <= exact * (1 + 1e-9) and exact <= b.up * (1 + 1e-9), (b, exact)
    if case != "long":
        assert b.up - b.lo <= 1e-4 * b.up, b
        # not lifted by the links: the first moment's radius squared is the value (to ARPACK's tolerance)
        assert abs(b.lo - exact) <= 1e-9 * exact, (b.lo, exact)
    else:
        # lifted by the links (unstable): the lower end is the first moment's, well below; the
        # upper end within 10 % above
        assert exact > 1.05 and b.lo < 1.0 < exact <= b.up <= 1.1 * exact, (b, exact)


@pytest.mark.slow
def test_first_moment_bound_is_below_the_dense_operator(paper_scenario):
    """lower <= rho(L) with rho(L) from the dense eigenvalues of the block operator on the
    symmetric matrices (paper, Gilbert-Elliott on three actuation links): 8 x 276 unknowns
    (24 s: slow)."""
    ms = Q.MeanSquare(paper_scenario, _laws(paper_scenario, "burst"))
    pm = ms.maps(H, C)
    bl, Ps, Qs = ms._chain(ms.laws)
    Pj = np.kron(np.kron(Ps[2], Ps[1]), Ps[0])
    As = [pm.mean(q) for q in Qs]
    n, S = pm.dim, len(As)
    iu = np.tril_indices(n)
    m = len(iu[0])
    K = np.zeros((S * m, S * m))
    for j in range(S * m):
        X = np.zeros((S, n, n))
        X[j // m, iu[0][j % m], iu[1][j % m]] = 1.0
        X = X + np.swapaxes(X, 1, 2)
        X[:, np.arange(n), np.arange(n)] *= 0.5
        Y = np.einsum("st,sij->tij", Pj, X)
        K[:, j] = np.stack([A @ y @ A.T for A, y in zip(As, Y)])[:, iu[0], iu[1]].reshape(-1)
    dense = float(np.abs(np.linalg.eigvals(K)).max())
    lo = Q._first_moment_radius(Pj, As) ** 2
    assert lo <= dense * (1 + 1e-12) and abs(lo - dense) <= 1e-12 * dense, (lo, dense)


def test_bracket_in_stability_json_and_on_the_console(root, tmp_path, monkeypatch, capsys):
    """Where the bracket is not within MARKOV_RTOL, stability.json says so (mss.rho_ms_bracket,
    rho_ms its upper end) and so does the console (the scenario's own Gilbert-Elliott links)."""
    import bipcons.cli as cli_module
    monkeypatch.setattr(Q, "MARKOV_BRACKET_MIN", 1)
    monkeypatch.setattr(Q, "MARKOV_ITERATIONS", 5)         # a wide bracket on purpose
    monkeypatch.setattr(cli_module, "leave", lambda code, **_: sys.exit(code))
    src = tmp_path / "ge.toml"
    src.write_text((root / "scenarios" / "paper.toml").read_text() + "".join(
        f'[communication.links."follower{i}->plant{i}"]\n'
        'loss = { model = "gilbert-elliott", p_gb = 0.05, p_bg = 0.25 }\n' for i in (1, 2, 3)))
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as info:
        cli_module.main(["stability", str(src), "--out", str(out), "--h", "0.003", "--c", "1", "--no-plots"])
    assert info.value.code in (0, None)
    text = capsys.readouterr().out
    d = json.loads((out / "stability.json").read_text())
    lo, up = d["mss"]["rho_ms_bracket"][0][0]
    assert lo < up and d["rho_ms"][0][0] == up and "not exact" in d["mss"]["rho_ms_bracket_rule"]
    assert "rho_ms_bracket" in text and "not exact" in text, text


def test_too_many_chain_states_refused_quickly(paper_scenario):
    import time
    t = time.perf_counter()
    act = _act(paper_scenario) + [f"follower{j}->follower{i}" for i in range(1, 5) for j in range(1, 5) if i != j]
    with pytest.raises(ValueError, match="joint chain states"):
        Q.MeanSquare(paper_scenario, Q.LinkLaws(bursts={n: GE for n in act}))
    assert time.perf_counter() - t < 2.0
