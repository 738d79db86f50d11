"""The public API of the co-simulation: :func:`build_fmus` and :func:`run`.

Contract of :func:`run` (used by ``bipcons run``):

* returns a :class:`bipcons.results.SimResult` (``status="complete"``), sampled every
  ``round(output_interval / h)`` steps, including 0 and ``t_end``;
* on a failure (an FMU returning an error status or raising, a non-finite output, an output
  beyond ``communication.divergence_bound``) raises :class:`~bipcons.errors.SimulationError`
  (:class:`~bipcons.errors.DivergenceError` for the last two) whose message names the time, the
  FMU instance and the call or variable, with ``.result`` holding the samples up to the failure
  (``status="diverged"`` for a DivergenceError, else ``"stopped"``; ``message`` = the error
  text);
* on a signal recorded by :func:`bipcons.interrupt.deferred` (SIGINT, SIGTERM, SIGHUP), or
  Ctrl-C without handlers, stops at the next recorded communication point and raises
  :class:`~bipcons.errors.Interrupted` with ``result`` (``status="interrupted"``,
  ``meta["t_reached"]`` the time reached);
* any step ``h > 0`` works (the grid is a :class:`bipcons.plan.Plan`: see its
  ``HORIZON_RULE``, ``RECORDING_RULE`` and ``EVENT_RULE``, written into meta.json with the
  effective values); invalid settings (a non-positive step,
  an unknown scheme, link or instance, a loss outside [0, 1), more than
  :data:`bipcons.timing.MAX_STEPS` steps, a recording that cannot fit in memory) raise before
  anything runs: ``SimulationError``/``ValueError`` with ``result=None``;
* it returns data only: writing files (the CLI uses :class:`bipcons.outdir.OutputDir`) and
  drawing progress bars is the caller's;
* every FMU instance is terminated and freed, and the extracted FMUs deleted, in all cases.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time as _time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from .. import signals
from ..budget import check_delays, check_recording
from ..errors import DivergenceError, InputError, Interrupted, SimulationError
from ..fmus.build import build_fmu, default_cache_dir, source_hash
from ..linkmodels import RULES
from ..plan import Plan
from ..renames import keywords
from ..results import SimResult, versions
from ..scenario import Communication
from . import algorithm as _alg
from .execution import Connection, Execution
from .manipulators import LinkEffects, ProfileSignals
from .network import checked, link_entries, network
from .observers import DivergenceMonitor, Recorder
from .slave import LoadedFMU, fmu_slave

__all__ = ["build_fmus", "run_fmus", "run", "execute", "instantiated", "communication_for", "algorithm", "link_effects"]


def algorithm(net, comm, order=None):
    """The master algorithm ``comm`` asks for: Jacobi, or Gauss-Seidel in ``order`` (instance
    names; default: the network's order, leader, follower1, plant1, follower2, ...), with the
    follower's feedthrough honoured or not (``comm.feedthrough``)."""
    algo = _alg.make(comm.scheme, order, feedthrough=comm.feedthrough)
    if algo.name == "gauss-seidel" and order is None:
        algo.order = [i.name for i in net.instances]
    return algo


def link_effects(net, comm):
    """The :class:`~.manipulators.LinkEffects` of ``comm`` on ``net`` (None when no link has
    a delay, a loss or an event)."""
    effects = LinkEffects(link_entries(net, comm), seed=comm.seed)
    return effects if effects else None


def build_fmus(scenario, out_dir, *, fmi: int = 2) -> dict[str, Path]:
    """Build (or reuse) every FMU the scenario needs into ``out_dir``.

    Returns ``{instance name: FMU path}`` (``leader``, ``plant1``.., ``follower1``..); instances
    of the same kind and shape share one file, whose start values are the scenario's values for
    the first of them (parameters, and inputs at t0) and whose DefaultExperiment is the
    scenario's horizon and step (:func:`bipcons.export.system`), so the FMU alone, e.g. in
    ``fmpy.simulate_fmu``, simulates that instance with its neighbourhood frozen at t0. ``run``
    itself uses FMUs with neutral start values (it sets every parameter), cached across
    scenarios. ``fmi``: 2 (FMI 2.0, pythonfmu) or 3 (FMI 3.0, pythonfmu3; the same slaves).
    """
    from ..export import system
    net = network(scenario)
    specs = [c.spec.as_fmi(fmi) for c in system(scenario).components]   # net.instances first
    out = {}
    built = {}
    for inst, spec in zip(net.instances, specs):
        if spec not in built:
            built[spec] = build_fmu(spec, out_dir)
        out[inst.name] = built[spec]
    return out


def run_fmus(scenario, fmu_dir=None) -> dict[str, Path]:
    """The FMUs :func:`run` steps for ``scenario`` with ``fmu_dir``, built or reused:
    ``{file name: path}``. They have neutral start values (``run`` sets every parameter), so
    scenarios of the same shapes share them. A sweep ships these to its workers."""
    return {p.name: p for p in _fmus_of(network(scenario), fmu_dir).values()}


def _fmus_of(net, fmu_dir, fmi: int = 2) -> dict:
    """{instance spec: the FMU file of that spec for FMI version ``fmi``}."""
    cache = Path(fmu_dir) if fmu_dir is not None else default_cache_dir()
    paths = {}
    for inst in net.instances:
        if inst.spec not in paths:
            paths[inst.spec] = build_fmu(inst.spec.as_fmi(fmi), cache)
    return paths


def communication_for(scenario, base: Communication | None = None, **settings) -> Communication:
    """The :class:`~bipcons.scenario.Communication` a run uses: ``base`` (default the
    scenario's) with ``settings`` changed by name (``None``: unchanged), validated when built
    and its link, instance and edge names checked against ``scenario``
    (:class:`~bipcons.errors.ScenarioError` naming the field; an unknown setting:
    :class:`~bipcons.errors.InputError` naming the closest)."""
    comm = scenario.communication if base is None else base
    if not isinstance(comm, Communication):
        raise InputError(f"communication: expected a bipcons.scenario.Communication, got "
                         f"{type(comm).__name__}", argument="communication")
    return checked(comm.replace(**settings), scenario)


@keywords(step="h")
def run(scenario, communication: Communication | None = None, *, t_end: float | None = None,
        h: float | None = None, output_interval: float | None = None,
        progress: Callable[[int, int], None] | None = None, order=None, fmu_dir=None,
        fmi: int = 2, **settings) -> SimResult:
    """Co-simulate ``scenario`` with FMUs stepped by the fmpy master (see the module docstring).

    Parameters
    ----------
    communication : :class:`~bipcons.scenario.Communication`, default the scenario's
        The master's settings (the communication step ``h``, scheme, feedthrough, recording interval, link
        delays and loss, periods, weight events; see ``docs/stability.md``).
    h, output_interval, **settings
        Any of those settings changed by name, e.g. ``h=2e-3, scheme="gauss-seidel",
        feedthrough=False, links={"follower1->plant1": {"delay": 2}}, events=[{"t": 20,
        "link": "follower2->follower1", "weight": -2}]`` (``None``: unchanged; see
        :func:`communication_for`). The recording interval is rounded to
        ``round(output_interval / h)`` steps (:class:`bipcons.plan.Plan`).
    t_end : the horizon [s] (default the scenario's); any value > 0 (a shorter last step).
    progress : called as ``progress(steps_done, steps_total)`` while stepping (a progress bar).
    fmu_dir : where FMUs are built/reused (default :func:`bipcons.fmus.build.default_cache_dir`).
    order : Gauss-Seidel order (instance names); default leader, follower1, plant1, follower2, ...
    fmi : the FMUs' FMI version, 2 (pythonfmu) or 3 (pythonfmu3, stepped through fmpy.fmi3; the
        same slaves, the same numbers).
    """
    if fmi not in (2, 3):
        raise InputError(f"fmi: expected 2 or 3, got {fmi!r}", argument="fmi")
    comm = communication_for(scenario, communication, h=h,
                             output_interval=output_interval, **settings)
    plan = Plan.of(comm, float(scenario.t_end if t_end is None else t_end))
    net = network(scenario)
    algo = algorithm(net, comm, order)
    columns = [c for s in signals.SERIES for c in net.record[s.name]]
    check_recording(plan.n_samples, len(columns) + 1, t_end=plan.horizon()[1] - plan.t0,
                    output_interval=plan.every * plan.h)
    check_delays(link_entries(net, comm))     # the delay FIFOs fit in memory
    paths = _fmus_of(net, fmu_dir, fmi)
    effects = link_effects(net, comm)

    recorder = Recorder(columns, every=plan.every, capacity=plan.n_samples)
    monitor = DivergenceMonitor(comm.divergence_bound)
    meta = _meta(scenario, net, comm, plan, algo, monitor)
    if fmi != 2:       # (an FMI 2.0 run's meta.json as before)
        meta["fmi"] = fmi
        meta["fmus"] = {i.name: i.spec.as_fmi(fmi).model_identifier() for i in net.instances}

    wall = _time.perf_counter()

    def finish(status, message):
        if effects is not None:
            meta["samples_lost"] = effects.n_lost
        return _result(scenario, recorder, meta, wall, status, message)
    try:
        execute(net, paths, plan=plan, algorithm=algo, observers=[monitor, recorder],
                progress=progress, links=effects, periods=comm.periods, offsets=comm.offsets)
    except Interrupted as e:
        meta["t_reached"] = e.time
        raise e.with_result(finish("interrupted", str(e)))  # noqa: B904 - the caught error itself
    except SimulationError as e:
        raise e.with_result(finish(  # noqa: B904 - the caught error itself
            "diverged" if isinstance(e, DivergenceError) else "stopped", str(e)))
    return finish("complete", "")


def _meta(scenario, net, comm: Communication, plan: Plan, algo, monitor) -> dict:
    """What ``meta.json`` says about a co-simulation: the plan's effective values and rules,
    the master's settings, the links with an effect, the FMUs and the versions."""
    links = {name: comm.link(name, agent=L["agent"]) for name, L in net.links.items()}
    active = {name: e.rules() for name, e in links.items() if e.active}
    used = {key for r in active.values() for key, v in r.items() if v} | (
        {"offsets"} if comm.offsets else set())
    rules = {k: v for k, v in RULES.items() if k in used or (k in ("mode", "streams") and used)}
    return {"engine": "cosim", "scheme": algo.name, **plan.meta(),
            "feedthrough": comm.feedthrough,
            "links": active, "loss_seed": comm.seed, "periods": dict(comm.periods),
            **({"offsets": dict(comm.offsets)} if comm.offsets else {}),
            **({"link_rules": rules, "link_numbers": sorted(links)} if rules else {}),
            "communication": comm.to_dict(),
            "scenario": scenario.name,
            "scenario_path": scenario.path, "leader_observer": scenario.gains.leader_observer,
            "observer_sign": scenario.gains.observer_sign,
            "order": list(algo.order) if algo.name == "gauss-seidel" else None,
            "fmus": {i.name: i.spec.model_identifier() for i in net.instances},
            "fmu_sources": source_hash(), "divergence_bound": monitor.bound,
            "versions": versions()}


@contextmanager
def instantiated(net, paths: dict, *, plan: Plan, algorithm, observers, links=None, periods=None,
                 offsets=None) -> Iterator[Execution]:
    """The :class:`~.execution.Execution` of ``net`` on the FMU files ``paths`` ({spec: path}),
    initialised (at k = 0), for the ``with`` block; then, whatever happens, every instance
    terminated and freed, the extracted FMUs deleted (and the ``sys.path`` entries pythonfmu
    added for them removed). :func:`execute` steps one to its end; ``bench/cosim.py`` keeps
    several alive to step them in turns."""
    tmp = Path(tempfile.mkdtemp(prefix="bipcons_run_"))
    ex = None
    try:
        loaded = {spec: LoadedFMU(path, tmp / spec.model_identifier())
                  for spec, path in paths.items()}
        slaves = [fmu_slave(i.name, loaded[i.spec], inputs=i.inputs, outputs=i.outputs,
                            parameters=i.parameters) for i in net.instances]
        ex = Execution(slaves, [Connection(a, b) for a, b in net.connections], plan=plan,
                       algorithm=algorithm, manipulators=[ProfileSignals(net.signals)],
                       observers=observers, links=links, periods=periods, offsets=offsets)
        ex.initialize()
        yield ex
    finally:
        if ex is not None:
            ex.close()
        # pythonfmu puts each instance's resources folder first on sys.path: undo that
        sys.path[:] = [p for p in sys.path if not p.startswith(str(tmp))]
        shutil.rmtree(tmp, ignore_errors=True)


@keywords(step="h")
def execute(net, paths: dict, *, plan: Plan | None = None, algorithm, observers,
            progress: Callable[[int, int], None] | None = None, links=None, periods=None,
            h: float | None = None, k_end: int | None = None, offsets=None) -> float:
    """Instantiate ``net`` from the FMU files ``paths`` ({spec: path}), run the ``plan``
    (or ``k_end`` whole steps of ``h``: ``Plan.grid(h, k_end * h)``).

    The shared engine of :func:`run` and ``bench/cosim.py``; the instances live in
    :func:`instantiated` (always terminated and freed, the extracted FMUs removed). Returns the
    wall time of the stepping loop. A ``KeyboardInterrupt`` while stepping becomes
    :class:`~bipcons.errors.Interrupted` with the time reached.
    """
    if plan is None:
        if h is None or k_end is None:
            raise TypeError("execute: give plan=, or h= and k_end=")
        plan = Plan.grid(h, k_end * h)
    k_last = plan.horizon()[0]
    with instantiated(net, paths, plan=plan, algorithm=algorithm, observers=observers, links=links,
                      periods=periods, offsets=offsets) as ex:
        wall = _time.perf_counter()
        try:
            # a diverging run overflows (the monitor's |bus|^2, the FMUs' products): the monitor
            # reports it as one line, so numpy's warnings would only repeat it
            with np.errstate(over="ignore", invalid="ignore"):
                ex.run_until(k_last, progress=(None if progress is None else
                                               lambda _: progress(ex.k, k_last)))
        except KeyboardInterrupt:
            t = ex.time(ex.k)
            raise Interrupted(f"interrupted at t = {t:.3f} s", signal=2, time=t) from None
        return _time.perf_counter() - wall


def _result(scenario, rec: Recorder, meta, wall, status, message) -> SimResult:
    """The recorded samples as a SimResult (possibly fewer than planned)."""
    K = rec.n
    data = rec.data[:K] if K else np.zeros((0, len(rec.columns)))   # no sample: not set up
    t = rec.t[:K] if K else np.zeros(0)
    return SimResult.from_flat(t, data, dims=scenario.dims, d=np.asarray(scenario.d),
                               meta=dict(meta, wall_s=_time.perf_counter() - wall),
                               status=status, message=message)
