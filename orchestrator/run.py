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
* on Ctrl-C raises a ``SimulationError`` with ``status="interrupted"`` partial results;
* invalid settings (``h``, ``output_interval``, ``t_end`` not integer multiples, an unknown
  scheme) raise before anything runs: ``SimulationError``/``ValueError`` with ``result=None``;
* it returns data only: writing files and drawing progress bars is the caller's (the CLI's);
* every FMU instance is terminated and freed, and the extracted FMUs deleted, in all cases.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time as _time
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import DivergenceError, Interrupted, SimulationError
from .. import signals
from ..results import SimResult, versions
from ..timing import integer_ratio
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

    def ratio(a, b, na, nb):
        k = integer_ratio(a, b)
        if not k:
            raise SimulationError(f"{na} = {a:g} s is not a positive integer multiple of "
                                  f"{nb} = {b:g} s")
        return k
    every = ratio(every_t, h, "output_interval", "the communication step h")
    n_out = ratio(t_end, every_t, "t_end", "output_interval")
    return h, scheme, t_end, every_t, every, n_out * every


def run(scenario, *, t_end=None, step=None, output_interval=None,
        progress: Callable[[int, int], None] | None = None, scheme=None, order=None,
        fmu_dir=None) -> SimResult:
    """Co-simulate ``scenario`` with FMUs stepped by the fmpy master (see the module docstring).

    Parameters
    ----------
    t_end, step, output_interval
        Override the scenario's horizon, communication step ``h`` (s) and recording interval
        (an integer multiple of ``h``; ``t_end`` an integer multiple of it).
    progress : called as ``progress(steps_done, steps_total)`` while stepping (a progress bar).
    scheme : ``"jacobi"`` or ``"gauss-seidel"`` (default: the scenario's).
    order : Gauss-Seidel order (instance names); default leader, follower1, plant1, follower2, ...
    fmu_dir : where FMUs are built/reused (default :func:`bipcons.fmus.build.default_cache_dir`).
    """
    h, scheme, t_end, every_t, every, k_end = _settings(scenario, step, scheme, t_end,
                                                        output_interval)
    algo = _alg.make(scheme, order)
    net = network(scenario)
    cache = Path(fmu_dir) if fmu_dir is not None else default_cache_dir()
    paths = {}
    for inst in net.instances:
        if inst.spec not in paths:
            paths[inst.spec] = build_fmu(inst.spec, cache)

    columns = [c for s in signals.SERIES for c in net.record[s.name]]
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
    except Interrupted as e:
        raise e.with_result(finish("interrupted", str(e)))  # noqa: B904 - the caught error itself
    except SimulationError as e:
        raise e.with_result(finish(  # noqa: B904 - the caught error itself
            "diverged" if isinstance(e, DivergenceError) else "stopped", str(e)))
    return finish("complete", "")


def execute(net, paths: dict, *, step: float, k_end: int, algorithm, observers,
            progress: Callable[[int, int], None] | None = None, order_default: bool = True,
            t0: float = 0.0) -> float:
    """Instantiate ``net`` from the FMU files ``paths`` ({spec: path}), run ``k_end`` steps.

    The shared engine of :func:`run` and ``bench/cosim.py``. Extracts the FMUs into a temporary
    folder, always terminates and frees the instances and removes the folder (and the
    ``sys.path`` entries pythonfmu added for it). Returns the wall time of the stepping loop.
    A ``KeyboardInterrupt`` while stepping becomes :class:`~bipcons.errors.Interrupted` with
    the time reached.
    """
    tmp = Path(tempfile.mkdtemp(prefix="bipcons_run_"))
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
        ex.initialize()
        wall = _time.perf_counter()
        try:
            ex.run_until(k_end, progress=(None if progress is None else
                                          lambda _: progress(ex.k, k_end)))
        except KeyboardInterrupt:
            t = ex.time(ex.k)
            raise Interrupted(f"interrupted at t = {t:.3f} s", time=t) from None
        return _time.perf_counter() - wall
    finally:
        if ex is not None:
            ex.close()
        # pythonfmu puts each instance's resources folder first on sys.path: undo that
        sys.path[:] = [p for p in sys.path if not p.startswith(str(tmp))]
        shutil.rmtree(tmp, ignore_errors=True)


def _result(scenario, net, rec: Recorder, meta, wall, status, message) -> SimResult:
    """The recorded samples as a SimResult (possibly fewer than planned)."""
    K, dims = rec.n, scenario.dims
    data = rec.data[:K] if K else np.zeros((0, len(rec.columns)))
    t = rec.t[:K].copy() if K else np.zeros(0)
    series, o = {}, 0
    for s in signals.SERIES:
        size = len(net.record[s.name])
        series[s.name] = data[:, o:o + size].reshape(s.array_shape(dims, K)).copy()
        o += size
    meta = dict(meta, wall_s=_time.perf_counter() - wall)
    return SimResult(t=t, d=np.asarray(scenario.d), meta=meta, status=status, message=message,
                     **series)
