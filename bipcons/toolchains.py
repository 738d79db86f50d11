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
* :func:`run_fmpy`: FMPy's ``simulate_ssp`` on the archive, no parameter set (its rows realigned;
  ``initial_exchange=True`` adds the exchange before the first step that FMPy leaves out).
* :func:`run_container`: the network as one FMU (:func:`bipcons.container.export_fmu`) in
  ``fmpy.simulate_fmu``; ``columns`` are then the container's output names.

Hosts with no Python in them, run as programs with ``PATH`` as their only environment
(:data:`BARE_ENV`): :func:`run_ecos_cli` (ecospy's ``ecos`` program), :func:`run_c_host` (the
C host of ``tests/hosts/fmi2_host.c``; :func:`run_c_host3` its FMI 3.0 twin, ``fmi3_host.c``)
and :func:`run_cosim_c` (libcosim's C library from
``tests/hosts/cosim_host.c``); the last two take the compiled program.

libcosim and ecos load the FMUs into this process; pythonfmu's instances can corrupt the heap
at interpreter exit (PythonFMU#228): callers end such processes with ``os._exit`` (the CLI and
the test session do), or run these in a subprocess.
"""

from __future__ import annotations

import ctypes
import os
import time as _time
from pathlib import Path
from typing import Any

import numpy as np

from . import interrupt
from .errors import SimulationError
from .export import read_ssd

__all__ = ["BARE_ENV", "RUNNERS", "ecos_program", "run_bipcons", "run_c_host", "run_c_host3", "run_container",
           "run_cosim_c", "run_ecos", "run_ecos_cli", "run_fmpy", "run_in_subprocess",
           "run_libcosim", "steps"]

#: the environment of the hosts without Python: what ``env -i PATH=/usr/bin:/bin`` leaves, plus
#: the caller's OpenBLAS kernel selection (``OPENBLAS_CORETYPE``, ``OPENBLAS_L2_SIZE``, ...) when
#: it has one: those pick the kernels numpy's OpenBLAS computes with inside the FMUs (not the
#: interpreter), and the same bits need the same kernel (numpy 2.4's OpenBLAS picks another
#: kernel than OPENBLAS_CORETYPE=Haswell on an AVX-512 machine: 1.3e-13 apart over 1 s of the paper)
BARE_ENV = {"PATH": "/usr/bin:/bin", **{k: v for k, v in os.environ.items() if k.startswith("OPENBLAS_")}}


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
    out: dict[str, list[tuple[int, str]]] = {}
    for i, ref in enumerate(columns):
        comp, _, var = ref.partition(".")
        out.setdefault(comp, []).append((i, var))
    return out


# --------------------------------------------------------------------------- libcosim
def run_libcosim(folder, columns, *, t_end: float, every: int = 1, h: float | None = None,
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
    h = float(sysm.h if h is None else h)
    k_end = steps(t_end, h)
    h_ns = round(h * 1e9)
    if osp:
        ex = CosimExecution.from_osp_config_file(str(Path(folder)))
    else:
        ex = CosimExecution.from_ssp_file(str(Path(folder)), step_size=h_ns)
    plan, sample = _libcosim_reader(ex, columns)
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
def _libcosim_reader(ex, columns):
    """``(plan, sample)``: the value references of ``columns`` per slave of the libcosim
    execution ``ex``, and ``sample(row)`` that reads them all into ``row`` through a
    last-value observer (one C call per slave)."""
    from libcosimpy._internal import libcosimc
    from libcosimpy.CosimObserver import CosimObserver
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
    sample.observer = obs   # type: ignore[attr-defined]  # alive as long as the reader: its C side is read
    return plan, sample


def run_ecos(folder, columns, *, t_end: float, every: int = 1, h: float | None = None,
             record: bool = True, parameter_set: bool = True):
    """Run the unzipped .ssp ``folder`` in ecos (see the module docstring); ``parameter_set``:
    apply the archive's .ssv sets (``init(parameter_set=<name>)``), or none (the FMUs' own
    start values)."""
    from ecospy import EcosSimulation
    from ecospy.lib import dll
    sysm = read_ssd(folder)
    h = float(sysm.h if h is None else h)
    k_end = steps(t_end, h)
    sim = EcosSimulation(step_size=h, ssp_path=str(Path(folder)))
    try:
        if parameter_set:
            sim.init(parameter_set=sysm.name)   # ecos applies only the sets named here
        else:
            sim.init()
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


def run_bipcons(folder, columns, *, t_end: float, every: int = 1, h: float | None = None,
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
    h = float(sysm.h if h is None else h)
    k_end = steps(t_end, h)
    insts = [_Instance(c) for c in sysm.components]
    net = _Net(insts, [(a, b) for a, b, _ in sysm.connections])
    paths = {i.spec: i.spec.path for i in insts}
    rec = Recorder(list(columns), every=every, capacity=k_end // every + 1)
    algo: Any = alg.Jacobi(feedthrough=feedthrough)
    if nanosecond_times:
        algo = NanosecondTimes(algo, h)
    wall = execute(net, paths, h=h, k_end=k_end, algorithm=algo,
                   observers=[DivergenceMonitor(divergence_bound), rec])
    return rec.t[:rec.n].copy(), rec.data[:rec.n].copy(), wall


# --------------------------------------------------------------------------- FMPy
_FMPY_ROW_SHIFT = 1      # simulate_ssp's row k holds the values after step k + 1


def run_fmpy(ssp, columns, *, t_end: float, every: int = 1, h: float | None = None,
             initial_exchange: bool = False):
    """FMPy's ``simulate_ssp`` on the zipped archive ``ssp``, no parameter set.

    Its rows are one step late (row k holds the values after step k + 1, at its time t_k) and
    it steps while its running sum of ``h`` is below ``t_end``: the samples returned are the
    values after steps ``1..t_end/h`` (every ``every``-th) at their true times. It has no row
    for t0, and gives every input 0.0 over the first step (it never reads the outputs after
    initialisation); ``initial_exchange=True`` sets each input from its source output before
    the first step instead, which is what the other masters do.
    """
    import zipfile
    from xml.etree import ElementTree as ET

    import fmpy.ssp.simulation as S

    from .export import OSP_NS
    with zipfile.ZipFile(ssp) as z:
        root = ET.fromstring(z.read("SystemStructure.ssd"))
    fsa = root.find(f".//{{{OSP_NS}}}FixedStepAlgorithm")
    base = None if fsa is None else fsa.get("baseStepSize")
    if h is None and base is None:
        raise SimulationError(f"{ssp}: no osp:FixedStepAlgorithm baseStepSize in the .ssd")
    h = float(h if h is not None else str(base))
    k_end = steps(t_end, h)
    saved = S.get_connections, S.do_step
    if initial_exchange:
        conns: list = []
        first = [True]

        def recording(system):
            conns[:] = saved[0](system)
            return conns

        def stepping(component, time, step_size):
            if first[0]:
                first[0] = False
                for start, end in conns:
                    end.value = S.get_value(start.parent, start.name)
            saved[1](component, time, step_size)
        S.get_connections, S.do_step = recording, stepping
    try:
        wall = _time.perf_counter()
        r = S.simulate_ssp(str(ssp), stop_time=t_end, step_size=h)
        wall = _time.perf_counter() - wall
    finally:
        S.get_connections, S.do_step = saved
    rows = np.arange(every - _FMPY_ROW_SHIFT, k_end, every)
    Y = np.stack([r[c][rows] for c in columns], axis=1)
    return (rows + _FMPY_ROW_SHIFT) * h, Y, wall


def run_container(fmu, columns, *, t_end: float, every: int = 1, h: float | None = None):
    """The network as one FMU in ``fmpy.simulate_fmu`` (``columns``: its output names; an FMI 3.0
    container's are arrays, each flattened row-major into as many columns); the samples at
    ``t = k * every * h``, ``k = 0..``, with ``h`` its DefaultExperiment step."""
    import fmpy
    md = fmpy.read_model_description(str(fmu))
    h = float(h if h is not None else md.defaultExperiment.stepSize)
    steps(t_end, h)
    wall = _time.perf_counter()
    r = fmpy.simulate_fmu(str(fmu), stop_time=t_end, step_size=h, output_interval=every * h,
                          output=list(columns))
    wall = _time.perf_counter() - wall
    K = len(r["time"])
    return np.asarray(r["time"]), np.concatenate([np.asarray(r[c]).reshape(K, -1) for c in columns], axis=1), wall


# --------------------------------------------------------------------------- hosts without Python
def ecos_program(dest) -> tuple[Path, str]:
    """ecospy's ``ecos`` program copied into ``dest`` (with its run bit) and the folder of the
    TBB library it needs; :class:`SimulationError` when ecospy or Debian's libtbb12 is missing."""
    import importlib.util
    import shutil
    import subprocess
    spec = importlib.util.find_spec("ecospy")
    if spec is None or spec.origin is None:
        raise SimulationError("ecospy is not installed (pip install ecospy)")
    p = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, check=False)
    tbb = [line.split("=>")[-1].strip() for line in p.stdout.splitlines() if "libtbb.so.12 " in line]
    if not tbb:
        raise SimulationError("ecos needs Debian's libtbb12 (apt-get install libtbb12)")
    src, dest = Path(spec.origin).parent / "binaries", Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("ecos", "proxyfmu", "libecosc.so"):
        shutil.copyfile(src / name, dest / name)
        (dest / name).chmod(0o755)
    return dest / "ecos", str(Path(tbb[0]).parent)


