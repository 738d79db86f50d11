"""The FMI 3.0 wrapper of the bipcons slaves (pythonfmu3): one array variable per declared array.

The slaves of :mod:`.slaves` declare their variables and compute their steps once, as FMI 2.0
slaves of pythonfmu (:class:`~.base.ArraySlave`: one Real per array element). An FMI 3.0 FMU of
the same kind is :class:`Front`, a pythonfmu3 slave that holds one instance of that class (the
*core*) and does nothing of its own but translate:

* every array the core declares (``A``, ``x``, ``theta_hat``...) is one ``Float64`` variable with
  its ``Dimension`` elements (scalars stay scalars), with the same causality, variability,
  description and start values; every string parameter one ``String``; their value references
  are 0, 1, ... in declaration order; then the independent variable ``time`` (pythonfmu3 does not
  declare one, and FMI 3.0 requires exactly one);
* ``fmi3GetFloat64``/``fmi3SetFloat64`` of a list of arrays are the core's ``get_real``/
  ``set_real`` of their elements, in order (a master's list of consecutive arrays is one
  contiguous run of elements: the core's one-slice path); ``nValues`` must be the number of
  elements (else the call is refused, nothing set);
* the lifecycle calls go to the core unchanged (``do_step``: the core's True, or False for a
  refused step, as pythonfmu3's result with status ``fmi3OK`` or ``fmi3Discard``).

The core's numerics, checks and messages are the FMI 2.0 ones; a message that names an FMI 2.0
function names its FMI 3.0 counterpart here (:data:`RENAMED`).

Start time: pythonfmu3's ``fmi3EnterInitializationMode`` drops ``startTime`` (it never calls
``setup_experiment``). bipcons' loader in front of the library (:mod:`bipcons.fmus.loader`)
passes it by setting the undeclared value reference :data:`START_TIME_VR` before it enters
initialisation mode. Without the loader the FMU starts at the model description's
``DefaultExperiment`` start time (0 without one), and a first ``fmi3DoStep`` from another time is
refused with a message saying so, never stepped from the wrong initial outputs.

The step past the first one: bipcons' loader calls :meth:`Front._step_fast` itself instead of
pythonfmu3's ``fmi3DoStep`` (which reads the result through four attribute look-ups with fresh
strings, 345 ns a step). It answers a step that succeeded with no message queued; any other
outcome (a refused step, a message, an exception) is stored and the loader then calls
pythonfmu3's ``fmi3DoStep``, which this slave answers with the stored outcome, stepping nothing
again: messages, ``fmi3Discard`` and ``fmi3Fatal`` stay pythonfmu3's. The loader finds the
instance through :meth:`Front._claim` (the one made last on its thread) right after pythonfmu3
made it.

``fmi3GetFloat64``/``fmi3SetFloat64`` the same way (:meth:`Front._loader_calls`): pythonfmu3's
wrapper makes every call through ``PyObject_CallMethod`` with the method's name and four fresh
strings for its log queue, then this slave's method translates the value references. The
loader instead asks :meth:`Front._io_elements` once per list of value references for the core's
element value references (kept by the loader, compared with the host's list at every call) and
then calls the core's ``get_real``/``set_real`` with them itself: the FMI 2.0 FMU's call, on the
same values. A call that raises or queues a message is stored (:meth:`Front._io_stash`) and
pythonfmu3's function called, which this slave answers with the stored outcome (nothing is read
or set twice), so the messages and statuses stay pythonfmu3's. A list with the independent
variable ``time`` goes through pythonfmu3.

Every entry point pythonfmu3's C++ wrapper calls catches what escapes it (:func:`_escaping`: the
wrapper releases its references to the class, the instance and the log queue on an exception and
again when the instance is freed, as pythonfmu 0.7's does); the types this FMU has no variable of
(Int32, Int64, UInt64, Boolean) are refused with a message naming the value reference.
"""

from __future__ import annotations

import ctypes
import threading
import weakref

from pythonfmu3 import (
    Dimension,
    Float64,
    Fmi3Causality,
    Fmi3Slave,
    Fmi3Status,
    Fmi3StepResult,
    Fmi3Variability,
    String,
)

__all__ = ["Front", "START_TIME_VR", "RENAMED"]

START_TIME_VR = 0x7FFFFFF0      # set by the loader before fmi3EnterInitializationMode: startTime
# (pythonfmu3 hands value references to Python as C ints: below 2**31)
TIME = "time"                   # the independent variable
RENAMED = (("fmi2SetReal", "fmi3SetFloat64"), ("fmi2GetReal", "fmi3GetFloat64"),
           ("fmi2SetString", "fmi3SetString"), ("fmi2DoStep", "fmi3DoStep"),
           ("fmi2Discard", "fmi3Discard"), ("fmi2ExitInitializationMode", "fmi3ExitInitializationMode"),
           ("fmi2GetRealStatus(fmi2LastSuccessfulTime)", "lastSuccessfulTime"))

