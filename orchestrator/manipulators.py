"""Manipulators: scenario events applied before each step (libcosim's manipulators).

A manipulator owns named *signals* on the output bus (e.g. ``fault:plant2.f[1]``) that
connections route to slave inputs, and writes them in :meth:`apply` before the step from
``t_k`` to ``t_{k+1}``; the slave holds the value over the step (zero-order hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..linkmodels import DelayPMF, GilbertElliott, Quantizer, Schedule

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

    The models of :mod:`bipcons.linkmodels` (``delay_pmf`` instead of ``delay``, ``burst``
    instead of ``loss``, ``schedule``, ``quantizer``) are applied through the link's modes
    (:meth:`LinkEffects.modes`); every entry of one link has the same models.
    """

    target: str
    link: str
    delay: int = 0
    loss: float = 0.0
    own: str | None = None
    events: tuple = ()
    delay_pmf: DelayPMF | None = None
    burst: GilbertElliott | None = None
    schedule: Schedule | None = None
    quantizer: Quantizer | None = None

    @property
    def general(self) -> bool:
        """Whether a model beyond a fixed delay and i.i.d. loss acts (the modes' path)."""
        return (self.delay_pmf is not None or self.burst is not None or self.schedule is not None
                or self.quantizer is not None)

    @property
    def depth(self) -> int:
        """``D``: the FIFO depth, the largest mode the link can take."""
        return self.delay_pmf.max if self.delay_pmf is not None else int(self.delay)

    @property
    def can_hold(self) -> bool:
        """Whether the link's mode can be -1 (hold the last value delivered)."""
        return bool(self.loss) or self.burst is not None or self.schedule is not None \
            or self.delay_pmf is not None

    @property
    def active(self) -> bool:
        return bool(self.delay or self.loss or self.events or self.general)


