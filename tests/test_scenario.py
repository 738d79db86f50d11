"""Scenario files: the paper scenario against SPEC section 7, and a corpus of bad files whose exact
one-line messages are stored in their first line (``# expect: ...``)."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from bipcons.errors import ScenarioError
from bipcons.scenario import Scenario, load, loads

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
BAD = sorted((ROOT / "tests" / "bad_scenarios").glob("*.toml"))

# SPEC section 7: "Not given by the paper -- use these and say so in the scenario file"
SPEC7_UNSPECIFIED = {
    "graph.pinning", "gains.rho", "gains.alpha1", "gains.tau1", "gains.tau2", "gains.c0",
    "gains.varrho", "leader.x0", "initial.x", "initial.xh", "initial.zh", "initial.xh0",
    "initial.theta_hat", "reference.t_end",
}


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load(PAPER)


def paper_text(old: str = "", new: str = "") -> str:
    """paper.toml with the first ``old`` below the header comment replaced by ``new``."""
    text = PAPER.read_text()
    k = text.index('name = "paper"')
    head, body = text[:k], text[k:]
    if old:
        assert old in body, old
        body = body.replace(old, new, 1)
    return head + body


def error_of(text: str, path: str = "<string>") -> str:
    with pytest.raises(ScenarioError) as info:
        loads(text, path=path)
    return str(info.value)


# --------------------------------------------------------------------------- SPEC section 7
def test_paper_shapes_and_values(paper):
    a, g, i = paper.agents, paper.gains, paper.initial
    assert (a.n, a.m, a.p, a.q, paper.n_followers) == (2, 1, 2, 1, 4)
    np.testing.assert_array_equal(a.A, [[-1, 2], [-2, -1]])
    np.testing.assert_array_equal(a.C, [[1, 1], [0, 1]])
    np.testing.assert_array_equal(paper.d, [1, 1, -1, -1])
    np.testing.assert_array_equal(paper.graph.g, [1, 0, 0, 0])
    assert paper.graph.laplacian[3, 3] == 4          # the paper prints 2
    assert g.varrho == pytest.approx(11.81, abs=1e-2)
    assert g.varrho == pytest.approx(1 / min(np.linalg.eigvals(paper.graph.laplacian_g).real))
    np.testing.assert_array_equal(g.Lbar, [[60.2346, 3.6715], [21.2365, 30.5379]])
    np.testing.assert_array_equal(g.P1, [[5.3733, 0.3662], [0.3662, 0.9438]])
    np.testing.assert_array_equal(g.P2, [[4.5655, 0.7925], [0.7925, 1.9544]])
    assert (g.iota, g.rho, g.tau1, g.alpha1, g.tau2) == (6, 0.1, 10, 0.01, 0.1)
    assert (g.observer_sign, g.leader_observer) == ("stable", "central")
    assert {k: g.source[k] for k in ("Lbar", "P1", "P2")} == dict.fromkeys(("Lbar", "P1", "P2"),
                                                                             "given")
    np.testing.assert_array_equal(paper.leader.x0, [1, -1])
    np.testing.assert_array_equal(i.x, [[2, -1], [-1.5, 1], [1, 2], [-2, -0.5]])
    assert i.xh.shape == i.xh0.shape == (4, 2) and i.zh.shape == (4, 1) and i.theta_hat.shape == (4, 2, 1)
    assert not (i.xh.any() or i.zh.any() or i.xh0.any() or i.theta_hat.any())
    np.testing.assert_array_equal(i.c, [1, 1, 1, 1])
    assert (paper.t_end, paper.dt) == (100.0, 1e-3)
    assert paper.communication.scheme == "jacobi"
    assert paper.name == "paper" and paper.path == str(PAPER)
    assert paper.params().K1.shape == (1, 2)


def test_paper_leader_input(paper):
    t = np.linspace(0, 100, 1001)
    np.testing.assert_allclose(paper.leader.phi0(t), np.stack([np.sin(t), np.cos(t)], axis=-1),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(paper.leader.u0(t)[:, 0], 0.7 * np.sin(t), rtol=0, atol=1e-15)


def spec7_faults(t: float) -> list[float]:
    """SPEC section 7, written out again (independently of bipcons.profiles)."""
    f1 = math.sin(0.2 * t)
    f2 = 0.0 if t < 10 else math.cos(0.1 * t - 1) + math.sin(0.3 * t - 3) - 1
    if t < 15:
        f3 = 0.0
    elif t < 70:
        f3 = 2 * (1 - math.exp(-0.5 * t + 7.5))
    else:
        f3 = 2 - (1 - math.exp(-0.5 * t + 35))
    f4 = 0.0 if t < 15 else math.cos(0.2 * t - 3 + math.pi / 2)
    return [f1, f2, f3, f4]


@pytest.mark.parametrize("t", [0.0, 3.7, 9.999, 10.0, 12.5, 14.999, 15.0, 15.5, 42.0, 69.999,
                               70.0, 71.3, 100.0])
def test_paper_faults_match_spec(paper, t):
    np.testing.assert_allclose(paper.fault_values(t)[:, 0], spec7_faults(t), rtol=0, atol=1e-12)


def test_paper_faults_vectorised(paper):
    t = np.linspace(0, 100, 2001)
    f = paper.fault_values(t)
    assert f.shape == (2001, 4, 1)
    np.testing.assert_allclose(f[:, :, 0], [spec7_faults(s) for s in t], rtol=0, atol=1e-12)


def test_paper_unspecified_lists_spec7(paper):
    assert SPEC7_UNSPECIFIED <= set(paper.unspecified)
    assert len(set(paper.unspecified)) == len(paper.unspecified)


def test_pickle_round_trip(paper):
    paper.graph.csr()  # something in the graph's cache
    copy = pickle.loads(pickle.dumps(paper))
    assert (copy.name, copy.path, copy.unspecified, copy.t_end, copy.dt) == (
        paper.name, paper.path, paper.unspecified, paper.t_end, paper.dt)
    np.testing.assert_array_equal(copy.graph.adj, paper.graph.adj)
    np.testing.assert_array_equal(copy.d, paper.d)
    assert copy.faults == paper.faults and copy.leader.phi == paper.leader.phi
    t = np.linspace(0, 100, 101)
    np.testing.assert_array_equal(copy.fault_values(t), paper.fault_values(t))
    for a, b in zip(copy.params(), paper.params()):
        np.testing.assert_array_equal(a, b)
    assert copy.gains.source == paper.gains.source
    assert vars(copy.communication) == vars(paper.communication)


def test_arrays_are_read_only(paper):
    with pytest.raises(ValueError):
        paper.agents.A[0, 0] = 0.0
    with pytest.raises(ValueError):
        paper.initial.x[0, 0] = 0.0


def test_distributed_variant():
    s = load(ROOT / "scenarios" / "paper_distributed.toml")
    assert s.gains.leader_observer == "distributed" and s.name == "paper_distributed"
    np.testing.assert_array_equal(s.gains.Lbar, load(PAPER).gains.Lbar)


# --------------------------------------------------------------------------- schema variants
def test_loads_names_string_and_defaults_name():
    s = loads(paper_text('name = "paper"\n', ""))
    assert s.path == "<string>" and s.name == "<string>"
    assert load(PAPER).replace(t_end=10.0).t_end == 10.0


ADJACENCY = """adjacency = [
    [0.0, 2.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, 0.0],
    [0.0, 0.0, 0.0, 2.0],
    [-1.0, 0.0, 3.0, 0.0],
]"""


def test_edges_equal_adjacency(paper):
    s = loads(paper_text(ADJACENCY, (
        "n_followers = 4\nedges = [\n"
        "  { from = 2, to = 1, weight = 2.0 }, { from = 3, to = 2, weight = -1.0 },\n"
        "  { from = 4, to = 3, weight = 2.0 }, { from = 1, to = 4, weight = -1.0 },\n"
        "  { from = 3, to = 4, weight = 3.0 },\n]")))
    np.testing.assert_array_equal(s.graph.adj, paper.graph.adj)
    np.testing.assert_array_equal(s.d, paper.d)


def test_stated_partition_flipped_is_kept():
    s = loads(paper_text("partition = [1, 1, -1, -1]", "partition = [-1, -1, 1, 1]"))
    np.testing.assert_array_equal(s.d, [-1, -1, 1, 1])


def test_partition_computed_when_absent():
    s = loads(paper_text("partition = [1, 1, -1, -1]", ""))
    np.testing.assert_array_equal(s.d, [1, 1, -1, -1])


def test_per_follower_c0_and_given_varrho_and_estimates():
    text = paper_text("c0 = 1.0", "c0 = [1.0, 2.0, 3.0, 4.0]")
    text = text.replace('varrho = "auto"', "varrho = 12.5")
    text = text.replace("[initial]\n", "[initial]\n"
                        "theta_hat = [[0.1, 0.2], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]\n"
                        "zh = [[0.5], [0.0], [0.0], [0.0]]\n")
    s = loads(text)
    np.testing.assert_array_equal(s.initial.c, [1, 2, 3, 4])
    assert s.gains.varrho == 12.5 and s.gains.source["varrho"] == "given"
    np.testing.assert_array_equal(s.initial.theta_hat[0, :, 0], [0.1, 0.2])
    assert s.initial.zh[0, 0] == 0.5


def test_missing_faults_are_zero():
    text = paper_text()
    start = text.index("# f1 = sin(0.2 t)\n[[faults]]")
    stop = text.index("[initial]\n", start)
    s = loads(text[:start] + text[stop:])
    assert s.fault_values(np.array([0.0, 50.0])).shape == (2, 4, 1)
    assert not s.fault_values(np.linspace(0, 100, 11)).any()


TWO_FAULTS = """
[agents]
A = [[-1.0, 2.0], [-2.0, -1.0]]
B = [[1.0, 0.0], [0.0, 1.0]]
C = [[1.0, 0.0], [0.0, 1.0]]
E = [[1.0, 0.0], [0.0, 1.0]]
[graph]
adjacency = [[0.0, -1.0], [-1.0, 0.0]]
pinning = [1.0, 0.0]
[gains]
iota = 1.0
Lbar = [[5.0, 0.0], [0.0, 5.0]]
P1 = [[1.0, 0.0], [0.0, 1.0]]
P2 = [[1.0, 0.0], [0.0, 1.0]]
rho = 0.1
tau1 = 1.0
alpha1 = 0.0
tau2 = 0.1
c0 = 1.0
[leader]
x0 = [1.0, 0.0]
phi = [1.0]
theta0 = [[0.0, 0.5]]
[[faults]]
follower = 2
profiles = [{ type = "step", t0 = 1.0, value = 2.0 }, 0.5]
[initial]
x = [[0.0, 0.0], [1.0, 1.0]]
theta_hat = [[[0.0, 0.0]], [[0.0, 0.0]]]
"""


def test_vector_faults_and_inputs():
    s = loads(TWO_FAULTS)
    assert (s.agents.m, s.agents.q) == (2, 2) and s.leader.theta0.shape == (1, 2)
    np.testing.assert_array_equal(s.d, [1, -1])
    np.testing.assert_array_equal(s.fault_values(2.0), [[0, 0], [2, 0.5]])
    np.testing.assert_array_equal(s.leader.u0(3.0), [0.0, 0.5])


def test_vector_fault_errors():
    one = TWO_FAULTS.replace("profiles = [{ type = \"step\", t0 = 1.0, value = 2.0 }, 0.5]",
                             "profile = 0.5")
    assert error_of(one) == ("<string>: faults[0].profile: one profile needs q = 1, but agents.E "
                             "has q = 2 columns: give profiles = [...] with 2 entries")
    three = TWO_FAULTS.replace("value = 2.0 }, 0.5]", "value = 2.0 }, 0.5, 0.1]")
    assert error_of(three) == ("<string>: faults[0].profiles: expected q = 2 profiles (the columns "
                               "of agents.E), got 3")
    flat = TWO_FAULTS.replace("theta0 = [[0.0, 0.5]]", "theta0 = [0.0, 0.5]")
    assert error_of(flat) == ("<string>: leader.theta0: a flat array needs m = 1, but agents.B has "
                              "m = 2 columns: give an (r, m) = (1, 2) matrix")


# --------------------------------------------------------------------------- the bad corpus
def test_corpus_is_large_enough():
    assert len(BAD) >= 15


@pytest.mark.parametrize("path", BAD, ids=[p.stem for p in BAD])
def test_bad_scenario_message(path, monkeypatch):
    first = path.read_text().splitlines()[0]
    assert first.startswith("# expect: ")
    expected = first[len("# expect: "):]
    monkeypatch.chdir(ROOT)
    rel = path.relative_to(ROOT).as_posix()
    with pytest.raises(ScenarioError) as info:
        load(rel)
    assert str(info.value) == expected


def test_toml_syntax_error_names_file_and_line():
    text = paper_text("tau2 = 0.1", "tau2 = = 0.1")
    line = next(k for k, s in enumerate(text.splitlines(), start=1) if s.startswith("tau2"))
    msg = error_of(text, path="scenarios/broken.toml")
    assert msg.startswith(f"scenarios/broken.toml: line {line}, column ")
    assert "invalid TOML" in msg


def test_missing_file():
    with pytest.raises(ScenarioError) as info:
        load("scenarios/no_such_file.toml")
    assert str(info.value) == ("scenarios/no_such_file.toml: cannot read the file: No such file or "
                               "directory")


@pytest.mark.parametrize("old, new, expected", [
    ('Lbar = [[60.2346, 3.6715], [21.2365, 30.5379]]', "Lbar = 5",
     'gains.Lbar: expected a matrix or "design", got 5'),
    ('varrho = "auto"', 'varrho = "automatic"',
     'gains.varrho: expected a number or "auto", got string "automatic"'),
    ('varrho = "auto"', "varrho = -1.0", "gains.varrho: must be > 0, got -1"),
    ("c0 = 1.0", "c0 = [1.0, 1.0]", "gains.c0: expected one number or N = 4 entries (N from "
     "graph.adjacency), got 2"),
    ("c0 = 1.0", "c0 = [1.0, 1.0, 0.0, 1.0]", "gains.c0[2]: must be > 0, got 0"),
    ("P2 = [[4.5655, 0.7925], [0.7925, 1.9544]]", "P2 = [[1.0, 2.0], [2.0, 1.0]]",
     "gains.P2: must be positive definite, but its smallest eigenvalue is -1"),
    ("partition = [1, 1, -1, -1]", "partition = [1, 1, 0, -1]",
     "graph.partition[2]: expected +1 or -1, got 0"),
    ("[0.0, 0.0, -1.0, 0.0]", "[0.0, 1.0, -1.0, 0.0]",
     "graph.adjacency[1][1]: must be 0 (no self-loops), got 1"),
    ('scheme = "jacobi"', 'scheme = "gauss_seidel"',
     'communication.scheme: expected "jacobi" or "gauss-seidel", got string "gauss_seidel"'),
    ("h = 1e-3", "h = 3e-3\nperiods = {plant9 = 2}", "communication.periods.plant9: not an "
     "instance; expected one of leader, plant1, follower1, plant2, follower2, plant3, follower3, "
     "plant4, follower4"),
    ("h = 1e-3", "h = 3e-3\nlinks = {\"follower1->follower2\" = {delay = 1}}",
     "communication.links.follower1->follower2: no link 'follower1->follower2' in this scenario "
     "(did you mean 'follower3->follower2'?); links are 'SRC->DST' between instances, e.g. "
     "'follower2->follower1'"),
    ("h = 1e-3", "h = 3e-3\nevents = [{t = 1.0, link = \"plant1->follower1\", weight = 1.0}]",
     "communication.events[0].link: no graph edge 'plant1->follower1' in this scenario (did you "
     "mean 'follower2->follower1'?); graph edges are 'SRC->DST' between instances, e.g. "
     "'follower2->follower1'"),
    ("h = 1e-3", "h = 3e-3\nloss = 1.0", "communication.loss: must be < 1, got 1.0"),
    ("follower = 2", "follower = 1", "faults[1].follower: follower 1 already has a fault "
     "(faults[0])"),
    ('profile = { type = "named", name = "paper_f2" }', "",
     "faults[1]: give either profile = {...} (q = 1) or profiles = [...] (q profiles)"),
    ("[initial]\n", "[initial]\ntheta_hat = [[0.0], [0.0], [0.0], [0.0]]\n",
     "initial.theta_hat: expected shape (4, 2, 1) (N = 4 from graph.adjacency, r = 2 from leader.phi, "
     "m = 1 from agents.B), got (4, 1, 1)"),
    ('phi = [{ type = "sinusoid", omega = 1.0 }, { type = "cosine", omega = 1.0 }]', "phi = []",
     "leader.phi: expected at least one profile (the regressor phi_0)"),
    ('"gains.rho",', '"gains.rho[",', 'unspecified[1]: "gains.rho[" is not a field path of a '
     'scenario ("rho[" is not a key with optional [i] indices)'),
    ('"gains.rho",', '"gain.rho",', 'unspecified[1]: "gain.rho" is not a field path of a '
     "scenario (the top level has no key gain)"),
    ("\n[leader]\n", "\n[gains.design]\nW1 = 0.0\n\n[leader]\n",
     "gains.design.W1: must be positive definite, but its smallest eigenvalue is 0"),
    ("\n[leader]\n", "\n[gains.design]\nW1 = [[1.0, 0.0]]\n\n[leader]\n",
     "gains.design.W1: expected shape (1, 1) (m = 1 from agents.B), got (1, 2)"),
])
def test_more_messages(old, new, expected):
    assert error_of(paper_text(old, new)) == f"<string>: {expected}"


def test_unspecified_may_name_defaulted_fields():
    text = paper_text('"reference.dt",',
                      '"reference.dt", "gains.design.gamma", "faults[0].profile",')
    assert "gains.design.gamma" in loads(text).unspecified


# --------------------------------------------------------------------------- LMI design
@pytest.fixture(scope="module")
def design():
    return pytest.importorskip("bipcons.lmi")


def test_assumption_error_names_agents(design):
    msg = error_of(paper_text("E = [[1.0], [1.0]]", "E = [[1.0], [0.0]]"))
    assert msg.startswith("<string>: agents: ")


def test_designed_scenario(design):
    pytest.importorskip("cvxpy")
    s = load(ROOT / "scenarios" / "paper_designed.toml")
    g, a = s.gains, s.agents
    assert g.Lbar.shape == (2, 2) and g.P1.shape == g.P2.shape == (2, 2)
    for P in (g.P1, g.P2):
        np.testing.assert_allclose(P, P.T, atol=1e-9)
        assert np.linalg.eigvalsh(P).min() > 0
    assert g.source["Lbar"]["certified"] and g.source["P1"]["certified"]
    # decay rate alpha = 1 of the observer: augmented error matrix of SPEC section 6
    K = g.iota * a.E.T
    aug = np.block([[a.A - g.Lbar @ a.C, a.E], [-K @ g.Lbar @ a.C, np.zeros((1, 1))]])
    assert np.linalg.eigvals(aug).real.max() < -1.0
    copy = pickle.loads(pickle.dumps(s))
    np.testing.assert_array_equal(copy.gains.Lbar, g.Lbar)


def test_infeasible_design_names_field(design):
    pytest.importorskip("cvxpy")
    text = (ROOT / "scenarios" / "paper_designed.toml").read_text()
    text = text.replace("alpha = 1.0 ", "alpha = 1000.0 ", 1)
    assert "alpha = 1000.0" in text
    assert error_of(text).startswith("<string>: gains.Lbar: ")
