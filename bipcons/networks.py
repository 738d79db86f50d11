"""Large networks of the paper's agents: scenario files with N followers (issue 25).

:func:`network_data` takes a scenario (the paper's, by default: its agents, gains, leader and
fault profiles) and puts ``n`` copies of its agent on a random structurally balanced signed
digraph with a spanning tree rooted at follower 1 (every follower hears follower 1 through a
path, so the leader reaches all of them through the pinned follower 1), ``pinned`` pinned
followers (follower 1 and ``pinned - 1`` others, ``g_i = 1``), the fault profiles of the source
cycled over the followers (follower i gets the source's fault ``(i - 1) mod N_source + 1``) and
initial states drawn uniformly in [-2, 2]. The graph is written as an edge list, so a file with
200 followers stays small. ``bench/make_network.py`` writes the files of ``scenarios/``
(``n6``, ``n12``, ``n50``, ``n200``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["balanced_digraph", "network_data", "network_text"]


def balanced_digraph(n: int, *, rng, pinned: int = 1, p_edge: float = 0.3,
                     weight: tuple[float, float] = (0.5, 2.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(adj, g, d)``: a random structurally balanced digraph on ``n`` followers with a spanning
    tree rooted at follower 1 (0-based index 0), about ``4 p_edge`` extra in-edges per follower,
    weights uniform in ``weight``, signs ``sgn(a_ij) = d_i d_j`` (``d_1 = +1``), follower 1 and
    ``pinned - 1`` random others pinned with ``g_i = 1``."""
    if n < 1 or not 1 <= pinned <= n:
        raise ValueError(f"need n >= 1 and 1 <= pinned <= n, got n = {n}, pinned = {pinned}")
    rng = np.random.default_rng(rng)
    d = rng.choice([-1, 1], size=n)
    d[0] = 1
    adj = np.zeros((n, n))
    order = np.r_[0, 1 + rng.permutation(n - 1)]
    for k in range(1, n):
        i, j = order[k], order[rng.integers(0, k)]        # j -> i, j already in the tree
        adj[i, j] = rng.uniform(*weight)
    p = min(1.0, p_edge * 4.0 / max(n, 4))
    extra = (rng.random((n, n)) < p) & ~np.eye(n, dtype=bool) & (adj == 0)
    adj[extra] = rng.uniform(*weight, size=int(extra.sum()))
    adj = np.round(adj * np.outer(d, d), 4)
    g = np.zeros(n)
    g[0] = 1.0
    if pinned > 1:
        g[1 + rng.choice(n - 1, size=pinned - 1, replace=False)] = 1.0
    return adj, g, d


def network_data(n: int, *, seed: int = 0, pinned: int = 2, source=None, name: str | None = None) -> dict:
    """The data of a scenario file (what ``tomllib`` would give) with ``n`` followers (see the
    module docstring); ``source``: a :class:`~bipcons.scenario.Scenario` (default
    ``scenarios/paper.toml``)."""
    if source is None:
        from pathlib import Path

        from .scenario import load
        source = load(Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml")
    rng = np.random.default_rng(seed)
    adj, g, d = balanced_digraph(n, rng=rng, pinned=pinned)
    data = source.to_data()
    n0 = source.n_followers
    nx = source.agents.n
    data["name"] = name or f"n{n}"
    data["description"] = (f"{n} followers with the agents, gains, leader and faults of "
                           f"{source.name!r} on a random structurally balanced signed digraph "
                           f"(seed {seed}, spanning tree from follower 1, {pinned} pinned)")
    data["unspecified"] = []
    rows, cols = np.nonzero(adj)
    data["graph"] = {"n_followers": n,
                     "edges": [{"from": int(j) + 1, "to": int(i) + 1, "weight": float(adj[i, j])}
                               for i, j in zip(rows, cols)],
                     "pinning": g.tolist(), "partition": [int(v) for v in d]}
    gains = data["gains"]
    gains["c0"] = 1.0
    gains["varrho"] = "auto"
    faults = [f for f in data["faults"]]
    by = {f["follower"]: f for f in faults}
    data["faults"] = [{"follower": i + 1, "profiles": by[i % n0 + 1]["profiles"]}
                      for i in range(n) if (i % n0 + 1) in by]
    x = np.round(rng.uniform(-2.0, 2.0, (n, nx)), 3)
    ini = data["initial"]
    data["initial"] = {"x": x.tolist()}
    for k in ("xh", "zh", "xh0", "theta_hat"):   # the source's zero defaults, resized
        arr = np.asarray(ini[k], dtype=float)
        if np.any(arr):
            raise ValueError(f"source initial.{k} is not zero: cannot be cycled to {n} followers")
    data["communication"] = dict(data["communication"], output_interval=0.1)
    return data


def network_text(n: int, **kw) -> str:
    """:func:`network_data` as scenario-file text."""
    from .tomlfile import dumps
    data = network_data(n, **kw)
    return dumps(data, header=f"{data['name']}: {data['description']}.\n"
                              "Written by bench/make_network.py (bipcons.networks); regenerate, do not edit.")