_incref = ctypes.pythonapi.Py_IncRef
_incref.argtypes = [ctypes.py_object]
_incref.restype = None

# what do_step returns: pythonfmu3 reads ``status`` and ``terminateSimulation`` from it (looking
# them up on a bool raises and clears two AttributeErrors per step)
_STEPPED = Fmi3StepResult(status=Fmi3Status.ok)
_REFUSED = Fmi3StepResult(status=Fmi3Status.discard)

# thread id -> the Front made last on that thread (bipcons' loader claims it: Front._claim)
_BORN: dict[int, weakref.ref] = {}

_CAUSALITY = {"parameter": Fmi3Causality.parameter, "input": Fmi3Causality.input,
              "output": Fmi3Causality.output}
_VARIABILITY = {"fixed": Fmi3Variability.fixed, "continuous": Fmi3Variability.continuous}


def _escaping(front) -> None:
    """pythonfmu3's wrapper releases one reference each to the class, the instance and the log
    queue when an exception leaves a call, and again when the instance is freed: one more each."""
    for obj in (type(front), front, front.log_queue):
        _incref(obj)


def _renamed(text: str) -> str:
    for old, new in RENAMED:
        text = text.replace(old, new)
    return text


def _rethrow(front, e: BaseException, *, again: bool = False):
    """The exception ``e`` with its message in FMI 3.0 names (the same type when it can be);
    the first call takes the references the wrapper will release (:func:`_escaping`)."""
    if not again:
        _escaping(front)
    text = _renamed(str(e))
    if text == str(e) or not isinstance(e, (ValueError, TypeError, KeyError, RuntimeError)):
        return e
    return type(e)(text)


def _name(enum_value) -> str:
    return getattr(enum_value, "name", str(enum_value))


