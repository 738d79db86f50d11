"""The execution: owns time, the buses, the slaves' lifecycle (libcosim's split).

* Time is ``t = t0 + k h`` from the integer step counter ``k`` (never ``t += h``), on the
  grid of a :class:`~bipcons.plan.Plan`: any ``h > 0`` works, ``ceil(T / h)`` steps, the last
  one shorter when ``T`` is not a multiple of ``h`` (FMI allows any step length), ending at
  ``T``. The plan is the one owner of those facts; the execution reads it.
* *Link effects* (:class:`~.manipulators.LinkEffects`: per-connection delays, packet loss,
  weight events) act on the input bus; *periods* make slaves multi-rate (see
  :mod:`.algorithm`).
* The *output bus* holds every slave output, then every manipulator signal; the *input bus*
  every driven slave input. A connection routes one bus entry to one input: the routing is a
  single index array, so "set all inputs from the outputs" is one ``np.take``.
* The *algorithm* (:mod:`.algorithm`) steps the slaves; *manipulators*
  (:mod:`.manipulators`) write their signals for the step from ``t_k`` as soon as ``t_k`` is
  reached (after initialisation, then after each step), so slaves hold ``f(t_k)`` over the
  step and observers at ``t_k`` see ``f(t_k)``; *observers*
  (:mod:`.observers`) look at the bus after initialisation and after every ``every``-th step.
* :meth:`Execution.close` terminates and frees every slave, always (use it in ``finally`` or as
  a context manager).

Failures raise :class:`~bipcons.errors.SimulationError` naming the time, the slave and the call:
``t = 12.345 s: follower3 (fmi2DoStep) returned fmi2Error: <the FMU's log>``.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass

import numpy as np

from .. import interrupt
from ..errors import Interrupted, SimulationError, SlaveFailure
from ..plan import Plan
from ..renames import keywords
from .algorithm import Jacobi
from .slave import STATUS, fmi3_names

__all__ = ["Connection", "Execution", "Observable", "STOP_GRACE"]

STOP_GRACE = 0.5   # [s] of wall time an interrupted run may go on to reach a recording point


@dataclass(frozen=True)
class Connection:
    """``source`` (``"slave.var"`` or a manipulator signal name) drives ``"slave.var"`` input."""

    source: str
    target: str


def _split(ref: str) -> tuple[str, str]:
    name, _, var = ref.partition(".")
    if not var:
        raise SimulationError(f"connection end {ref!r} is not of the form 'slave.variable'")
    return name, var


def _plan_of(plan: Plan | None, h: float | None, t0: float) -> Plan:
    """The execution's plan: ``plan`` itself, or the open-ended grid of a bare step ``h``."""
    if plan is not None and h is None:
        return plan
    if plan is None and h is not None:
        return Plan.grid(h, t0=t0)
    raise TypeError("Execution: give exactly one of plan= and h=")


def _checked_periods(periods, by_name: dict) -> dict:
    """``{slave name: p}`` with every name a slave's and every ``p`` an integer >= 1."""
    periods = dict(periods or {})
    for name, p in periods.items():
        if name not in by_name:
            raise SimulationError(f"period for {name!r}: no such slave")
        if not (isinstance(p, (int, np.integer)) and p >= 1):
            raise SimulationError(f"period of {name} = {p!r} must be an integer >= 1 "
                                  "(a multiple of the base step)")
    return periods


def _checked_offsets(offsets, periods: dict, by_name: dict) -> dict:
    """``{slave name: o}`` with every name a slave's and ``0 <= o <`` its period."""
    offsets = dict(offsets or {})
    for name, o in offsets.items():
        if name not in by_name:
            raise SimulationError(f"offset for {name!r}: no such slave")
        p = periods.get(name, 1)
        if not (isinstance(o, (int, np.integer)) and 0 <= o < p):
            raise SimulationError(f"offset of {name} = {o!r} must be an integer in 0 .. {p - 1} "
                                  f"(below its period {p})")
    return {k: int(v) for k, v in offsets.items() if v}


def _output_bus(slaves, manipulators) -> tuple[list[str], dict[str, slice], list[slice]]:
    """The names of the output bus (every slave's outputs, then every manipulator's signals),
    each slave's slice of it and each manipulator's."""
    names: list[str] = []
    out_slices = {}
    for s in slaves:
        a = len(names)
        names += [f"{s.name}.{v}" for v in s.outputs]
        out_slices[s.name] = slice(a, len(names))
    signal_slices = []
    for m in manipulators:
        a = len(names)
        names += list(m.signals)
        signal_slices.append(slice(a, len(names)))
    return names, out_slices, signal_slices


