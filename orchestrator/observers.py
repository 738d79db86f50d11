"""Observers: look at the output bus after initialisation (k = 0) and every ``every`` steps.

* :class:`Recorder` keeps selected bus entries at the output interval (preallocated).
* :class:`DivergenceMonitor` stops the run when an output is non-finite or beyond a bound,
  naming the time, the slave and the variable:
  ``t = 3.210 s: plant2.x[1] = 1.2e+07 exceeds the divergence bound 1e+06``.
"""

from __future__ import annotations

import numpy as np

from ..errors import DivergenceError

__all__ = ["Recorder", "DivergenceMonitor"]


class Recorder:
    """Record ``columns`` (bus names) every ``every`` steps into a (capacity, n) array."""

    def __init__(self, columns, *, every: int, capacity: int):
        self.columns = list(columns)
        self.every = int(every)
        self.capacity = int(capacity)
        self.n = 0

    def setup(self, view):
        """``view``: the execution's read-only :class:`~.execution.Observable`."""
        self._bus = view.bus
        self._idx = np.array([view.index[c] for c in self.columns], dtype=np.intp)
        self.t = np.empty(self.capacity)
        self.data = np.empty((self.capacity, len(self.columns)))
        self.n = 0

    def observe(self, k: int, t: float):
        if self.n < self.capacity:
            np.take(self._bus, self._idx, out=self.data[self.n])
            self.t[self.n] = t
            self.n += 1

    def column(self, name: str) -> np.ndarray:
        return self.data[:self.n, self.columns.index(name)]


class DivergenceMonitor:
    """Check every step that all bus entries are finite and ``|v| <= bound``.

    The per-step check is one dot product (``bus . bus <= bound^2``, which NaN fails); only when
    it trips are the entries inspected one by one, so a large but legal norm costs nothing more.
    """

    every = 1

    def __init__(self, bound: float):
        if not bound > 0:
            raise ValueError(f"divergence bound must be > 0, got {bound:g}")
        self.bound = float(bound)

    def setup(self, view):
        self._bus = view.bus
        self._names = view.names
        self._b2 = self.bound * self.bound
        self._dot = np.dot

    def observe(self, k: int, t: float):
        bus = self._bus
        if not self._dot(bus, bus) <= self._b2:
            self._inspect(t)

    def _inspect(self, t: float):
        bus = self._bus
        bad = np.flatnonzero(~np.isfinite(bus))
        if len(bad):
            i = int(bad[0])
            raise self._error(t, i, f"{self._names[i]} = {bus[i]:g} is not finite")
        bad = np.flatnonzero(np.abs(bus) > self.bound)
        if len(bad):
            i = int(bad[np.argmax(np.abs(bus[bad]))])
            raise self._error(t, i, f"{self._names[i]} = {bus[i]:.3g} exceeds the divergence "
                                    f"bound {self.bound:g}")

    def _error(self, t, i, text):
        name = self._names[i]
        return DivergenceError(f"t = {t:.3f} s: {text} (diverged)", time=t,
                               instance=name.split(".", 1)[0], variable=name)
