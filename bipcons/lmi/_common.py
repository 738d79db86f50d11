"""Shared helpers of the LMI design: argument normalisation, eigenvalue margins, solving with
CLARABEL (status handling), JSON conversion of results and number formatting."""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np

from ..checks import matrix as _matrix
from ..checks import spd as _spd
from ..errors import DimensionError

_SOLVER = "CLARABEL"


def _system(A, B, C, E) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    A = _matrix("A", A)
    n = A.shape[0]
    if A.shape[1] != n:
        raise DimensionError(f"A has shape {A.shape[0]} x {A.shape[1]}, expected n x n (square)",
                             argument="A")
    B = _matrix("B", B, rows=n) if B is not None else None
    C = _matrix("C", C, cols=n) if C is not None else None
    E = _matrix("E", E, rows=n) if E is not None else None
    return A, B, C, E


def _sym(X: np.ndarray) -> np.ndarray:
    return 0.5 * (X + X.T)


def _max_eig(X: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(_sym(X))[-1])


def _min_eig(X: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(_sym(X))[0])


def _weight(W1: Any, m: int) -> np.ndarray:
    """The m x m weight of Theorem 2: identity for ``None``, ``W1 * I`` for a scalar."""
    if W1 is None:
        return np.eye(m)
    W = np.atleast_2d(np.array(W1, dtype=float))
    if W.shape == (1, 1) and m != 1:
        W = W[0, 0] * np.eye(m)
    return _spd("W1", W, m)


def _fmt(x: complex | float) -> str:
    """Format a (possibly complex) number compactly: ``1``, ``-0.5``, ``1+2j``."""
    z = complex(x)
    if abs(z.imag) <= 1e-9 * max(1.0, abs(z)):
        return f"{z.real:.6g}"
    return f"{z.real:.6g}{z.imag:+.6g}j"


def _rank(X: np.ndarray, rank_tol: float) -> int:
    s = np.linalg.svd(X, compute_uv=False)
    if s.size == 0:
        return 0
    return int(np.sum(s > rank_tol * max(1.0, s[0])))


def fields_jsonable(record) -> dict:
    """A result dataclass's fields as JSON-serialisable Python (its ``to_dict``)."""
    return _jsonable({k: getattr(record, k) for k in record.__dataclass_fields__})


def _jsonable(x: Any) -> Any:
    """Turn numpy values into JSON-serialisable Python (complex -> [re, im], nan -> None)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (complex, np.complexfloating)):
        z = complex(x)
        return [_jsonable(z.real), _jsonable(z.imag)]
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else None
    if x is None or isinstance(x, str):
        return x
    if hasattr(x, "to_dict"):
        return x.to_dict()
    return str(x)


def _versions() -> dict[str, str]:
    from ..version import versions

    return versions()


def _solve(problem, **options) -> tuple[str, float]:
    """Solve with CLARABEL (``options``: its settings); return (status, wall time). Solver
    failures become a status string."""
    import cvxpy as cp

    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():   # "solution may be inaccurate": the status says it
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=cp.CLARABEL, **options)
        status = str(problem.status)
    except cp.error.SolverError as exc:
        status = f"solver_error: {exc}"
    return status, time.perf_counter() - t0


def _status_ok(status: str) -> tuple[bool, bool]:
    """Return (usable, inaccurate) for a cvxpy status string."""
    import cvxpy as cp

    if status == cp.OPTIMAL:
        return True, False
    if status == cp.OPTIMAL_INACCURATE:
        return True, True
    return False, False


def _scalars_text(scalars: dict) -> str:
    return ", ".join(f"{k} = {_fmt(v) if isinstance(v, (int, float)) else v}" for k, v in scalars.items())
