"""Input checks shared by the library: matrices, symmetric positive-definite matrices, scalars.

In the manner of python-control's ``_ssmatrix``: each check returns the argument normalised
(a float array, a float) or raises a typed error whose message starts with the argument's name
and whose ``argument`` field holds it -- :class:`~bipcons.errors.DimensionError` for a wrong
number of dimensions or shape, :class:`~bipcons.errors.InputError` for a wrong value. Both are
``ValueError`` subclasses under :class:`~bipcons.errors.BipconsError`.

:func:`spd_problem` gives the *reason* text alone (``"must be symmetric, but [0][1] = ..."``), so
the scenario loader can put its field path in front of the same words.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import DimensionError, InputError

__all__ = ["matrix", "spd", "spd_problem", "positive", "one_of", "SYMMETRY_RTOL"]

#: ``X`` counts as symmetric when ``|X[i, j] - X[j, i]| <= SYMMETRY_RTOL * max(1, max |X|)``
SYMMETRY_RTOL = 1e-9


def matrix(name: str, X: Any, *, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    """``X`` as a finite, non-empty real 2-D float array of shape ``rows x cols`` (``None``: any).

    Raises :class:`DimensionError` for the dimensions or the shape (``"C has shape 2 x 3,
    expected ? x 2"``) and :class:`InputError` for entries that are not real or not finite.
    """
    try:
        arr = np.array(X, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a real matrix: {exc}", argument=name) from None
    if arr.ndim != 2:
        raise DimensionError(f"{name} must be a 2-D matrix, got an array with {arr.ndim} "
                             "dimension(s)", argument=name)
    exp_r = "?" if rows is None else str(rows)
    exp_c = "?" if cols is None else str(cols)
    if (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        raise DimensionError(f"{name} has shape {arr.shape[0]} x {arr.shape[1]}, expected "
                             f"{exp_r} x {exp_c}", argument=name)
    if arr.size == 0:
        raise DimensionError(f"{name} is empty (shape {arr.shape[0]} x {arr.shape[1]})",
                             argument=name)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} has non-finite entries", argument=name)
    return arr


def spd_problem(X: np.ndarray) -> str | None:
    """Why the square float array ``X`` is not symmetric positive definite, or ``None`` if it is.

    The reason reads after the argument's name: ``"must be symmetric, but [0][1] = 0.3662 and
    [1][0] = 0.3663"`` (the largest asymmetry, beyond :data:`SYMMETRY_RTOL`) or ``"must be positive
    definite, but its smallest eigenvalue is -1"`` (of the symmetric part).
    """
    if not np.all(np.isfinite(X)):
        return "must have finite entries"
    scale = max(1.0, float(np.abs(X).max()))
    i, j = np.unravel_index(np.argmax(np.abs(X - X.T)), X.shape)
    if abs(X[i, j] - X[j, i]) > SYMMETRY_RTOL * scale:
        return f"must be symmetric, but [{i}][{j}] = {X[i, j]:g} and [{j}][{i}] = {X[j, i]:g}"
    lam = float(np.linalg.eigvalsh(0.5 * X + 0.5 * X.T)[0])  # halves first: no overflow
    if lam <= 0:
        return f"must be positive definite, but its smallest eigenvalue is {lam:g}"
    return None


def spd(name: str, X: Any, n: int) -> np.ndarray:
    """``X`` as a symmetric positive-definite n x n float array (symmetrised: ``(X + X^T) / 2``).

    Raises as :func:`matrix` for the shape, and :class:`InputError` with the reason of
    :func:`spd_problem` (``"W1 must be positive definite, but its smallest eigenvalue is -1"``).
    """
    X = matrix(name, X, rows=n, cols=n)
    problem = spd_problem(X)
    if problem:
        raise InputError(f"{name} {problem}", argument=name)
    return 0.5 * (X + X.T)


def positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    """``value`` as a finite float ``> 0`` (``>= 0`` with ``allow_zero``), else :class:`InputError`."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a real number, got {value!r}", argument=name) from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise InputError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}",
                         argument=name)
    return v


def one_of(name: str, value: Any, allowed: tuple[str, ...]) -> str:
    """``value`` if it is one of ``allowed``, else :class:`InputError` (``"<name> must be 'a' or
    'b', got ..."``)."""
    if value not in allowed:
        choices = ", ".join(repr(a) for a in allowed[:-1]) + f" or {allowed[-1]!r}"
        raise InputError(f"{name} must be {choices}, got {value!r}", argument=name)
    return value
