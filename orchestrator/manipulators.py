"""Manipulators: scenario events applied before each step (libcosim's manipulators).

A manipulator owns named *signals* on the output bus (e.g. ``fault:plant2.f[1]``) that
connections route to slave inputs, and writes them in :meth:`apply` before the step from
``t_k`` to ``t_{k+1}``; the slave holds the value over the step (zero-order hold).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ProfileSignals"]


class ProfileSignals:
    """Signals ``name -> profile(t)`` (bipcons profiles), evaluated a block of steps at a time.

    Values are computed vectorised for ``block`` communication points at once, on the same
    grid ``t0 + k h`` as the execution; :meth:`apply` then copies one row.
    """

    def __init__(self, signals: dict, *, block: int = 4096):
        self.signals = tuple(signals)
        self._profiles = tuple(signals.values())
        self._block = int(block)

    def setup(self, ex, view: np.ndarray):
        self._view = view
        self._t0, self._h = ex.t0, ex.h
        self._k0 = None
        self._table = None

    def values(self, t) -> np.ndarray:
        """Signal values at times ``t`` (array): shape ``t.shape + (n_signals,)``."""
        t = np.asarray(t, dtype=float)
        if not self._profiles:
            return np.zeros(t.shape + (0,))
        return np.stack([np.broadcast_to(np.asarray(p(t), dtype=float), t.shape)
                         for p in self._profiles], axis=-1)

    def apply(self, k: int, t: float):
        j = k - self._k0 if self._k0 is not None else -1
        if not 0 <= j < self._block:
            self._k0, j = k, 0
            self._table = self.values(self._t0 + (k + np.arange(self._block)) * self._h)
        self._view[:] = self._table[j]