def _ecos_config(columns, every: int, path: Path) -> None:
    """ecos' CSV configuration: exactly ``columns``, every ``every``-th step."""
    by: dict = {}
    for col in columns:
        comp, _, var = col.partition(".")
        by.setdefault(comp, []).append(var)
    rows = "\n".join(f'    <ecos:component name="{comp}">'
                     + "".join(f'<ecos:variable name="{v}"/>' for v in names) + "</ecos:component>"
                     for comp, names in by.items())
    path.write_text('<?xml version="1.0" encoding="UTF-8"?>\n<ecos:CsvConfig xmlns:ecos='
                    '"http://github.com/Ecos-platform/libecos/resources/schema/CsvConfig" '
                    f'decimationFactor="{every}">\n  <ecos:components>\n{rows}\n'
                    "  </ecos:components>\n</ecos:CsvConfig>\n")


def run_ecos_cli(ssp, columns, *, t_end: float, every: int = 1, h: float | None = None,
                 workdir, timeout: float = 1800.0):
    """ecospy's ``ecos simulate`` program (C++, no Python) on the zipped archive ``ssp``, no
    ``--parameterSet``, with ``PATH`` and the TBB folder as its only environment. Returns its
    CSV (6 decimals, as ecos prints) and the simulation's wall time as ecos reports it. ecos dies with
    SIGFPE for fewer than 10 steps (its progress report): ``t_end`` must be >= 10 h."""
    import subprocess

    from .export import read_ssd, unzip
    workdir = Path(workdir)
    exe, tbb = ecos_program(workdir / "ecos")
    with interrupt.temporary_directory(prefix="bipcons_ecos_") as tmp:
        name = read_ssd(unzip(ssp, Path(tmp) / "x")).name
        h = float(h if h is not None else read_ssd(Path(tmp) / "x").h)
    steps(t_end, h)
    _ecos_config(columns, every, workdir / "csv.xml")
    out = workdir / f"{name}.csv"
    out.unlink(missing_ok=True)
    wall = _time.perf_counter()
    p = subprocess.run([str(exe), "simulate", "--path", str(ssp), "--stopTime", repr(t_end),
                        "--stepSize", repr(h), "--csvConfig", str(workdir / "csv.xml")],
                       cwd=workdir, env={**BARE_ENV, "LD_LIBRARY_PATH": tbb}, capture_output=True,
                       text=True, timeout=timeout, check=False)
    wall = _time.perf_counter() - wall
    if p.returncode != 0 or not out.is_file():
        tail = " | ".join((p.stderr or p.stdout).strip().splitlines()[-3:])
        raise SimulationError(f"ecos simulate failed (exit {p.returncode}): {tail}")
    import re
    reports = re.findall(r"100% complete, simulated [0-9.]+s in ([0-9.]+)s", p.stdout)
    if reports:     # its own report: the simulation alone, without loading and unzipping
        wall = float(reports[-1])
    lines = out.read_text().splitlines()
    index = {h.removesuffix("[REAL]").replace("::", ".", 1): i
             for i, h in enumerate(lines[0].split(", "))}
    rows = [line.split(", ") for line in lines[1:]]
    t = np.array([float(r[1]) for r in rows])
    Y = np.array([[float(r[index[c]]) for c in columns] for r in rows])
    return t, Y, wall


