"""numba compilation of :mod:`bipcons.dynamics` for the reference simulator.

The equations stay written once, in numpy, in ``dynamics``. Importing this module

* overloads the four small kernels (``apply``, ``regress``, ``outer``, ``neighbour_sum``) with
  explicit loops, unrolled for the 1- and 2-element dimensions of this field (a loop of unknown
  trip count 2 costs more than its arithmetic; a BLAS call per 2x2 product far more). They add in
  the same order as the general loop, so every path gives the same bits;
* registers every equation (public function) of ``dynamics`` with
  :func:`numba.extending.register_jitable`, so any jitted code can call them unchanged.

Only numba's public extension API is used (``overload``, ``register_jitable``).

Tests check that the jitted and the plain numpy forms agree (``tests/test_dynamics.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba.extending import overload, register_jitable

from . import dynamics

__all__ = ["EQUATIONS"]

_KERNELS = ("apply", "regress", "outer", "neighbour_sum")
# Kernels and equations are only ever called from jitted code: inline them there (LLVM level) and
# skip the Python / C entry points numba would otherwise generate for each. Any: numba's type
# stubs (its TypedDict of jit options) lack the two wrapper flags that its jit accepts.
_OPTIONS: Any = {"forceinline": True, "no_cpython_wrapper": True, "no_cfunc_wrapper": True}


@overload(dynamics.apply, jit_options=_OPTIONS)
def _apply(M, X):
    def impl(M, X):
        N, n = X.shape
        r = M.shape[0]
        out = np.empty((N, r))
        if n == 2 and r == 2:
            m00, m01, m10, m11 = M[0, 0], M[0, 1], M[1, 0], M[1, 1]
            for i in range(N):
                x0, x1 = X[i, 0], X[i, 1]
                out[i, 0] = 0.0 + m00 * x0 + m01 * x1
                out[i, 1] = 0.0 + m10 * x0 + m11 * x1
        elif n == 2 and r == 1:
            m00, m01 = M[0, 0], M[0, 1]
            for i in range(N):
                out[i, 0] = 0.0 + m00 * X[i, 0] + m01 * X[i, 1]
        elif n == 1 and r == 2:
            m00, m10 = M[0, 0], M[1, 0]
            for i in range(N):
                x0 = X[i, 0]
                out[i, 0] = 0.0 + m00 * x0
                out[i, 1] = 0.0 + m10 * x0
        elif n == 1 and r == 1:
            m00 = M[0, 0]
            for i in range(N):
                out[i, 0] = 0.0 + m00 * X[i, 0]
        else:
            for i in range(N):
                for a in range(r):
                    s = 0.0
                    for b in range(n):
                        s += M[a, b] * X[i, b]
                    out[i, a] = s
        return out
    return impl


@overload(dynamics.regress, jit_options=_OPTIONS)
def _regress(th, phi0):
    def impl(th, phi0):
        N, r, m = th.shape
        out = np.empty((N, m))
        if r == 2 and m == 1:
            p0, p1 = phi0[0], phi0[1]
            for i in range(N):
                out[i, 0] = 0.0 + th[i, 0, 0] * p0 + th[i, 1, 0] * p1
        else:
            for i in range(N):
                for j in range(m):
                    s = 0.0
                    for k in range(r):
                        s += th[i, k, j] * phi0[k]
                    out[i, j] = s
        return out
    return impl


@overload(dynamics.outer, jit_options=_OPTIONS)
def _outer(phi0, S):
    def impl(phi0, S):
        N, m = S.shape
        r = phi0.shape[0]
        out = np.empty((N, r, m))
        if r == 2 and m == 1:
            p0, p1 = phi0[0], phi0[1]
            for i in range(N):
                s = S[i, 0]
                out[i, 0, 0] = p0 * s
                out[i, 1, 0] = p1 * s
        else:
            for i in range(N):
                for k in range(r):
                    for j in range(m):
                        out[i, k, j] = phi0[k] * S[i, j]
        return out
    return impl


@overload(dynamics.neighbour_sum, jit_options=_OPTIONS)
def _neighbour_sum(ptr, idx, w, src):
    def impl(ptr, idx, w, src):
        N = ptr.shape[0] - 1
        n = src.shape[1]
        out = np.empty((N, n))
        if n == 2:
            for i in range(N):
                s0 = 0.0
                s1 = 0.0
                for e in range(ptr[i], ptr[i + 1]):
                    j, we = idx[e], w[e]
                    s0 += we * src[j, 0]
                    s1 += we * src[j, 1]
                out[i, 0] = s0
                out[i, 1] = s1
        else:
            for i in range(N):
                for k in range(n):
                    s = 0.0
                    for e in range(ptr[i], ptr[i + 1]):
                        s += w[e] * src[idx[e], k]
                    out[i, k] = s
        return out
    return impl


#: the equations: every public function of ``dynamics`` but the kernels and the constructors
EQUATIONS = tuple(name for name in dynamics.__all__ if name not in _KERNELS
                  and name not in ("Params", "make_params", "fault_gain")
                  and callable(getattr(dynamics, name)))

# Each equation is compiled (and optimised) as a function of its own, then inlined by LLVM into
# its caller: optimised in isolation, numba's broadcasting loops keep their fast versions (one big
# numba-level inlined function came out 40% slower for N = 256), and inlined, the calls and the
# reference counting across them disappear (25% faster for the paper's N = 4 than plain calls).
for _name in EQUATIONS:
    register_jitable(**_OPTIONS)(getattr(dynamics, _name))
