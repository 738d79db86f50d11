"""The ``bipcons`` command line.

    bipcons validate SCENARIO
    bipcons design SCENARIO [--check-paper] [--json] [--h H [--scheme S] [--no-feedthrough] [--write FILE]]
    bipcons reference SCENARIO --out DIR [--t-end T] [--dt DT] [--format parquet|csv] [--no-plots]
    bipcons build-fmus SCENARIO --out DIR [--fmi 2|3]
    bipcons export SCENARIO --out DIR [--h H] [--signed-edges] [--shared-fmus] [--fmu] [--fmi 2|3] [--verify]
    bipcons run SCENARIO --out DIR [--h H] [--scheme jacobi|gauss-seidel] [--t-end T] ...
    bipcons sweep SWEEPFILE --out DIR [--workers N] [--scheduler ADDRESS] [--max-points N]
    bipcons report DIR [--out FILE]
    bipcons stability SCENARIO --out DIR [--h H,...] [--c C,...] [--run RESULTS_DIR ...]

Exit status (every command): 0 success; 1 a run that stopped part-way (divergence, an FMU
error; its partial results are written and the message says where and why); 2 a user mistake
(bad scenario file, bad option, infeasible design, an unusable output folder, a damaged results
file), one line on stderr and no traceback; 130 / 143 / 129 interrupted by SIGINT (Ctrl-C) /
SIGTERM / SIGHUP, with one line saying what was written.

Every command that writes goes through :mod:`bipcons.outdir` (``--out`` checked and locked
before any work, results written aside and swapped in), and every command runs inside
:func:`bipcons.interrupt.deferred`: ``run``, ``reference`` and ``sweep`` poll for signals (a
run stops at the next communication point or chunk, never inside an FMU call, and writes its
partial results; a sweep stops within about 2 s); the other commands' work runs inside
:func:`bipcons.interrupt.immediate` (a signal stops it at once; a write is never interrupted).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import warnings
from pathlib import Path

import click
import numpy as np

from . import interrupt
from .console import (
    EXIT_INTERRUPTED,
    SECONDS,
    Bar,
    Finite,
    Grid,
    LinkModel,
    after_write,
    announce,
    cap_lines,
    communication_lines,
    design_errors,
    fail,
    guard,
    h_option,
    leave,
    reference_estimate,
    show_warning,
    usage_line,
    with_options,
)
from .errors import BipconsError, InputError, Interrupted, ScenarioError, SimulationError
from .outdir import EXPORT, FMUS, STABILITY, SWEEP, OutputDir

__all__ = ["main", "cli"]


def _load(path: str):
    from .scenario import load
    return load(path)


LONG_COMMANDS = {"run", "reference", "sweep"}   # they poll for signals (see main)
# what a command that does not poll leaves when a signal stops it
LEFT_BY_SIGNAL = {"stability": "nothing was written", "export": "nothing was written",
                  "report": "nothing was written",
                  "build-fmus": "every FMU in the folder is complete (the one being built was "
                                "discarded)"}


def _print_version(ctx, _param, value):
    if value and not ctx.resilient_parsing:
        from .version import version_text
        click.echo(version_text())
        ctx.exit()


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=_print_version,
              help="Show the versions of bipcons and of the numerical stack it runs on, and exit.")
@click.option("--max-memory", default=None, metavar="SIZE",
              help="Refuse heavy numerics (LMIs, large eigen-decompositions) estimated above SIZE "
                   "(4G, 500MB), besides the memory available (bipcons.budget).")
def cli(max_memory):
    """Bipartite fault-tolerant consensus over signed digraphs: design, reference, co-simulation."""
    if max_memory is not None:
        from . import budget
        try:
            budget.set_max_memory(budget.parse_bytes(max_memory))
        except BipconsError as e:
            fail(str(e))


scenario_arg = click.argument("scenario", type=click.Path(dir_okay=False))


@cli.command()
@scenario_arg
def validate(scenario):
    """Check a scenario file and print what it describes."""
    s = _load(scenario)
    g = s.graph
    click.echo(f"{scenario}: ok — scenario {s.name!r}: N = {s.n_followers} followers, "
               f"n = {s.agents.n}, m = {s.agents.m}, p = {s.agents.p}, q = {s.agents.q}")
    vp = [i + 1 for i in range(s.n_followers) if s.d[i] > 0]
    vq = [i + 1 for i in range(s.n_followers) if s.d[i] < 0]
    click.echo(f"  partition V_p = {vp}, V_q = {vq}; varrho = {s.gains.varrho:.4g} "
               f"(min Re lambda(L_G) = {g.spectrum().real.min():.4g})")
    click.echo(f"  leader observer: {s.gains.leader_observer}, sign: {s.gains.observer_sign}; "
               f"T = {s.t_end:g} s, reference dt = {s.dt:g} s, communication step = "
               f"{s.communication.h:g} s ({s.communication.scheme})")
    for line in communication_lines(s):
        click.echo(f"  {line}")
    if s.gains.c_max is not None:
        click.echo(f"  adaptive gains capped at c_max = {s.gains.c_max:g} (projection; c_i(0) = "
                   f"{', '.join(f'{v:g}' for v in s.initial.c)})")
    if s.unspecified:
        click.echo(f"  not given by the source, chosen here: {', '.join(s.unspecified)}")


@cli.command()
@scenario_arg
@click.option("--check-paper", is_flag=True,
              help="Also test the scenario's given Lbar, P1, P2 against the printed and the corrected inequalities.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of text.")
@click.option("--objective", type=click.Choice(["decay", "feasibility"]), default=None,
              help="Theorem 2: the largest decay rate alpha per inequality, or the plain problem "
                   "at [gains.design] alpha_c (default: decay, unless the scenario sets alpha_c).")
@h_option("Communication step h [s]: also design the cap c_max of the adaptive gains "
                   "certified for the sampled loop at h.")
@click.option("--scheme", type=click.Choice(["jacobi", "gauss-seidel"]), default=None,
              help="With --h: the master algorithm (default: the scenario's).")
@click.option("--feedthrough/--no-feedthrough", default=None,
              help="With --h: does the master honour the follower's feedthrough (default: the "
                   "scenario's).")
@click.option("--sigma", type=Finite(0), default=None,
              help="With --h: decay rate [1/s] certified for every mode (default: half the "
                   "decay rate of the loop at c_i(0)).")
@click.option("--sigma-alt", type=Finite(0), default=None,
              help="With --h: decay rate [1/s] certified for the alternating modes (default 10).")
@click.option("--observer", type=click.Choice(["step", "scenario"]), default="step",
              show_default=True,
              help="With --h: choose the observer gain Lbar for the step (the smallest predicted "
                   "fault MAE, the cap then certified for it), or keep the scenario's.")
@click.option("--write", "write", type=click.Path(dir_okay=False), default=None,
              help="With --h: write the scenario with that step and the designed c_max to FILE.")
@click.option("--loss", type=click.FloatRange(0, 1, max_open=True), default=None,
              help="With --h: certify the cap for mean-square stability under this i.i.d. loss "
                   "of every agent link (E[A^T P A] < P on the gain box vertices).")
def design(scenario, check_paper, as_json, objective, h, scheme, feedthrough, sigma, sigma_alt,
           observer, write, loss):
    """Solve Theorems 1 and 2 (LMIs, CLARABEL) and print the gains and their certificates;
    with --h, the cap of the adaptive gains certified for the sampled loop at that step
    (with --loss: in mean square under that loss)."""

    from . import lmi
    from .api import design as design_gains
    s = _load(scenario)
    if loss is not None and h is None:
        fail("--loss needs --h (the cap is certified for a step)")
    a, gn = s.agents, s.gains
    sc = gn.design
    if write is not None and h is None:
        fail("--write needs --h (the design for a step is what it writes)")
    if h is None and (scheme or feedthrough is not None or sigma is not None or sigma_alt is not None):
        fail("--scheme, --feedthrough, --sigma and --sigma-alt need --h")
    target = None
    if write is not None:      # checked before any work (bipcons.outdir.OutputFile)
        from .api import written_by_design
        from .outdir import OutputFile
        target = OutputFile(write, check=written_by_design, option="--write",
                            protect=[scenario]).open()
    if loss is not None:
        try:
            _design_ms(s, scenario, h, loss, scheme=scheme, feedthrough=feedthrough, target=target,
                       as_json=as_json)
        finally:
            if target is not None:
                target.close()
        return
    try:
        with design_errors(scenario):
            d = design_gains(s, h=h, scheme=scheme, feedthrough=feedthrough, objective=objective,
                             sigma=sigma, sigma_alt=sigma_alt, observer=observer)
        obs, ctl = d.observer, d.controller
        out = {"scenario": s.name, **d.to_dict()}
        checks = []
        if check_paper:
            with design_errors(scenario):
                checks = lmi.check_matrices(a.A, a.B, a.C, a.E, iota=gn.iota, Lbar=gn.Lbar,
                                            P1=gn.P1, P2=gn.P2, c_n=sc["c_n"], beta1=sc["beta1"],
                                            W1=sc["W1"], rho=gn.rho, gamma=sc["gamma"], beta=sc["beta"])
            out["check"] = [c.to_dict() for c in checks]
        if target is not None:
            out["written"] = str(target.write(d.text()))
        if as_json:
            click.echo(json.dumps(out, indent=2, allow_nan=False))
            return
        np.set_printoptions(precision=4, suppress=True)
        click.echo(f"Theorem 1 (observer), {obs.solver} {obs.status}, scalars {obs.scalars}:")
        click.echo(f"  Lbar =\n{obs.Lbar}")
        click.echo(f"  certificate: LMI max eig {obs.lmi_max_eig:.4g} (<= -eps), lambda_min(M) - 1 = "
                   f"{obs.M_min_eig - 1:.3g}; error eigenvalues {np.round(obs.error_eigs, 3)}"
                   f"{'; certified' if obs.certified else '; NOT certified'}")
        click.echo(f"Theorem 2 (controller), scalars {ctl.scalars}:")
        if ctl.scalars["objective"] == "decay":
            click.echo(f"  decay rates: alpha = {ctl.scalars['alpha39']:.4g} for (39), "
                       f"{ctl.scalars['alpha40']:.4g} for (40) (the largest with eps I <= Q <= I)")
        click.echo(f"  P1 =\n{ctl.P1}\n  P2 =\n{ctl.P2}")
        for rep in (ctl.lmi39, ctl.lmi40):
            click.echo(f"  {rep.name}: LMI max eig {rep.lmi_max_eig:.4g}, lambda(Q) in "
                       f"[{rep.Q_min_eig:.3g}, {rep.Q_max_eig:.3g}], {rep.status}"
                       f"{', certified' if rep.certified else ', NOT certified'}")
        click.echo(f"  leader-observer error eigenvalues (A - rho B B^T P2): "
                   f"{np.round(ctl.leader_error_eigs, 3)}")
        if checks:
            click.echo("Check of the scenario's given matrices:")
            for c in checks:
                click.echo(f"  {c.name:<28} {c.form:<10} max eig {c.max_eig:+.4g}  "
                           f"{'satisfied' if c.satisfied else 'FAILS'}  {c.note}")
        if d.cap is not None:
            for line in cap_lines(d.cap, d.scenario, d.step_observer):
                click.echo(line)
        if write is not None:
            click.echo(f"design: wrote {write}", err=True)
    finally:
        if target is not None:
            target.close()


def _design_ms(s, scenario, h, loss, *, scheme, feedthrough, target, as_json):
    """``design --h H --loss P``: the mean-square cap (bipcons.mss.design_cap_ms); ``target``: the
    ``--write`` file, opened (checked) before any work as for ``design --h``."""
    from . import mss as Q
    from . import stability as S
    try:
        laws = Q.LinkLaws.of(s, loss=loss)
        st = S.LoopSettings.of(s, scheme=scheme, feedthrough=feedthrough)
        d = Q.design_cap_ms(s, h, laws, settings=st)
    except (ValueError, ScenarioError) as e:
        fail(f"{scenario}: {e}")
    if target is not None and d["c_max"] is not None:
        d["written"] = str(target.write(Q.design_text(s, d)))
    if as_json:
        click.echo(json.dumps(d, indent=2, allow_nan=False, default=float))
    else:
        c0 = float(np.max(s.initial.c))
        click.echo(f"mean-square cap at h = {h:g} s, i.i.d. loss {loss:g} on {len(laws.loss)} agent links "
                   f"(rho_ms at c_i(0) = {d['rho_ms_c0']:.6g}; uniform c*(h, p) = "
                   f"{'none below 20' if d['c_star_ms'] is None else format(d['c_star_ms'], '.6g')}):")
        if d["c_max"] is None:
            click.echo(f"  no cap works: even the box at c_i(0) = {c0:g} is not mean-square certified "
                       f"({d['tried'][0]['reason']})")
        else:
            click.echo(f"  c_max = {d['c_max']:.6g}: c_i in [c_i(0), c_max] certified in mean square "
                       f"(margin {d['tried'][-1]['margin']:.3g}; {len(d['tried'])} boxes tried, {d['wall_s']:.1f} s)")
    if target is not None:
        if d["c_max"] is None:
            fail(f"{target.shown}: nothing written, no cap is certified")
        click.echo(f"design: wrote {target.path}", err=True)


def _run_options(f):
    f = click.option("--format", "fmt", type=click.Choice(["parquet", "csv"]), default="parquet",
                     show_default=True, help="Time-series file format.")(f)
    f = click.option("--no-plots", is_flag=True, help="Skip the PNG figures.")(f)
    f = click.option("--t-end", type=SECONDS, default=None, help="Horizon [s] (default: the scenario's).")(f)
    f = click.option("--out", "-o", required=True, type=click.Path(file_okay=False),
                     help="Output folder (created).")(f)
    return f


@cli.command()
@scenario_arg
@_run_options
@click.option("--dt", type=SECONDS, default=None, help="RK4 step [s], <= 2e-3 (default: the scenario's).")
@click.option("--progress/--no-progress", default=True, show_default=True)
def reference(scenario, out, t_end, fmt, no_plots, dt, progress):
    """Simulate the monolithic closed loop (RK4): the oracle the co-simulation is checked against."""
    from .api import simulate
    with OutputDir(out) as od:
        s = _load(scenario)
        try:
            est = reference_estimate(s, t_end=t_end, dt=dt, fmt=fmt, plots=not no_plots)
        except SimulationError as e:
            fail(with_options(str(e), {"--t-end": t_end, "--dt": dt}))
        od.reserve(est.disk)
        announce(est, "reference")
        with Bar("reference", progress) as bar:
            guard(lambda: simulate(s, t_end=t_end, dt=dt, progress=bar),
                   od, fmt=fmt, plots=not no_plots, label="reference")


@cli.command("build-fmus")
@scenario_arg
@click.option("--out", "-o", required=True, type=click.Path(file_okay=False))
@click.option("--fmi", type=click.Choice(["2", "3"]), default="2", show_default=True,
              help="FMI version: 2.0 (pythonfmu) or 3.0 (pythonfmu3: vectors as arrays).")
def build_fmus(scenario, out, fmi):
    """Build (or reuse) the leader, plant and follower FMUs of a scenario into DIR."""
    from . import orchestrator
    with OutputDir(out, FMUS) as od:
        s = _load(scenario)
        paths = orchestrator.build_fmus(s, od.ensure(), fmi=int(fmi))
    for name, path in paths.items():
        click.echo(f"{name}: {Path(out) / path.name}")
    after_write(f"the FMUs are complete in {out}")


@cli.command("export")
@scenario_arg
@click.option("--out", "-o", required=True, type=click.Path(file_okay=False),
              help="Output folder (created); writes OUT/<scenario name>.ssp.")
@h_option("Communication step h [s] written into the archive (default: the scenario's).")
@click.option("--fmu-dir", type=click.Path(file_okay=False), default=None,
              help="Where built FMUs are cached (default: the bipcons FMU cache).")
@click.option("--signed-edges", is_flag=True,
              help="Carry sgn(a_ij) as LinearTransformation on xh connections (libcosim/ecos "
                   "apply it; FMPy does not).")
@click.option("--shared-fmus", is_flag=True,
              help="One FMU per kind and shape (the first instance's start values) instead of "
                   "one per instance: smaller, but then only hosts that apply the .ssv parameter "
                   "sets run the scenario.")
@click.option("--fmu", "as_fmu", is_flag=True,
              help="Write the whole network as one co-simulation FMU (OUT/<scenario name>.fmu, an "
                   "fmu-manipulation-toolbox container) instead of the SSP archive.")
@click.option("--fmi", type=click.Choice(["2", "3"]), default="2", show_default=True,
              help="FMI version of the FMUs in the archive: 2.0 (pythonfmu) or 3.0 (pythonfmu3).")
@click.option("--verify", is_flag=True,
              help="After writing, run it in every host installed here over a short horizon "
                   "(0.5 s) and print a table: host, FMI version, ran/failed, max difference "
                   "against bipcons' master in the host's ordering, us per FMU-step.")
def export(scenario, out, h, fmu_dir, signed_edges, shared_fmus, as_fmu, fmi, verify):
    """Write a self-contained SSP 1.0 archive of the co-simulation (runs in libcosim, ecos, FMPy),
    or with --fmu the network as one FMU."""
    from .outdir import safe_name
    if as_fmu and (signed_edges or shared_fmus):
        raise click.UsageError("--fmu takes neither --signed-edges nor --shared-fmus")
    with OutputDir(out, EXPORT) as od:
        s = _load(scenario)
        safe_name(s.name, where=f"{scenario}: name")      # refused before any work
        fmus = Path(fmu_dir) if fmu_dir else None
        if as_fmu:
            from .container import export_fmu
            path = export_fmu(s, od.ensure(), h=h, fmu_dir=fmus, fmi=int(fmi))
        else:
            from .export import export_ssp
            path = export_ssp(s, od.ensure(), h=h, fmu_dir=fmus, signed_edges=signed_edges,
                              shared_fmus=shared_fmus, fmi=int(fmi))
    click.echo(f"export: wrote {Path(out) / path.name}")
    if verify:
        from .verify import table
        from .verify import verify as run_hosts
        final = Path(out) / path.name
        rows = run_hosts(s, None if as_fmu else final, fmi=int(fmi), fmu_dir=fmus,
                         container=final if as_fmu else None)
        click.echo(table(rows))
    after_write(f"the {'FMU' if as_fmu else 'archive'} {Path(out) / path.name} is complete")


@cli.command()
@scenario_arg
@_run_options
@h_option("Communication step h [s] (default: the scenario's, 1 ms).")
@click.option("--scheme", type=click.Choice(["jacobi", "gauss-seidel"]), default=None,
              help="Master algorithm (default: the scenario's, jacobi).")
@click.option("--output-interval", type=SECONDS, default=None,
              help="Recording interval [s], rounded to a whole number of steps.")
@click.option("--feedthrough/--no-feedthrough", default=None,
              help="Honour the follower's direct feedthrough (default: the scenario's, yes); "
                   "--no-feedthrough is libcosim's plain ordering.")
@click.option("--delay", type=click.IntRange(min=0), default=None,
              help="Delay of every agent link, in whole steps (default: the scenario's).")
@click.option("--loss", type=Finite(0, 1, hi_open=True), default=None,
              help="Packet-loss probability of every agent link (default: the scenario's).")
@click.option("--seed", type=click.IntRange(min=0), default=None,
              help="Seed of the loss and delay draws.")
@click.option("--delay-pmf", type=LinkModel("delay"), default=None,
              help="Random delay of every agent link: a pmf over whole steps, e.g. "
                   "0:0.7,1:0.2,3:0.1 (instead of --delay; docs/links.md).")
@click.option("--burst", type=LinkModel("loss"), default=None,
              help="Gilbert-Elliott bursty loss of every agent link: P_GB,P_BG[,LOSS_GOOD,"
                   "LOSS_BAD] (default losses 0 and 1; instead of --loss).")
@click.option("--schedule", type=LinkModel("schedule"), default=None,
              help="Every agent link delivers only at steps k with (k - OFFSET) mod PERIOD in "
                   "STEPS: PERIOD:STEP,STEP,...[@OFFSET], e.g. 4:0,1.")
@click.option("--quantizer", type=LinkModel("quantizer"), default=None,
              help="Quantize the values every agent link sends: uniform:STEP or "
                   "log:DENSITY,U0.")
@click.option("--fmu-dir", type=click.Path(file_okay=False), default=None,
              help="Where built FMUs are cached (default: OUT/fmus).")
@click.option("--fmi", type=click.Choice(["2", "3"]), default="2", show_default=True,
              help="FMI version of the FMUs: 2.0 (pythonfmu) or 3.0 (pythonfmu3; the same numbers).")
@click.option("--progress/--no-progress", default=True, show_default=True)
def run(scenario, out, t_end, fmt, no_plots, h, scheme, output_interval, feedthrough, delay,
        loss, seed, delay_pmf, burst, schedule, quantizer, fmu_dir, fmi, progress):
    """Co-simulate the scenario: FMUs stepped by the fmpy master (the main job)."""
    from .api import cosimulate
    from .budget import preflight
    for a, b, x, y in (("--delay", "--delay-pmf", delay, delay_pmf), ("--loss", "--burst", loss, burst)):
        if x is not None and y is not None:
            fail(f"{a} and {b} both set the agent links' {a[2:]}: give one")
    links = {"delay": delay_pmf if delay_pmf is not None else delay,
             "loss": burst if burst is not None else loss, "schedule": schedule,
             "quantizer": quantizer}
    with OutputDir(out) as od:
        s = _load(scenario)
        names = {"delay": ("--delay" if delay is not None else "--delay-pmf" if delay_pmf is not None
                           else "communication.delay")}
        try:
            est = preflight(s, fmt=fmt, plots=not no_plots, options=names, h=h,
                            scheme=scheme, t_end=t_end, output_interval=output_interval,
                            feedthrough=feedthrough, seed=seed, **links)
        except (SimulationError, ScenarioError, InputError) as e:
            fail(with_options(str(e), {"--h": h, "--t-end": t_end, "--output-interval":
                                       output_interval, "--loss": loss, "--seed": seed}))
        od.reserve(est.disk)
        announce(est, "run")
        with Bar("co-simulation", progress) as bar:
            guard(lambda: cosimulate(s, h=h, scheme=scheme, t_end=t_end,
                                      output_interval=output_interval, feedthrough=feedthrough,
                                      seed=seed, progress=bar, **links,
                                      fmu_dir=Path(fmu_dir) if fmu_dir else od.real / "fmus",
                                      fmi=int(fmi)),
                   od, fmt=fmt, plots=not no_plots, label="run")


@cli.command()
@click.argument("sweepfile", type=click.Path(dir_okay=False))
@click.option("--out", "-o", required=True, type=click.Path(file_okay=False),
              help="Output folder (created; a sweep already there resumes).")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="Points run at once, each in a process of its own (default: one per core); "
                   "0 = serial, in this process.")
@click.option("--engine", type=click.Choice(["local", "dask"]), default=None,
              help="local: the points forked from one template of this process (the default); "
                   "dask: on an embedded Dask LocalCluster of --workers workers (TLS).")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Address of an existing Dask scheduler (e.g. tcp://host:8786 or "
                   "tls://host:8786) instead.")
@click.option("--tls-ca-file", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --scheduler tls://...: the CA certificate (PEM) of the cluster "
                   "(default: Dask's configuration distributed.comm.tls.*).")
@click.option("--tls-cert", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --scheduler tls://...: this client's certificate (PEM).")
@click.option("--tls-key", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --scheduler tls://...: this client's private key (PEM; default: in "
                   "--tls-cert).")
@click.option("--max-points", type=click.IntRange(min=1), default=None,
              help="Refuse a sweep of more points than this, counted before they are "
                   "expanded (default 10000).")
@click.option("--dashboard", is_flag=True,
              help="Run the points on the embedded Dask LocalCluster and serve its dashboard (on "
                   "127.0.0.1 only).")
@click.option("--progress/--no-progress", default=True, show_default=True)
def sweep(sweepfile, out, workers, engine, scheduler, tls_ca_file, tls_cert, tls_key, max_points,
          dashboard, progress):
    """Run one co-simulation per point of a sweep file; one row per point in OUT/sweep.csv."""
    from . import sweep as W
    security = None
    if tls_ca_file or tls_cert or tls_key:
        if not scheduler:
            fail("--tls-ca-file, --tls-cert and --tls-key go with --scheduler tls://...; the "
                  "embedded cluster always uses TLS with temporary credentials")
        if not (tls_ca_file and tls_cert):
            fail("--scheduler with TLS needs both --tls-ca-file and --tls-cert")
        from distributed.security import Security
        security = Security(tls_ca_file=tls_ca_file, tls_client_cert=tls_cert,
                            tls_client_key=tls_key, require_encryption=True)
    clash = (("--scheduler", "the scheduler's workers run the points") if scheduler else
             ("--workers 0", "the points run in this process") if workers == 0 else
             ("--dashboard", "the dashboard is the Dask cluster's") if dashboard and engine == "local" else None)
    if engine is not None and clash:
        fail(f"--engine {engine} does not go with {clash[0]} ({clash[1]}); --engine says how the points "
             "run on this machine: local (forked from one template) or dask (a LocalCluster)")
    # checked before any work or folder: the address, the TLS files, a scheduler that answers
    from .sweep.engine import capped_workers, check_scheduler
    if scheduler:
        if not scheduler.startswith("tls://") and security is not None:
            fail(f"--tls-ca-file, --tls-cert and --tls-key go with a tls:// scheduler, not "
                 f"{scheduler}")
        check_scheduler(scheduler, security)
    elif workers != 0:
        workers = capped_workers(workers, lambda line: click.echo(line, err=True))
    csv_path = Path(out) / "sweep.csv"
    with OutputDir(out, SWEEP) as od:
        try:
            table = W.run_sweep(sweepfile, Path(out), workers=workers, scheduler=scheduler,
                                progress=progress and sys.stderr.isatty(),
                                max_points=max_points or W.MAX_POINTS, security=security,
                                dashboard=dashboard, output=od, engine=engine,
                                notice=lambda line: click.echo(line, err=True))
        except Interrupted as e:   # finished points are on disk, sweep.csv lists them
            fail(f"{e}; finished points are in {csv_path}" if csv_path.is_file() else
                  f"{e}; no point had run",
                  interrupt.exit_status(e.signal) if e.signal else EXIT_INTERRUPTED)
    eng, spec = table.engine, table.spec
    assert spec is not None                # run_sweep's table carries its spec
    counts = {s: sum(r["status"] == s for r in table) for s in W.STATUSES}
    click.echo(f"sweep {spec.name}: {len(table)} points "
               f"({', '.join(f'{n} {s}' for s, n in counts.items() if n)}); ran "
               f"{eng['points_run']}, skipped {eng['points_skipped']} already finished; "
               f"{eng['engine']}{' ' + eng.get('scheduler', '') if 'scheduler' in eng else ''}; "
               f"{eng['wall_s']:.1f} s; wrote {csv_path} and figures/")
    for s in W.stability_summary(table.rows, spec):
        def ms(v):
            return "none" if v is None else f"{v * 1e3:g} ms"
        click.echo(f"  {s['setting']}: stable up to h = {ms(s['largest_stable_h'])}, "
                   f"first diverged at h = {ms(s['first_diverged_h'])}")
    after_write(f"every point ran; {csv_path} is complete")


@cli.command()
@click.argument("folder", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "-o", "out", type=click.Path(dir_okay=False), default=None,
              help="The HTML file (default: FOLDER/report.html).")
def report(folder, out):
    """Write one self-contained HTML page for a run, a stability analysis or a sweep folder."""
    from .report import write_report
    path = write_report(Path(folder), Path(out) if out else None)
    click.echo(f"report: wrote {path}")
    after_write(f"the page {path} is complete")


@cli.command()
@scenario_arg
@click.option("--out", "-o", required=True, type=click.Path(file_okay=False),
              help="Output folder: stability.json, stability_chart.png.")
@click.option("--h", "h", type=Grid(), default=None,
              help="Communication steps [s]: 0.001,0.002,... or start:stop:count "
                   "(default 0.0005:0.01:40).")
@click.option("--c", "c", type=Grid(), default=None,
              help="Uniform coupling gains (default: 60 log-spaced in [0.5, 10]).")
@click.option("--scheme", type=click.Choice(["jacobi", "gauss-seidel"]), default=None,
              help="Master algorithm (default: the scenario's).")
@click.option("--feedthrough/--no-feedthrough", default=None,
              help="Does the master honour the follower's feedthrough (default: the scenario's).")
@click.option("--run", "runs", multiple=True, type=click.Path(exists=True, file_okay=False),
              help="A results folder of `bipcons run` to predict and draw on the chart "
                   "(repeatable).")
@click.option("--observer-u", type=click.Choice(["reported", "recomputed"]), default="reported",
              show_default=True,
              help="Without feedthrough: the follower's observer integrates the u it reported to "
                   "the master (SPEC 9) or one recomputed from the new inputs.")
@click.option("--no-plots", is_flag=True, help="Skip the PNG chart.")
@click.option("--loss", type=click.FloatRange(0, 1, max_open=True), default=None,
              help="I.i.d. packet loss of every agent link: also rho_ms, the mean-square radius "
                   "(default: the scenario's links; docs/stability.md).")
@click.option("--burst", type=LinkModel("loss"), default=None,
              help="Gilbert-Elliott loss of every agent link: P_GB,P_BG[,LOSS_GOOD,LOSS_BAD] "
                   "(instead of --loss).")
@click.option("--schedule", type=LinkModel("schedule"), default=None,
              help="Every agent link delivers only at steps k with (k - OFFSET) mod PERIOD in "
                   "STEPS: PERIOD:STEP,STEP,...[@OFFSET].")
@click.option("--critical-loss", is_flag=True,
              help="Also p_star(h), the smallest loss with rho_ms >= 1, and the rho_ms(p, h) "
                   "chart (mss_chart.png).")
@click.option("--worst-case", is_flag=True,
              help="Also the worst case over arbitrary deliver/hold sequences of the lossy or "
                   "scheduled links (the support): the joint spectral radius bracket at each "
                   "(h, c) of --h x --c (default c: c_i(0); at most 5 points) and the "
                   "destabilising schedule as worst_case_<i>.toml.")
@click.option("--quantizer", type=LinkModel("quantizer"), default=None,
              help="Quantize the values every agent link sends: uniform:STEP or log:DENSITY,U0 "
                   "(default: the scenario's quantizers): the sector-bound certificate (log) or the "
                   "ultimate bound (uniform) at each (h, c) of --h x --c (at most 5 points).")
def stability(scenario, out, h, c, scheme, feedthrough, runs, observer_u, no_plots, loss, burst,
              schedule, critical_loss, worst_case, quantizer):
    """Sampled-data stability chart: rho(h, c) of the frozen-c loop, c*(h), h*(c), runs;
    under lossy links also rho_ms, the mean-square radius, and with --critical-loss p_star."""
    from . import mss as Q
    from . import stability as S
    from .budget import check_stability
    from .console import MAX_GRID_POINTS
    from .results import SimResult
    if loss is not None and burst is not None:
        fail("--loss and --burst both set the agent links' loss: give one")
    n_h, n_c = len(h) if h else 40, len(c) if c else 60     # the defaults: 40 x 60
    if n_h * n_c > MAX_GRID_POINTS:        # counted before any work or folder
        fail(f"--h x --c: {n_h:,} x {n_c:,} = {n_h * n_c:,} points; at most "
             f"{MAX_GRID_POINTS:,} are allowed (each is an eigenvalue problem)")
    if worst_case:
        from .worstcase import MAX_POINTS as WC_POINTS
        if not h or len(h) * (len(c) if c else 1) > WC_POINTS:
            fail(f"--worst-case: give --h (and --c) with at most {WC_POINTS} (h, c) points in all "
                 f"(each is a search over products and an SDP), got {n_h} x {len(c) if c else 1}")
    with OutputDir(out, STABILITY) as od:
        s = _load(scenario)
        over = {k: v for k, v in (("loss", burst if burst is not None else loss),
                                  ("schedule", schedule), ("quantizer", quantizer)) if v is not None}
        try:
            from .orchestrator.run import communication_for
            s_links = s.replace(communication=communication_for(s, **over)) if over else s
            laws = Q.LinkLaws.of(s_links)
        except (ValueError, ScenarioError, InputError) as e:
            fail(str(e))
        for r in runs:           # every run folder read (validated) before any work
            folder = Path(r)
            table = next((folder / f"timeseries.{e}" for e in ("parquet", "csv")
                          if (folder / f"timeseries.{e}").exists()), None)
            if table is None:
                fail(f"--run {folder}: no timeseries.parquet or timeseries.csv")
            S.check_run(f"--run {folder}", SimResult.read(table), s)   # one of this scenario
        try:
            ls = S.LoopSettings.of(s, scheme=scheme, feedthrough=feedthrough,
                                   observer_u=observer_u)
            check_stability(s, ls.delays)
            if worst_case:
                from . import worstcase as W
                W._check_support(laws)
            res = Q.analyse(s, laws=laws, h=h, c=c, scheme=scheme, feedthrough=feedthrough, runs=runs,
                            observer_u=observer_u, critical_loss=critical_loss)
            if worst_case:
                assert res.mss is not None
                res.mss["worst_case"] = W.analyse(s, laws, [(hh, cc) for hh in res.h for cc in
                                                            (c if c else [s.initial.c])], settings=ls)
            quant = _quantizers(s_links)
            if quant:
                from . import quantization as QZ
                qpts = [(hh, cc) for hh in res.h for cc in (c if c else [s.initial.c])]
                if len(qpts) > QZ.MAX_POINTS:      # the scenario's own step and gains
                    qpts = [(s.communication.h, s.initial.c)]
                if laws.empty:
                    try:
                        res.settings["quantization"] = QZ.analyse(s_links, quant, qpts, settings=ls)
                        res.settings.pop("unmodelled", None)
                    except ValueError as e:      # a structure the sector bound does not cover
                        res.settings["quantization"] = {"links": sorted(quant), "not_analysed": str(e)}
                else:
                    res.settings["quantization"] = {"links": sorted(quant), "not_analysed": (
                        "quantizers together with lossy, delay-pmf or scheduled links: the sector bound "
                        "is for the loss-free map")}
        except (ValueError, FileNotFoundError) as e:
            fail(str(e))

        def write(folder):
            for i, pt in enumerate((res.mss or {}).get("worst_case") or []):
                pt["scenario_file"] = None if pt["schedule"] is None else f"worst_case_{i + 1}.toml"
                if pt["scenario_file"]:
                    W.write_scenario(s, pt, Path(folder) / pt["scenario_file"])
            return res.write(folder, plot=not no_plots)
        path = od.commit(write)
    click.echo(f"stability: wrote {path.name}{'' if no_plots else ', stability_chart.png'} to {out}",
               err=True)
    for k, (hh, cs) in enumerate(zip(res.h, res.c_star)):
        ms_text = ""
        if res.rho_ms is not None:
            ms_text = f"; rho_ms in [{res.rho_ms[k].min():.6g}, {res.rho_ms[k].max():.6g}] over c"
            brk = [b for b in ((res.mss or {}).get("rho_ms_bracket") or [[]] * len(res.h))[k] if b]
            if brk:
                ms_text += (f" (rho_ms_bracket: {min(b[0] for b in brk):.10g} <= rho_ms <= "
                            f"{max(b[1] for b in brk):.6g}, certified; not exact)")
        click.echo(f"  h = {hh * 1e3:7.3f} ms: c* = {'none in range' if cs is None else f'{cs:.4g}'}{ms_text}")
    if res.mss is not None and res.mss.get("p_star") is not None:
        for hh, ps in zip(res.mss["h"], res.mss["p_star"]):
            click.echo(f"  h = {hh * 1e3:7.3f} ms, c = {res.mss['c']:.4g}: p* = "
                       f"{'none below 0.999' if ps is None else f'{ps:.4g}'} (loss on {res.mss['on']})")
    for pt in (res.settings.get("quantization") or {}).get("points", []):
        if "log" in pt:
            lg = pt["log"]
            cd = lg["certified_density"]
            click.echo(f"  quantizers at h = {pt['h'] * 1e3:g} ms, c = {pt['c']}: log density {lg['density']:g} "
                       f"(sector {lg['sector']:.4g}) {'certified' if lg['certified'] else 'NOT certified'}; "
                       f"smallest certified density {'none' if cd is None else f'{cd:.4g}'} (sector bound, "
                       "conservative)")
        if "uniform" in pt:
            b = pt["uniform"]["bound_delta_max"]
            click.echo(f"  quantizers at h = {pt['h'] * 1e3:g} ms, c = {pt['c']}: uniform step "
                       f"{pt['uniform']['step']:g}: ultimate bound of each consensus-error state "
                       f"{'none (rho >= 1)' if b is None else f'{b:.4g}'}")
    for pt in (res.mss or {}).get("worst_case") or []:
        up = "inf" if pt["upper"] is None else f"{pt['upper']:.6g}"
        click.echo(f"  worst case at h = {pt['h'] * 1e3:g} ms, c = {pt['c']}: JSR in [{pt['lower']:.6g}, {up}] per "
                   f"step over {len(pt['support'])} links; "
                   + ("no schedule delivering every link found" if pt["scenario_file"] is None else
                      f"schedule (period {pt['product_length']}, every link delivering) rho = "
                      f"{pt['hyper_rho']:.6g}: {pt['scenario_file']}"))
    for p in res.predictions:
        cross = p["t_cross_predicted"]
        click.echo(f"  run {p['run']}: h = {p['h'] * 1e3:g} ms, c* = {p['c_star']:.4g}, "
                   f"max c reached {p['c_max_end']:.4g}; predicted "
                   f"{'unstable from t = %.3g s' % cross if cross is not None else 'stable'}, "
                   f"observed {p['observed']}"
                   f"{' at t = %.3g s' % p['t_diverged'] if p['t_diverged'] is not None else ''}"
                   f" -> {'agrees' if p['agrees'] else 'DISAGREES'}")
    after_write(f"the complete analysis was written to {out}")


def _quantizers(scenario) -> dict:
    """The scenario's quantized links: link -> Quantizer."""
    from .orchestrator.network import link_names
    names = link_names(scenario.graph, scenario.gains.leader_observer)
    out = {}
    for n, a in names.items():
        q = getattr(scenario.communication.link(n, agent=a), "quantizer", None)
        if q is not None:
            out[n] = q
    return out


