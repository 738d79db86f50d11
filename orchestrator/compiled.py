"""The master's step as one compiled call over the FMUs' FMI functions, the interpreter lock held.

The Python algorithms (:mod:`.algorithm`) make every FMI call of a step through FMPy's ctypes
functions: per call a ctypes dispatch, and the interpreter lock released before it and taken
back after it (pythonfmu's wrapper takes it again inside). Here the same calls, in the same
order, are one :func:`numba.njit` function that calls the FMUs' C functions through their
addresses (a numba intrinsic emitting an indirect call; no C compiler at run time, the machine
code cached on disk by numba like the reference simulator's), holding the lock throughout.

A step is a *program*: rows ``(op, a, b)`` of an integer array, executed in order:

* ``GATHER a b``: ``inbus[dst[j]] = bus[src[j]]`` for ``j`` in ``a:b`` (the routing);
* ``SET i``, ``GET_FT i``, ``STEP i``, ``GET_OUT i``: ``fmi2SetReal`` of slave ``i``'s inputs,
  ``fmi2GetReal`` of its feedthrough outputs or of its other outputs, ``fmi2DoStep(t, h, 1)``,
  with the value-reference arrays and bus views :meth:`.slave.FMUSlave.bind` made; for an FMI 3.0
  slave (:class:`~.slave.FMU3Slave`) ``fmi3SetFloat64``, ``fmi3GetFloat64`` (with ``nValues``) and
  ``fmi3DoStep(t, h, true, ...)`` with the four result pointers the slave allocated. A table row
  says which (its last column), so one program can step FMUs of both versions.

:func:`program` has a :class:`~.algorithm.Jacobi` or :class:`~.algorithm.GaussSeidel`
step write its program from the very lists its Python path iterates, so both
make the same FMI calls in the same order, and the numbers are the same bits (a test runs
both). The first status above ``fmi2Warning`` stops the step where the Python path stops
(nothing after it is called) and is reported as the same :class:`~bipcons.errors.SlaveFailure`
(slave, call, status), so the messages and the partial results are the same too.

It applies to FMU slaves (:class:`~.slave.FMUSlave`) on a plain grid: no link effects, no
multi-rate periods, a bus of numbers (those keep the Python path, as do mock slaves).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from ..errors import SlaveFailure

__all__ = ["CompiledStep", "program", "supported", "warm", "GATHER", "SET", "GET_FT", "STEP", "GET_OUT"]

GATHER, SET, GET_FT, STEP, GET_OUT = range(5)
_CALL = {SET: "fmi2SetReal", GET_FT: "fmi2GetReal", STEP: "fmi2DoStep", GET_OUT: "fmi2GetReal"}
_CALL3 = {SET: "fmi3SetFloat64", GET_FT: "fmi3GetFloat64", STEP: "fmi3DoStep", GET_OUT: "fmi3GetFloat64"}
# columns of the slave table (FMUSlave.fmi_row): component, the three functions, then
# (value references, count, buffer) of the other outputs, the feedthrough outputs, the inputs;
# FMI 3.0 (FMU3Slave.fmi_row) adds nValues of the three, the address of fmi3DoStep's three flags
# and of its lastSuccessfulTime (zeros for FMI 2.0); the last column is the FMI version
_COLUMNS = ("comp", "get", "set", "step", "out_vr", "out_n", "out_buf", "ft_vr", "ft_n",
            "ft_buf", "in_vr", "in_n", "in_buf", "out_nv", "ft_nv", "in_nv", "flags", "last", "fmi")
_FMI = len(_COLUMNS) - 1

@intrinsic
def _fmi2_real(typingctx, fn, comp, vr, n, buf):
    """``fn(comp, vr, n, buf)`` for fmi2GetReal/fmi2SetReal at the address ``fn``."""
    sig = types.int32(types.intp, types.intp, types.intp, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        ptr = ir.IntType(8).as_pointer()
        size_t = context.get_value_type(types.uintp)
        fnty = ir.FunctionType(ir.IntType(32), [ptr, ptr, size_t, ptr])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(args[1], ptr), builder.inttoptr(args[2], ptr),
                                args[3], builder.inttoptr(args[4], ptr)])
    return sig, codegen


@intrinsic
def _fmi2_do_step(typingctx, fn, comp, t, h):
    """``fn(comp, t, h, fmi2True)`` for fmi2DoStep at the address ``fn``."""
    sig = types.int32(types.intp, types.intp, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(i32, [ptr, ir.DoubleType(), ir.DoubleType(), i32])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(args[1], ptr), args[2], args[3],
                                ir.Constant(i32, 1)])
    return sig, codegen


@intrinsic
def _fmi3_float64(typingctx, fn, comp, vr, n, buf, nv):
    """``fn(comp, vr, n, buf, nv)`` for fmi3GetFloat64/fmi3SetFloat64 at the address ``fn``."""
    sig = types.int32(types.intp, types.intp, types.intp, types.intp, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        ptr = ir.IntType(8).as_pointer()
        size_t = context.get_value_type(types.uintp)
        fnty = ir.FunctionType(ir.IntType(32), [ptr, ptr, size_t, ptr, size_t])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(args[1], ptr), builder.inttoptr(args[2], ptr),
                                args[3], builder.inttoptr(args[4], ptr), args[5]])
    return sig, codegen


@intrinsic
def _fmi3_do_step(typingctx, fn, comp, t, h, flags, last):
    """``fn(comp, t, h, true, &flags[0], &flags[1], &flags[2], last)`` for fmi3DoStep at ``fn``
    (the fmi3Boolean argument passed in a full 32-bit register: 1, whatever the callee reads)."""
    sig = types.int32(types.intp, types.intp, types.float64, types.float64, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(i32, [ptr, ir.DoubleType(), ir.DoubleType(), i32, ptr, ptr, ptr, ptr])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        flags = builder.inttoptr(args[4], ptr)
        one = ir.Constant(ir.IntType(64), 1)
        two = ir.Constant(ir.IntType(64), 2)
        return builder.call(f, [builder.inttoptr(args[1], ptr), args[2], args[3], ir.Constant(i32, 1),
                                flags, builder.gep(flags, [one]), builder.gep(flags, [two]),
                                builder.inttoptr(args[5], ptr)])
    return sig, codegen


@njit(cache=True)
def _run(ops, tab, dst, src, bus, inbus, t, h):
    """Execute the program ``ops`` (rows ``(op, a, b)``, see the module docstring) with the slave
    table ``tab`` (columns :data:`_COLUMNS`); ``(-1, 0)``, or ``(row, status)`` of the first call
    that returned a status above fmi2Warning (nothing after it is called)."""
    for r in range(ops.shape[0]):
        op, a, b = ops[r, 0], ops[r, 1], ops[r, 2]
        if op == 0:        # GATHER
            for j in range(a, b):
                inbus[dst[j]] = bus[src[j]]
            continue
        row = tab[a]
        # numba's stub types a call of an @intrinsic with the definition's typingctx argument,
        # which a call in nopython code never passes (numba supplies it): hence the ignores
        st: int
        if row[18] == 3:   # FMI 3.0
            if op == 1:
                st = _fmi3_float64(row[2], row[0], row[10], row[11], row[12], row[15])  # type: ignore[call-arg]
            elif op == 2:
                st = _fmi3_float64(row[1], row[0], row[7], row[8], row[9], row[14])  # type: ignore[call-arg]
            elif op == 3:
                st = _fmi3_do_step(row[3], row[0], t, h, row[16], row[17])  # type: ignore[call-arg]
            else:
                st = _fmi3_float64(row[1], row[0], row[4], row[5], row[6], row[13])  # type: ignore[call-arg]
        elif op == 1:      # SET
            st = _fmi2_real(row[2], row[0], row[10], row[11], row[12])  # type: ignore[call-arg]
        elif op == 2:      # GET_FT
            st = _fmi2_real(row[1], row[0], row[7], row[8], row[9])  # type: ignore[call-arg]
        elif op == 3:      # STEP
            st = _fmi2_do_step(row[3], row[0], t, h)  # type: ignore[call-arg]
        else:              # GET_OUT
            st = _fmi2_real(row[1], row[0], row[4], row[5], row[6])  # type: ignore[call-arg]
        if st > 1:
            return r, st
    return -1, 0


@njit(cache=True)
def _run_steps(ops, tab, dst, src, bus, inbus, t0, h, n_steps):
    """``n_steps`` steps of the program from ``t0`` (``t = t0 + k h``) and nothing else: no
    observer, no manipulator, no Python between the steps (the benchmarks' physical floor)."""
    for k in range(n_steps):
        r, st = _run(ops, tab, dst, src, bus, inbus, t0 + k * h, h)
        if r >= 0:
            return k, r, st
    return n_steps, -1, 0


def supported(ex) -> bool:
    """Whether the execution ``ex`` can be stepped by the compiled step: FMU slaves only, a bus
    of numbers, no link effects, no periods."""
    from .slave import FMU3Slave, FMUSlave
    return (all(type(s) in (FMUSlave, FMU3Slave) for s in ex.slaves) and ex.bus.ndim == 1
            and getattr(ex, "links", None) is None
            and not any(int(p) > 1 for p in (getattr(ex, "periods", None) or {}).values()))


def _table_row(s) -> tuple:
    """The slave's row of the table (:data:`_COLUMNS`)."""
    row = tuple(s.fmi_row())
    if len(row) == 13:                    # FMI 2.0
        return row + (0, 0, 0, 0, 0, 2)
    return row + (3,)


class _Writer:
    """Collects the program rows and the gather index pairs."""

    def __init__(self, index):
        self.rows, self.dst, self.src = [], [], []
        self._index = index          # slave -> its row in the table

    def gather(self, dst, src):
        dst, src = np.asarray(dst, dtype=np.intp).ravel(), np.asarray(src, dtype=np.intp).ravel()
        if len(dst):
            a = sum(len(d) for d in self.dst)
            self.dst.append(dst)
            self.src.append(src)
            self.rows.append((GATHER, a, a + len(dst)))

    def call(self, op, s):
        self.rows.append((op, self._index[s.name], 0))

    # the calls an algorithm's program is written with (one row each)
    def set_inputs(self, s):
        self.call(SET, s)

    def get_feedthrough(self, s):
        self.call(GET_FT, s)

    def do_step(self, s):
        self.call(STEP, s)

    def get_outputs(self, s):
        self.call(GET_OUT, s)


def program(algo, ex):
    """The program ``(ops, dst, src)`` of one step of ``algo`` (set up on ``ex``): the algorithm
    writes it (``algo.write_program(writer)``) from the lists its Python ``step`` iterates (see
    :mod:`.algorithm`), so the two cannot make different calls."""
    w = _Writer({s.name: i for i, s in enumerate(ex.slaves)})
    write = getattr(algo, "write_program", None)
    if write is None:
        raise TypeError(f"no compiled step for {type(algo).__name__}")
    write(w)
    ops = np.array(w.rows, dtype=np.intp).reshape(-1, 3)
    cat = (lambda parts: np.concatenate(parts) if parts else np.zeros(0, dtype=np.intp))
    return ops, cat(w.dst), cat(w.src)


class CompiledStep:
    """``step(t, h, k)`` of ``algo`` on ``ex`` as one compiled call (see the module docstring);
    raises the :class:`~bipcons.errors.SlaveFailure` the Python step would."""

    def __init__(self, algo, ex):
        self._ops, self._dst, self._src = program(algo, ex)
        self._tab = np.array([_table_row(s) for s in ex.slaves], dtype=np.intp).reshape(
            len(ex.slaves), len(_COLUMNS))
        self._slaves = list(ex.slaves)
        self._bus, self._inbus = ex.bus, ex.inbus

    def __call__(self, t: float, h: float, k: int = 0):
        r, st = _run(self._ops, self._tab, self._dst, self._src, self._bus, self._inbus,
                          t, h)
        if r >= 0:
            raise self._failure(r, st)

    def _failure(self, r: int, st: int) -> SlaveFailure:
        op, i, _ = self._ops[r]
        names = _CALL3 if self._tab[i, _FMI] == 3 else _CALL
        return SlaveFailure(self._slaves[i], names[int(op)], int(st))

    def run_steps(self, t0: float, h: float, n_steps: int) -> None:
        """``n_steps`` steps from ``t0`` in one compiled loop, nothing between them (what the
        benchmarks call the physical floor: the FMI calls alone)."""
        _k, r, st = _run_steps(self._ops, self._tab, self._dst, self._src, self._bus,
                               self._inbus, t0, h, n_steps)
        if r >= 0:
            raise self._failure(r, st)


def warm() -> None:
    """Load the compiled step's machine code (numba's on-disk cache, or compile it) for the
    argument types :class:`CompiledStep` passes (``intp`` program, table and routing, a
    ``float64`` bus), by a call on an empty program: no FMU is called. The first call in a
    process costs 0.40-0.44 s of CPU (measured 25 December: numba's typing and target
    registries, then the cached code); a process that forks sweep points
    (:data:`bipcons.sweep.pointproc.WARM_COMPILED`) makes it once for all of them. numba
    imports scipy on the way, whose BLAS starts its idle thread pool as numpy's does (a point
    would start it too)."""
    ops = np.zeros((0, 3), dtype=np.intp)
    index = np.zeros(0, dtype=np.intp)
    bus = np.zeros(0, dtype=np.float64)
    _run(ops, np.zeros((0, len(_COLUMNS)), dtype=np.intp), index, index.copy(), bus, bus.copy(), 0.0, 0.0)
