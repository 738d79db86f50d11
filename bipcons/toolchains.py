"""Run an exported ``.ssp`` (:mod:`bipcons.export`) in libcosim, ecos or bipcons' own master.

Every runner takes the *unzipped* archive folder and returns ``(t, Y, wall_s)``: the sample
times, the values of ``columns`` (``"component.variable"`` names, e.g. from
:func:`bipcons.export.record_columns`) at ``t = k * every * h`` for ``k = 0..``, and the wall
time of the stepping loop. :meth:`bipcons.results.SimResult.from_flat` turns them into a ``SimResult``.

* :func:`run_libcosim` (``libcosimpy``): loads the folder with ``CosimExecution.from_ssp_file``
  (the step from the ``osp:FixedStepAlgorithm`` annotation), reads values through a
  last-value observer. Its fixed-step algorithm reads all outputs after a step, then sets all
  inputs, then steps (declared feedthrough not ordered); time is int64 nanoseconds.
* :func:`run_ecos` (``ecospy``, needs Debian's ``libtbb12``): ``EcosSimulation(ssp_path=...)``;
  the same plain Jacobi order, time a running float sum.
* :func:`run_bipcons`: the folder read back with :func:`bipcons.export.read_ssd` and stepped by
  bipcons' master (:mod:`bipcons.orchestrator`), ``feedthrough=True`` (default: ``u`` read
  after the neighbour inputs are set) or ``False`` (libcosim's order).

libcosim and ecos load the FMUs into this process; pythonfmu's instances can corrupt the heap
at interpreter exit (PythonFMU#228): callers end such processes with ``os._exit`` (the CLI and
the test session do), or run these in a subprocess.
"""

from __future__ import annotations

import ctypes
import tempfile
import time as _time
from pathlib import Path

import numpy as np

from .errors import SimulationError
from .export import read_ssd

__all__ = ["RUNNERS", "run_bipcons", "run_ecos", "run_in_subprocess", "run_libcosim", "steps"]


def steps(t_end: float, h: float) -> int:
    """``t_end / h`` as an integer (refusing a horizon that is not a multiple of ``h``)."""
    from .timing import integer_ratio
    k = integer_ratio(t_end, h)
    if not k:
        raise SimulationError(f"t_end = {t_end:g} s is not a positive integer multiple of the "
                              f"step h = {h:g} s")
    return k


def _group(columns):
    """{component: [(column index, variable), ...]} in column order."""
    out = {}
    for i, ref in enumerate(columns):
        comp, _, var = ref.partition(".")
        out.setdefault(comp, []).append((i, var))
    return out


