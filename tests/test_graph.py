"""Signed digraphs: Laplacian, structural balance, reachability, spectrum (SPEC section 1)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bipcons.errors import GraphError
from bipcons.graph import SignedDigraph, from_edges, random_balanced

PAPER_ADJ = [[0, 2, 0, 0], [0, 0, -1, 0], [0, 0, 0, 2], [-1, 0, 3, 0]]
PAPER_G = [1, 0, 0, 0]


@pytest.fixture
def paper():
    return SignedDigraph(PAPER_ADJ, PAPER_G)


def test_laplacian_of_the_paper_example(paper):
    L = paper.laplacian
    # l_ii = sum_j |a_ij|, l_ij = -a_ij; the paper prints l_44 = 2, its definition gives 4
    expected = np.array([[2, -2, 0, 0], [0, 1, 1, 0], [0, 0, 2, -2], [1, 0, -3, 4]], float)
    np.testing.assert_array_equal(L, expected)
    assert L[3, 3] == 4
    np.testing.assert_array_equal(paper.laplacian_g, expected + np.diag(PAPER_G))


def test_partition_and_gauge_transform(paper):
    d = paper.partition()
    np.testing.assert_array_equal(d, [1, 1, -1, -1])
    D = np.diag(d)
    # D L D is the Laplacian of |Adj| and L_G, D L D + G share the spectrum
    absL = np.diag(np.abs(paper.adj).sum(1)) - np.abs(paper.adj)
    np.testing.assert_allclose(D @ paper.laplacian @ D, absL)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(D @ paper.laplacian @ D + np.diag(PAPER_G))),
                               np.sort_complex(paper.spectrum()), atol=1e-12)


def test_varrho_is_one_over_min_real_eigenvalue(paper):
    lam = np.linalg.eigvals(paper.laplacian_g).real.min()
    assert paper.varrho() == pytest.approx(1 / lam, rel=1e-12)
    assert paper.varrho() == pytest.approx(11.81, abs=5e-3)  # SPEC section 7


def test_unbalanced_names_the_cycle():
    g = SignedDigraph([[0, 1, 0], [0, 0, 1], [-1, 0, 0]], [1, 0, 0])
    with pytest.raises(GraphError, match=r"^signed digraph is not structurally balanced: the cycle "
                       r"1 -\[\+\]- 2 -\[\+\]- 3 -\[-\]- 1 has a negative sign product$"):
        g.partition()


def test_opposite_signed_pair_of_arcs_is_unbalanced():
    g = SignedDigraph([[0, 1], [-1, 0]], [1, 0])
    with pytest.raises(GraphError, match=r"the edges 2->1 \(a_12 = 1\) and 1->2 \(a_21 = -1\) have opposite signs"):
        g.partition()


def test_unreachable_followers_are_named():
    g = SignedDigraph([[0, 0, 0], [1, 0, 0], [0, 0, 0]], [1, 0, 0])
    assert g.unreachable() == [2]
    with pytest.raises(GraphError, match=r"^follower\(s\) 3 cannot be reached from the leader"):
        g.validate()
    with pytest.raises(GraphError, match="cannot be reached"):
        g.varrho()


def test_stated_partition_checked(paper):
    np.testing.assert_array_equal(paper.validate([-1, -1, 1, 1]), [-1, -1, 1, 1])  # global flip is the same partition
    with pytest.raises(GraphError, match=r"stated partition disagrees with the edge signs: a_12 = 2 but d_1 d_2 = -1"):
        paper.validate([1, -1, -1, -1])


def test_malformed_inputs():
    with pytest.raises(GraphError, match="square"):
        SignedDigraph([[0, 1, 0]], [1])
    with pytest.raises(GraphError, match="self-loop at follower 2"):
        SignedDigraph([[0, 1], [0, 1]], [1, 0])
    with pytest.raises(GraphError, match=r"pinning gain g_2 = -1 is negative"):
        SignedDigraph([[0, 1], [1, 0]], [1, -1])
    with pytest.raises(GraphError, match="non-finite"):
        SignedDigraph([[0, np.nan], [1, 0]], [1, 0])


def test_edge_list_matches_matrix(paper):
    g = from_edges(4, [(2, 1, 2), (3, 2, -1), (4, 3, 2), (1, 4, -1), (3, 4, 3)], PAPER_G)
    np.testing.assert_array_equal(g.adj, paper.adj)


def test_csr_rows_are_in_edges(paper):
    ptr, idx, w = paper.csr()
    for i in range(4):
        np.testing.assert_array_equal(idx[ptr[i]:ptr[i + 1]], paper.in_neighbours(i))
        np.testing.assert_array_equal(w[ptr[i]:ptr[i + 1]], paper.adj[i, paper.in_neighbours(i)])


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 24), seed=st.integers(0, 2**31 - 1))
def test_random_balanced_partition_reproduces_the_signs(n, seed):
    rng = np.random.default_rng(seed)
    d_true = rng.choice([-1, 1], size=n)
    g = random_balanced(n, rng=rng, d=d_true)
    d = g.validate()
    rows, cols = np.nonzero(g.adj)
    np.testing.assert_array_equal(np.sign(g.adj[rows, cols]), d[rows] * d[cols])
    # the gauge is unique up to one global flip per weakly connected component
    for comp in g.components():
        assert np.all(d[comp] == d_true[comp]) or np.all(d[comp] == -d_true[comp])
    assert g.spectrum().real.min() > 0


@settings(max_examples=40, deadline=None)
@given(n=st.integers(3, 16), seed=st.integers(0, 2**31 - 1))
def test_flipping_a_non_bridge_edge_is_detected(n, seed):
    """Flip one arc of a balanced graph: unbalanced iff that edge lies on an undirected cycle
    (is not a bridge); the error names a cycle with a negative sign product."""
    rng = np.random.default_rng(seed)
    g = random_balanced(n, rng=rng, p_edge=1.0)
    adj = g.adj
    und = (adj != 0) | (adj.T != 0)
    arcs = [(int(i), int(j)) for i, j in zip(*np.nonzero(adj)) if adj[j, i] == 0]
    for i, j in arcs:
        cut = und.copy()
        cut[i, j] = cut[j, i] = False
        # reachable j from i without the edge? (BFS on the undirected graph)
        seen, todo = {i}, [i]
        while todo:
            k = todo.pop()
            for v in np.flatnonzero(cut[k]):
                if int(v) not in seen:
                    seen.add(int(v))
                    todo.append(int(v))
        trial = adj.copy()
        trial[i, j] = -trial[i, j]
        flipped = SignedDigraph(trial, g.g)
        if j in seen:  # on a cycle: must be detected
            with pytest.raises(GraphError, match="negative sign product"):
                flipped.partition()
        else:  # a bridge: still balanced, with d_i flipped on one side
            d = flipped.partition()
            rows, cols = np.nonzero(trial)
            np.testing.assert_array_equal(np.sign(trial[rows, cols]), d[rows] * d[cols])


def test_a_flipped_cycle_edge_of_the_paper_graph_is_detected(paper):
    adj = paper.adj.copy()
    adj[0, 1] = -adj[0, 1]  # a_12 (edge 2 -> 1) lies on the undirected cycle 1-2-3-4-1
    with pytest.raises(GraphError, match="negative sign product"):
        SignedDigraph(adj, PAPER_G).partition()


def test_huge_weights_are_a_graph_error():
    g = SignedDigraph([[0, 1e308, 1e308], [1, 0, 0], [1, 0, 0]], [1, 0, 0])
    with pytest.raises(GraphError, match="non-finite"):
        g.spectrum()