def _stopped(command: str | None, sig: int | None):
    """A signal stopped a command's work: one line saying what was written, exit 128 + it."""
    sig = sig or interrupt.requested() or interrupt.last_signal()
    left = LEFT_BY_SIGNAL.get(command or "")
    if sig is None:
        fail("interrupted", EXIT_INTERRUPTED)
    fail(f"{command}: interrupted by {interrupt.signal_name(sig)}{'; ' + left if left else ''}",
          interrupt.exit_status(sig))


def _command(argv) -> str | None:
    args = [str(a) for a in (sys.argv[1:] if argv is None else list(argv))]
    if args[:1] == ["--max-memory"]:   # the group's one option with a value
        args = args[2:]
    return next((a for a in args if not a.startswith("-")), None)


def main(argv=None):
    """Entry point: turn every :class:`BipconsError` into one line and exit status 2.

    Every command runs inside :func:`bipcons.interrupt.deferred` from before its arguments
    are parsed until the process exits; those of :data:`LONG_COMMANDS` poll for signals, the
    others run inside :func:`bipcons.interrupt.immediate` (a signal stops them at once, exit
    128 + the signal, with one line saying what was written)."""
    os.environ.setdefault("MPLBACKEND", "Agg")  # figures go to files; no display needed
    os.environ.setdefault("NUMBA_OPT", "1")  # half the cold compile, same speed and bits (docs/performance.md)
    warnings.showwarning = show_warning         # "bipcons: warning: ..." (a renamed key, ...)
    command = _command(argv)
    polls = command in LONG_COMMANDS
    with interrupt.deferred(), (contextlib.nullcontext() if polls else interrupt.immediate()):
        try:
            try:
                rv = cli.main(args=argv, prog_name="bipcons", standalone_mode=False)
            except click.exceptions.Abort:   # a KeyboardInterrupt (the third signal)
                _stopped(command, None)
            except click.UsageError as e:     # one line naming the option (exit 2)
                fail(usage_line(e), e.exit_code)
            except click.ClickException as e:
                fail(e.format_message(), e.exit_code)
            except Interrupted as e:          # e.g. a signal while the FMU loader compiled
                fail(f"{command}: {e}; {LEFT_BY_SIGNAL.get(command or '', 'nothing was written')}"
                     if command in LEFT_BY_SIGNAL else f"{e}; nothing was written",
                     interrupt.exit_status(e.signal) if e.signal else EXIT_INTERRUPTED)
            except BipconsError as e:
                fail(str(e))
            except interrupt.Stop as e:
                _stopped(command, e.signal)
            except KeyboardInterrupt:
                _stopped(command, None)
            except OSError as e:
                name = getattr(e, "filename", None)
                fail(f"{name}: {e.strerror or e}" if name else str(e.strerror or e))
            except MemoryError:
                fail("not enough memory: the estimate made before the work started was too "
                      "low; shorten --t-end, lengthen --output-interval or use fewer points")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            _leave(command, code)
        _leave(command, rv if isinstance(rv, int) else 0)


def _leave(command: str | None, code: int) -> None:
    """Exit with ``code``, decided with the signals blocked (:func:`_last_word`); the mask is
    restored only if ``leave`` returns (the in-process tests)."""
    old = None
    with contextlib.suppress(AttributeError, ValueError, OSError):
        old = signal.pthread_sigmask(signal.SIG_BLOCK, interrupt.SIGNALS)
    try:
        leave(_last_word(command, code), hard=True)
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _last_word(command: str | None, code: int) -> int:
    """The exit status of a command that succeeded (signals blocked): a signal recorded after
    the command's own last check (while it printed its summary) makes it 128 + the signal
    with one line (its results are complete); one that comes later stays pending and dies
    with the process."""
    if code != 0:
        return code
    sig = interrupt.requested()
    if sig is None:
        return 0
    click.echo(f"bipcons: error: {command}: interrupted by {interrupt.signal_name(sig)} after "
               "its work was done; what it wrote is complete", err=True)
    return interrupt.exit_status(sig)


if __name__ == "__main__":
    main()
