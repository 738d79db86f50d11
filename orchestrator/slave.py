"""The slave interface of the master, and its FMU implementations on fmpy's raw FMI 2.0 calls
(:class:`FMUSlave`) and FMI 3.0 calls (:class:`FMU3Slave`, :func:`fmu_slave` picks by version).

A *slave* is anything with this shape (FMUs here, mock slaves in the tests)::

    name: str
    inputs: tuple[str, ...]      # the inputs the master drives, in the order of its input view
    outputs: tuple[str, ...]     # the outputs the master reads, in the order of its output view
    n_feedthrough: int           # the first n outputs depend directly on inputs
    instantiate()                # create the instance and set its parameters
    enter_initialization(t0)     # setup experiment + enter initialisation mode
    exit_initialization()
    bind(outputs, inputs)        # 1-D float64 views of the master's buses (contiguous)
    get_outputs() -> int         # write the other outputs (view[n_feedthrough:]); FMI status
    get_feedthrough() -> int     # write the feedthrough outputs (view[:n_feedthrough])
    set_inputs() -> int          # send the input view to the slave; FMI status
    do_step(t, h, no_set_prior) -> int
    log_tail() -> str            # the last log messages, for error reports
    terminate(); free()

``get_outputs``/``set_inputs``/``do_step`` are attributes holding plain callables (for an FMU:
``functools.partial`` of the ctypes function with its pointers preallocated), so the master's
hot loop has no per-call conversions. A feedthrough output must be read after the inputs it
depends on are set (the algorithms do that in dependency order). Statuses are FMI's: 0 OK, 1 warning, 2 discard, 3 error,
4 fatal, 5 pending; anything above warning stops the run.
"""

from __future__ import annotations

import collections
import ctypes
import functools
from typing import TYPE_CHECKING

import numpy as np

from ..errors import SimulationError

if TYPE_CHECKING:
    from fmpy.fmi2 import FMU2Slave

__all__ = ["FMUSlave", "FMU3Slave", "LoadedFMU", "STATUS", "OK", "fmu_slave", "fmi3_names"]

STATUS = ("fmi2OK", "fmi2Warning", "fmi2Discard", "fmi2Error", "fmi2Fatal", "fmi2Pending")
_FMI3_NAMES = (("fmi2SetReal", "fmi3SetFloat64"), ("fmi2GetReal", "fmi3GetFloat64"), ("fmi2", "fmi3"))


def fmi3_names(text: str) -> str:
    """``text`` with the FMI 2.0 call and status names the master uses in FMI 3.0 names."""
    for old, new in _FMI3_NAMES:
        text = text.replace(old, new)
    return text
OK = 1   # statuses <= OK let the run go on


def _ok(*_args) -> int:
    return 0


# One logger for every instance, dispatching on the instance name: fmpy's native proxy (which
# formats the variadic message) keeps a single Python logger, so one callback struct is shared.
_LOGS: dict = {}
_CALLBACKS = None


def _callbacks():
    global _CALLBACKS
    if _CALLBACKS is None:
        from fmpy import calloc, free
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )

        def logger(_env, instance, status, category, message):
            name = instance.decode("utf-8", "replace") if instance else ""
            log = _LOGS.get(name)
            if log is not None:
                log.append((int(status), (category or b"").decode("utf-8", "replace"),
                            message.decode("utf-8", "replace") if message else ""))

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            from fmpy.logging import addLoggerProxy
            addLoggerProxy(ctypes.byref(cb))
        except Exception:  # noqa: BLE001 - without the proxy messages stay unformatted
            pass
        _CALLBACKS = cb
    return _CALLBACKS