def run_c_host(folder, columns, *, t_end: float, program, workdir, h: float | None = None,
               timeout: float = 1800.0):
    """The C host (``tests/hosts/fmi2_host.c``, compiled: ``program``) on the unzipped archive
    ``folder``: it sets no parameter (the FMUs' start values), steps in libcosim's order and
    records every step. Returns ``(t, Y, stepping wall)``."""
    import zipfile

    import fmpy
    sysm = read_ssd(folder)
    h = float(sysm.h if h is None else h)
    k_end = steps(t_end, h)
    workdir = Path(workdir)
    names = [c.name for c in sysm.components]
    vrs, lines = {}, [f"step {h!r}", f"steps {k_end}"]
    for c in sysm.components:
        d = workdir / "fmus" / c.name
        with zipfile.ZipFile(c.spec) as z:
            z.extractall(d)
        md = fmpy.read_model_description(str(d))
        vrs[c.name] = {v.name: v.valueReference for v in md.modelVariables}
        lines.append(f"fmu {c.name} {d} {md.coSimulation.modelIdentifier} {md.guid}")
    for a, b, _ in sysm.connections:
        (ca, va), (cb, vb) = a.split(".", 1), b.split(".", 1)
        lines.append(f"connect {names.index(ca)} {vrs[ca][va]} {names.index(cb)} {vrs[cb][vb]}")
    for col in columns:
        comp, var = col.split(".", 1)
        lines.append(f"record {names.index(comp)} {vrs[comp][var]}")
    return _run_plan(program, lines, workdir / "plan.txt", workdir / "out.csv", timeout, "the C host")


