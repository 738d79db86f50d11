"""The public API of the co-simulation: :func:`build_fmus` and :func:`run`.

Contract of :func:`run` (used by ``bipcons run``):

* returns a :class:`bipcons.results.SimResult` (``status="complete"``), sampled at
  ``t = k * output_interval`` including 0 and ``t_end``;
* on a failure (an FMU returning an error status or raising, a non-finite output, an output
  beyond ``communication.divergence_bound``) raises :class:`~bipcons.errors.SimulationError`
  (:class:`~bipcons.errors.DivergenceError` for the last two) whose message names the time, the
  FMU instance and the call or variable, with ``.result`` holding the samples up to the failure
  (``status="diverged"`` for a DivergenceError, else ``"stopped"``; ``message`` = the error
  text);
* on a signal recorded by :func:`bipcons.interrupt.deferred` (SIGINT, SIGTERM, SIGHUP) stops at
  the next recorded communication point and raises :class:`~bipcons.errors.Interrupted` with
  ``.result`` (``status="interrupted"``, ``meta["t_reached"]`` the time reached); a
  ``KeyboardInterrupt`` (no handler installed) propagates with ``.result`` attached the same way;
* invalid settings (``h``, ``output_interval``, ``t_end`` not integer multiples, more than
  :data:`bipcons.timing.MAX_STEPS` steps, a recording that cannot fit in memory, an unknown
  scheme) raise before anything runs: ``SimulationError``/``ValueError`` without ``.result``;
* with ``out_dir`` it also writes the (complete or partial) result there
  (:meth:`SimResult.write`, default Parquet) before returning or raising, through
  :class:`bipcons.outdir.OutputDir` (checked and locked before the run, replaced as a whole);
* every FMU instance is terminated and freed, and the extracted FMUs deleted, in all cases.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time as _time
from pathlib import Path

import numpy as np

from ..budget import check_recording
from ..outdir import OutputDir
from ..errors import DivergenceError, Interrupted, SimulationError
from ..results import SimResult, versions
from ..timing import integer_ratio, too_many_steps
from ..fmus.build import build_fmu, default_cache_dir, source_hash

from . import algorithm as _alg
from .execution import Connection, Execution
from .manipulators import ProfileSignals
from .network import network
from .observers import DivergenceMonitor, Recorder
from .slave import FMUSlave, LoadedFMU

__all__ = ["build_fmus", "run", "execute"]


def build_fmus(scenario, out_dir) -> dict[str, Path]:
    """Build (or reuse) every FMU the scenario needs into ``out_dir``.

    Returns ``{instance name: FMU path}`` (``leader``, ``plant1``.., ``follower1``..); instances
    of the same kind and shape share one file.
    """
    net = network(scenario)
    out = {}
    built = {}
    for inst in net.instances:
        if inst.spec not in built:
            built[inst.spec] = build_fmu(inst.spec, out_dir)
        out[inst.name] = built[inst.spec]
    return out


def _settings(scenario, step, scheme, t_end, output_interval):
    comm = scenario.communication
    h = float(comm.step if step is None else step)
    scheme = comm.scheme if scheme is None else scheme
    t_end = float(scenario.t_end if t_end is None else t_end)
    every_t = float(comm.output_interval if output_interval is None else output_interval)
    if not h > 0:
        raise SimulationError(f"communication step h = {h:g} must be > 0")
    if not t_end > 0:
        raise SimulationError(f"t_end = {t_end:g} must be > 0")
    why = too_many_steps(t_end, h, what="t_end", step="the communication step h")
    if why:
        raise SimulationError(why)

    def ratio(a, b, na, nb):
        k = integer_ratio(a, b)
        if not k:
            raise SimulationError(f"{na} = {a:g} s is not a positive integer multiple of "
                                  f"{nb} = {b:g} s")
        return k
    every = ratio(every_t, h, "output_interval", "the communication step h")
    n_out = ratio(t_end, every_t, "t_end", "output_interval")
    return h, scheme, t_end, every_t, every, n_out * every


def run(scenario, *, out_dir=None, step=None, scheme=None, t_end=None, output_interval=None,
        progress: bool = True, fmu_dir=None, order=None, fmt: str = "parquet") -> SimResult:
    """Co-simulate ``scenario`` with FMUs stepped by the fmpy master (see the module docstring).

    Parameters
    ----------
    step, scheme, t_end, output_interval
        Override the scenario's communication step ``h`` (s), ``"jacobi"`` or
        ``"gauss-seidel"``, horizon and recording interval (an integer multiple of ``h``;
        ``t_end`` an integer multiple of it).
    progress : show a tqdm progress bar.
    fmu_dir : where FMUs are built/reused (default :func:`bipcons.fmus.build.default_cache_dir`).
    order : Gauss-Seidel order (instance names); default leader, follower1, plant1, follower2, ...
    """
    h, scheme, t_end, every_t, every, k_end = _settings(scenario, step, scheme, t_end,
                                                        output_interval)
    if out_dir is not None and not isinstance(out_dir, OutputDir):   # checked before the run
        with OutputDir(out_dir) as od:
            return run(scenario, out_dir=od, step=step, scheme=scheme, t_end=t_end,
                       output_interval=output_interval, progress=progress, fmu_dir=fmu_dir,
                       order=order, fmt=fmt)
    algo = _alg.make(scheme, order)
    net = network(scenario)
    columns = [c for key in ("x0", "x", "f", "xh", "fh", "xh0", "th", "c", "u")
               for c in net.record[key]]
    check_recording(k_end // every + 1, len(columns) + 1, t_end=t_end, output_interval=every_t)
    cache = Path(fmu_dir) if fmu_dir is not None else default_cache_dir()
    paths = {}
    for inst in net.instances:
        if inst.spec not in paths:
            paths[inst.spec] = build_fmu(inst.spec, cache)
    recorder = Recorder(columns, every=every, capacity=k_end // every + 1)
    monitor = DivergenceMonitor(scenario.communication.divergence_bound)
    meta = {"engine": "cosim", "scheme": algo.name, "step": h, "t_end": t_end,
            "output_interval": every_t, "scenario": scenario.name,
            "scenario_path": scenario.path, "leader_observer": scenario.gains.leader_observer,
            "observer_sign": scenario.gains.observer_sign,
            "order": ([i.name for i in net.instances] if algo.name == "gauss-seidel" and order is None
                      else (list(order) if order is not None else None)),
            "fmus": {i.name: i.spec.model_identifier() for i in net.instances},
            "fmu_sources": source_hash(), "divergence_bound": monitor.bound,
            "versions": versions()}

    wall = _time.perf_counter()

    def finish(status, message):
        return _result(scenario, net, recorder, meta, wall, status, message)
    try:
        execute(net, paths, step=h, k_end=k_end, algorithm=algo, observers=[monitor, recorder],
                progress=progress, order_default=order is None)
    except SimulationError as e:
        if isinstance(e, Interrupted):
            meta["t_reached"] = e.time
        e.result = finish("diverged" if isinstance(e, DivergenceError) else
                          "interrupted" if isinstance(e, Interrupted) else "stopped", str(e))
        _write(e.result, out_dir, fmt)
        raise
    except KeyboardInterrupt as e:
        meta["t_reached"] = getattr(e, "time", 0.0)
        e.result = finish("interrupted", f"interrupted at t = {meta['t_reached']:.3f} s")
        _write(e.result, out_dir, fmt)
        raise
    result = finish("complete", "")
    _write(result, out_dir, fmt)
    return result


def execute(net, paths: dict, *, step: float, k_end: int, algorithm, observers,
            progress: bool = False, order_default: bool = True, t0: float = 0.0) -> float:
    """Instantiate ``net`` from the FMU files ``paths`` ({spec: path}), run ``k_end`` steps.

    The shared engine of :func:`run` and ``bench/cosim.py``. Extracts the FMUs into a temporary
    folder, always terminates and frees the instances and removes the folder (and the
    ``sys.path`` entries pythonfmu added for it). Returns the wall time of the stepping loop.
    A ``KeyboardInterrupt`` gets ``.time`` (the time reached) before propagating.
    """
    tmp = Path(tempfile.mkdtemp(prefix="bipcons_run_"))
    bar = None
    ex = None
    try:
        loaded = {spec: LoadedFMU(path, tmp / spec.model_identifier())
                  for spec, path in paths.items()}
        slaves = [FMUSlave(i.name, loaded[i.spec], inputs=i.inputs, outputs=i.outputs,
                           parameters=i.parameters) for i in net.instances]
        if algorithm.name == "gauss-seidel" and order_default:
            algorithm.order = [i.name for i in net.instances]
        ex = Execution(slaves, [Connection(a, b) for a, b in net.connections], step=step, t0=t0,
                       algorithm=algorithm, manipulators=[ProfileSignals(net.signals)],
                       observers=observers)
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=k_end, unit="step", unit_scale=True, desc="co-simulation",
                       leave=False)
        ex.initialize()
        wall = _time.perf_counter()
        try:
            # a diverging run overflows (the monitor's |bus|^2, the FMUs' products): the monitor
            # reports it as one line, so numpy's warnings would only repeat it
            with np.errstate(over="ignore", invalid="ignore"):
                ex.run_until(k_end, progress=bar.update if bar is not None else None)
        except KeyboardInterrupt as e:
            e.time = ex.time(ex.k)
            raise
        return _time.perf_counter() - wall
    finally:
        if bar is not None:
            bar.close()
        if ex is not None:
            ex.close()
        # pythonfmu puts each instance's resources folder first on sys.path: undo that
        sys.path[:] = [p for p in sys.path if not p.startswith(str(tmp))]
        shutil.rmtree(tmp, ignore_errors=True)


def _write(result, out_dir, fmt):
    if out_dir is not None:
        out_dir.commit(lambda folder: result.write(folder, fmt=fmt))


def _result(scenario, net, rec: Recorder, meta, wall, status, message) -> SimResult:
    """The recorded samples as a SimResult (possibly fewer than planned)."""
    ag, r = scenario.agents, len(scenario.leader.phi)
    n, m, q, N = ag.n, ag.m, ag.q, scenario.n_followers
    K = rec.n
    data = rec.data[:K] if K else np.zeros((0, len(rec.columns)))
    t = rec.t[:K].copy() if K else np.zeros(0)
    cols, o = {}, 0
    shapes = {"x0": (n,), "x": (N, n), "f": (N, q), "xh": (N, n), "fh": (N, q), "xh0": (N, n),
              "th": (N, r, m), "c": (N,), "u": (N, m)}
    for key in ("x0", "x", "f", "xh", "fh", "xh0", "th", "c", "u"):
        size = len(net.record[key])
        cols[key] = data[:, o:o + size].reshape((K,) + shapes[key]).copy()
        o += size
    meta = dict(meta, wall_s=_time.perf_counter() - wall)
    return SimResult(t=t, d=np.asarray(scenario.d), meta=meta, status=status, message=message,
                     **cols)