class LoadedFMU:
    """An FMU file read and extracted once, shared by all instances of it."""

    def __init__(self, path, unzip_dir):
        import fmpy
        self.path = str(path)
        self.md = fmpy.read_model_description(self.path)
        self.unzip_dir = fmpy.extract(self.path, unzipdir=str(unzip_dir))
        self.variables = {v.name: v for v in self.md.modelVariables}

    @property
    def model_identifier(self) -> str:
        return self.md.coSimulation.modelIdentifier

    @property
    def fmi(self) -> int:
        """The FMI major version (2 or 3)."""
        return int(str(self.md.fmiVersion).split(".")[0])

    def feedthrough(self) -> set:
        """Outputs whose ModelStructure ``dependencies`` name an input (or are not given)."""
        out = set()
        for u in self.md.outputs:
            deps = u.dependencies
            if deps is None or any(getattr(d, "causality", None) == "input" for d in deps):
                out.add(u.variable.name)
        return out

    def vr(self, name: str, who: str) -> int:
        try:
            return self.variables[name].valueReference
        except KeyError:
            raise SimulationError(f"{who}: the FMU {self.model_identifier} has no variable "
                                  f"{name!r}") from None


class FMUSlave:
    """One FMU instance (see the module docstring for the interface)."""

    _row: tuple          # the bound calls as integers (fmi_row)

    def __init__(self, name: str, fmu: LoadedFMU, *, inputs=(), outputs=(), parameters=None):
        self.name = name
        self.fmu = fmu
        self.inputs = tuple(inputs)
        ft = fmu.feedthrough()
        # feedthrough outputs first, so each group is one contiguous view
        self.outputs = tuple([v for v in outputs if v in ft] + [v for v in outputs if v not in ft])
        self.n_feedthrough = sum(v in ft for v in outputs)
        self._vr_in = [fmu.vr(v, name) for v in self.inputs]
        self._vr_out = [fmu.vr(v, name) for v in self.outputs]
        self._params = dict(parameters or {})
        for p in self._params:
            fmu.vr(p, name)
        # the FMU's last messages: (status, category, message)
        self._log: collections.deque[tuple[int, str, str]] = collections.deque(maxlen=20)
        self._slave: FMU2Slave | None = None
        self._initialized = False
        self.failed = False
        self.get_outputs = self.get_feedthrough = self.set_inputs = self.do_step = _ok

    # ------------------------------------------------------------------ logging
    def _make_callbacks(self):
        _LOGS[self.name] = self._log
        return _callbacks()

    def log_tail(self, n: int = 3) -> str:
        """The last ``n`` messages the FMU logged (errors first), one line."""
        msgs = [m for m in self._log if m[0] > OK] or list(self._log)
        return " | ".join(" ".join(m[2].split()) for m in msgs[-n:] if m[2].strip())

    def _check(self, what: str, fn, *args):
        """Call an fmpy method during setup; turn any failure into a SimulationError."""
        try:
            return fn(*args)
        except Exception as e:  # noqa: BLE001 - fmpy raises plain Exceptions
            self.failed = True
            log = self.log_tail()
            raise SimulationError(f"{self.name} ({what}) failed: {e}" + (f": {log}" if log else "")) from e

    # ------------------------------------------------------------------ lifecycle
    def _instance(self) -> FMU2Slave:
        """fmpy's slave (after :meth:`instantiate`)."""
        if self._slave is None:
            raise SimulationError(f"{self.name}: the FMU is not instantiated")
        return self._slave

    def instantiate(self):
        from fmpy.fmi2 import FMU2Slave
        md = self.fmu.md
        self._slave = FMU2Slave(guid=md.guid, unzipDirectory=self.fmu.unzip_dir,
                                modelIdentifier=self.fmu.model_identifier, instanceName=self.name)
        self._check("fmi2Instantiate", self._slave.instantiate, False, self._make_callbacks(), True)
        reals = {k: v for k, v in self._params.items() if not isinstance(v, str)}
        strings = {k: v for k, v in self._params.items() if isinstance(v, str)}
        if reals:
            self._check("fmi2SetReal", self._slave.setReal,
                        [self.fmu.vr(k, self.name) for k in reals], [float(v) for v in reals.values()])
        if strings:
            self._check("fmi2SetString", self._slave.setString,
                        [self.fmu.vr(k, self.name) for k in strings], list(strings.values()))

    def enter_initialization(self, t0: float):
        slave = self._instance()
        self._check("fmi2SetupExperiment", slave.setupExperiment, None, float(t0))
        self._check("fmi2EnterInitializationMode", slave.enterInitializationMode)

    def exit_initialization(self):
        self._check("fmi2ExitInitializationMode", self._instance().exitInitializationMode)
        self._initialized = True

    def bind(self, outputs: np.ndarray, inputs: np.ndarray):
        """Precompute the raw calls on the given bus views (kept alive here)."""
        # FMPy's raw ctypes functions (argtypes set by FMPy), not its public wrappers: those add
        # ~0.65 us per call (bench/fmpy_calls.py: 4.76 vs 5.41 us for a 4-output fmi2GetReal,
        # ratio 1.14), three calls per FMU-step, ~14 % of the paper co-simulation. The status
        # the raw calls return is checked by the algorithm, as the wrappers would.
        slave = self._instance()
        fn = slave._functions
        comp = slave.component
        dbl = ctypes.POINTER(ctypes.c_double)
        self._views = (outputs, inputs)
        nft = self.n_feedthrough
        self._vra: dict[str, ctypes.Array] = {}
        # the same calls as integers, for the compiled step (orchestrator/compiled.py):
        # (value-reference array, count, buffer) of the other outputs, feedthrough outputs, inputs
        parts = {"out": (0, 0, 0), "ft": (0, 0, 0), "in": (0, 0, 0)}

        def raw(kind, vrs, view):
            vr = (ctypes.c_uint * len(vrs))(*vrs)
            self._vra[kind] = vr
            parts[kind] = (ctypes.addressof(vr), len(vrs), view.ctypes.data)
            return vr

        def getter(kind, vrs, view):
            return functools.partial(fn["fmi2GetReal"], comp, raw(kind, vrs, view), len(vrs),
                                     view.ctypes.data_as(dbl))
        if len(self._vr_out) > nft:
            self.get_outputs = getter("out", self._vr_out[nft:], outputs[nft:])
        if nft:
            self.get_feedthrough = getter("ft", self._vr_out[:nft], outputs[:nft])
        if self._vr_in:
            self.set_inputs = functools.partial(fn["fmi2SetReal"], comp,
                                                raw("in", self._vr_in, inputs), len(self._vr_in),
                                                inputs.ctypes.data_as(dbl))
        self.do_step = functools.partial(fn["fmi2DoStep"], comp)
        addr = (lambda f: ctypes.cast(f, ctypes.c_void_p).value)
        self._row = ((int(comp), addr(fn["fmi2GetReal"]), addr(fn["fmi2SetReal"]),
                      addr(fn["fmi2DoStep"])) + parts["out"] + parts["ft"] + parts["in"])

    def fmi_row(self) -> tuple:
        """The bound calls as integers (after :meth:`bind`): component, the addresses of
        fmi2GetReal, fmi2SetReal, fmi2DoStep, then (value-reference array, count, buffer) of
        the other outputs, the feedthrough outputs and the inputs (zeros when empty). The
        arrays are this object's; it keeps them alive."""
        return self._row

    def terminate(self):
        if self._slave is not None and self._initialized and not self.failed:
            self._initialized = False
            self._slave.fmi2Terminate(self._slave.component)

    def free(self):
        _LOGS.pop(self.name, None)
        if self._slave is not None:
            s, self._slave = self._slave, None
            self.get_outputs = self.get_feedthrough = self.set_inputs = self.do_step = _ok
            try:
                s.fmi2FreeInstance(s.component)
            finally:
                s.freeLibrary()


