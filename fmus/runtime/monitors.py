"""Slaves that compute what a recording needs from other slaves' outputs (no dynamics).

:class:`Consensus` gives the consensus errors ``delta_i = x_i - d_i x_0`` (SPEC 5,
:func:`dynamics.consensus_error`) as outputs, for hosts that record only FMU outputs: the
network exported as one FMU (:func:`bipcons.export.export_fmu`) exposes them.
"""

from __future__ import annotations

import numpy as np

from ._deps import dynamics as dy
from .base import ArraySlave

__all__ = ["Consensus"]


class Consensus(ArraySlave):
    """``delta_i = x_i - d_i x_0`` for the ``N`` followers, from the inputs it holds.

    ``delta`` depends directly on the inputs ``x`` (the plants' states, follower-major) and
    ``x0`` (the leader's): it is computed when it is read after they were set, so a master that
    sets the states of ``t_k`` and then reads gets ``delta(t_k)``.
    """
    __slots__ = ("_i", "_o", "_d")

    description = "bipcons consensus error: delta_i = x_i - d_i x_0 (SPEC 5)"

    @classmethod
    def feedthrough(cls, config):
        return {"delta": ("x", "x0")}

    def declare(self):
        N, n = self.CONFIG["N"], self.CONFIG["n"]
        self.parameter("d", (N,), 1.0, "partition gauge d_i (+1 or -1)")
        self._i = self.input("x", (N, n), "plant states x_i")
        self.input("x0", (n,), "leader state x_0")
        self._o = self.output("delta", (N, n), "consensus error delta_i = x_i - d_i x_0")

    def compile(self):
        self._d = self.value("d").reshape(self.CONFIG["N"])

    def refresh_feedthrough(self):
        N, n = self.CONFIG["N"], self.CONFIG["n"]
        v, i = self._v, self._i
        x = np.array(v[i:i + N * n]).reshape(N, n)
        x0 = np.array(v[i + N * n:i + N * n + n])
        self._v[self._o:self._o + N * n] = dy.consensus_error(x, self._d, x0).ravel().tolist()

    def initial_outputs(self, t0):
        self.refresh_feedthrough()

    def refresh_inputs(self):
        pass                      # the inputs are read from the value store when computed

    def step(self, t, h):
        self._dirty = True        # delta follows the inputs: recomputed at the next read