def _driven_inputs(connections, index: dict, by_name: dict) -> dict[str, str]:
    """``{target input: source}`` of the connections, each source on the bus, each target a
    known slave's and driven once."""
    driven: dict[str, str] = {}
    for c in connections:
        if c.source not in index:
            raise SimulationError(f"connection {c.source} -> {c.target}: no such output or "
                                  "signal")
        if c.target in driven:
            raise SimulationError(f"input {c.target} is driven twice ({driven[c.target]} and "
                                  f"{c.source})")
        sname, _ = _split(c.target)
        if sname not in by_name:
            raise SimulationError(f"connection {c.source} -> {c.target}: no slave {sname!r}")
        driven[c.target] = c.source
    return driven


def _route_table(slaves, driven: dict[str, str], index: dict) -> tuple[np.ndarray, dict[str, slice]]:
    """The routing (per input-bus entry, in the order of the slaves' inputs, the output-bus
    index of its source) and each slave's slice of the input bus. Every input a slave lists must
    be driven, and every connection must end at one."""
    driven = dict(driven)
    route: list[int] = []
    in_slices = {}
    for s in slaves:
        a = len(route)
        for v in s.inputs:
            ref = f"{s.name}.{v}"
            if ref not in driven:
                raise SimulationError(f"input {ref} is not connected")
            route.append(index[driven.pop(ref)])
        in_slices[s.name] = slice(a, len(route))
    if driven:
        extra = next(iter(driven))
        raise SimulationError(f"connection {driven[extra]} -> {extra}: {extra} is not an "
                              "input the slave drives")
    return np.array(route, dtype=np.intp), in_slices


@dataclass(frozen=True)
class Observable:
    """What an observer may look at (libcosim's ``observable`` split): the output bus as a
    read-only view (outputs of every slave, then the manipulator signals), its names and their
    index, and the time grid. Observers never see the slaves, the routing or the algorithm."""

    bus: np.ndarray
    names: tuple
    index: dict
    h: float
    t0: float


