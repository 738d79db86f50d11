"""Signed digraphs of the leader-follower network (SPEC section 1).

Convention: ``adj[i, j] = a_ij`` is the weight of the edge ``j -> i`` (follower i hears follower j);
``a_ij > 0`` cooperative, ``a_ij < 0`` competitive, ``0`` no edge. ``g[i] > 0`` iff follower i hears
the leader (node 0). Followers are numbered 1..N in messages and 0..N-1 in arrays.

    L   = diag(sum_j |a_ij|) - Adj          (l_ii = sum_j |a_ij|,  l_ij = -a_ij)
    L_G = L + diag(g)
    structurally balanced  <=>  sgn(a_ij) = d_i d_j  for some d in {+1, -1}^N
    varrho = 1 / min_i Re(lambda_i(L_G))
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .errors import GraphError

__all__ = ["SignedDigraph", "from_edges", "random_balanced"]


def _as_square(adj, name: str = "adjacency") -> np.ndarray:
    a = np.asarray(adj, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] == 0:
        raise GraphError(f"{name} must be a non-empty square matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GraphError(f"{name} has non-finite entries")
    if np.any(np.diag(a) != 0):
        i = int(np.flatnonzero(np.diag(a))[0])
        raise GraphError(f"{name} has a self-loop at follower {i + 1} (a_{i + 1}{i + 1} must be 0)")
    return a


@dataclass(frozen=True, eq=False)
class SignedDigraph:
    """A signed digraph of N followers plus the pinning gains to the leader.

    Construction checks shapes and finiteness only; :meth:`validate` checks what the method
    needs (structural balance, reachability from the leader) and raises :class:`GraphError`
    naming the conflicting cycle or the unreachable followers.

    Parameters
    ----------
    adj : (N, N) array
        ``adj[i, j] = a_ij``, weight of the edge ``j -> i``.
    g : (N,) array
        Pinning gains ``g_i >= 0``.
    """

    adj: np.ndarray
    g: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        a = _as_square(self.adj)
        g = np.asarray(self.g, dtype=float).reshape(-1)
        if g.shape != (a.shape[0],):
            raise GraphError(f"pinning gains must have length N = {a.shape[0]}, got {g.shape[0]}")
        if not np.all(np.isfinite(g)):
            raise GraphError("pinning gains have non-finite entries")
        if np.any(g < 0):
            i = int(np.flatnonzero(g < 0)[0])
            raise GraphError(f"pinning gain g_{i + 1} = {g[i]:g} is negative (must be >= 0)")
        a.setflags(write=False)
        g.setflags(write=False)
        object.__setattr__(self, "adj", a)
        object.__setattr__(self, "g", g)

    # ------------------------------------------------------------------ basic quantities
    @property
    def n_followers(self) -> int:
        return self.adj.shape[0]

    @property
    def laplacian(self) -> np.ndarray:
        """``L = diag(sum_j |a_ij|) - Adj`` (SPEC section 1)."""
        with np.errstate(over="ignore"):   # huge weights: inf, refused by spectrum()
            return np.diag(np.abs(self.adj).sum(axis=1)) - self.adj

    @property
    def laplacian_g(self) -> np.ndarray:
        """``L_G = L + G``."""
        return self.laplacian + np.diag(self.g)

    @property
    def in_degree(self) -> np.ndarray:
        """``sum_j |a_ij|`` for every follower."""
        return np.abs(self.adj).sum(axis=1)

    def in_neighbours(self, i: int) -> np.ndarray:
        """Indices j (0-based) with ``a_ij != 0``, in increasing order."""
        return np.flatnonzero(self.adj[i])

    def csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The in-edges as CSR arrays ``(ptr, idx, w)``: row i holds ``w = a_ij`` at ``idx = j``."""
        if "csr" not in self._cache:
            rows, cols = np.nonzero(self.adj)
            ptr = np.zeros(self.n_followers + 1, dtype=np.int64)
            np.add.at(ptr, rows + 1, 1)
            self._cache["csr"] = (np.cumsum(ptr), cols.astype(np.int64), self.adj[rows, cols].copy())
        return self._cache["csr"]

    # ------------------------------------------------------------------ structure
    def partition(self) -> np.ndarray:
        """The gauge ``d`` in {+1, -1}^N with ``sgn(a_ij) = d_i d_j`` on every edge.

        Computed by two-colouring the underlying undirected graph (edge signs as parity); each
        weakly connected component is anchored at its smallest follower, which gets ``d = +1``.
        Raises :class:`GraphError` naming a cycle whose sign product is negative.
        """
        if "d" in self._cache:
            return self._cache["d"]
        n = self.n_followers
        sign = np.sign(self.adj)
        d = np.zeros(n, dtype=int)
        parent = np.full(n, -1)
        for root in range(n):
            if d[root]:
                continue
            d[root] = 1
            queue = deque([root])
            while queue:
                i = queue.popleft()
                for j in range(n):
                    if sign[i, j] == 0 and sign[j, i] == 0:
                        continue
                    if sign[i, j] != 0 and sign[j, i] != 0 and sign[i, j] != sign[j, i]:
                        raise GraphError(
                            f"signed digraph is not structurally balanced: the edges {j + 1}->{i + 1} "
                            f"(a_{i + 1}{j + 1} = {self.adj[i, j]:g}) and {i + 1}->{j + 1} "
                            f"(a_{j + 1}{i + 1} = {self.adj[j, i]:g}) have opposite signs")
                    s = int(sign[i, j] if sign[i, j] != 0 else sign[j, i])
                    if d[j] == 0:
                        d[j] = s * d[i]
                        parent[j] = i
                        queue.append(j)
                    elif d[j] != s * d[i]:
                        raise GraphError(
                            "signed digraph is not structurally balanced: the cycle "
                            f"{self._cycle_text(parent, i, j)} has a negative sign product")
        d.setflags(write=False)
        self._cache["d"] = d
        return d

    def _cycle_text(self, parent: np.ndarray, i: int, j: int) -> str:
        """The cycle closed by the edge i-j through the BFS tree, as '1 -[+]- 2 -[+]- 3 -[-]- 1' (edge signs in brackets)."""
        def path(k):
            out = [k]
            while parent[k] >= 0:
                k = int(parent[k])
                out.append(k)
            return out
        pi, pj = path(i), path(j)
        common = next(k for k in pi if k in pj)
        nodes = [common] + pi[: pi.index(common)][::-1] + pj[: pj.index(common)]
        nodes.append(common)
        text = str(nodes[0] + 1)
        for a, b in zip(nodes[:-1], nodes[1:]):
            w = self.adj[b, a] if self.adj[b, a] != 0 else self.adj[a, b]
            text += f" -[{'+' if w > 0 else '-'}]- {b + 1}"
        return text

    def unreachable(self) -> list[int]:
        """Followers (0-based) with no directed path from the leader."""
        n = self.n_followers
        seen = np.zeros(n, dtype=bool)
        queue = deque(int(i) for i in np.flatnonzero(self.g > 0))
        seen[list(queue)] = True
        while queue:
            j = queue.popleft()
            for i in np.flatnonzero(self.adj[:, j]):  # edge j -> i
                if not seen[i]:
                    seen[i] = True
                    queue.append(int(i))
        return [int(i) for i in np.flatnonzero(~seen)]

    def validate(self, d=None) -> np.ndarray:
        """Check balance (and a stated partition ``d`` if given) and reachability; return ``d``."""
        comp = self.partition()
        if d is not None:
            d = np.asarray(d, dtype=int).reshape(-1)
            if d.shape != comp.shape or not np.all(np.isin(d, (-1, 1))):
                raise GraphError(f"stated partition must be N = {self.n_followers} entries of +1/-1")
            # a partition is defined up to a global sign flip per weakly connected component
            ok = all(np.all(d[c] == comp[c]) or np.all(d[c] == -comp[c]) for c in self.components())
            if not ok:
                bad = next(
                    (int(i), int(j)) for i, j in zip(*np.nonzero(self.adj))
                    if np.sign(self.adj[i, j]) != d[i] * d[j])
                i, j = bad
                raise GraphError(
                    f"stated partition disagrees with the edge signs: a_{i + 1}{j + 1} = "
                    f"{self.adj[i, j]:g} but d_{i + 1} d_{j + 1} = {d[i] * d[j]:+d}")
            comp = d
        missing = self.unreachable()
        if missing:
            names = ", ".join(str(i + 1) for i in missing)
            raise GraphError(
                f"follower(s) {names} cannot be reached from the leader (no directed path from "
                "node 0 through pinning and graph edges), so L_G is singular")
        return comp

    def components(self) -> list[np.ndarray]:
        """Weakly connected components of the follower graph (0-based index arrays)."""
        n = self.n_followers
        und = (self.adj != 0) | (self.adj.T != 0)
        label = np.full(n, -1)
        comps: list = []
        for r in range(n):
            if label[r] >= 0:
                continue
            stack, members = [r], []
            label[r] = len(comps)
            while stack:
                i = stack.pop()
                members.append(i)
                for j in np.flatnonzero(und[i]):
                    if label[j] < 0:
                        label[j] = len(comps)
                        stack.append(int(j))
            comps.append(np.array(sorted(members)))
        return comps

    # ------------------------------------------------------------------ spectrum
    def spectrum(self) -> np.ndarray:
        """Eigenvalues of ``L_G``, sorted by real part."""
        LG = self.laplacian_g
        if not np.all(np.isfinite(LG)):
            raise GraphError("the Laplacian L_G has non-finite entries (edge weights too large)")
        ev = np.linalg.eigvals(LG)
        return ev[np.argsort(ev.real)]

    def varrho(self) -> float:
        """``varrho = 1 / min_i Re(lambda_i(L_G))``; needs every follower reachable."""
        self.validate()
        lam = float(self.spectrum().real.min())
        if lam <= 0:
            raise GraphError(f"min Re(lambda(L_G)) = {lam:g} is not positive")
        return 1.0 / lam