def _run_plan(program, lines: list[str], plan: Path, out: Path, timeout: float, host: str):
    """Write a C host's plan, run the host on it in :data:`BARE_ENV` and read its CSV back:
    ``(t, Y, stepping wall)``."""
    import subprocess
    plan.write_text("\n".join(lines) + "\n")
    p = subprocess.run([str(program), str(plan), str(out)], env=BARE_ENV, capture_output=True,
                       text=True, timeout=timeout, check=False)
    if p.returncode != 0:
        raise SimulationError(f"{host} failed (exit {p.returncode}): {p.stderr.strip()[-500:]}")
    C = np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)
    return C[:, 0], C[:, 1:], float(p.stdout.split()[1])


def run_c_host3(folder, columns, *, t_end: float, program, workdir, h: float | None = None,
                timeout: float = 1800.0):
    """The FMI 3.0 C host (``tests/hosts/fmi3_host.c``, compiled: ``program``) on the unzipped
    archive ``folder`` of ``bipcons export --fmi 3``: as :func:`run_c_host`, its plan naming the
    arrays the connectors' elements (``x[1]``) belong to and each element's index."""
    import zipfile

    import fmpy

    from .fmus.modeldesc import base_name
    from .fmus.runtime.base import element_names
    sysm = read_ssd(folder)
    h = float(sysm.h if h is None else h)
    k_end = steps(t_end, h)
    workdir = Path(workdir)
    names = [c.name for c in sysm.components]
    arrays: dict = {}                # component -> {array: (vr, [element names], start)}
    lines = [f"step {h!r}", f"steps {k_end}"]
    for c in sysm.components:
        d = workdir / "fmus" / c.name
        with zipfile.ZipFile(c.spec) as z:
            z.extractall(d)
        md = fmpy.read_model_description(str(d))
        arrays[c.name] = {v.name: (v.valueReference,
                                   element_names(v.name, tuple(int(x.start) for x in (v.dimensions or ()))),
                                   str(v.start or "").split())
                          for v in md.modelVariables}
        lines.append(f"fmu {c.name} {d} {md.coSimulation.modelIdentifier} {md.guid}")

    def element(comp: str, var: str) -> tuple[int, int]:
        vr, els, _ = arrays[comp][base_name(var)]
        return vr, els.index(var)
    outs: dict = {n: [] for n in names}
    for c in sysm.components:
        for a in dict.fromkeys(base_name(v) for v in c.inputs):
            vr, els, start = arrays[c.name][a]
            lines.append(f"in {names.index(c.name)} {vr} {len(els)} " + " ".join(start or ["0"] * len(els)))
    refs = [a for a, _, _ in sysm.connections] + list(columns)
    for ref in refs:
        comp, var = ref.split(".", 1)
        if base_name(var) not in outs[comp]:
            outs[comp].append(base_name(var))
            vr, els, _ = arrays[comp][base_name(var)]
            lines.append(f"out {names.index(comp)} {vr} {len(els)}")
    for a, b, _ in sysm.connections:
        (ca, va), (cb, vb) = a.split(".", 1), b.split(".", 1)
        lines.append(f"connect {names.index(ca)} {' '.join(map(str, element(ca, va)))} "
                     f"{names.index(cb)} {' '.join(map(str, element(cb, vb)))}")
    for col in columns:
        comp, var = col.split(".", 1)
        lines.append(f"record {names.index(comp)} {' '.join(map(str, element(comp, var)))}")
    return _run_plan(program, lines, workdir / "plan3.txt", workdir / "out3.csv", timeout, "the FMI 3.0 C host")