@keywords(step="h")
class Execution:
    """A co-simulation: slaves, connections, an algorithm, observers and manipulators.

    Parameters
    ----------
    slaves : sequence of slaves (see :mod:`.slave`)
    connections : sequence of :class:`Connection`; every input a slave lists must be driven once.
    plan : :class:`~bipcons.plan.Plan`
        The time grid (step, horizon, the step of each event); or ``step``:
    h : float
        A communication step ``h`` > 0 alone (an open-ended grid, ``Plan.grid(h, t0=t0)``).
    algorithm : default :class:`~.algorithm.Jacobi`.
    manipulators, observers : sequences (see their modules).
    links : optional :class:`~.manipulators.LinkEffects` (delays, loss, weight events).
    periods : optional ``{slave name: p}``, ``p`` an integer >= 1 (multi-rate).
    offsets : optional ``{slave name: o}``, ``0 <= o < p`` (its clock's phase, in base steps).
    width : optional int
        Each bus entry is a row of ``width`` numbers instead of one number (the buses have
        shape ``(entries, width)``): the linear analysis (:mod:`.linear`) steps slaves whose
        values are rows of the step map. Nothing else changes: routing, link effects and the
        algorithms act on whole entries.
    """

    def __init__(self, slaves, connections, *, plan: Plan | None = None, h: float | None = None,
                 t0: float = 0.0, algorithm=None, manipulators=(), observers=(), links=None,
                 periods=None, width=None, offsets=None):
        self.plan = _plan_of(plan, h, t0)
        self.slaves = list(slaves)
        self.by_name = {s.name: s for s in self.slaves}
        if len(self.by_name) != len(self.slaves):
            raise SimulationError("slave names must be unique")
        self.h, self.t0 = self.plan.h, self.plan.t0
        self.k_end, self.t_end = self.plan.k_end, self.plan.t_end   # None: open-ended
        self.k = 0
        self.algorithm = algorithm or Jacobi()
        self.manipulators = list(manipulators)
        self.observers = list(observers)
        self.links = links
        self.periods = _checked_periods(periods, self.by_name)
        self.offsets = _checked_offsets(offsets, self.periods, self.by_name)

        self.bus_names, self.out_slices, self.signal_slices = _output_bus(self.slaves,
                                                                          self.manipulators)
        self.index = {n: i for i, n in enumerate(self.bus_names)}
        if len(self.index) != len(self.bus_names):
            raise SimulationError("duplicate output or signal names on the bus")
        self.shape = () if width is None else (int(width),)   # of one bus entry
        self.bus = np.zeros((len(self.bus_names),) + self.shape)

        driven = _driven_inputs(connections, self.index, self.by_name)
        self.route, self.in_slices = _route_table(self.slaves, driven, self.index)
        self.inbus = np.zeros((len(self.route),) + self.shape)
        self._live: list = []
        self._failed: set[str] = set()
        self._initialized = False
        self._plan_feedthrough()

    def _plan_feedthrough(self):
        """Levels of the input-setting order implied by outputs with direct feedthrough.

        A slave whose inputs read a feedthrough output of slave T must have its inputs set after
        T's inputs are set and that output re-read. ``self.levels`` lists, per level, the slaves
        and the input-bus entries sourced from feedthrough outputs (re-gathered at that level).
        A cycle through feedthrough outputs is an algebraic loop: refused.
        """
        owner = {}
        for s in self.slaves:
            sl = self.out_slices[s.name]
            for i in range(sl.start, sl.start + getattr(s, "n_feedthrough", 0)):
                owner[i] = s.name
        deps: dict[str, set[str]] = {s.name: set() for s in self.slaves}
        ft_inputs: dict[str, list[int]] = {s.name: [] for s in self.slaves}
        for s in self.slaves:
            sl = self.in_slices[s.name]
            for j in range(sl.start, sl.stop):
                src = int(self.route[j])
                if src in owner:
                    deps[s.name].add(owner[src])
                    ft_inputs[s.name].append(j)
        level: dict[str, int] = {}

        def visit(name, stack):
            if name in level:
                return level[name]
            if name in stack:
                cyc = " -> ".join(stack[stack.index(name):] + [name])
                raise SimulationError(f"algebraic loop through outputs with direct feedthrough: {cyc}")
            lv = 0
            for d in deps[name]:
                lv = max(lv, visit(d, stack + [name]) + 1)
            level[name] = lv
            return lv
        for s in self.slaves:
            visit(s.name, [])
        self.levels = []
        for lv in range(max(level.values(), default=-1) + 1):
            members = [s for s in self.slaves if level[s.name] == lv]
            dst = np.array([j for s in members for j in ft_inputs[s.name]], dtype=np.intp)
            self.levels.append((members, dst, self.route[dst]))

    # ------------------------------------------------------------------ helpers
    def time(self, k: int) -> float:
        """The time of communication point ``k`` (:meth:`~bipcons.plan.Plan.time`)."""
        return self.plan.time(k)

    def fail(self, k: int, f: SlaveFailure) -> SimulationError:
        """The error for a slave failure during step k (or initialisation)."""
        t = self.time(k)
        s = f.slave
        if f.exception is not None:
            text = f"raised {type(f.exception).__name__}: {f.exception}"
        else:
            text = f"returned {STATUS[f.status] if 0 <= f.status < len(STATUS) else f.status}"
        call = f.call
        if getattr(getattr(s, "fmu", None), "fmi", 2) == 3:    # the algorithms name FMI 2.0 calls
            call, text = fmi3_names(call), fmi3_names(text)
        self._failed.add(s.name)
        if hasattr(s, "failed"):
            s.failed = True
        log = s.log_tail() if hasattr(s, "log_tail") else ""
        return SimulationError(f"t = {t:.3f} s: {s.name} ({call}) {text}"
                               + (f": {log}" if log else ""), time=t, instance=s.name)

    # ------------------------------------------------------------------ lifecycle
    def initialize(self, *, max_passes: int | None = None):
        """Instantiate, initialise (iterating the initial exchange to a fixed point), observe k=0.

        In initialisation mode outputs may depend on inputs (the follower's ``u`` on its
        neighbours' ``xh``); the exchange is repeated until the bus stops changing (at most
        ``len(slaves) + 1`` passes), so initial outputs are consistent for acyclic dependencies.
        """
        try:
            for s in self.slaves:
                self._live.append(s)
                s.instantiate()
            for s in self.slaves:
                s.enter_initialization(self.t0)
                s.bind(self.bus[self.out_slices[s.name]], self.inbus[self.in_slices[s.name]])
            for m, sl in zip(self.manipulators, self.signal_slices):
                m.setup(self, self.bus[sl])
                m.apply(0, self.t0)
            passes = max_passes or len(self.slaves) + 1
            last = None
            for _ in range(passes):
                self._exchange()
                if last is not None and np.array_equal(last, self.bus, equal_nan=True):
                    break
                last = self.bus.copy()
            for s in self.slaves:
                s.exit_initialization()
            self._get_all()
        except SlaveFailure as f:
            raise self.fail(0, f) from f.exception
        if self.links is not None:
            self.links.setup(self)
        self.algorithm.setup(self)
        view = self.observable()
        for o in self.observers:
            o.setup(view)
        self._initialized = True
        self.k = 0
        for o in self.observers:
            o.observe(0, self.t0)

    def observable(self) -> Observable:
        """The read-only view given to observers."""
        bus = self.bus.view()
        bus.flags.writeable = False
        return Observable(bus=bus, names=tuple(self.bus_names), index=dict(self.index),
                          h=self.h, t0=self.t0)

    def _get_all(self):
        for s in self.slaves:
            for get in (s.get_feedthrough, s.get_outputs):
                try:
                    st = get()
                except Exception as e:  # noqa: BLE001
                    raise SlaveFailure(s, "fmi2GetReal", exception=e) from e
                if st > 1:
                    raise SlaveFailure(s, "fmi2GetReal", st)

    def _exchange(self):
        self._get_all()
        np.take(self.bus, self.route, axis=0, out=self.inbus)
        for s in self.slaves:
            if not s.inputs:
                continue
            try:
                st = s.set_inputs()
            except Exception as e:  # noqa: BLE001
                raise SlaveFailure(s, "fmi2SetReal", exception=e) from e
            if st > 1:
                raise SlaveFailure(s, "fmi2SetReal", st)

    def interrupted(self, k: int, signum: int) -> Interrupted:
        t = self.time(k)
        return Interrupted(f"interrupted by {interrupt.signal_name(signum)} at t = {t:.3f} s",
                           signal=signum, time=t)

    def run_until(self, k_end: int, *, progress=None, progress_every: int = 1000):
        """Step until the step counter reaches ``k_end``; ``progress(n_steps)`` now and then.

        Between communication points it polls :func:`bipcons.interrupt.requested`: after a
        signal it goes on to the next point that every observer records (at most
        :data:`STOP_GRACE` s of wall time), then raises :class:`~bipcons.errors.Interrupted`.
        """
        if not self._initialized:
            self.initialize()
        h, t0 = self.h, self.t0
        step = self.algorithm.step
        manips = [m.apply for m in self.manipulators]
        obs = [(o.every, o.observe) for o in self.observers]
        stop_every = max((e for e, _ in obs), default=1)
        requested, deadline = interrupt.requested, None
        k = self.k
        last = k
        final, t_end = self.k_end, self.t_end
        if final is not None and k_end > final:
            raise SimulationError(f"run_until({k_end}) goes beyond the horizon of {final} steps")
        try:
            while k < k_end:
                sig = requested()
                if sig is not None:
                    if deadline is None:
                        deadline = _time.monotonic() + STOP_GRACE
                    if k % stop_every == 0 or _time.monotonic() >= deadline:
                        raise self.interrupted(k, sig)
                if k + 1 == final and t_end is not None:   # the last step: it ends at t_end
                    ta = t0 + k * h                           # (maybe shorter)
                    step(ta, t_end - ta, k)
                else:
                    step(t0 + k * h, h, k)
                k += 1
                self.k = k
                t = t0 + k * h if k != final else t_end
                # signals for the step from t_k: written now, so observers see f(t_k) at t_k
                for apply in manips:
                    apply(k, t)
                for every, observe in obs:
                    if k % every == 0 or k == final:
                        observe(k, t)
                if progress is not None and k - last >= progress_every:
                    progress(k - last)
                    last = k
        except SlaveFailure as f:
            raise self.fail(k, f) from f.exception
        finally:
            if progress is not None and k > last:
                progress(k - last)

    def close(self):
        """Terminate and free every instantiated slave; never raises for one slave's failure.

        A slave that returned an error status is only freed (FMI 2.0 forbids fmi2Terminate
        after fmi2Error/fmi2Fatal). Returns the list of teardown problems (normally empty).
        """
        errors = []
        for s in reversed(self._live):
            if s.name not in self._failed:
                try:
                    s.terminate()
                except Exception as e:  # noqa: BLE001
                    errors.append(f"{s.name} (terminate): {e}")
            try:
                s.free()
            except Exception as e:  # noqa: BLE001
                errors.append(f"{s.name} (free): {e}")
        self._live = []
        self._initialized = False
        return errors

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