# --------------------------------------------------------------------------- libcosim
def run_libcosim(folder, columns, *, t_end: float, every: int = 1, step: float | None = None,
                 record: bool = True, osp: bool = False):
    """Run the unzipped .ssp ``folder`` in libcosim (see the module docstring).

    ``record=False`` runs ``simulate_until(t_end)`` in one call (for timing) and returns only
    the final sample. ``osp=True`` loads the folder's ``OspSystemStructure.xml`` instead of the
    .ssd (libcosim's own format; its step from ``BaseStepSize``).
    """
    from libcosimpy import CosimLogging
    from libcosimpy._internal import libcosimc
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel
    from libcosimpy.CosimObserver import CosimObserver

    CosimLogging.log_output_level(CosimLogLevel.ERROR)   # DEBUG to stdout otherwise
    sysm = read_ssd(folder)
    h = float(sysm.step if step is None else step)
    k_end = steps(t_end, h)
    h_ns = round(h * 1e9)
    if osp:
        ex = CosimExecution.from_osp_config_file(str(Path(folder)))
    else:
        ex = CosimExecution.from_ssp_file(str(Path(folder)), step_size=h_ns)
    obs = CosimObserver.create_last_value()
    if not ex.add_observer(obs):
        raise SimulationError("libcosim: could not add the observer")
    plan = []
    for comp, items in _group(columns).items():
        idx = ex.slave_index_from_instance_name(comp)
        refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
        missing = [var for _, var in items if var not in refs]
        if missing:
            raise SimulationError(f"libcosim: {comp} has no variable {missing[0]!r}")
        n = len(items)
        vr = (ctypes.c_uint32 * n)(*[refs[var] for _, var in items])
        out = (ctypes.c_double * n)()
        plan.append((idx, vr, n, out, np.array([i for i, _ in items], dtype=np.intp)))
    get = libcosimc().cosim_observer_slave_get_real
    get.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t,
                    ctypes.c_void_p]
    get.restype = ctypes.c_int
    optr = ctypes.cast(obs.ptr(), ctypes.c_void_p)

    def sample(row):
        for idx, vr, n, out, cols in plan:
            if get(optr, idx, vr, n, out) != 0:
                raise SimulationError(f"libcosim: reading slave {idx} failed")
            row[cols] = out[:]

    n_rows = k_end // every + 1 if record else 1
    Y = np.empty((n_rows, len(columns)))
    t = h * every * np.arange(n_rows) if record else np.array([k_end * h])
    if record:
        ts = CosimObserver.create_time_series()   # only for k = 0: libcosim initialises on
        if not ex.add_observer(ts):               # the first step, before which nothing reads
            raise SimulationError("libcosim: could not add the observer")
        from libcosimpy.CosimEnums import CosimVariableType
        for idx, vr, n, _, _ in plan:
            for j in range(n):
                ts.start_time_series(idx, vr[j], CosimVariableType.REAL)
    wall = _time.perf_counter()
    if not record:
        if not ex.simulate_until(round(k_end * h_ns)):
            raise SimulationError("libcosim: simulate_until failed")
        wall = _time.perf_counter() - wall
        sample(Y[0])
        return t, Y, wall
    step = ex.step
    for k in range(1, k_end + 1):
        if not step(1):
            raise SimulationError(f"libcosim: step {k} (t = {k * h:.6g} s) failed")
        if k == 1:   # before the observer's ring buffer drops step 0
            _first_sample(libcosimc(), ts, plan, Y[0])
        if k % every == 0:
            sample(Y[k // every])
    wall = _time.perf_counter() - wall
    return t, Y, wall


def _first_sample(lib, ts, plan, row):
    """The values at step 0 from a time-series observer (the Python wrapper trims step 0)."""
    f = lib.cosim_observer_slave_get_real_samples
    f.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32, ctypes.c_int64, ctypes.c_size_t,
                  ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    f.restype = ctypes.c_int64
    val, stp, tim = ctypes.c_double(), ctypes.c_int64(), ctypes.c_int64()
    ptr = ctypes.cast(ts.ptr(), ctypes.c_void_p)
    for idx, vr, n, _, cols in plan:
        for j in range(n):
            got = f(ptr, idx, vr[j], 0, 1, ctypes.byref(val), ctypes.byref(stp), ctypes.byref(tim))
            if got != 1 or stp.value != 0:
                raise SimulationError(f"libcosim: no sample at step 0 for slave {idx}")
            row[cols[j]] = val.value


# --------------------------------------------------------------------------- ecos
def run_ecos(folder, columns, *, t_end: float, every: int = 1, step: float | None = None,
             record: bool = True):
    """Run the unzipped .ssp ``folder`` in ecos (see the module docstring)."""
    from ecospy import EcosSimulation
    from ecospy.lib import dll
    sysm = read_ssd(folder)
    h = float(sysm.step if step is None else step)
    k_end = steps(t_end, h)
    sim = EcosSimulation(step_size=h, ssp_path=str(Path(folder)))
    try:
        sim.init(parameter_set=sysm.name)   # ecos applies only the sets named here
        get = dll.ecos_simulation_get_real
        ids = [ref.replace(".", "::", 1).encode() for ref in columns]
        val = ctypes.c_double()
        handle = sim.sim

        def sample(row):
            for j, ident in enumerate(ids):
                if not get(handle, ident, ctypes.byref(val)):
                    raise SimulationError(f"ecos: cannot read {columns[j]}")
                row[j] = val.value
        n_rows = k_end // every + 1 if record else 1
        Y = np.empty((n_rows, len(columns)))
        t = h * every * np.arange(n_rows) if record else np.array([k_end * h])
        if record:
            sample(Y[0])
        wall = _time.perf_counter()
        if not record:
            sim.step(k_end)
            wall = _time.perf_counter() - wall
            sample(Y[0])
            return t, Y, wall
        for k in range(1, k_end + 1):
            sim.step(1)
            if k % every == 0:
                sample(Y[k // every])
        return t, Y, _time.perf_counter() - wall
    finally:
        sim.terminate()


# --------------------------------------------------------------------------- bipcons' master
class _File:
    """An FMU file as the key the orchestrator's engine expects of an FMU spec."""

    def __init__(self, path):
        self.path = Path(path)

    def model_identifier(self) -> str:
        return self.path.stem

    def __hash__(self):
        return hash(self.path)

    def __eq__(self, other):
        return isinstance(other, _File) and other.path == self.path


class _Net:
    def __init__(self, instances, connections):
        self.instances, self.connections, self.signals = instances, connections, {}


class _Instance:
    def __init__(self, c):
        self.name, self.spec = c.name, _File(c.spec)
        self.parameters, self.inputs, self.outputs = c.parameters, c.inputs, c.outputs


class NanosecondTimes:
    """Wrap an algorithm so the slaves get libcosim's times: ``t_k`` from int64 nanoseconds
    (``k h_ns 1e-9``) and ``h_k = (t_{k+1} - t_k)`` in ns, converted (not the float grid)."""

    def __init__(self, inner, h: float):
        self.inner, self.name = inner, inner.name
        self._h, self._h_ns = h, round(h * 1e9)

    def setup(self, ex):
        self.inner.setup(ex)

    def step(self, t, h, *rest):
        k = round(t / self._h)
        a, b = k * self._h_ns, (k + 1) * self._h_ns
        self.inner.step(a * 1e-9, (b - a) * 1e-9, *rest)


def run_bipcons(folder, columns, *, t_end: float, every: int = 1, step: float | None = None,
                feedthrough: bool = True, divergence_bound: float = 1e6,
                nanosecond_times: bool = False):
    """Run the unzipped .ssp ``folder`` with bipcons' master (Jacobi).

    ``feedthrough=True``: the follower's ``u`` is read after its neighbour inputs are set
    (bipcons' default); ``False``: all outputs after the step, then all inputs (libcosim's order).
    ``nanosecond_times``: hand the FMUs libcosim's times (:class:`NanosecondTimes`), to measure
    what those cost the FMUs with everything else equal.
    """
    from .orchestrator import algorithm as alg
    from .orchestrator.observers import DivergenceMonitor, Recorder
    from .orchestrator.run import execute
    sysm = read_ssd(folder)
    if any(f is not None and f != 1.0 for _, _, f in sysm.connections):
        raise SimulationError(f"{folder}: bipcons' master does not apply LinearTransformation "
                              "(export without signed_edges)")
    h = float(sysm.step if step is None else step)
    k_end = steps(t_end, h)
    insts = [_Instance(c) for c in sysm.components]
    net = _Net(insts, [(a, b) for a, b, _ in sysm.connections])
    paths = {i.spec: i.spec.path for i in insts}
    rec = Recorder(list(columns), every=every, capacity=k_end // every + 1)
    algo = alg.Jacobi(feedthrough=feedthrough)
    if nanosecond_times:
        algo = NanosecondTimes(algo, h)
    wall = execute(net, paths, step=h, k_end=k_end, algorithm=algo,
                   observers=[DivergenceMonitor(divergence_bound), rec])
    return rec.t[:rec.n].copy(), rec.data[:rec.n].copy(), wall


# --------------------------------------------------------------------------- subprocess entry
RUNNERS = {"libcosim": run_libcosim, "ecos": run_ecos, "bipcons": run_bipcons}


def run_in_subprocess(host: str, folder, scenario_path, *, t_end: float, every: int = 1,
                      step: float | None = None, timeout: float = 1800.0, **options):
    """Run ``host`` on the unzipped .ssp in a fresh interpreter (a crash of a third-party
    master, or pythonfmu's heap problem at exit, cannot take the caller down). Returns
    ``(t, Y, wall_s, columns)``; raises :class:`SimulationError` with the child's stderr."""
    import json
    import subprocess
    import sys
    with tempfile.TemporaryDirectory(prefix="bipcons_host_") as tmp:
        out = Path(tmp) / "out.npz"
        args = dict(host=host, folder=str(folder), scenario=str(scenario_path), t_end=t_end,
                    every=every, step=step, out=str(out), options=options)
        p = subprocess.run([sys.executable, "-m", "bipcons.toolchains", json.dumps(args)],
                           capture_output=True, text=True, timeout=timeout, check=False)
        if p.returncode != 0 or not out.is_file():
            tail = " | ".join((p.stderr or p.stdout).strip().splitlines()[-3:])
            raise SimulationError(f"{host} run failed (exit {p.returncode}): {tail}")
        z = np.load(out)
        return z["t"], z["Y"], float(z["wall"]), [str(c) for c in z["columns"]]


def _main(argv) -> int:
    import json
    import os
    import sys

    from .export import record_columns
    from .scenario import load
    a = json.loads(argv[0])
    cols = [c for v in record_columns(load(a["scenario"])).values() for c in v]
    try:
        t, Y, wall = RUNNERS[a["host"]](a["folder"], cols, t_end=a["t_end"], every=a["every"],
                                       step=a["step"], **a["options"])
        np.savez(a["out"], t=t, Y=Y, wall=wall, columns=np.array(cols))
        code = 0
    except Exception as e:  # noqa: BLE001 - reported to the parent on stderr
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)   # skip teardown: pythonfmu can corrupt the heap at exit (PythonFMU#228)


if __name__ == "__main__":
    import sys
    _main(sys.argv[1:])