class LinkEffects:
    """Delays, packet loss, link models and weight events on the input bus (called by the
    algorithms).

    The algorithm gathers input-bus entries from the output bus and calls :meth:`deliver`
    once per base step ``k`` for each entry, as soon as its source value for step ``k`` is
    final. Every link has a *mode* per base step (:meth:`modes`): ``a >= 0`` delivers the
    sample gathered at step ``k - a`` (before step 0: the value of the initial exchange, t0),
    ``-1`` holds the value last delivered. Rules (stated in the run's meta.json):

    * fixed delay ``d``: mode ``d``; i.i.d. loss ``p``: mode -1 with probability ``p``, one draw
      per link and base step from ``numpy.random.default_rng`` seeded with
      ``SeedSequence(seed, spawn_key=(link number,))`` (links numbered in sorted name order), so
      a run is reproducible from ``seed`` and independent of the other links' settings;
    * Gilbert-Elliott loss: the loss draw of step ``k`` is that same stream's ``k``-th uniform,
      compared with the loss probability of the chain's state at ``k``; the chain moves on the
      uniforms of ``SeedSequence(seed, spawn_key=(link number, 2))`` (its first one draws the
      start state, see :class:`~bipcons.linkmodels.GilbertElliott`);
    * schedule: the link is closed at the steps its :class:`~bipcons.linkmodels.Schedule`
      excludes; a step is *closed* when the loss model drops it or the schedule excludes it;
    * fixed delay ``d`` with loss or a schedule: mode ``d`` at open steps, -1 at closed ones;
    * delay pmf: sample ``j`` gets its delay ``d_j`` from the uniforms of
      ``SeedSequence(seed, spawn_key=(link number, 1))`` and arrives at ``j + d_j`` unless the
      loss model drops it (the loss draw of step ``j``, the step it is sent: then it never
      arrives) or the schedule closes step ``j + d_j``. The receiver uses the freshest sample that has
      arrived (an older one arriving after a fresher one is discarded): at step ``k`` a newer
      sample ``j`` than the one held arriving gives mode ``k - j``; otherwise mode -1 on a link
      with loss or a schedule, ``k - j*`` (``j*`` the freshest arrived, the one held) on one
      without; before the first arrival -1 (the t0 value);
    * quantizer: applied to the value sent (before the FIFO and the hold);
    * events at ``t``: from the step :meth:`bipcons.plan.Plan.step_at` gives (the first
      communication point ``>= t``), applied to the value delivered.

    A fixed delay with i.i.d. loss (and no other model) takes the original fast path (the same
    arithmetic as before the modes existed); :meth:`force_modes` overrides the drawn modes (the
    linear analysis builds the step map of each mode with it). The buses may carry a trailing
    dimension (:attr:`Execution.shape`): every rule acts on whole entries, and :meth:`held`
    names every memory cell the link effects hold (the linear analysis reads and seeds them).
    """

    BLOCK = 4096

    def __init__(self, entries, *, seed: int = 0):
        self.entries = [e for e in entries if e.active]
        self.seed = int(seed)
        self.links = sorted({e.link for e in entries})
        self._forced = None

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
        self._depth = np.array([e.depth for e in E], dtype=np.intp)
        dmax = int(self._depth.max()) if E else 0
        # slots 0 .. dmax - 1: the FIFO (slot j % D holds the sample gathered at step j), the
        # last column: the value last delivered (the hold)
        self._buf = np.repeat(ex.inbus[self._pos][:, None], max(dmax, 1) + 1, axis=1)
        self._hold_slot = max(dmax, 1)
        self._last = self._buf[:, self._hold_slot]
        link_no = {name: i for i, name in enumerate(self.links)}
        self._link = np.array([link_no[e.link] for e in E], dtype=np.intp)
        L = len(self.links)
        self._p = np.zeros(L)
        self._model: list = [None] * L     # per link: its first entry (the models of the link)
        for e in E:
            self._p[link_no[e.link]] = e.loss
            if self._model[link_no[e.link]] is None:
                self._model[link_no[e.link]] = e
        self._link_depth = np.zeros(L, dtype=np.intp)
        self._link_hold = np.zeros(L, dtype=bool)
        for i, e in enumerate(self._model):
            if e is not None:
                self._link_depth[i], self._link_hold[i] = e.depth, e.can_hold
        self._rng = [np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(i,)))
                     for i in range(L)]
        self._rng_delay = {i: np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(i, 1)))
                           for i, e in enumerate(self._model) if e is not None and e.delay_pmf is not None}
        self._rng_burst = {i: np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(i, 2)))
                           for i, e in enumerate(self._model) if e is not None and e.burst is not None}
        self._bad = {i: self._model[i].burst.start(r) for i, r in self._rng_burst.items()}
        self._pending = {i: np.full(self._model[i].delay_pmf.max, -1, dtype=np.intp)
                         for i in self._rng_delay}
        self._fresh = {i: -1 for i in self._rng_delay}     # the freshest sample arrived
        self._blocks: dict = {}            # block number -> (lost, modes), the last two drawn
        self._drawn = -1                   # the last block drawn
        self._general = np.array([e.general for e in E], dtype=bool)
        self._any_general = bool(self._general.any())
        self._quant = [(np.flatnonzero([e.quantizer == q for e in E]), q)
                       for q in {e.quantizer for e in E if e.quantizer is not None}]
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
        """The FIFOs and the held values: ``(entry, slot)`` (plus the bus entries' trailing
        dimension); see :meth:`held`."""
        return self._buf

    def held(self, k: int) -> list[tuple[str, int, int]]:
        """The memory cells of the link effects before base step ``k``, as ``(name, entry,
        slot)`` into :attr:`buffer`: for a connection of FIFO depth ``D`` (its fixed delay, or
        its delay pmf's largest delay), ``"fifo:<target>[a]"`` is the sample gathered at step
        ``k + a - D`` (for a fixed delay ``d``: the one delivered at step ``k + a``),
        ``a = 0 .. D - 1``; then, for a link that can hold (loss, a schedule, a delay pmf),
        ``"last:<target>"``, the value last delivered."""
        out = []
        for n, e in enumerate(self.entries):
            D = e.depth
            out += [(f"fifo:{e.target}[{a}]", n, (k + a) % D) for a in range(D)]
            if e.can_hold:
                out.append((f"last:{e.target}", n, self._hold_slot))
        return out

    def _subset(self, idx):
        key = id(idx)
        got = self._cache.get(key)
        if got is None or got[0] is not idx:
            n = self._entry_at[idx]
            got = (idx, n[n >= 0])
            self._cache[key] = got
        return got[1]

    # ------------------------------------------------------------------ the draws
    def _block(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lost, modes)`` of block ``b`` (base steps ``b * BLOCK ...``), per link; blocks are
        drawn in order (each link's streams consumed block after block) and the last two kept."""
        if b < self._drawn - 1:
            raise ValueError(f"link modes of step {b * self.BLOCK} asked after those of step "
                             f"{self._drawn * self.BLOCK}: they are drawn in order")
        while self._drawn < b:
            self._drawn += 1
            self._blocks[self._drawn] = self._draw(self._drawn * self.BLOCK)
            self._blocks.pop(self._drawn - 2, None)
        return self._blocks[b]

    def _draw(self, k0: int) -> tuple[np.ndarray, np.ndarray]:
        B, L = self.BLOCK, len(self.links)
        lost = np.zeros((L, B), dtype=bool)
        modes = np.zeros((L, B), dtype=np.intp)
        kk = k0 + np.arange(B)
        for i, (rng, p) in enumerate(zip(self._rng, self._p)):
            u = rng.random(B)
            lost[i] = u < p
            e = self._model[i]
            if e is None:
                continue
            if e.burst is not None:
                bad = e.burst.states(self._rng_burst[i].random(B), self._bad[i])
                self._bad[i] = bool(bad[-1])
                lost[i] = e.burst.lost(u, bad)
            closed = lost[i] if e.schedule is None else lost[i] | ~e.schedule.open(kk)
            if e.delay_pmf is None:
                modes[i] = np.where(closed, -1, e.delay)
                continue
            D = e.delay_pmf.max
            j = kk
            arrive = np.full(B + D, -1, dtype=np.intp)
            arrive[:D] = self._pending[i]
            # the loss draw of step j drops the sample sent at j (it never arrives); a schedule
            # closes arrival steps (a sample arriving at a closed step is dropped)
            np.maximum.at(arrive, j + e.delay_pmf.draw(self._rng_delay[i], B) - k0, np.where(lost[i], -1, j))
            self._pending[i] = arrive[B:].copy()
            got = arrive[:B] if e.schedule is None else np.where(e.schedule.open(kk), arrive[:B], -1)
            after = np.maximum.accumulate(np.maximum(got, self._fresh[i]))
            before = np.concatenate(([self._fresh[i]], after[:-1]))
            self._fresh[i] = int(after[-1])
            gated = e.schedule is not None or e.burst is not None or bool(e.loss)
            stale = -1 if gated else np.where(after >= 0, kk - after, -1)
            modes[i] = np.where(got > before, kk - got, stale)
        return lost, modes

    def lost(self, k: int) -> np.ndarray:
        """Per link: is the delivery of base step ``k`` dropped by the link's loss model."""
        b, j = divmod(k, self.BLOCK)
        return self._block(b)[0][:, j]

    def modes(self, k: int) -> np.ndarray:
        """Per link (in :attr:`links` order) the mode at base step ``k`` as drawn by the link
        models from the seed (see the class docstring); 0 for a link without effects."""
        b, j = divmod(k, self.BLOCK)
        return self._block(b)[1][:, j]

    def force_modes(self, fn) -> None:
        """Deliver the modes ``fn(k)`` (an int array per link, in :attr:`links` order) instead
        of the drawn ones; ``None`` goes back to the drawn ones. A mode must be in
        ``-1 .. D`` of its link (``-1`` only on a link that can hold); the links without any
        effect are not on the input bus' path and take none."""
        self._forced = fn

    def _forced_modes(self, k: int) -> np.ndarray:
        assert self._forced is not None
        m = np.asarray(self._forced(k))
        if m.shape != (len(self.links),) or not np.issubdtype(m.dtype, np.integer):
            raise ValueError(f"forced modes at step {k}: expected {len(self.links)} integers "
                             f"(one per link), got {m!r}")
        bad = (m < -1) | (m > self._link_depth) | ((m == -1) & ~self._link_hold)
        bad &= np.array([e is not None for e in self._model], dtype=bool)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"forced mode {int(m[i])} at step {k} on link {self.links[i]}: "
                             f"expected -1 .. {int(self._link_depth[i])}"
                             + ("" if self._link_hold[i] else " without -1 (it cannot hold)"))
        return m

    # ------------------------------------------------------------------ delivery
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
        if self._forced is not None:
            val = self._by_modes(k, n, val, self._forced_modes(k))
        elif not self._any_general:
            val = self._fast(k, n, val)
        else:
            gen, n_gen, fast, n_fast = self._split_of(n)
            if not len(n_fast):
                val = self._by_modes(k, n, val, self.modes(k))
            else:
                val[fast] = self._fast(k, n_fast, val[fast])
                if len(n_gen):
                    val[gen] = self._by_modes(k, n_gen, val[gen], self.modes(k))
        g, b = self._gain[n], self._own_gain[n]
        if (b != 0).any() or (g != 1).any():
            col = self._column
            val = g.reshape(col) * val + b.reshape(col) * self._bus[self._own[n]]
        self._inbus[pos] = val

    def _fast(self, k: int, n: np.ndarray, val: np.ndarray) -> np.ndarray:
        """A fixed delay and i.i.d. loss: the original arithmetic (a FIFO slot ``k % d``, the
        last value on a lost draw)."""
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
        return val

    def _by_modes(self, k: int, n: np.ndarray, val: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """Every model through the modes: quantize the sample sent, deliver the sample of mode
        ``a`` (or hold), put the sample sent into the FIFO."""
        link, D, nf, Df, quant = self._plan_of(n)
        for sel, q in quant:
            val[sel] = q(val[sel])
        a = modes[link]
        out = val.copy()
        old = a > 0
        if old.any():
            out[old] = self._buf[n[old], (k - a[old]) % D[old]]
        hold = a < 0
        if hold.any():
            out[hold] = self._last[n[hold]]
        if len(nf):
            self._buf[nf, k % Df] = val[D > 0]
        if self._forced is None:
            self.n_lost += int(self.lost(k)[link].sum())
        self._last[n] = out
        return out

    def _split_of(self, n: np.ndarray) -> tuple:
        """The entries of a subset on the modes' path and on the fast path (cached per subset,
        so that the arrays passed on are the same objects every step)."""
        key = ("split", id(n))
        got = self._cache.get(key)
        if got is None or got[0] is not n:
            gen = self._general[n]
            got = (n, (gen, n[gen], ~gen, n[~gen]))
            self._cache[key] = got
        return got[1]

    def _plan_of(self, n: np.ndarray) -> tuple:
        """Per subset of entries (cached: the algorithms pass the same subsets every step): their
        links, FIFO depths, the entries with a FIFO and theirs, each quantizer's selection."""
        key = ("modes", id(n))
        got = self._cache.get(key)
        if got is None or got[0] is not n:
            D = self._depth[n]
            quant = [(sel, q) for idx, q in self._quant for sel in [np.isin(n, idx)] if sel.any()]
            got = (n, (self._link[n], D, n[D > 0], D[D > 0], quant))
            self._cache[key] = got
        return got[1]
