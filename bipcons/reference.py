"""The reference simulator: the whole closed loop as one ODE, fixed-step RK4 (the oracle).

State: the leader ``x_0`` and, for every follower, ``x_i, xh_i, zh_i, xh0_i, th_i, c_i``. The
right-hand side (:func:`closed_loop_rhs`) composes the functions of :mod:`bipcons.dynamics` (SPEC
sections 2-5) for all followers at once; numba compiles it into the RK4 loop (via
:mod:`bipcons._jit`). Inputs that depend on time only (``u_0(t)``, ``phi_0(t)``, the faults) are
evaluated in numpy on the RK4 half-step grid, a chunk at a time, so the jitted loop never calls
back into Python.

What is recorded is the table :data:`bipcons.signals.SERIES`: the loop writes the series of
:data:`RECORDED` (the state blocks and the algebraic ``fh, u, f`` at each sample) into buffers
made from the table; any other registered series is derived from them afterwards (its
``derive``). The loop keeps the state as one flat vector (stage states are views of slices of a
work vector) and is compiled with plain ``@njit`` and cached on disk (``cache=True``, keyed also
on the sources of ``dynamics`` and ``_jit``). It works on unowned views of its arguments
(:func:`_unowned`: numba's ``carray`` over cffi's ``from_buffer``, both public), on which the many
reference-count updates of the dynamics functions are no-ops: that alone makes it about 3x
faster. What it costs is the dynamics functions' own work: ~49 small arrays allocated per
right-hand side.

One compiled loop serves every scenario with the same agent dimensions (the shape of every
parameter matrix); the follower count ``N`` and the leader-observer form stay run-time values
(:func:`_loop_for`). The dimensions are compile-time constants of the loop (closure variables),
and every array the dynamics functions see has a constant inner shape (the views are ``carray``
views of a given shape, not reshapes). So LLVM, after inlining the dynamics functions, keeps only
the kernels' branch for these dimensions and drops the broadcasting checks of numpy's operators
on the small axes: a quarter of the machine code of the loop written for any shape, compiled in
less than half the time, and faster (``bench/reference.py`` measures both).

``dt <= 2e-3`` is enforced: the consensus loop of the paper's example is about 475 rad/s and a
literal RK4 diverges for ``dt >= 5e-3`` (SPEC section 7).
"""

from __future__ import annotations

import hashlib
import inspect
import time as _time
from pathlib import Path
from typing import Callable

import cffi
import numpy as np
from numba import carray, njit
from numba.extending import register_jitable

from . import _jit, dynamics, interrupt, signals
from .budget import check_recording, recorded_columns
from .dynamics import (
    adaptive_gain_rhs,
    cap_gain,
    control_law,
    fault_estimate,
    leader_error_central,
    leader_error_distributed,
    leader_observer_rhs,
    leader_rhs,
    local_error,
    observer_rhs,
    output,
    plant_rhs,
)
from .errors import DivergenceError, Interrupted, SimulationError
from .profiles import evaluate_vector
from .renames import keywords
from .results import SimResult, versions
from .timing import MAX_REFERENCE_DT, integer_ratio, too_many_steps

__all__ = ["simulate", "grid", "closed_loop_rhs", "rk4_numpy", "MAX_DT", "RECORDED"]

MAX_DT = MAX_REFERENCE_DT

#: the series the jitted loop records, in the order of its ``rec_*`` arguments
RECORDED = ("x0", "x", "xh", "fh", "xh0", "theta_hat", "c", "u", "f")


