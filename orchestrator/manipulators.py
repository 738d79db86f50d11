"""Manipulators: scenario events applied before each step (libcosim's manipulators).

A manipulator owns named *signals* on the output bus (e.g. ``fault:plant2.f[1]``) that
connections route to slave inputs, and writes them in :meth:`apply` before the step from
``t_k`` to ``t_{k+1}``; the slave holds the value over the step (zero-order hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ProfileSignals", "LinkEffects", "LinkEntry"]


class ProfileSignals:
    """Signals ``name -> profile(t)`` (bipcons profiles), evaluated a block of steps at a time.

    Values are computed vectorised for ``block`` communication points at once, at the times of
    the execution's plan; :meth:`apply` then copies one row.
    """

    def __init__(self, signals: dict, *, block: int = 4096):
        self.signals = tuple(signals)
        self._profiles = tuple(signals.values())
        self._block = int(block)

    def setup(self, ex, view: np.ndarray):
        self._view = view
        self._times = ex.plan.times          # the grid's times (t_end exactly at the end)
        self._k0: int | None = None             # the first step of the block in the table
        self._table: np.ndarray | None = None   # the values over that block of steps

    def values(self, t) -> np.ndarray:
        """Signal values at times ``t`` (array): shape ``t.shape + (n_signals,)``."""
        t = np.asarray(t, dtype=float)
        if not self._profiles:
            return np.zeros(t.shape + (0,))
        return np.stack([np.broadcast_to(np.asarray(p(t), dtype=float), t.shape)
                         for p in self._profiles], axis=-1)

    def apply(self, k: int, t: float):
        j = k - self._k0 if self._k0 is not None else -1
        table = self._table
        if table is None or not 0 <= j < self._block:
            self._k0, j = k, 0
            table = self._table = self.values(self._times(k + np.arange(self._block)))
        self._view[:] = table[j]


# --------------------------------------------------------------------------- link effects
@dataclass(frozen=True)
class LinkEntry:
    """One driven input under the effects of its link.

    ``delay`` (whole base steps, a FIFO per connection) and ``loss`` (Bernoulli probability
    per base step; a lost sample leaves the receiver with its last value) act on the value
    sent; ``events`` ``((t, gain, own_gain), ...)`` switch, from the first communication point
    ``t_k >= t``, the value delivered to ``gain * sent + own_gain * own``, where ``own`` is a bus
    entry of the receiver (its own estimate): that is how a change of the edge weight a_ij is
    applied exactly in the connection (see :func:`~.network.link_entries`).
    """

    target: str
    link: str
    delay: int = 0
    loss: float = 0.0
    own: str | None = None
    events: tuple = ()


class LinkEffects:
    """Delays, packet loss and weight events on the input bus (called by the algorithms).

    The algorithm gathers input-bus entries from the output bus and calls :meth:`deliver`
    once per base step ``k`` for each entry, as soon as its source value for step ``k`` is
    final. Rules (stated in the run's meta.json):

    * delay ``d``: the value delivered at step ``k`` is the one gathered at ``k - d``; before
      that, the value of the initial exchange (t0);
    * loss: one draw per link and base step from ``numpy.random.default_rng`` seeded with
      ``SeedSequence(seed, spawn_key=(link number,))`` (links numbered in sorted name order), so
      a run is reproducible from ``seed`` and independent of the other links' settings;
    * events at ``t``: from the step :meth:`bipcons.plan.Plan.step_at` gives (the first
      communication point ``>= t``).

    The buses may carry a trailing dimension (:attr:`Execution.shape`): every rule acts on whole
    entries, and :meth:`held` names the samples the FIFOs hold (the linear analysis reads and
    seeds them).
    """

    BLOCK = 4096

    def __init__(self, entries, *, seed: int = 0):
        self.entries = [e for e in entries
                        if e.delay or e.loss or e.events]
        self.seed = int(seed)
        self.links = sorted({e.link for e in entries})

    def __bool__(self):
        return bool(self.entries)

    def setup(self, ex):
        """Resolve names on the execution's buses; called after the initial exchange."""
        pos = {}
        for s in ex.slaves:
            sl = ex.in_slices[s.name]
            for j, v in enumerate(s.inputs):
                pos[f"{s.name}.{v}"] = sl.start + j
        E = self.entries
        for e in E:
            if e.target not in pos:
                raise ValueError(f"link {e.link}: {e.target} is not a driven input")
        self._bus, self._inbus = ex.bus, ex.inbus
        self._entry_at = np.full(len(ex.inbus), -1, dtype=np.intp)
        for n, e in enumerate(E):
            self._entry_at[pos[e.target]] = n
        self._pos = np.array([pos[e.target] for e in E], dtype=np.intp)
        self._delay = np.array([e.delay for e in E], dtype=np.intp)
        dmax = int(self._delay.max()) if E else 0
        self._buf = np.repeat(ex.inbus[self._pos][:, None], max(dmax, 1), axis=1)
        self._last = ex.inbus[self._pos].copy()
        link_no = {name: i for i, name in enumerate(self.links)}
        self._link = np.array([link_no[e.link] for e in E], dtype=np.intp)
        self._p = np.zeros(len(self.links))
        for e in E:
            self._p[link_no[e.link]] = e.loss
        self._rng = [np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(i,)))
                     for i in range(len(self.links))]
        self._lost = np.zeros((len(self.links), 0), dtype=bool)
        self._lost_k0 = 0
        self._gain = np.ones(len(E))
        self._own_gain = np.zeros(len(E))
        self._column = (-1,) + (1,) * (ex.inbus.ndim - 1)   # gains broadcast over an entry's row
        self._own = np.array([ex.index[e.own] if e.own else 0 for e in E], dtype=np.intp)
        evs = []
        for n, e in enumerate(E):
            for t, g, b in e.events:
                evs.append((ex.plan.step_at(t), n, float(g), float(b)))
        self._events = sorted(evs)
        self._next = 0
        self._cache = {}
        self.n_lost = 0

    @property
    def buffer(self) -> np.ndarray:
        """The FIFOs: ``(entry, slot)`` (plus the bus entries' trailing dimension); see :meth:`held`."""
        return self._buf

    def held(self, k: int) -> list[tuple[str, int, int]]:
        """The samples the FIFOs hold before base step ``k``, as ``(name, entry, slot)`` into
        :attr:`buffer`: for a connection with delay ``d``, ``"fifo:<target>[a]"`` is the sample
        delivered at step ``k + a`` (gathered at ``k + a - d``), ``a = 0 .. d - 1``."""
        return [(f"fifo:{e.target}[{a}]", n, (k + a) % e.delay)
                for n, e in enumerate(self.entries) for a in range(e.delay)]

    def _subset(self, idx):
        key = id(idx)
        got = self._cache.get(key)
        if got is None or got[0] is not idx:
            n = self._entry_at[idx]
            got = (idx, n[n >= 0])
            self._cache[key] = got
        return got[1]

    def lost(self, k: int) -> np.ndarray:
        """Per link: is the sample of base step ``k`` lost (draws made in order, in blocks)."""
        while k >= self._lost_k0 + self._lost.shape[1]:
            self._lost_k0 += self._lost.shape[1]
            self._lost = np.array([rng.random(self.BLOCK) < p for rng, p in
                                   zip(self._rng, self._p)]).reshape(len(self.links), self.BLOCK)
        return self._lost[:, k - self._lost_k0]

    def deliver(self, k: int, idx) -> None:
        n = self._subset(idx)
        if not len(n):
            return
        while self._next < len(self._events) and self._events[self._next][0] <= k:
            _, e, g, b = self._events[self._next]
            self._gain[e], self._own_gain[e] = g, b
            self._next += 1
        pos = self._pos[n]
        val = self._inbus[pos]
        d = self._delay[n]
        dl = d > 0
        if dl.any():
            nd, slot = n[dl], k % d[dl]
            old = self._buf[nd, slot]
            self._buf[nd, slot] = val[dl]
            val[dl] = old
        p = self._p[self._link[n]]
        if p.any():
            lost = self.lost(k)[self._link[n]] & (p > 0)
            if lost.any():
                val[lost] = self._last[n[lost]]
                self.n_lost += int(lost.sum())
        self._last[n] = val
        g, b = self._gain[n], self._own_gain[n]
        if (b != 0).any() or (g != 1).any():
            col = self._column
            val = g.reshape(col) * val + b.reshape(col) * self._bus[self._own[n]]
        self._inbus[pos] = val