def run_cosim_c(folder, columns, *, t_end: float, program, workdir, h: float | None = None,
                timeout: float = 1800.0):
    """libcosim's C library called from C (``tests/hosts/cosim_host.c``, compiled:
    ``program``) on the unzipped archive ``folder``, ``PATH`` its only environment. libcosim
    initialises on its first step: the samples are steps ``1..t_end/h``. Returns
    ``(t, Y, stepping wall)``."""
    import subprocess
    h = float(read_ssd(folder).h if h is None else h)
    k_end = steps(t_end, h)
    out = Path(workdir) / "cosim.csv"
    p = subprocess.run([str(program), str(folder), str(k_end), str(round(h * 1e9)), str(out),
                        *[c.replace(".", ":", 1) for c in columns]], env=BARE_ENV,
                       capture_output=True, text=True, timeout=timeout, check=False)
    if p.returncode != 0:
        raise SimulationError(f"the libcosim C host failed (exit {p.returncode}): "
                              f"{p.stderr.strip()[-500:]}")
    C = np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)
    return C[:, 0] * h, C[:, 1:], float(p.stdout.split()[1])


# --------------------------------------------------------------------------- subprocess entry
RUNNERS: dict[str, Any] = {"libcosim": run_libcosim, "ecos": run_ecos, "bipcons": run_bipcons,
                           "fmpy": run_fmpy, "container": run_container}


def run_in_subprocess(host: str, folder, scenario_path, *, t_end: float, every: int = 1,
                      h: float | None = None, timeout: float = 1800.0, **options):
    """Run ``host`` (a key of :data:`RUNNERS`) on the unzipped .ssp in a fresh interpreter (a
    crash of a third-party master, or pythonfmu's heap problem at exit, cannot take the caller
    down); for ``fmpy`` ``folder`` is the zipped .ssp, for ``container`` the FMU of
    :func:`bipcons.container.export_fmu`. Returns ``(t, Y, wall_s, columns)``; raises
    :class:`SimulationError` with the child's stderr."""
    import json
    import subprocess
    import sys
    with interrupt.temporary_directory(prefix="bipcons_host_") as tmp:
        out = Path(tmp) / "out.npz"
        args = dict(host=host, folder=str(folder), scenario=str(scenario_path), t_end=t_end,
                    every=every, h=h, out=str(out), options=options)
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
    saved = None
    if a["host"] == "container":
        import fmpy

        from .container import outputs, outputs3
        if fmpy.read_model_description(a["folder"]).fmiVersion.startswith("3"):
            # FMI 3.0: the output arrays, saved as the archive's columns of their elements
            o3 = outputs3(load(a["scenario"]), h=a["h"])
            cols, saved = [name for _, _, name, _ in o3], [c for *_, els in o3 for c in els]
        else:
            cols = [name for _, _, name in outputs(load(a["scenario"]))]
    else:
        cols = [c for v in record_columns(load(a["scenario"])).values() for c in v]
    try:
        t, Y, wall = RUNNERS[a["host"]](a["folder"], cols, t_end=a["t_end"], every=a["every"],
                                       h=a["h"], **a["options"])
        np.savez(a["out"], t=t, Y=Y, wall=wall, columns=np.array(cols if saved is None else saved))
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