def closed_loop_rhs(p, ptr, idx, w, g, d, central, x0, x, xh, zh, xh0, th, c, u0, phi0, f):
    """Time derivatives of the closed loop and the control ``u`` (SPEC sections 2-5).

    Plain numpy, callable as is (``bench/reference.py`` times it so); the RK4 loop runs the same
    function compiled.
    """
    fh = fault_estimate(p, xh, zh)
    phi = local_error(ptr, idx, w, g, d, xh, xh, xh0)
    u = control_law(p, c, phi, fh, d, th, phi0)
    dx0 = leader_rhs(p, x0, u0)
    dx = plant_rhs(p, x, u, f)
    dxh, dzh = observer_rhs(p, xh, zh, u, output(p, x))
    if central:
        eps = leader_error_central(x0, xh0)
    else:
        eps = leader_error_distributed(ptr, idx, w, g, x0, xh0, xh0)
    dxh0, dth = leader_observer_rhs(p, xh0, th, phi0, eps)
    dc = adaptive_gain_rhs(p, phi)
    return dx0, dx, dxh, dzh, dxh0, dth, dc, u


def rk4_numpy(scenario, n_steps: int) -> list[np.ndarray]:
    """``n_steps`` plain-numpy RK4 steps of :func:`closed_loop_rhs` from the initial state.

    Returns the final ``[x0, x, xh, zh, xh0, th, c]``. Slow (the dynamics run as numpy, not
    compiled): it is the check on the jitted loop (tests) and the baseline of ``bench/reference.py``.
    """
    dt = scenario.dt
    p = scenario.params()
    ptr, idx, w = scenario.graph.csr()
    g, d = np.asarray(scenario.graph.g, float), np.asarray(scenario.d, float)
    central = scenario.gains.leader_observer == "central"
    ini = scenario.initial
    y = [np.array(v, dtype=float) for v in
         (scenario.leader.x0, ini.x, ini.xh, ini.zh, ini.xh0, ini.theta_hat, ini.c)]
    tt = np.arange(2 * n_steps + 1) * (0.5 * dt)
    PHI0 = scenario.leader.phi0(tt)
    U0, F = PHI0 @ scenario.leader.theta0, scenario.fault_values(tt)

    def rhs(state, a):
        x0, x, xh, zh, xh0, th, c = state
        return closed_loop_rhs(p, ptr, idx, w, g, d, central, x0, x, xh, zh, xh0, th, c, U0[a], PHI0[a], F[a])[:7]

    for k in range(n_steps):
        a = 2 * k
        k1 = rhs(y, a)
        k2 = rhs([v + 0.5 * dt * kv for v, kv in zip(y, k1)], a + 1)
        k3 = rhs([v + 0.5 * dt * kv for v, kv in zip(y, k2)], a + 1)
        k4 = rhs([v + dt * kv for v, kv in zip(y, k3)], a + 2)
        y = [v + (dt / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
             for v, a1, a2, a3, a4 in zip(y, k1, k2, k3, k4)]
        y[6] = cap_gain(p, y[6])
    return y


# the same function for the RK4 loop: numba inlines it there before typing (the dynamics functions
# it calls are compiled on their own, then inlined by LLVM: see bipcons._jit)
_closed_loop_rhs = njit(inline="always")(closed_loop_rhs)


_FFI = cffi.FFI()


@njit(inline="always")
def _unowned(a, shape):
    """A C-contiguous view of shape ``shape`` of the memory of ``a`` (C-contiguous, with as many
    elements) that does not own (or reference-count) it: numba's ``carray`` over cffi's
    ``from_buffer`` (both public). Reference counting an owned array is an atomic
    read-modify-write, and the dynamics functions take hundreds of references per call; on an
    unowned array, and every view of it, these are no-ops. The caller keeps ``a`` alive.

    Compile-time constants in ``shape`` are constants of the view's shape and strides for LLVM
    (a ``reshape`` computes its strides in a call LLVM cannot see into)."""
    return carray(_FFI.from_buffer(a), shape)


@njit(inline="always")
def _put(dst, off, src):
    """``dst[off:off + src.size] = src.ravel()`` (src C-contiguous) without numba's broadcasting."""
    s = _unowned(src, (src.size,))
    for i in range(s.size):
        dst[off + i] = s[i]


def _build_rk4_chunk(fingerprint: int, shapes: tuple):
    """The jitted RK4 loop for parameter matrices of the shapes ``shapes[:10]`` (in the order of
    :class:`~.dynamics.Params`) and agent dimensions ``shapes[10] = (n, q, r, m)``, for any
    follower count and either leader-observer form.

    Closure variables are compile-time constants of the loop and part of numba's cache key, so
    each combination is compiled (and cached on disk) once. numba's on-disk cache checks only
    the file defining a function (this one), not what it calls; ``fingerprint`` (of
    :mod:`.dynamics` and :mod:`._jit`, see :func:`_fingerprint`) is a closure variable for that
    reason: editing the equations or the kernels recompiles instead of reusing stale machine
    code."""
    (s_A, s_B, s_C, s_E, s_Ebar, s_K, s_Lbar, s_K1, s_BtP1, s_BtP2), (n, q, r, m) = \
        shapes[:10], shapes[10]

    @njit(cache=True)
    def _rk4_chunk(p, ptr, idx, w, g, d, central, dims, dt, n_steps, every, bound, Y, work,
                   f, U0, PHI0, FU, fidx, rec_x0, rec_x, rec_xh, rec_fh, rec_xh0, rec_th, rec_c,
                   rec_u, rec_f, rec_start):
        """Advance the flat state ``Y`` (layout: :func:`_offsets`) ``n_steps`` RK4 steps in place;
        ``work`` (5, Y.size) and ``f`` (N, q) are scratch space.

        ``U0, PHI0, FU`` hold the inputs at the half steps ``t_k + j dt / 2`` (j = 0 .. 2 n_steps);
        ``FU`` the distinct fault signals only: follower i has ``FU[:, fidx[i]]``.
        The states at steps ``k = 0, every, 2 every, .. n_steps`` (with their ``fh, u, f``) are
        written into the flat ``rec_*`` arrays as sample ``rec_start + k // every``. Returns the
        number of steps done: fewer than ``n_steps`` when x0, x, xh or c left ``bound`` or became
        non-finite.

        ``closed_loop_rhs`` has one call site (the stage loop), so its code is there once; the
        stage states are views of one work vector, so only the dynamics functions allocate.
        """
        fingerprint  # noqa: B018  (makes it a closure variable: see _build_rk4_chunk)
        N = dims[0]  # n, q, r, m are the closure's constants
        o_x, o_xh, o_zh, o_xh0, o_th, o_c, size = _offsets(N, n, q, r, m)
        # unowned views of the arguments (the caller owns them until this returns), of constant
        # inner shapes (the caller checked the shapes: _loop_for, _check_inputs)
        p = dynamics.Params(_unowned(p.A, s_A), _unowned(p.B, s_B), _unowned(p.C, s_C),
                            _unowned(p.E, s_E), _unowned(p.Ebar, s_Ebar), _unowned(p.K, s_K),
                            _unowned(p.Lbar, s_Lbar), _unowned(p.K1, s_K1),
                            _unowned(p.BtP1, s_BtP1), _unowned(p.BtP2, s_BtP2),
                            p.rho, p.tau1, p.alpha1, p.tau2, p.sign, p.c_max)
        ptr, idx, w = _unowned(ptr, ptr.shape), _unowned(idx, idx.shape), _unowned(w, w.shape)
        g, d, fidx = _unowned(g, (N,)), _unowned(d, (N,)), _unowned(fidx, (N,))
        Y, work, f = _unowned(Y, (size,)), _unowned(work, (5, size)), _unowned(f, (N, q))
        U0 = _unowned(U0, (U0.shape[0], m))
        PHI0 = _unowned(PHI0, (PHI0.shape[0], r))
        FU = _unowned(FU, (FU.shape[0], FU.shape[1], q))
        Z = work[0]
        K = work[1:]
        # the stage state's blocks: views of Z made once (Z is rewritten in place every stage)
        x0 = _unowned(Z[0:n], (n,))
        x = _unowned(Z[o_x:o_xh], (N, n))
        xh = _unowned(Z[o_xh:o_zh], (N, n))
        zh = _unowned(Z[o_zh:o_xh0], (N, q))
        xh0 = _unowned(Z[o_xh0:o_th], (N, n))
        th = _unowned(Z[o_th:o_c], (N, r, m))
        c = _unowned(Z[o_c:size], (N,))
        for k in range(n_steps + 1):
            for st in range(4):
                if st == 0:
                    for i in range(size):
                        Z[i] = Y[i]
                else:
                    h = dt if st == 3 else 0.5 * dt
                    Kp = K[st - 1]
                    for i in range(size):
                        Z[i] = Y[i] + h * Kp[i]
                a = 2 * k + (st + 1) // 2
                if st != 2:  # stages 2 and 3 share the half step
                    for i in range(N):
                        for jq in range(q):
                            f[i, jq] = FU[a, fidx[i], jq]
                dx0, dx, dxh, dzh, dxh0, dth, dc, u = _closed_loop_rhs(
                    p, ptr, idx, w, g, d, central, x0, x, xh, zh, xh0, th, c, U0[a], PHI0[a], f)
                Ks = K[st]
                _put(Ks, 0, dx0)
                _put(Ks, o_x, dx)
                _put(Ks, o_xh, dxh)
                _put(Ks, o_zh, dzh)
                _put(Ks, o_xh0, dxh0)
                _put(Ks, o_th, dth)
                _put(Ks, o_c, dc)
                if st == 0 and k % every == 0:
                    j = rec_start + k // every
                    _put(rec_x0, j * n, x0)
                    _put(rec_x, j * N * n, x)
                    _put(rec_xh, j * N * n, xh)
                    _put(rec_fh, j * N * q, fault_estimate(p, xh, zh))
                    _put(rec_xh0, j * N * n, xh0)
                    _put(rec_th, j * N * r * m, th)
                    _put(rec_c, j * N, c)
                    _put(rec_u, j * N * m, u)
                    _put(rec_f, j * N * q, f)
                if k == n_steps:
                    return n_steps
            s = dt / 6.0
            K1, K2, K3, K4 = K[0], K[1], K[2], K[3]
            for i in range(size):
                Y[i] += s * (K1[i] + 2.0 * K2[i] + 2.0 * K3[i] + K4[i])
            if p.c_max < np.inf:  # gains.c_max: the law projected after the step
                _put(Y, o_c, cap_gain(p, Y[o_c:size]))
            for i in range(size):  # every state; 'not <=' also catches NaN
                if not (abs(Y[i]) <= bound):
                    return k
        return n_steps

    return _rk4_chunk


def _fingerprint() -> int:
    """A 60-bit hash of the sources compiled into the RK4 loop besides this file."""
    h = hashlib.sha256()
    for mod in (dynamics, _jit):
        h.update(Path(inspect.getfile(mod)).read_bytes())
    return int(h.hexdigest()[:15], 16)


_FINGERPRINT = _fingerprint()
#: the parameter matrices of :class:`~.dynamics.Params`, in its order (their shapes key the loop)
_MATRICES = ("A", "B", "C", "E", "Ebar", "K", "Lbar", "K1", "BtP1", "BtP2")
_LOOPS: dict = {}  # shapes -> the RK4 loop built for them


def _loop_for(p, dims):
    """The RK4 loop for the shapes of ``p``'s matrices and the dimensions ``dims = (N, n, q, r,
    m)`` (any ``N``): built once per process, compiled by numba on its first call or loaded from
    numba's disk cache."""
    shapes = tuple(tuple(int(v) for v in np.shape(getattr(p, name))) for name in _MATRICES)
    shapes += (tuple(int(v) for v in dims[1:]),)
    loop = _LOOPS.get(shapes)
    if loop is None:
        loop = _LOOPS[shapes] = _build_rk4_chunk(_FINGERPRINT, shapes)
    return loop


def _check_inputs(U0, PHI0, FU, fidx, dims) -> None:
    """The loop views its inputs with the compiled inner shapes and indexes ``FU`` by ``fidx``
    unchecked: refuse anything else."""
    N, n, q, r, m = dims
    rows = U0.shape[0]
    if (U0.shape != (rows, m) or PHI0.shape != (rows, r) or FU.ndim != 3 or FU.shape[0] != rows
            or FU.shape[2] != q or fidx.shape != (N,)
            or (N and not 0 <= fidx.min() <= fidx.max() < FU.shape[1])):
        raise SimulationError(f"inputs of inconsistent shapes: u_0 {U0.shape}, phi_0 {PHI0.shape}, "
                              f"faults {FU.shape} for N = {N}, m = {m}, r = {r}, q = {q}")


@register_jitable
def _offsets(N, n, q, r, m):
    """Flat state ``[x0 | x | xh | zh | xh0 | th | c]``: start of each block after x0, and size."""
    o_x = n
    o_xh = o_x + N * n
    o_zh = o_xh + N * n
    o_xh0 = o_zh + N * q
    o_th = o_xh0 + N * n
    o_c = o_th + N * r * m
    return o_x, o_xh, o_zh, o_xh0, o_th, o_c, o_c + N


@keywords(step="dt")
def simulate(scenario, *, t_end: float | None = None, dt: float | None = None,
             output_interval: float | None = None,
             progress: Callable[[int, int], None] | None = None,
             chunk_steps: int = 20000) -> SimResult:
    """Simulate the scenario's closed loop with fixed-step RK4 and return a :class:`SimResult`.

    Parameters
    ----------
    scenario : bipcons.scenario.Scenario
    t_end, dt, output_interval : float, optional
        Override the scenario's horizon, RK4 step ``dt`` (``<= 2e-3``; default
        ``reference.dt``) and recording interval (an integer multiple of the step; default:
        the scenario's communication output interval).
    progress : callable, optional
        Called as ``progress(steps_done, steps_total)`` after each chunk (a progress bar).

    Raises
    ------
    SimulationError
        Bad step settings.
    DivergenceError
        A state left ``communication.divergence_bound`` or became non-finite; ``.result``
        holds the samples up to the last good one.
    Interrupted
        A signal recorded by :func:`bipcons.interrupt.deferred` arrived: the run stops at the
        end of the current chunk (chunks are sized to about :data:`CHUNK_WALL` s of wall time);
        ``.result`` holds the samples up to there (``status="interrupted"``).
    """
    t_end, dt, every_t, n_steps, every = grid(scenario, t_end, dt, output_interval)
    run = _Run(scenario, t_end=t_end, dt=dt, every_t=every_t, n_steps=n_steps, every=every,
               chunk_steps=chunk_steps)
    return run.march(progress)


class _Run:
    """One reference run: the compiled RK4 loop with its fixed arguments, the flat state ``Y``
    it advances in place, its scratch space, the recording buffers and the fault table; it
    steps in chunks of whole recording intervals (:meth:`march`)."""

    def __init__(self, scenario, *, t_end: float, dt: float, every_t: float, n_steps: int,
                 every: int, chunk_steps: int):
        self.scenario = scenario
        self.t_end, self.dt, self.every_t, self.n_steps, self.every = t_end, dt, every_t, n_steps, every
        self.args, self.Y = _kernel_arguments(scenario, dt)
        self.dims = N, n, q, r, m = self.args[7]
        self.work = np.empty((5, self.Y.size))  # RK4 stage state and the four stage derivatives
        self.f = np.empty((N, q))  # the faults at a stage
        self.K = n_steps // every + 1
        self.rec, self.flat = _recording(scenario, self.K, t_end=t_end, every_t=every_t)
        self.bound = float(scenario.communication.divergence_bound)
        self.unique, self.fidx = _fault_table(scenario)
        distinct = len(self.fidx if self.unique is None else self.unique)
        self.chunk = _chunk_cap(every, chunk_steps, r + m + distinct * q)
        self.wall = 0.0   # set when stepping starts: wall_s leaves the compilation out

    def inputs(self, done: int, todo: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``u_0, phi_0`` and the faults of steps ``done .. done + todo`` (:func:`_inputs`),
        checked against the loop's shapes."""
        U0, PHI0, FU = _inputs(self.scenario, self.unique, done, todo, self.dt)
        _check_inputs(U0, PHI0, FU, self.fidx, self.dims)
        return U0, PHI0, FU

    def march(self, progress: Callable[[int, int], None] | None) -> SimResult:
        """Compile (or load) the loop, record sample 0, then step to the horizon in chunks
        sized to about :data:`CHUNK_WALL` s, stopping early for a signal or a divergence."""
        every, n_steps = self.every, self.n_steps
        inputs = self.inputs(0, min(self.chunk, n_steps))
        loop = _loop_for(self.args[0], self.dims)

        def advance(steps: int, inputs: tuple, sample: int) -> int:
            """Up to ``steps`` steps recorded from sample ``sample`` on; the steps made."""
            return loop(*self.args, steps, every, self.bound, self.Y, self.work, self.f, *inputs,
                        self.fidx, *self.flat, sample)

        advance(0, inputs, 0)   # compiles (or loads from the cache) once per process; records sample 0
        self.wall = _time.perf_counter()
        done = 0
        size = min(self.chunk, max(every, (_FIRST_CHUNK // every) * every))  # grows to ~CHUNK_WALL s
        while done < n_steps:
            sig = interrupt.requested()
            if sig is not None:
                raise self.interrupted(sig, done)
            todo = min(size, n_steps - done)
            if done:  # the first chunk reuses the inputs of the compiling call (as long or longer)
                inputs = self.inputs(done, todo)
            t_chunk = _time.perf_counter()
            got = advance(todo, inputs, done // every)
            if got < todo:
                raise self.diverged(done + got)
            done += todo
            size = _next_chunk(size, _time.perf_counter() - t_chunk, every, self.chunk)
            if progress is not None:
                progress(done, n_steps)
        return self.result(self.K, self.meta())

    def meta(self) -> dict:
        """The result's metadata, ``wall_s`` counted from the start of stepping."""
        return _meta(self.scenario, self.dt, self.t_end, self.every_t,
                     _time.perf_counter() - self.wall)

    def result(self, kept: int, meta: dict, *, status: str = "complete", message: str = "") -> SimResult:
        """The first ``kept`` samples as a :class:`SimResult`."""
        return _result(self.scenario, self.rec, kept, self.every_t, meta, status=status,
                       message=message)

    def interrupted(self, sig: int, done: int) -> Interrupted:
        """The error of the run stopped by signal ``sig`` after ``done`` steps, with its samples."""
        t = done * self.dt
        meta = self.meta()
        meta["t_reached"] = t
        msg = f"interrupted by {interrupt.signal_name(sig)} at t = {t:.3f} s"
        return Interrupted(msg, signal=sig, time=t, result=self.result(
            done // self.every + 1, meta, status="interrupted", message=msg))

    def diverged(self, good: int) -> DivergenceError:
        """The error of the run whose state left the bound in the step after ``good`` good
        steps, with the samples up to the last good one."""
        t = (good + 1) * self.dt
        kept = good // self.every + 1
        msg = (f"t = {t:.3f} s: the reference diverged: {_offender(self.Y, self.dims, self.bound)}; "
               f"results up to t = {(kept - 1) * self.every_t:.3f} s kept")
        return DivergenceError(msg, time=t, result=self.result(
            kept, self.meta(), status="diverged", message=msg))


def _recording(scenario, K: int, *, t_end: float, every_t: float) -> tuple[dict, list]:
    """Buffers for ``K`` samples of every :data:`RECORDED` series (checked against the
    recording budget) and their flat views, in the order of the loop's ``rec_*`` arguments."""
    check_recording(K, recorded_columns(scenario), t_end=t_end, output_interval=every_t,
                    interval_option="communication.output_interval in the scenario")
    sdims = scenario.dims
    rec = {name: np.empty(signals.get(name).array_shape(sdims, K)) for name in RECORDED}
    return rec, [rec[name].reshape(-1) for name in RECORDED]


def _chunk_cap(every: int, chunk_steps: int, values: int) -> int:
    """The most steps of one chunk: whole recording intervals, at most ``chunk_steps``, and
    inputs (``values`` per half step, two half steps per step) of about :data:`_INPUT_BYTES`."""
    per_step = 2 * 8 * values
    return max(every, (min(chunk_steps, _INPUT_BYTES // per_step) // every) * every)


def grid(scenario, t_end, dt, output_interval) -> tuple[float, float, float, int, int]:
    """The reference's grid for ``scenario`` with these overrides (``None``: the scenario's):
    ``(t_end, dt, output interval, steps, steps per sample)``, checked (SimulationError)."""
    t_end = float(scenario.t_end if t_end is None else t_end)
    dt = float(scenario.dt if dt is None else dt)
    every_t = float(scenario.communication.output_interval if output_interval is None
                    else output_interval)
    if not (0 < dt <= MAX_DT):
        raise SimulationError(
            f"reference dt = {dt:g} is too large: fixed-step RK4 needs dt <= {MAX_DT:g} "
            "(the consensus loop is about 475 rad/s)" if dt > 0 else f"reference dt = {dt:g} must be > 0")
    why = too_many_steps(t_end, dt, what="t_end", step="the RK4 step dt")
    if why:
        raise SimulationError(why)
    n_steps = _ratio(t_end, dt, "t_end", "dt")
    every = _ratio(every_t, dt, "output_interval", "dt")
    if n_steps % every:
        raise SimulationError(f"t_end = {t_end:g} is not a multiple of output_interval = {every_t:g}")
    return t_end, dt, every_t, n_steps, every


def _kernel_arguments(scenario, dt: float):
    """The fixed arguments of the RK4 loop ``(p, ptr, idx, w, g, d, central, dims, dt)`` and the
    initial flat state ``Y`` (layout :func:`_offsets`).

    Uniform argument types, so that one numba specialisation serves every scenario of the loop's
    dimensions: writeable
    (scenario arrays may be read-only, a different numba type), C-contiguous float64 / int64."""
    p = scenario.params()
    p = p._replace(**{name: np.array(v, dtype=float, order="C") for name, v in zip(p._fields, p)
                      if isinstance(v, np.ndarray)})
    ptr, idx, w = scenario.graph.csr()
    ptr, idx = (np.array(v, dtype=np.int64, order="C") for v in (ptr, idx))
    w, g, d = (np.array(v, dtype=float, order="C") for v in (w, scenario.graph.g, scenario.d))
    central = scenario.gains.leader_observer == "central"
    ini = scenario.initial
    N, n = np.shape(ini.x)
    q, (r, m) = np.shape(ini.zh)[1], np.shape(ini.theta_hat)[1:]
    dims = (int(N), int(n), int(q), int(r), int(m))
    # the flat state [x0 | x | xh | zh | xh0 | theta_hat | c], advanced in place by the loop
    Y = np.concatenate([np.ravel(np.asarray(v, dtype=float)) for v in
                        (scenario.leader.x0, ini.x, ini.xh, ini.zh, ini.xh0, ini.theta_hat, ini.c)])
    if Y.size != _offsets(*dims)[-1] or ptr.shape != (N + 1,) or g.shape != (N,) \
            or d.shape != (N,):
        raise SimulationError("initial states, graph and partition have inconsistent shapes")
    return (p, ptr, idx, w, g, d, central, dims, dt), Y


def _result(scenario, rec: dict, K: int, every_t: float, meta: dict, *,
            status: str = "complete", message: str = "") -> SimResult:
    """The first ``K`` recorded samples as a SimResult; series the loop does not record are
    derived from those it does (their ``derive`` in :data:`bipcons.signals.SERIES`)."""
    series = {name: a[:K] for name, a in rec.items()}
    for s in signals.SERIES:
        if s.name not in series:
            if s.derive is None:
                raise SimulationError(f"series {s.name!r} is neither recorded by the reference "
                                      "loop nor derivable (give it a derive function)")
            series[s.name] = np.asarray(s.derive(series, scenario))
    return SimResult(t=np.arange(K) * every_t, d=np.asarray(scenario.d), meta=meta,
                     status=status, message=message, **series)


_INPUT_BYTES = 16 << 20
CHUNK_WALL = 0.25      # [s] target wall time of a chunk: how soon a signal is noticed
_FIRST_CHUNK = 2000    # steps of the first timed chunk


def _next_chunk(size: int, elapsed: float, every: int, cap: int) -> int:
    """The next chunk's steps (whole recording intervals, <= ``cap``): aimed at CHUNK_WALL s,
    growing at most 4x at a time."""
    want = size * 4 if elapsed <= 0 else int(size * min(4.0, CHUNK_WALL / elapsed))
    return int(min(cap, max(every, (want // every) * every)))


# the blocks of the flat state, named as the co-simulation names them (instance.variable)
_BLOCKS = (("leader", "x0"), ("plant", "x"), ("follower", "xh"), ("follower", "zh"),
           ("follower", "xh0"), ("follower", "theta_hat"), ("follower", "c"))


def _offender(Y: np.ndarray, dims, bound: float) -> str:
    """Name the first entry of the flat state that is non-finite or beyond ``bound``."""
    N, n, q, r, m = dims
    shapes = ((n,), (N, n), (N, n), (N, q), (N, n), (N, r, m), (N,))
    o = 0
    for (inst, var), shape in zip(_BLOCKS, shapes):
        size = int(np.prod(shape))
        block = Y[o:o + size].reshape(shape)
        o += size
        bad = np.argwhere(~(np.abs(block) <= bound))
        if len(bad):
            ix = [int(v) for v in bad[0]]
            value = float(block[tuple(ix)])
            if inst == "leader":
                name = f"leader.{var}[{ix[0] + 1}]"
            else:
                name = f"{inst}{ix[0] + 1}.{var}" + (
                    f"[{','.join(str(v + 1) for v in ix[1:])}]" if len(ix) > 1 else "")
            what = "is not finite" if not np.isfinite(value) else f"exceeds the divergence bound {bound:g}"
            return f"{name} = {value:.3g} {what}"
    return f"a state exceeds the divergence bound {bound:g} or is not finite"


def _fault_table(scenario):
    """The distinct fault signals and, for each follower, the index of its own: many followers of
    a large graph share a few profiles, which are then evaluated once (``None``: evaluate every
    follower's, through ``scenario.fault_values``)."""
    n = len(scenario.faults)
    try:
        unique = list(dict.fromkeys(scenario.faults))
    except TypeError:  # unhashable profiles
        unique = None
    if unique is None or len(unique) == n:
        return None, np.arange(n, dtype=np.int64)
    return unique, np.array([unique.index(fi) for fi in scenario.faults], dtype=np.int64)


def _inputs(scenario, unique, done: int, todo: int, dt: float):
    """``u_0, phi_0`` and the distinct fault signals on the RK4 half-step grid ``t_k + j dt / 2``
    of steps ``done .. done + todo`` (j = 0 .. 2 todo), as C-contiguous float64 arrays."""
    tt = (2 * done + np.arange(2 * todo + 1)) * (0.5 * dt)
    PHI0 = np.ascontiguousarray(scenario.leader.phi0(tt), dtype=float)
    U0 = np.ascontiguousarray(PHI0 @ scenario.leader.theta0, dtype=float)
    FU = (scenario.fault_values(tt) if unique is None
          else np.stack([evaluate_vector(fi, tt) for fi in unique], axis=-2))
    return U0, PHI0, np.ascontiguousarray(FU, dtype=float)


def _ratio(a: float, b: float, na: str, nb: str) -> int:
    k = integer_ratio(a, b)
    if not k:
        raise SimulationError(f"{na} = {a:g} is not a positive integer multiple of {nb} = {b:g}")
    return k


def _meta(scenario, dt, t_end, every_t, wall) -> dict:
    return {"engine": "reference", "integrator": "rk4", "dt": dt, "t_end": t_end,
            "output_interval": every_t, "scenario": scenario.name, "scenario_path": scenario.path,
            "leader_observer": scenario.gains.leader_observer,
            "observer_sign": scenario.gains.observer_sign, "wall_s": wall, "versions": versions()}