def fmu_slave(name: str, fmu: LoadedFMU, **kwargs) -> FMUSlave:
    """The slave of an FMU instance for the FMU's FMI version (:class:`FMUSlave`, :class:`FMU3Slave`)."""
    return (FMU3Slave if fmu.fmi == 3 else FMUSlave)(name, fmu, **kwargs)


def _shape(var) -> tuple:
    return tuple(int(d.start) for d in (getattr(var, "dimensions", None) or ()))


class FMU3Slave(FMUSlave):
    """One FMI 3.0 FMU instance (fmpy.fmi3), the same interface as :class:`FMUSlave`.

    The master's views are element names (``x[1]``, ``A[1,2]``: FMI's structured names of the
    array elements, as in FMI 2.0); an FMI 3.0 ``fmi3GetFloat64``/``fmi3SetFloat64`` moves whole
    arrays. Each view (the feedthrough outputs, the other outputs, the inputs) must therefore be
    a run of whole arrays, each in row-major order (bipcons' networks are): it is then one call
    on the arrays' value references with ``nValues`` = the view's length, into or from the same
    bus memory, so the numbers moved are the FMI 2.0 run's. Parameters given by element are set
    array by array, the elements not given keeping their start values (from the model
    description: FMI 3.0 allows no get before initialisation mode).
    """

    def __init__(self, name: str, fmu: LoadedFMU, *, inputs=(), outputs=(), parameters=None):
        from ..fmus.modeldesc import base_name
        self.name = name
        self.fmu = fmu
        self.inputs = tuple(inputs)
        ft = fmu.feedthrough()
        self.outputs = tuple([v for v in outputs if base_name(v) in ft] +
                             [v for v in outputs if base_name(v) not in ft])
        self.n_feedthrough = sum(base_name(v) in ft for v in outputs)
        nft = self.n_feedthrough
        self._vr_in = self._arrays(self.inputs, "inputs")
        self._vr_ft = self._arrays(self.outputs[:nft], "outputs")
        self._vr_out = self._arrays(self.outputs[nft:], "outputs")
        self._params = dict(parameters or {})
        self._by_array: dict[str, dict[str, object]] = {}
        for p in self._params:
            self._by_array.setdefault(base_name(p), {})[p] = self._params[p]
            self._variable(base_name(p), p)
        self._log: collections.deque[tuple[int, str, str]] = collections.deque(maxlen=20)
        self._slave = None
        self._initialized = False
        self.failed = False
        self.get_outputs = self.get_feedthrough = self.set_inputs = self.do_step = _ok

    def _variable(self, base: str, element: str):
        var = self.fmu.variables.get(base)
        if var is None:
            raise SimulationError(f"{self.name}: the FMU {self.fmu.model_identifier} has no variable "
                                  f"{element!r}")
        return var

    def _arrays(self, names, what: str) -> list[int]:
        """The value references of the whole arrays that ``names`` (element names) run through."""
        from ..fmus.modeldesc import base_name
        from ..fmus.runtime.base import element_names
        vrs, i = [], 0
        while i < len(names):
            var = self._variable(base_name(names[i]), names[i])
            els = element_names(var.name, _shape(var))
            if tuple(names[i:i + len(els)]) != tuple(els):
                raise SimulationError(f"{self.name}: FMI 3.0 moves whole arrays: the {what} "
                                      f"{', '.join(names[i:i + len(els)])} are not the array {var.name} "
                                      f"({', '.join(els)}) in order")
            vrs.append(var.valueReference)
            i += len(els)
        return vrs

    def _make_logger(self):
        """This instance's message callback (fmpy wraps it and keeps it alive with the instance;
        FMI 3.0 messages are plain strings, so no shared formatting proxy as for FMI 2.0)."""
        log = self._log

        def logger(_env, status, category, message):
            log.append((int(status), (category or b"").decode("utf-8", "replace"),
                        message.decode("utf-8", "replace") if message else ""))
        return logger

    def instantiate(self):
        from fmpy.fmi3 import FMU3Slave as _Slave
        md = self.fmu.md
        self._slave = slave = _Slave(guid=md.guid, unzipDirectory=self.fmu.unzip_dir,
                                     modelIdentifier=self.fmu.model_identifier, instanceName=self.name)
        self._check("fmi3InstantiateCoSimulation", slave.instantiate, False, True, False, False,
                    self._make_logger())
        for base, given in self._by_array.items():
            var = self.fmu.variables[base]
            if var.type == "String":
                self._check("fmi3SetString", slave.setString, [var.valueReference], [str(given[base])])
                continue
            from ..fmus.runtime.base import element_names
            els = element_names(base, _shape(var))
            starts = str(var.start or "").split()    # the elements not given keep their start
            if len(starts) != len(els) and any(e not in given for e in els):
                raise SimulationError(f"{self.name}: the FMU {self.fmu.model_identifier} gives no start "
                                      f"value for every element of {base}")
            values = [float(given.get(e, x)) for e, x in zip(els, starts or els)]   # type: ignore[arg-type]
            self._check("fmi3SetFloat64", slave.setFloat64, [var.valueReference], values)

    def enter_initialization(self, t0: float):
        slave = self._instance()
        self._check("fmi3EnterInitializationMode", slave.enterInitializationMode, None, float(t0))

    def exit_initialization(self):
        self._check("fmi3ExitInitializationMode", self._instance().exitInitializationMode)
        self._initialized = True

    def bind(self, outputs: np.ndarray, inputs: np.ndarray):
        """Precompute the raw calls on the given bus views (kept alive here)."""
        from fmpy.fmi3 import fmi3Boolean, fmi3Float64
        slave = self._instance()
        fn = slave._functions
        comp = slave.component
        dbl = ctypes.POINTER(ctypes.c_double)
        self._views = (outputs, inputs)
        nft = self.n_feedthrough
        self._vra: dict[str, ctypes.Array] = {}
        parts = {"out": (0, 0, 0, 0), "ft": (0, 0, 0, 0), "in": (0, 0, 0, 0)}

        def raw(kind, vrs, view):
            vr = (ctypes.c_uint * len(vrs))(*vrs)
            self._vra[kind] = vr
            parts[kind] = (ctypes.addressof(vr), len(vrs), view.ctypes.data, len(view))
            return vr

        def getter(kind, vrs, view):
            return functools.partial(fn["fmi3GetFloat64"], comp, raw(kind, vrs, view), len(vrs),
                                     view.ctypes.data_as(dbl), len(view))
        if self._vr_out:
            self.get_outputs = getter("out", self._vr_out, outputs[nft:])
        if self._vr_ft:
            self.get_feedthrough = getter("ft", self._vr_ft, outputs[:nft])
        if self._vr_in:
            self.set_inputs = functools.partial(fn["fmi3SetFloat64"], comp, raw("in", self._vr_in, inputs),
                                                len(self._vr_in), inputs.ctypes.data_as(dbl), len(inputs))
        # fmi3DoStep's four results (eventHandlingNeeded, terminateSimulation, earlyReturn,
        # lastSuccessfulTime): these FMUs have no event mode and never return early
        self._flags = (fmi3Boolean * 3)()
        self._last = fmi3Float64()
        flag = ctypes.sizeof(fmi3Boolean)
        base = ctypes.addressof(self._flags)
        ptrs = tuple(ctypes.cast(base + i * flag, ctypes.POINTER(fmi3Boolean)) for i in range(3))
        last = ctypes.pointer(self._last)
        step = fn["fmi3DoStep"]

        def do_step(t, h, no_set_prior, step=step, comp=comp, e=ptrs[0], s=ptrs[1], r=ptrs[2], last=last):
            return step(comp, t, h, no_set_prior, e, s, r, last)
        self.do_step = do_step
        addr = (lambda f: ctypes.cast(f, ctypes.c_void_p).value)
        self._row = ((int(comp), addr(fn["fmi3GetFloat64"]), addr(fn["fmi3SetFloat64"]), addr(step))
                     + parts["out"][:3] + parts["ft"][:3] + parts["in"][:3]
                     + (parts["out"][3], parts["ft"][3], parts["in"][3], base, ctypes.addressof(self._last)))

    def fmi_row(self) -> tuple:
        """As :meth:`FMUSlave.fmi_row`, then ``nValues`` of the other outputs, the feedthrough
        outputs and the inputs, and the addresses of fmi3DoStep's three flags and its
        lastSuccessfulTime (see :mod:`.compiled`)."""
        return self._row

    def terminate(self):
        if self._slave is not None and self._initialized and not self.failed:
            self._initialized = False
            self._slave.fmi3Terminate(self._slave.component)

    def free(self):
        if self._slave is not None:
            s, self._slave = self._slave, None
            self.get_outputs = self.get_feedthrough = self.set_inputs = self.do_step = _ok
            try:
                s.fmi3FreeInstance(s.component)
            finally:
                s.freeLibrary()
