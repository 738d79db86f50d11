"""The slave base class of every bipcons FMU: variables in one flat, array-backed store.

pythonfmu's default ``get_real``/``set_real`` look every value reference up in a dict, check its
type and call a per-variable getter (about 0.3 us per value). Here all Real values live in one
Python list indexed by value reference; each kind of slave declares its variables so that its
inputs and its outputs each occupy one contiguous range of value references, so a step reads its
inputs and publishes its outputs with one slice each, and ``get_real``/``set_real`` of such a
range (what a master asks for: the outputs or inputs of one FMU, in order) are one list slice
too (:meth:`ArraySlave._contiguous`); any other list of value references goes value by value. The
do-nothing slave of the benchmark floor uses exactly the same machinery (:class:`~.slaves.Null`),
so the floor measures the same I/O plumbing.

Lifecycle (FMI 2.0 co-simulation): parameters are set before or during initialisation mode;
outputs are computed on ``exit_initialization_mode`` (and, in initialisation mode, lazily before a
``get`` that follows a ``set``, so a master can iterate the initial exchange); each ``do_step``
ends by computing the outputs at the new time from the new state and the inputs it held. A
slave may declare outputs with direct feedthrough (``FEEDTHROUGH``, written into the model
description's ``ModelStructure``): after a ``set`` in step mode they are recomputed before the
first ``get``, which samples them: from then until the next ``do_step`` they are latched (every
later ``get`` returns the same values, whatever is set in between) and the step uses exactly
those values. A master that reads them after setting the inputs they depend on (bipcons' master
honours the declared dependency) samples them from the new inputs; one that reads all outputs
right after a step and sets the inputs afterwards (libcosim's and ecos' plain Jacobi) samples
them from the held inputs, and the step then uses those: an output such as the follower's ``u``
is one value in the FMU, in whatever it drives and in any observer that reads it later. If they
were not read since the last step, ``do_step`` computes them from the inputs it holds.

Variable names follow FMI's structured convention: ``A[1,2]``, ``y[1]``, ``c`` (1-based).

The slaves defend themselves: ``fmi2SetReal`` refuses a non-finite value, and a parameter (all
are ``fixed``: they are compiled into the step maps) once initialisation mode is over;
``fmi2SetString`` refuses a parameter then too; ``fmi2DoStep`` refuses a step size that is not
a finite number > 0 or a non-finite time. A refused call stores nothing and raises; pythonfmu
0.7 turns every exception into ``fmi2Fatal`` (its wrapper has no path to ``fmi2Error`` from
Python), with the message, which names the instance and the variable, in the FMU's log.
A step that would make an output non-finite (every state is an output, or enters one: the
follower's ``zh`` through ``fh = zh + K xh``) is refused too: the outputs keep their values at
the current communication point, the message names the instance, the variable and the time,
and ``do_step`` returns False, which pythonfmu reports as ``fmi2Discard`` (the only other
status it lets Python return; ``fmi2GetRealStatus(fmi2LastSuccessfulTime)`` is then the
current point). Every later step is refused the same way. A feedthrough output computed
non-finite when it is read (the follower's ``u`` once ``c`` has overflowed) makes
``fmi2GetReal`` raise (``fmi2Fatal``), and later steps are refused.
"""

from __future__ import annotations

import ctypes
import itertools
import math

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real, String
from pythonfmu.enums import Fmi2Status

__all__ = ["ArraySlave", "element_names", "shared", "shared_array", "interned"]

_isfinite = math.isfinite
_incref = ctypes.pythonapi.Py_IncRef
_incref.argtypes = [ctypes.py_object]
_incref.restype = None


def _escaping(slave) -> None:
    """Called when an exception is about to leave an FMI entry point.

    pythonfmu 0.7's C++ wrapper handles it by releasing its references to the slave class,
    the instance and the log queue, and its destructor (fmi2FreeInstance) releases them again:
    one reference too many each time. Taking one extra reference on each here keeps the counts
    right, so a failing FMU can be freed without corrupting the interpreter.
    """
    for obj in (type(slave), slave, slave.log_queue):
        _incref(obj)