def from_edges(n: int, edges, pinning) -> SignedDigraph:
    """Build from an edge list ``[(j, i, a_ij), ...]`` (1-based, edge ``j -> i``) and pinning gains."""
    adj = np.zeros((n, n))
    for e in edges:
        j, i, w = e
        if not (1 <= i <= n and 1 <= j <= n):
            raise GraphError(f"edge {j}->{i} names a follower outside 1..{n}")
        adj[i - 1, j - 1] = w
    return SignedDigraph(adj, pinning)


def random_balanced(n: int, *, rng, p_edge: float = 0.3, weight=(0.5, 2.0), n_pinned: int = 1,
                    d=None) -> SignedDigraph:
    """A random structurally balanced digraph with every follower reachable from the leader.

    A random spanning tree (rooted at a pinned follower) guarantees reachability; extra edges are
    added with probability ``p_edge / sqrt(n)`` scaled so the mean in-degree stays small. Signs
    follow ``sgn(a_ij) = d_i d_j`` for a random (or given) gauge ``d``.
    """
    rng = np.random.default_rng(rng)
    d = rng.choice([-1, 1], size=n) if d is None else np.asarray(d)
    adj = np.zeros((n, n))
    order = rng.permutation(n)
    for k in range(1, n):
        i, j = order[k], order[rng.integers(0, k)]  # j -> i, j already in the tree
        adj[i, j] = rng.uniform(*weight)
    p = min(1.0, p_edge * 4.0 / max(n, 4))
    extra = (rng.random((n, n)) < p) & ~np.eye(n, dtype=bool)
    adj[extra] = np.where(adj[extra] == 0, rng.uniform(*weight, size=extra.sum()), adj[extra])
    adj = adj * np.outer(d, d)
    g = np.zeros(n)
    g[order[0]] = 1.0
    if n_pinned > 1:
        g[rng.choice(n, size=n_pinned - 1, replace=False)] = 1.0
    return SignedDigraph(adj, g)