class Front(Fmi3Slave):
    """An FMI 3.0 slave in front of one bipcons FMI 2.0 slave (``CORE``, set by the generated
    module together with the default start time ``T0``); see the module docstring."""

    CORE: type
    T0 = 0.0
    author = "bipcons"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        core = self._core = self.CORE(instance_name=kwargs["instance_name"],
                                      resources=kwargs.get("resources"), visible=kwargs.get("visible", False))
        core.log = self._relay                  # the core's messages go to this FMU's log
        self.description = getattr(core, "description", None)
        self.author, self.license = core.author, core.license
        self._t0 = float(self.T0)
        self._t0_given = False
        self._stepped = False
        # front vr -> the core's element value references (a list), or a string's core vr
        self._reals: dict[int, list[int]] = {}
        self._strs: dict[int, int] = {}
        groups: list[tuple[int, str]] = [(vr0, name) for name, (vr0, _) in core._arrays.items()]
        groups += [(vr, var.name) for vr, var in core.vars.items() if var.name in core._strings]
        for vr0, name in sorted(groups):
            var = core.vars[vr0]
            causality, variability = _CAUSALITY[_name(var.causality)], _VARIABILITY[_name(var.variability)]
            vr = len(self.vars)
            if name in core._strings:
                self.register_variable(String(name, causality=causality, variability=variability,
                                              description=var.description, start=core._strings[name]))
                self._strs[vr] = vr0
                continue
            _, shape = core._arrays[name]
            a, b = core.span(name)
            dims = [Dimension(start=str(s)) for s in shape]
            start = None
            if causality != Fmi3Causality.output:
                start = core._v[a:b] if shape else core._v[a]
            self.register_variable(Float64(name, causality=causality, variability=variability,
                                           description=var.description, dimensions=dims, start=start))
            self._reals[vr] = list(range(a, b))
        self._time_vr = len(self.vars)
        self.register_variable(Float64(TIME, causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous,
                                       description="simulation time"))
        self._known: dict[int, tuple[list, list]] = {}   # first vr -> (vrs, element vrs)
        self._outcome = None        # a step taken by _step_fast that pythonfmu3's call must report
        self._io_outcome = None     # a get/set the loader made that pythonfmu3's call must report
        self._bind_fast_paths()
        _BORN[threading.get_ident()] = weakref.ref(self)

    @staticmethod
    def _claim():
        """The instance made last on this thread (once), for bipcons' loader; None if none."""
        ref = _BORN.pop(threading.get_ident(), None)
        return ref() if ref is not None else None

    def _step_fast(self, current_time, step_size) -> int:
        """fmi3DoStep for bipcons' loader, past the first step: 0 when the step succeeded with
        nothing to say (the loader answers fmi3OK); -2 when it was taken with another outcome
        (stored: the loader calls pythonfmu3's fmi3DoStep, answered with it); -1 when it was not
        taken (the first step, or an outcome not yet reported: pythonfmu3's call steps)."""
        if not self._stepped or self._outcome is not None:
            return -1
        try:
            ok = self._core.do_step(current_time, step_size)
        except BaseException as e:  # noqa: BLE001 - raised again from pythonfmu3's call, as if from it
            self._outcome = e
            return -2
        if ok and not self.log_queue:
            return 0
        self._outcome = _STEPPED if ok else _REFUSED
        return -2

    def _loader_calls(self) -> tuple:
        """For bipcons' loader: the calls it makes itself (the module docstring): the step past
        the first one, the core's get_real and set_real, then :meth:`_io_elements`,
        :meth:`_io_stash` and the log queue pythonfmu3's wrapper empties after each call."""
        core = self._core
        return self._step_fast, core.get_real, core.set_real, self._io_elements, self._io_stash, self.log_queue

    def _io_elements(self, vrs):
        """For bipcons' loader: a new list of the core's element value references of the Float64
        arrays ``vrs`` (which the loader checked: variables of this FMU, settable for a set), or
        None when a call on ``vrs`` must go through pythonfmu3 (the independent variable among them)."""
        vrs = list(vrs)
        if not vrs or self._time_vr in vrs or any(vr not in self._reals for vr in vrs):
            return None
        return [e for vr in vrs for e in self._reals[vr]]

    def _io_stash(self, outcome) -> None:
        """For bipcons' loader: the outcome of a get or set it made (the values read, True for a
        set, or the exception raised), answered to pythonfmu3's call that follows."""
        self._io_outcome = outcome

    def _io_take(self):
        """The stored outcome of the loader's get or set (:meth:`_io_stash`), reported once."""
        outcome, self._io_outcome = self._io_outcome, None
        if isinstance(outcome, BaseException):
            raise _rethrow(self, outcome) from None
        return outcome

    def _bind_fast_paths(self) -> None:
        """Per-instance closures for the calls a master makes every step (pythonfmu3 looks the
        method up on the instance first): a value-reference list asked for before is one dict
        lookup and one list comparison, then the core's call; anything else goes the general
        way (the methods of the class)."""
        known, core = self._known, self._core
        core_get, core_set, core_step = core.get_real, core.set_real, core.do_step
        slow_get, slow_set, slow_step = Front.get_float64, Front.set_float64, Front.do_step

        def get_float64(vrs):
            if self._io_outcome is not None:        # read by the loader: reported, not read again
                return self._io_take()
            k = known.get(vrs[0]) if vrs else None
            if k is None or k[0] != vrs:
                return slow_get(self, vrs)
            try:
                return core_get(k[1])
            except BaseException as e:
                if _rethrow(self, e) is e:
                    raise
                raise _rethrow(self, e, again=True) from None

        def set_float64(vrs, values):
            if self._io_outcome is not None:        # set by the loader: reported, not set again
                self._io_take()
                return None
            k = known.get(vrs[0]) if vrs else None
            if k is None or k[0] != vrs or len(values) != len(k[1]):
                return slow_set(self, vrs, values)
            try:
                core_set(k[1], values)
            except BaseException as e:
                if _rethrow(self, e) is e:
                    raise
                raise _rethrow(self, e, again=True) from None

        def stepped(current_time, step_size):
            outcome = self._outcome
            if outcome is not None:        # taken by _step_fast: reported, not stepped again
                self._outcome = None
                if isinstance(outcome, BaseException):
                    raise _rethrow(self, outcome) from None
                return outcome
            try:
                return _STEPPED if core_step(current_time, step_size) else _REFUSED
            except BaseException as e:
                if _rethrow(self, e) is e:
                    raise
                raise _rethrow(self, e, again=True) from None

        def do_step(current_time, step_size):
            # the first step checks the start time (the class's method), then every step is the
            # core's alone: this closure replaces itself
            result = slow_step(self, current_time, step_size)
            if self._stepped:
                self.do_step = stepped  # type: ignore[method-assign]
            return result
        self.get_float64, self.set_float64, self.do_step = get_float64, set_float64, do_step  # type: ignore[method-assign]

    # ------------------------------------------------------------------ helpers
    def _relay(self, msg, status=Fmi3Status.ok, category=None, debug=False):
        self.log(_renamed(str(msg)), Fmi3Status(int(status)), category, bool(debug))

    def _elements(self, vrs, fn: str) -> list:
        """The core's element value references of the Float64 arrays ``vrs`` (remembered under
        the first one: a master asks for the same lists every step)."""
        if type(vrs) is list and vrs:
            known = self._known.get(vrs[0])
            if known is not None and known[0] == vrs:
                return known[1]
        out: list[int] = []
        for vr in vrs:
            els = self._reals.get(vr)
            if els is None:
                what = ("the independent variable time" if vr == self._time_vr else
                        "a String variable" if vr in self._strs else "not a variable of this FMU")
                raise ValueError(f"{self.instance_name}: {fn}: value reference {vr} is {what}: "
                                 "call refused (nothing was set or read)")
            out += els
        if type(vrs) is list and vrs:
            self._known[vrs[0]] = (list(vrs), out)
        return out

    # ------------------------------------------------------------------ Float64, String
    def get_float64(self, vrs):
        try:
            if self._time_vr in vrs:            # time alone, or among the arrays
                core = self._core
                out: list = []
                for vr in vrs:
                    out += [core._t] if vr == self._time_vr else core.get_real(self._elements([vr], "fmi3GetFloat64"))
                return out
            return self._core.get_real(self._elements(vrs, "fmi3GetFloat64"))
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None

    def set_float64(self, vrs, values):
        try:
            if len(vrs) == 1 and vrs[0] == START_TIME_VR:
                if self._core._running or self._core._init_phase:
                    raise ValueError(f"{self.instance_name}: the start time can be given only before "
                                     "fmi3EnterInitializationMode")
                self._t0, self._t0_given = float(values[0]), True
                return
            els = self._elements(vrs, "fmi3SetFloat64")
            if len(values) != len(els):
                raise ValueError(f"{self.instance_name}: fmi3SetFloat64: {len(values)} values for "
                                 f"{len(els)} array elements of value references {list(vrs)}: call "
                                 "refused (nothing was set)")
            self._core.set_real(els, values)
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None

    def _string_vrs(self, vrs, fn: str) -> list:
        out = []
        for vr in vrs:
            if vr not in self._strs:
                raise ValueError(f"{self.instance_name}: {fn}: value reference {vr} is not a String "
                                 "variable of this FMU: call refused")
            out.append(self._strs[vr])
        return out

    def get_string(self, vrs):
        try:
            return self._core.get_string(self._string_vrs(vrs, "fmi3GetString"))
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None

    def set_string(self, vrs, values):
        try:
            core_vrs = self._string_vrs(vrs, "fmi3SetString")
            if len(values) != len(core_vrs):
                raise ValueError(f"{self.instance_name}: fmi3SetString: {len(values)} values for "
                                 f"{len(core_vrs)} variables: call refused (nothing was set)")
            self._core.set_string(core_vrs, list(values))
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None

    # ------------------------------------------------------------------ lifecycle
    def enter_initialization_mode(self):
        try:
            self._core.setup_experiment(self._t0)
            self._core.enter_initialization_mode()
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None

    def exit_initialization_mode(self):
        try:
            self._core.exit_initialization_mode()
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None

    def do_step(self, current_time, step_size):
        try:
            if not self._stepped:
                self._stepped = True
                if not self._t0_given and current_time != self._t0:
                    self._core._refused = (
                        f"{self.instance_name}: fmi3DoStep from t = {current_time!r}: the FMU was "
                        f"initialised at t = {self._t0!r} (pythonfmu3 drops the startTime of "
                        "fmi3EnterInitializationMode; bipcons' loader passes it)")
                    self.log(self._core._refused, Fmi3Status.error)
                    return _REFUSED
            return _STEPPED if self._core.do_step(current_time, step_size) else _REFUSED
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None

    def terminate(self):
        try:
            self._core.terminate()
        except BaseException as e:
            if _rethrow(self, e) is e:
                raise
            raise _rethrow(self, e, again=True) from None


def _refused(type_name: str, setter: bool):
    fn = f"fmi3{'Set' if setter else 'Get'}{type_name}"

    def method(self, vrs, *values):
        try:
            raise ValueError(f"{self.instance_name}: {fn}: this FMU has no {type_name} variable "
                             f"(value references {list(vrs)}): call refused")
        except BaseException:
            _escaping(self)
            raise
    method.__name__ = f"{'set' if setter else 'get'}_{type_name.lower()}"
    return method


for _type in ("Int32", "Int64", "UInt64", "Boolean"):
    setattr(Front, f"get_{_type.lower()}", _refused(_type, False))
    setattr(Front, f"set_{_type.lower()}", _refused(_type, True))
