"""numba compilation of :mod:`bipcons.dynamics` for the reference simulator.

The equations stay written once, in numpy, in ``dynamics``. Importing this module

* registers every public function of ``dynamics`` with :func:`numba.extending.register_jitable`,
  so jitted code can call them unchanged, and
* overloads the four small kernels (``apply``, ``regress``, ``outer``, ``neighbour_sum``) with
  explicit loops: for the 2x2 matrices of this field, a BLAS call per product costs more than the
  arithmetic, and these loops are what make the reference fast.

Tests check that the jitted and the plain numpy forms agree (``tests/test_dynamics.py``).
"""

from __future__ import annotations

import numpy as np
from numba.extending import overload, register_jitable

from . import dynamics

_KERNELS = ("apply", "regress", "outer", "neighbour_sum")


@overload(dynamics.apply)
def _apply(M, X):
    def impl(M, X):
        N, n = X.shape
        r = M.shape[0]
        out = np.empty((N, r))
        for i in range(N):
            for a in range(r):
                s = 0.0
                for b in range(n):
                    s += M[a, b] * X[i, b]
                out[i, a] = s
        return out
    return impl


@overload(dynamics.regress)
def _regress(th, phi0):
    def impl(th, phi0):
        N, r, m = th.shape
        out = np.zeros((N, m))
        for i in range(N):
            for k in range(r):
                for j in range(m):
                    out[i, j] += th[i, k, j] * phi0[k]
        return out
    return impl


@overload(dynamics.outer)
def _outer(phi0, S):
    def impl(phi0, S):
        N, m = S.shape
        r = phi0.shape[0]
        out = np.empty((N, r, m))
        for i in range(N):
            for k in range(r):
                for j in range(m):
                    out[i, k, j] = phi0[k] * S[i, j]
        return out
    return impl


@overload(dynamics.neighbour_sum)
def _neighbour_sum(ptr, idx, w, src):
    def impl(ptr, idx, w, src):
        N = ptr.shape[0] - 1
        n = src.shape[1]
        out = np.zeros((N, n))
        for i in range(N):
            for e in range(ptr[i], ptr[i + 1]):
                j = idx[e]
                for k in range(n):
                    out[i, k] += w[e] * src[j, k]
        return out
    return impl


for _name in dynamics.__all__:
    _obj = getattr(dynamics, _name)
    if _name not in _KERNELS and _name not in ("Params", "make_params", "fault_gain") \
            and callable(_obj):
        register_jitable(_obj)