# --------------------------------------------------------------------------- shared read-only data
# A network of identical agents makes hundreds of instances of the same few models in one process.
# Every FMI call of a step reads an instance's constants (its value-reference spans, the step
# matrix of a plant, the slices and tuples that locate its inputs and outputs): held once per
# instance, those are hundreds of copies of the same values, each in its own cache lines, which
# at N = 200 no longer stay in the cache between two steps (docs/performance.md). The instances
# of one process share one copy of each instead: equal values, hence the same bits.
_SHARED: dict = {}


def shared(key, make):
    """The one object of this process for ``key`` (hashable), made by ``make()`` the first time.
    For data every instance with the same key may read and none writes."""
    try:
        return _SHARED[key]
    except KeyError:
        return _SHARED.setdefault(key, make())


def interned(value):
    """The process's one object equal to ``value`` (a tuple or frozenset of ints, a float, a
    slice): an instance's constant, shared with every instance that has an equal one. The key
    carries the types (``1 == 1.0``), so an interned value is always of the type it was given."""
    if isinstance(value, slice):
        key: tuple = ("slice", value.start, value.stop, value.step)
    elif isinstance(value, (tuple, frozenset)):
        key = (type(value), value, tuple(sorted({type(v).__name__ for v in value})))
    else:
        key = (type(value), value)
    return shared(key, lambda: value)


def shared_array(a: np.ndarray) -> np.ndarray:
    """A read-only array equal to ``a`` (same dtype, shape and bytes), shared by every instance
    whose array is bit-identical (the plants of identical agents hold the same step matrix).
    ``flags.writeable`` is False: nothing can write through one instance into another's."""
    a = np.ascontiguousarray(a)

    def make():
        c = a.copy()
        c.flags.writeable = False
        return c
    return shared(("array", a.dtype.str, a.shape, a.tobytes()), make)


def _first_nonfinite(values: list, vr0: int):
    """The value reference of the first non-finite value (``values[0]`` is ``vr0``), or None."""
    return next((vr0 + i for i, x in enumerate(values) if not math.isfinite(x)), None)


def element_names(name: str, shape: tuple) -> list[str]:
    """FMI names of an array's elements, row-major: ``x[1]``, ``A[1,1]``; a scalar is ``name``."""
    if not shape:
        return [name]
    return [f"{name}[{','.join(str(i + 1) for i in idx)}]"
            for idx in itertools.product(*(range(s) for s in shape))]


def _guarded(name: str):
    """pythonfmu's ``Fmi2Slave.<name>`` behind the same exception guard as the other entry points."""
    def method(self, *args):
        try:
            return getattr(Fmi2Slave, name)(self, *args)
        except BaseException:
            _escaping(self)
            raise
    method.__name__ = name
    return method


