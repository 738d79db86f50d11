"""Fixed-step master algorithms: Jacobi and Gauss-Seidel (libcosim's ``fixed_step_algorithm``).

Both advance every slave from ``t`` to ``t + h``; the difference is which outputs a slave's
inputs come from:

* :class:`Jacobi` (default): all inputs are set from the outputs at ``t`` (one routing for the
  whole system), then all slaves step, then all outputs are read. Along a chain a -> b -> c
  a change at a reaches c two steps later: one step of delay per connection.
* :class:`GaussSeidel`: slaves step one after the other in a fixed order; each slave's inputs
  are set just before its step from the freshest outputs (at ``t + h`` for slaves already
  stepped, at ``t`` for the others). The default order is the order the slaves were given; the
  bipcons network passes ``leader, follower1, plant1, follower2, plant2, ...``: follower i reads
  the freshest neighbour estimates and computes ``u_i`` (direct feedthrough) before plant i
  steps, so the plant receives exactly the ``u_i`` the follower's observer uses over the step.
  An order with a plant before its follower would feed the plant the previous step's ``u``
  while the observer uses the new one: allowed (it is a valid Gauss-Seidel order) but it breaks
  SPEC 3's "driven by exactly the input the plant receives".

Both step FMU slaves through one compiled call per step when they can (:mod:`.compiled`: the
same FMI calls in the same order, hence the same numbers; FMU slaves, no link effects, no
periods); ``compiled=False`` keeps the Python step below, which mock slaves, link effects and
multi-rate runs always use.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import numpy as np

from ..errors import SlaveFailure

__all__ = ["Jacobi", "GaussSeidel", "SlaveFailure", "make"]


#: with ``compiled=None``, a run of fewer FMU-steps (steps x slaves) than this keeps the Python
#: step unless numba is imported already: importing numba and loading the compiled step cost
#: ~0.5 s of CPU in a fresh process, what the compiled step saves in ~60000 FMU-steps
#: (docs/performance.md), e.g. a sweep point's child process running a short horizon
AUTO_MIN_FMU_STEPS = 60_000


def _worth_compiling(ex) -> bool:
    k_end = ex.plan.k_end
    return ("numba" in sys.modules or k_end is None
            or k_end * len(ex.slaves) >= AUTO_MIN_FMU_STEPS)


class _Base:
    """What both algorithms share: the feedthrough switch, multi-rate periods, link effects.

    ``feedthrough=True`` (default) honours declared direct feedthrough: a slave's feedthrough
    outputs are re-read after its inputs are set, before the slaves that read them get theirs.
    ``feedthrough=False`` is the plain ordering of libcosim's fixed-step algorithm: every output
    (feedthrough or not) is read right after the step, and those values are the inputs of the
    next step.

    Multi-rate (libcosim's decimation convention): a slave with period ``p`` (an integer number
    of base steps, :attr:`Execution.periods`) sets its inputs and steps at base steps with
    ``k % p == 0``, over ``p h`` (cut at the end of the horizon), and its outputs are read (and
    so seen by the others) at the end of its step, when ``(k + 1) % p == 0``. With a clock
    offset ``o`` (``0 < o < p``, :attr:`Execution.offsets`) it steps at ``k = 0`` over ``o``
    base steps, then at every ``k`` with ``(k - o) % p == 0`` over ``p``; its outputs are read
    at the end of each of its steps.

    Link effects (delay, loss, weight events; :class:`~.manipulators.LinkEffects`) act on the
    input bus: every entry is gathered and passed through them once per base step, as soon as
    its source value for that step is final.
    """

    # ``step(t, h, k)``: each algorithm's method, or the compiled step set on the instance
    step: Callable[[float, float, int], object]

    def __init__(self, *, feedthrough: bool = True, compiled: bool | None = None):
        self.feedthrough = bool(feedthrough)
        self.compiled = compiled

    def _select_step(self, ex, simple: bool):
        """Use the compiled step (:mod:`.compiled`: the same FMI calls in the same order, one
        compiled call) when the execution allows it (FMU slaves, no link effects, no periods):
        ``compiled=True`` requires it, ``None`` (default) uses it for runs of at least
        :data:`AUTO_MIN_FMU_STEPS` (or once numba is imported), ``False`` never. Sets
        :attr:`uses_compiled`."""
        self.__dict__.pop("step", None)
        self.uses_compiled = False
        if self.compiled is False or (self.compiled is None and not _worth_compiling(ex)):
            return
        from . import compiled as _compiled
        if simple and _compiled.supported(ex):
            self.step = _compiled.CompiledStep(self, ex)
            self.uses_compiled = True
        elif self.compiled:
            raise ValueError("the compiled step needs FMU slaves without link effects or periods")

    def _setup_common(self, ex):
        self._ex = ex
        self._bus, self._route, self._inbus = ex.bus, ex.route, ex.inbus
        self._links = getattr(ex, "links", None)
        periods = getattr(ex, "periods", None) or {}
        self._period = {s.name: int(periods.get(s.name, 1)) for s in ex.slaves}
        self._offset = dict(getattr(ex, "offsets", None) or {})
        self._multirate = any(p > 1 for p in self._period.values())

    def _span(self, s, k: int, t: float, h: float) -> tuple[bool, bool, float, float]:
        """(steps now, outputs read after this base step, t_a, step length) for slave ``s``."""
        p = self._period[s.name]
        if p == 1:
            return True, True, t, h
        plan = self._ex.plan
        last = plan.k_end if plan.k_end is not None else k + p
        o = self._offset.get(s.name, 0)
        if o:
            return self._span_offset(p, o, k, t, last)
        steps = k % p == 0
        reads = (k + 1) % p == 0 or k + 1 >= last
        if not steps:
            return False, reads, t, 0.0
        tb = plan.time(min(k + p, last))
        return True, reads, t, tb - t

    def _span_offset(self, p: int, o: int, k: int, t: float, last: int):
        """:meth:`_span` of a slave with period ``p`` and clock offset ``0 < o < p``: it steps at
        ``k = 0`` (to ``k = o``) and at ``k = o, o + p, ...``."""
        steps = k == 0 or (k - o) % p == 0
        reads = (k + 1 - o) % p == 0 or k + 1 >= last
        if not steps:
            return False, reads, t, 0.0
        nxt = o if k == 0 else k + p
        tb = self._ex.plan.time(min(nxt, last))
        return True, reads, t, tb - t


class Jacobi(_Base):
    """Set all inputs from the outputs at ``t``, step all, read all.

    With ``feedthrough=True``, outputs with direct feedthrough (declared by the slave) are
    re-read after their own inputs are set, and the inputs they drive are set after that (the
    execution's ``levels``), so a slave never receives a feedthrough value computed from inputs
    older than ``t``. With ``feedthrough=False`` (libcosim's plain Jacobi) all outputs are read
    after the step and every input of the next step comes from those values.

    Order of the calls: a slave's inputs are set and its feedthrough outputs re-read one after
    the other, and each slave's outputs are read right after its own step (not all steps first,
    then all reads). The values are the same: once the inputs are set, a slave's step and its
    outputs depend on no other slave's call, and the outputs read after a step are gathered
    only at the next step. What changes is that the calls to one FMU come together, while its
    state is still in the cache (at 401 FMUs it is not by the time the next phase comes back
    to it: docs/performance.md, the co-simulation step at N = 200).
    """

    name = "jacobi"

    def setup(self, ex):
        self._setup_common(ex)
        late: np.ndarray | list
        # per level (slave, sets its inputs, re-reads its feedthrough outputs): each slave's
        # two calls one after the other, as its step and its output read below (see the class
        # docstring)
        if self.feedthrough:
            self._levels = [([(s, bool(s.inputs), bool(getattr(s, "n_feedthrough", 0))) for s in members
                              if s.inputs or getattr(s, "n_feedthrough", 0)], dst, src)
                            for members, dst, src in ex.levels]
            late = np.concatenate([dst for _, dst, _ in self._levels]) if self._levels else []
        else:
            none = np.zeros(0, dtype=np.intp)
            self._levels = [([(s, True, False) for s in ex.slaves if s.inputs], none, none)]
            late = none
        mask = np.ones(len(ex.inbus), dtype=bool)
        mask[np.asarray(late, dtype=np.intp)] = False
        self._first = np.flatnonzero(mask)      # entries final right after the first gather
        self._all = list(ex.slaves)
        self._ft_after = [] if self.feedthrough else [
            s for s in ex.slaves if getattr(s, "n_feedthrough", 0)]
        self._simple = self._links is None and not self._multirate
        self._select_step(ex, self._simple)

    def step(self, t: float, h: float, k: int = 0):
        bus, inbus, links = self._bus, self._inbus, self._links
        np.take(bus, self._route, axis=0, out=inbus)
        if links is not None:
            links.deliver(k, self._first)
        plan = None if self._simple else {s.name: self._span(s, k, t, h) for s in self._all}
        s = None
        call = "fmi2SetReal"
        try:
            for calls, dst, src in self._levels:
                if len(dst):
                    inbus[dst] = bus[src]
                    if links is not None:
                        links.deliver(k, dst)
                for s, sets, ft in calls:
                    if plan is None or plan[s.name][0]:
                        if sets:
                            call = "fmi2SetReal"
                            st = s.set_inputs()
                            if st > 1:
                                raise SlaveFailure(s, call, st)
                        if ft:
                            call = "fmi2GetReal"
                            st = s.get_feedthrough()
                            if st > 1:
                                raise SlaveFailure(s, call, st)
            for s in self._all:
                call = "fmi2DoStep"
                if plan is None:
                    st = s.do_step(t, h, 1)
                else:
                    go, _, ta, hs = plan[s.name]
                    st = s.do_step(ta, hs, 1) if go else 0
                if st > 1:
                    raise SlaveFailure(s, call, st)
                if plan is None or plan[s.name][1]:
                    call = "fmi2GetReal"
                    st = s.get_outputs()
                    if st > 1:
                        raise SlaveFailure(s, call, st)
            call = "fmi2GetReal"
            for s in self._ft_after:
                if plan is None or plan[s.name][1]:
                    st = s.get_feedthrough()
                    if st > 1:
                        raise SlaveFailure(s, call, st)
        except SlaveFailure:
            raise
        except Exception as e:  # noqa: BLE001 - a mock or a Python error
            raise SlaveFailure(s, call, exception=e) from e

    def write_program(self, w) -> None:
        """This step as the compiled step's program (:func:`.compiled.program`): the calls of
        :meth:`step` (without plans or link effects), in its order, from the same lists."""
        w.gather(np.arange(len(self._route)), self._route)
        for calls, dst, src in self._levels:
            w.gather(dst, src)
            for s, sets, ft in calls:
                if sets:
                    w.set_inputs(s)
                if ft:
                    w.get_feedthrough(s)
        for s in self._all:
            w.do_step(s)
            if len(s.outputs) > s.n_feedthrough:   # else get_outputs does nothing
                w.get_outputs(s)
        for s in self._ft_after:
            w.get_feedthrough(s)


class GaussSeidel(_Base):
    """Step the slaves in ``order`` (names; default: as given), each with the freshest inputs.

    For each slave in turn: set its inputs from the bus, re-read its feedthrough outputs
    (``feedthrough=True``), step it, read its outputs (all of them, with
    ``feedthrough=False``).
    """

    name = "gauss-seidel"

    def __init__(self, order=None, *, feedthrough: bool = True, compiled: bool | None = None):
        super().__init__(feedthrough=feedthrough, compiled=compiled)
        self.order = None if order is None else list(order)

    def setup(self, ex):
        self._setup_common(ex)
        names = [s.name for s in ex.slaves] if self.order is None else self.order
        if sorted(names) != sorted(s.name for s in ex.slaves):
            raise ValueError(f"Gauss-Seidel order {names} must name every slave exactly once")
        plan = []
        for name in names:
            s = ex.by_name[name]
            sl = ex.in_slices[name]
            ft = bool(getattr(s, "n_feedthrough", 0))
            plan.append((s, ex.route[sl], ex.inbus[sl], np.arange(sl.start, sl.stop),
                         bool(s.inputs), ft and self.feedthrough, ft and not self.feedthrough))
        self._plan = plan
        self._select_step(ex, self._links is None and not self._multirate)

    def write_program(self, w) -> None:
        """This step as the compiled step's program (:func:`.compiled.program`): the calls of
        :meth:`step` (single-rate, without link effects), in its order, from the same plan."""
        for s, route, _inbus, idx, has_inputs, ft_before, ft_after in self._plan:
            w.gather(idx, route)
            if has_inputs:
                w.set_inputs(s)
            if ft_before:
                w.get_feedthrough(s)
            w.do_step(s)
            if len(s.outputs) > s.n_feedthrough:
                w.get_outputs(s)
            if ft_after:
                w.get_feedthrough(s)

    def step(self, t: float, h: float, k: int = 0):
        bus, links = self._bus, self._links
        multi = self._multirate
        call = "fmi2SetReal"
        s = None
        try:
            for s, route, inbus, idx, has_inputs, ft_before, ft_after in self._plan:
                go, reads, ta, hs = self._span(s, k, t, h) if multi else (True, True, t, h)
                np.take(bus, route, axis=0, out=inbus)
                if links is not None:
                    links.deliver(k, idx)
                if go:
                    if has_inputs:
                        call = "fmi2SetReal"
                        st = s.set_inputs()
                        if st > 1:
                            raise SlaveFailure(s, call, st)
                    if ft_before:
                        call = "fmi2GetReal"
                        st = s.get_feedthrough()
                        if st > 1:
                            raise SlaveFailure(s, call, st)
                    call = "fmi2DoStep"
                    st = s.do_step(ta, hs, 1)
                    if st > 1:
                        raise SlaveFailure(s, call, st)
                if not reads:
                    continue
                call = "fmi2GetReal"
                st = s.get_outputs()
                if st > 1:
                    raise SlaveFailure(s, call, st)
                if ft_after:
                    st = s.get_feedthrough()
                    if st > 1:
                        raise SlaveFailure(s, call, st)
        except SlaveFailure:
            raise
        except Exception as e:  # noqa: BLE001
            raise SlaveFailure(s, call, exception=e) from e


def make(scheme: str, order=None, *, feedthrough: bool = True, compiled: bool | None = None):
    """``"jacobi"`` or ``"gauss-seidel"`` (``order`` only for Gauss-Seidel); ``compiled``: see
    :meth:`_Base._select_step` (default: the compiled step where it applies)."""
    key = scheme.lower().replace("_", "-")
    if key == "jacobi":
        if order is not None:
            raise ValueError("an explicit order applies to Gauss-Seidel only")
        return Jacobi(feedthrough=feedthrough, compiled=compiled)
    if key in ("gauss-seidel", "gaussseidel", "gs"):
        return GaussSeidel(order, feedthrough=feedthrough, compiled=compiled)
    raise ValueError(f"unknown scheme {scheme!r}; expected 'jacobi' or 'gauss-seidel'")
