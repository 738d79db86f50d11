"""Small numerics for the FMUs (numpy only): matrix exponential and structure probing.

Probing turns a function of :mod:`dynamics` into the matrices it applies, by evaluating it on
unit vectors; every probe is then *verified* at random points so that a change in the
equations that breaks the assumed structure (affine, bilinear, quadratic) fails loudly at
instantiation instead of silently simulating something else.
"""

from __future__ import annotations

import numpy as np

from ._deps import errors

StructureError = errors.StructureError

__all__ = ["StructureError", "expm", "affine", "quadratic_factor", "zoh", "foh", "matmul_rows"]




# OpenBLAS runs a gemm on its worker threads once m*n*k exceeds about 4 * 65536; the workers
# then spin for a while after each call. An FMU shares the importer's process, where those
# spinning threads compete with the master's single thread (and whatever else runs on the
# machine) on every later step: the FMUs keep every product below that size.
_GEMM_BUDGET = 1 << 17


def matmul_rows(a: np.ndarray, b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``a @ b`` (2-D) computed in row blocks small enough to stay on the calling thread;
    into ``out`` (C-contiguous, ``(m, n)``) if given."""
    m, k = a.shape
    n = b.shape[1]
    rows = max(1, _GEMM_BUDGET // max(1, k * n))
    if out is None:
        out = np.empty((m, n))
    for i in range(0, m, rows):
        np.matmul(a[i:i + rows], b, out=out[i:i + rows])
    return out


def expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential: scaling and squaring with a degree-18 Taylor polynomial.

    The matrix is scaled by ``2^-s`` until its 1-norm is at most 1/8, where the truncation
    error of the Taylor series is below ``(1/8)^19 / 19! ~ 1e-34``, then squared ``s`` times.
    Accurate to rounding for the small, well-scaled matrices of the FMUs (checked against
    ``scipy.linalg.expm`` in the tests).
    """
    M = np.asarray(M, dtype=float)
    n = M.shape[0]
    nrm = float(np.abs(M).sum(axis=0).max()) if M.size else 0.0
    s = int(np.ceil(np.log2(nrm / 0.125))) if nrm > 0.125 else 0
    X = M / (2.0 ** s)
    out = np.eye(n)
    term = np.eye(n)
    for k in range(1, 19):
        term = term @ X / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def _check(name: str, got: np.ndarray, want: np.ndarray, scale: float) -> None:
    err = float(np.max(np.abs(got - want))) if got.size else 0.0
    if not err <= 1e-9 * max(scale, 1.0):
        raise StructureError(f"{name}: the compiled map disagrees with the dynamics function by "
                             f"{err:.3g} (the function is not of the assumed structure)")


def affine(f, n_in: int, *, name: str, rng=None) -> np.ndarray:
    """The matrix ``J`` with ``f(v) = J v`` (``f`` maps (n_in,) to a flat array), verified:
    ``f(0) = 0`` is checked, then ``J v`` against ``f(v)`` at random points."""
    rng = np.random.default_rng(12345) if rng is None else rng
    f0 = np.asarray(f(np.zeros(n_in)), dtype=float).ravel()
    _check(f"{name} (offset)", f0, np.zeros_like(f0), 1.0)
    J = np.empty((f0.size, n_in))
    for i in range(n_in):
        e = np.zeros(n_in)
        e[i] = 1.0
        J[:, i] = np.asarray(f(e), dtype=float).ravel()
    for _ in range(3):
        v = rng.standard_normal(n_in)
        got = np.asarray(f(v), dtype=float).ravel()
        _check(name, got, J @ v, float(np.abs(J).sum()))
    return J


def quadratic_factor(f, n_in: int, *, name: str, rng=None) -> np.ndarray:
    """``R`` with ``f(v) = ||R v||^2`` for a positive semidefinite quadratic form ``f``, verified.

    The form ``Q`` is probed by polarisation and factored by a symmetric eigendecomposition
    (rows for eigenvalues below ``1e-12 max`` are dropped; a negative eigenvalue is an error).
    """
    rng = np.random.default_rng(54321) if rng is None else rng
    basis = np.eye(n_in)
    diag = np.array([float(f(basis[i])) for i in range(n_in)])
    Q = np.diag(diag)
    for i in range(n_in):
        for j in range(i + 1, n_in):
            Q[i, j] = Q[j, i] = 0.5 * (float(f(basis[i] + basis[j])) - diag[i] - diag[j])
    w, U = np.linalg.eigh(Q)
    top = float(np.abs(w).max()) if w.size else 0.0
    if np.any(w < -1e-9 * max(top, 1.0)):
        raise StructureError(f"{name}: the quadratic form is not positive semidefinite "
                             f"(eigenvalue {w.min():.3g})")
    keep = w > 1e-12 * max(top, 1e-300)
    R = np.sqrt(w[keep])[:, None] * U[:, keep].T
    if R.shape[0] == 0:
        R = np.zeros((1, n_in))
    for _ in range(3):
        v = rng.standard_normal(n_in)
        s = R @ v
        _check(name, np.array([s @ s]), np.array([float(f(v))]), top * n_in)
    return R


def zoh(Ac: np.ndarray, Bc: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation with the input held over the step: ``x+ = Ad x + Bd w``."""
    n, k = Bc.shape
    M = np.zeros((n + k, n + k))
    M[:n, :n] = Ac
    M[:n, n:] = Bc
    F = expm(h * M)
    return F[:n, :n], F[:n, n:]


def foh(Ac: np.ndarray, Bc: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation with the input linear over the step (first-order hold).

    ``x+ = Ad x + G0 w_a + G1 (w_b - w_a)`` for ``w(t_a + s) = w_a + (s / h) (w_b - w_a)``.
    """
    n, k = Bc.shape
    M = np.zeros((n + 2 * k, n + 2 * k))
    M[:n, :n] = Ac
    M[:n, n:n + k] = Bc
    M[n:n + k, n + k:] = np.eye(k) / h
    F = expm(h * M)
    return F[:n, :n], F[:n, n:n + k], F[:n, n + k:]