class ArraySlave(Fmi2Slave):
    """Base class: declare variables in :meth:`declare`, compute in :meth:`compile`,
    :meth:`initial_outputs` and :meth:`step`. ``CONFIG`` (a class attribute set by the generated
    module) holds the dimensions fixed at build time."""
    # The state every FMI call reads in slots, not in the instance dict: with pythonfmu's
    # attributes the dict of a follower holds 55 names, past the 30 that instances of a class can
    # share keys for, so every instance had its own 1.6 kB table and each attribute read probed
    # it. A slot is a fixed offset in the object: at N = 200 (401 instances, whose data outgrow
    # the cache between two calls to the same one) that is fewer cache misses per call (see
    # docs/performance.md). Pythonfmu's own attributes stay in the dict.
    __slots__ = ("_v", "_arrays", "_strings", "_n_param", "_init_phase", "_pending", "_stale", "_dirty",
                 "_held", "_latch", "_has_ft", "_t0", "_t", "_running", "_spans", "_outs", "_refused",
                 "_ft_vrs", "_ft_span")

    CONFIG: dict = {}
    START: dict = {}      # start values by element name (``A[1,2]``, ``phi0``) over the defaults
    author = "bipcons"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._v: list = []                 # Real values by value reference (None: not Real)
        self._arrays: dict = {}            # name -> (first vr, shape)
        self._strings: dict = {}           # name -> value
        self._n_param = 0                  # parameters occupy vrs [0, _n_param)
        self._init_phase = False
        self._pending = False              # outputs must be recomputed before the next get
        self._stale = True                 # parameters changed since the last compile
        self._dirty = False                # step mode: inputs set since outputs were computed
        self._held = False                 # feedthrough outputs read (latched) since the last step
        self._latch = True                 # False: recompute them from the inputs at every step
        self._has_ft = bool(self.feedthrough(self.CONFIG))
        self._t0 = self._t = 0.0         # start time; the last communication point reached
        self._running = False              # initialisation mode is over: parameters are fixed
        self.declare()
        # first vr -> a contiguous vr list starting there: the same for every instance of this
        # model (class) in the process, so one dict for all of them (see shared)
        self._spans: dict = shared(("spans", type(self), len(self._v)), dict)
        outs = [vr for vr, var in self.vars.items() if var.causality == Fmi2Causality.output]
        self._outs = interned((min(outs), max(outs) + 1) if outs else (0, 0))   # contiguous (see module)
        self._refused = ""                 # why the last step was refused (then every later one)
        ft = self.feedthrough(self.CONFIG)
        self._ft_vrs = interned(frozenset(vr for name in ft for vr in range(*self.span(name))))
        self._ft_span = interned((min(self._ft_vrs), max(self._ft_vrs) + 1) if ft else (0, 0))

    # ------------------------------------------------------------------ declaration
    @classmethod
    def feedthrough(cls, config: dict) -> dict:
        """Direct dependencies: ``{output array: (input arrays...)}``; an input array name ``x``
        also matches ``x1``, ``x2``... Written into ``ModelStructure`` by the build step."""
        return {}

    def declare(self) -> None:
        raise NotImplementedError

    def _real(self, name, shape, causality, variability, start, description):
        vr0 = len(self.vars)
        starts = np.broadcast_to(np.asarray(start, dtype=float), shape).ravel() \
            if start is not None else [None] * int(np.prod(shape, dtype=int))
        for el, s in zip(element_names(name, shape), starts):
            s = self.START.get(el, s)
            vr = len(self.vars)
            self._v.append(0.0 if s is None else float(s) + 0.0)  # no "-0" start values
            var = Real(el, causality=causality, variability=variability, description=description,
                       getter=(lambda vr=vr: self._v[vr]),
                       setter=(lambda x, vr=vr: self._v.__setitem__(vr, float(x))))
            self.register_variable(var)
        self._arrays[name] = (vr0, tuple(shape))
        return vr0

    def parameter(self, name: str, shape: tuple = (), start=0.0, description: str | None = None):
        """A Real parameter (``causality="parameter"``, ``variability="fixed"``, start value)."""
        if self._n_param != len(self.vars):
            raise RuntimeError("declare every parameter before the inputs and outputs")
        self._real(name, shape, Fmi2Causality.parameter, Fmi2Variability.fixed, start, description)
        self._n_param = len(self.vars)

    def string_parameter(self, name: str, start: str, description: str | None = None):
        if self._n_param != len(self.vars):
            raise RuntimeError("declare every parameter before the inputs and outputs")
        self._strings[name] = self.START.get(name, start)
        self._v.append(None)

        def setter(value, name=name):
            self._strings[name] = str(value)
            self._stale = self._pending = True
        self.register_variable(String(name, causality=Fmi2Causality.parameter,
                                      variability=Fmi2Variability.fixed, description=description,
                                      getter=lambda name=name: self._strings[name],
                                      setter=setter))
        self._n_param = len(self.vars)

    def input(self, name: str, shape: tuple = (), description: str | None = None) -> int:
        return self._real(name, shape, Fmi2Causality.input, Fmi2Variability.continuous, 0.0,
                          description)

    def output(self, name: str, shape: tuple = (), description: str | None = None) -> int:
        return self._real(name, shape, Fmi2Causality.output, Fmi2Variability.continuous, None,
                          description)

    # ------------------------------------------------------------------ access for subclasses
    def value(self, name: str) -> np.ndarray:
        """A parameter's (or variable's) current value as an array of its declared shape."""
        vr0, shape = self._arrays[name]
        size = int(np.prod(shape, dtype=int))
        a = np.array(self._v[vr0:vr0 + size], dtype=float)
        return a.reshape(shape) if shape else a[0]

    def string(self, name: str) -> str:
        return self._strings[name]

    def span(self, name: str) -> tuple[int, int]:
        vr0, shape = self._arrays[name]
        return vr0, vr0 + int(np.prod(shape, dtype=int))

    # ------------------------------------------------------------------ FMI 2.0 entry points
    # Every method the C++ wrapper calls catches what escapes it (see _escaping); the try
    # blocks cost nothing on the normal path.
    def _contiguous(self, vrs) -> bool:
        """Whether the list ``vrs`` is ``[a, a + 1, .., a + len(vrs) - 1]`` inside the value store;
        if so it is remembered under ``a`` (in the dict the instances of this model share: the
        same lists for all of them). get/set first compare ``vrs`` with the list remembered
        under its first value reference (one C-level comparison: a master asks for the same lists
        every step) and then read or write one slice; any other list goes value by value, with
        its errors."""
        n = len(vrs)
        if not n or type(vrs) is not list:
            return False
        a = vrs[0]
        if type(a) is not int or a < 0 or a + n > len(self._v):
            return False
        span = list(range(a, a + n))  # our own list: the caller's may change after the call
        if vrs != span:
            return False
        self._spans[a] = span
        return True

    def get_real(self, vrs):
        try:
            if self._pending:
                self._refresh()
            elif (self._has_ft and (not self._held if self._latch else self._dirty)
                  and not self._ft_vrs.isdisjoint(vrs)):
                # the first read of the feedthrough outputs since the last step samples them
                # (from the inputs set by then) and latches them until the next step
                if self._dirty:
                    self.refresh_feedthrough()
                    self._dirty = False
                    if not _isfinite(sum(self._v[self._ft_span[0]:self._ft_span[1]])):
                        self._refuse_feedthrough()
                self._held = self._latch
            v = self._v
            if (type(vrs) is list and vrs and vrs == self._spans.get(vrs[0])) or self._contiguous(vrs):
                return v[vrs[0]:vrs[0] + len(vrs)]
            return [v[i] for i in vrs]
        except BaseException:
            _escaping(self)
            raise

    def _refuse_feedthrough(self) -> None:
        """Raise when a feedthrough output just computed is not finite (huge finite values pass);
        every later step is refused."""
        a, b = self._ft_span
        bad = _first_nonfinite(self._v[a:b], a)
        if bad is not None:
            self._refused = (f"{self.instance_name}: fmi2GetReal at t = {self._t!r}: "
                             f"{self.vars[bad].name} = {self._v[bad]!r}, computed from the state "
                             "and the inputs held, is not finite")
            raise ValueError(self._refused)

    def _refuse_set(self, vrs, values) -> None:
        """Raise for a non-finite value or a parameter set after initialisation (see module)."""
        for i, x in zip(vrs, values):
            if not math.isfinite(x):
                raise ValueError(f"{self.instance_name}: fmi2SetReal: {self.vars[i].name} = "
                                 f"{x!r} is not finite (nothing was set)")
            if self._running and i < self._n_param:
                raise ValueError(f"{self.instance_name}: fmi2SetReal: parameter "
                                 f"{self.vars[i].name} is fixed: it can be set only before "
                                 "fmi2ExitInitializationMode (nothing was set)")

    def set_real(self, vrs, values):
        try:
            n = len(vrs)
            span = n == len(values) and ((type(vrs) is list and n and vrs == self._spans.get(vrs[0]))
                                         or self._contiguous(vrs))
            # one C-level sum catches NaN and inf (a false alarm on huge finite values only
            # costs the exact check); the smallest value reference a parameter
            if not _isfinite(sum(values)) or (self._running and vrs and (
                    vrs[0] if span else min(vrs)) < self._n_param):
                self._refuse_set(vrs, values)
            v = self._v
            if span:
                v[vrs[0]:vrs[0] + n] = values
            else:
                for i, x in zip(vrs, values):
                    v[i] = x
            if self._init_phase:
                self._pending = True
                if any(i < self._n_param for i in vrs):
                    self._stale = True
            elif self._has_ft:
                self._dirty = True
        except BaseException:
            _escaping(self)
            raise

    def do_step(self, current_time, step_size):
        try:
            if self._refused:
                return self._refuse_step(None, None, current_time, step_size)
            if not (step_size > 0 and math.isfinite(step_size) and math.isfinite(current_time)):
                raise ValueError(f"{self.instance_name}: fmi2DoStep: communicationStepSize = "
                                 f"{step_size!r} at currentCommunicationPoint = "
                                 f"{current_time!r}: the step must be a finite number > 0 "
                                 "from a finite time")
            if self._dirty:
                # feedthrough outputs read since the last step are what the master routed on:
                # keep them (take only the new inputs); never read: compute them now
                (self.refresh_inputs if self._held else self.refresh_feedthrough)()
                self._dirty = False
            self._held = False
            v, (a, b) = self._v, self._outs
            before = v[a:b]        # finite, but for a feedthrough output sampled since the step
            if not _isfinite(sum(before)):      # a false alarm on huge finite values: exact check
                bad = _first_nonfinite(before, a)
                if bad is not None:
                    return self._refuse_step(bad, before, current_time, step_size, now=True)
            self.step(current_time, step_size)
            if not _isfinite(sum(v[a:b])):
                bad = _first_nonfinite(v[a:b], a)
                if bad is not None:
                    return self._refuse_step(bad, before, current_time, step_size)
            self._t = current_time + step_size
            return True
        except BaseException:
            _escaping(self)
            raise

    def _refuse_step(self, bad, before, t: float, h: float, *, now: bool = False) -> bool:
        """Log why the step from ``t`` is refused and keep the outputs at ``t`` (``before``, their
        values there). ``bad``: the value reference of the first non-finite output, after the
        step, or already at ``t`` (``now``: a feedthrough output computed when it was read);
        None: an earlier step was refused (see the module docstring)."""
        if bad is None:
            msg = (f"{self.instance_name}: fmi2DoStep from t = {t!r}: refused, an earlier step "
                   f"was refused ({self._refused})")
        else:
            v, (a, b) = self._v, self._outs
            what = (f"{self.vars[bad].name} = {v[bad]!r} at t = {t!r} is not finite" if now else
                    f"{self.vars[bad].name} would be {v[bad]!r}, not finite")
            self._refused = f"{self.instance_name}: fmi2DoStep from t = {t!r} with h = {h!r}: {what}"
            msg = self._refused + f": step refused, the outputs stay at t = {t!r} (fmi2Discard)"
            v[a:b] = before
            self._has_ft = self._dirty = False   # nor is u recomputed from the refused state
        self.log(msg, Fmi2Status.error)
        return False

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._t0 = self._t = float(start_time)

    def enter_initialization_mode(self):
        self._init_phase = True
        self._pending = True

    def exit_initialization_mode(self):
        try:
            self._refresh()
            self._init_phase = False
            self._held = False
            self._running = True
        except BaseException:
            _escaping(self)
            raise

    def _refresh(self):
        if self._stale:
            self.compile()
            self._stale = False
        self.initial_outputs(self._t0)
        self._pending = False

    get_string = _guarded("get_string")
    _set_string = _guarded("set_string")
    get_integer = _guarded("get_integer")
    set_integer = _guarded("set_integer")
    get_boolean = _guarded("get_boolean")
    set_boolean = _guarded("set_boolean")

    def set_string(self, vrs, values):
        if self._running and vrs:
            try:
                raise ValueError(f"{self.instance_name}: fmi2SetString: parameter "
                                 f"{self.vars[vrs[0]].name} is fixed: it can be set only before "
                                 "fmi2ExitInitializationMode (nothing was set)")
            except BaseException:
                _escaping(self)
                raise
        return self._set_string(vrs, values)

    # ------------------------------------------------------------------ to implement
    def compile(self) -> None:
        """Read the parameters and precompute what the steps need."""

    def initial_outputs(self, t0: float) -> None:
        """Publish the outputs at ``t0`` from the initial state and the current inputs."""

    def step(self, t: float, h: float) -> None:
        raise NotImplementedError

    def refresh_feedthrough(self) -> None:
        """Recompute the :meth:`feedthrough` outputs from the state and the inputs just set."""

    def refresh_inputs(self) -> None:
        """Take the inputs just set for the next step, keeping the feedthrough outputs as last
        latched (the master has already routed them)."""
