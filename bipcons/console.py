"""What the commands of :mod:`bipcons.cli` share: exit statuses, the one-line failure, option
types (seconds, grids), the progress bar, the guard that writes a (partial) run and exits with
the right status, and the text printed about a scenario's communication and a designed cap.

Exit statuses: :data:`EXIT_STOPPED` (1) a run that stopped part-way, its partial results
written; :data:`EXIT_USAGE` (2) a user mistake; :data:`EXIT_INTERRUPTED` (130) Ctrl-C when the
signal is not known (otherwise 128 + the signal number, :func:`bipcons.interrupt.exit_status`).
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import click
import numpy as np

from . import interrupt
from .errors import BipconsError, DesignError, Interrupted, SimulationError
from .outdir import OutputDir

if TYPE_CHECKING:
    from .budget import Estimate

__all__ = ["MAX_GRID", "MAX_GRID_POINTS", "Finite", "usage_line", "with_options", "OPTION_FIELDS",
           "EXIT_STOPPED", "EXIT_USAGE", "EXIT_INTERRUPTED", "fail", "leave", "finish_run",
           "summary", "communication_lines", "Seconds", "SECONDS", "Grid", "cap_lines",
           "design_errors", "h_option", "Bar", "guard", "announce", "after_write", "reference_estimate", "show_warning"]

EXIT_STOPPED, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    click.echo(f"bipcons: error: {message}", err=True)
    sys.exit(code)


def show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as one line on stderr (for :data:`warnings.showwarning`): the message names
    the file and field (a renamed key of a scenario file), so where in bipcons it was raised
    is noise."""
    click.echo(f"bipcons: warning: {message}", err=True)


def leave(code: int, *, hard: bool = False) -> NoReturn:
    """Exit with ``code``. After FMUs were loaded, skip the interpreter's teardown: pythonfmu 0.7's
    C++ wrapper can corrupt the heap when the interpreter is finalised after its instances were
    freed ("free(): corrupted ..." after a finished simulation, NTNU-IHB/PythonFMU#228), which
    would turn a finished run into a crash. Everything is written and flushed by then.
    ``hard`` (a long command, still inside :func:`interrupt.deferred`): skip it too, so a
    signal after the results are written finds the handlers still in place, not a teardown."""
    if hard or "bipcons.orchestrator" in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def finish_run(result, out: OutputDir, *, fmt: str, plots: bool, label: str) -> dict | None:
    """Write a (complete or partial) result into ``out`` as a whole: table + meta.json,
    metrics.json (when there is a sample), plots (when asked and there are two)."""
    from . import metrics
    plots = plots and len(result.t) > 1

    def write(folder: Path):
        nonlocal plots
        table = result.write(folder, fmt=fmt)
        m = metrics.write(result, folder) if len(result.t) else None
        plots = plots and interrupt.requested() is None   # a signal while writing: skip them
        if plots:
            from .plot import write_all
            write_all(result, folder / "plots")
        return table.name, m
    name, m = out.commit(write)
    click.echo(f"{label}: wrote {name}, meta.json{', metrics.json' if m else ''}"
               f"{', plots/*.png' if plots else ''} to {out.path}", err=True)
    return m


def summary(m: dict) -> str:
    def f(v, fmt="{:.3g}"):
        return "never" if v is None else fmt.format(v)
    mae = ", ".join(f(v, "{:.4f}") for v in m["mae_f"])
    return (f"settling (max_i |delta_i| < 0.05 / 0.01): {f(m['t_settle_0.05'], '{:.2f} s')} / "
            f"{f(m['t_settle_0.01'], '{:.2f} s')}; residual last 20 s: "
            f"{f(m['delta_max_last20s'], '{:.2g}')}; fault MAE per follower: [{mae}]; "
            f"theta_hat(T) of follower 1: {[round(v, 3) for v in m['theta_hat_final'][0]]}")


def communication_lines(s) -> list[str]:
    """What the master will do with the communication (the effective rules)."""
    from .orchestrator.network import link_names
    from .plan import Plan
    c = s.communication
    plan = Plan.of(c, s.t_end)          # the grid the run uses
    h = plan.h
    out = [f"master: feedthrough {'honoured' if c.feedthrough else 'not honoured (plain ordering)'}"
           f"; recording every {plan.every} steps = {plan.every * h:.6g} s (requested "
           f"{c.output_interval:g} s); {plan.k_end} steps"
           + (f", the last one {plan.last_step:.6g} s" if plan.shorter_last_step else "")]
    names = link_names(s.graph, s.gains.leader_observer)
    eff = {n: c.link(n, agent=a) for n, a in names.items()}
    eff = {n: e for n, e in eff.items() if e.active}
    if eff:
        random = any(e.loss or e.burst or e.delay_pmf for e in eff.values())
        out.append("links: " + "; ".join(f"{n} {e.text()}" for n, e in eff.items())
                   + (f" (loss seed {c.seed})" if random else ""))
    if c.periods:
        out.append("periods: " + ", ".join(f"{n} every {p} steps ({p * h:g} s)"
                                            + (f", offset {c.offsets[n]} steps" if c.offsets.get(n) else "")
                                            for n, p in c.periods.items()))
    for e, t in zip(plan.events, plan.event_times):
        out.append(f"event: at t = {e.t:g} s (from {t:g} s) "
                   f"{e.link} weight -> {e.weight:g}" + (" (drops out)" if e.weight == 0 else ""))
    return out


class Seconds(click.ParamType):
    """A finite number of seconds > 0 (click's FLOAT takes inf and nan)."""

    name = "seconds"

    def convert(self, value, param, ctx):
        v = click.FLOAT.convert(value, param, ctx)
        if not (v > 0 and v < float("inf")):
            self.fail(f"{value!r} is not a finite number > 0", param, ctx)
        return v


SECONDS = Seconds()


class Finite(click.ParamType):
    """A finite number (click's FLOAT and FloatRange take nan and inf) in [``lo``, ``hi``]
    (``hi_open``: below ``hi``)."""

    name = "number"

    def __init__(self, lo: float | None = None, hi: float | None = None, *, hi_open: bool = False):
        self.lo, self.hi, self.hi_open = lo, hi, hi_open

    def convert(self, value, param, ctx):
        v = click.FLOAT.convert(value, param, ctx)
        lo = -np.inf if self.lo is None else self.lo
        hi = np.inf if self.hi is None else self.hi
        inside = np.isfinite(v) and lo <= v and (v < hi if self.hi_open else v <= hi)
        if not inside:
            rng = (f" in [{lo:g}, {hi:g}{')' if self.hi_open else ']'}" if self.hi is not None
                   else f" >= {lo:g}" if self.lo is not None else "")
            self.fail(f"{value!r} is not a finite number{rng}", param, ctx)
        return v


def usage_line(e: click.UsageError) -> str:
    """A click usage error as the one line of :func:`fail`, naming the option (``--h: '0' is
    not a finite number > 0``) and where to read more."""
    msg = e.format_message()
    if isinstance(e, click.BadParameter) and not isinstance(e, click.MissingParameter):
        hint = e.param_hint if e.param_hint is not None else (
            e.param.get_error_hint(e.ctx) if e.param is not None and e.ctx is not None else None)
        if isinstance(hint, (list, tuple)):
            hint = " / ".join(hint)
        if hint:
            msg = f"{str(hint).replace(chr(39), '').replace(chr(34), '')}: {e.message}"
    where = e.ctx.command_path if e.ctx is not None else "bipcons"
    return f"{msg.rstrip('.')} (see {where} --help)"


# the scenario fields an option sets: its name is added to a message about them
OPTION_FIELDS = {"--h": ("communication step h", "communication.h"), "--t-end": ("t_end",),
                 "--dt": ("dt",), "--output-interval": ("output_interval", "recording interval"),
                 "--delay": ("delay",), "--loss": ("loss",), "--seed": ("seed",)}


def with_options(message: str, given: dict) -> str:
    """``message`` (about the settings of a run) prefixed with the options the user gave that
    it is about (``given``: option -> value, None when not given): ``--h 1e-300: ...``."""
    named = [f"{opt} {v!r}" if isinstance(v, float) else f"{opt} {v}"
             for opt, v in given.items()
             if v is not None and opt not in message
             and any(w in message for w in OPTION_FIELDS.get(opt, ()))]
    return f"{', '.join(named)}: {message}" if named else message


def _numbers(text: str, what: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"expected {what}") from None


def _pmf(text: str) -> dict:
    out = {}
    for item in text.split(","):
        d, sep, p = item.partition(":")
        try:
            out[d.strip()] = float(p)
        except ValueError:
            sep = ""
        if not sep:
            raise ValueError("expected DELAY:PROBABILITY pairs separated by commas, e.g. "
                             "0:0.7,1:0.2,3:0.1")
    return out


def _burst(text: str) -> dict:
    v = _numbers(text, "P_GB,P_BG or P_GB,P_BG,LOSS_GOOD,LOSS_BAD (numbers), e.g. 0.01,0.25")
    if len(v) not in (2, 4):
        raise ValueError(f"expected 2 or 4 numbers (P_GB,P_BG[,LOSS_GOOD,LOSS_BAD]), got {len(v)}")
    return {"model": "gilbert-elliott", "p_gb": v[0], "p_bg": v[1],
            **({"loss_good": v[2], "loss_bad": v[3]} if len(v) == 4 else {})}


def _schedule(text: str) -> dict:
    body, _, offset = text.partition("@")
    period, sep, steps = body.partition(":")
    try:
        out = {"period": int(period), "deliver": [int(s) for s in steps.split(",")]}
        if offset:
            out["offset"] = int(offset)
    except ValueError:
        sep = ""
    if not sep:
        raise ValueError("expected PERIOD:STEP,STEP,...[@OFFSET] (whole base steps), e.g. 4:0,1")
    return out


def _quantizer(text: str) -> dict:
    kind, _, rest = text.partition(":")
    if kind == "uniform":
        v = _numbers(rest, "uniform:STEP, e.g. uniform:0.01")
        if len(v) == 1:
            return {"kind": "uniform", "step": v[0]}
    elif kind == "log":
        v = _numbers(rest, "log:DENSITY,U0, e.g. log:0.9,1e-3")
        if len(v) == 2:
            return {"kind": "log", "density": v[0], "u0": v[1]}
    raise ValueError("expected uniform:STEP or log:DENSITY,U0, e.g. uniform:0.01 or log:0.9,1e-3")


class LinkModel(click.ParamType):
    """A link model given on the command line (``bipcons run --delay-pmf 0:0.7,1:0.3``): parsed
    into the table a scenario file would hold and checked by the scenario schema's own check of
    that key (:data:`bipcons.schema.LINK_VALUES`), so the two refuse the same values."""

    PARSERS = {"delay": ("PMF", _pmf), "loss": ("P_GB,P_BG", _burst),
               "schedule": ("PERIOD:STEPS", _schedule), "quantizer": ("KIND:PARAMS", _quantizer)}

    def __init__(self, key: str):
        self.key = key
        self.name, self._parse = self.PARSERS[key]

    def convert(self, value, param, ctx):
        if not isinstance(value, str):
            return value
        from pydantic_core import PydanticCustomError

        from .schema import LINK_VALUES
        try:
            table = self._parse(value)
            LINK_VALUES[self.key](table)
        except PydanticCustomError as e:      # (a ValueError too)
            ctx_ = e.context or {}
            sub = str(ctx_.get("sub", "")).lstrip(".")
            sub = f"delay {sub}" if sub and self.key == "delay" else sub
            self.fail(f"{value!r}: {sub + ': ' if sub else ''}{ctx_.get('detail', e)}", param, ctx)
        except ValueError as e:
            self.fail(f"{value!r}: {e}", param, ctx)
        return table


def cap_lines(cap, designed, step_observer=None) -> list[str]:
    """What ``design --h`` prints about the cap (and the observer gain chosen for the step,
    ``step_observer``, when it changed the scenario's)."""
    import numpy as np

    from .certificate import multiplier_words
    ct = cap.certificate
    comm = designed.communication
    star = "none up to 20" if cap.c_star is None else f"{cap.c_star:.6g}"
    chosen = step_observer is not None and step_observer.changed
    head = []
    if chosen:
        so = step_observer
        head = [f"Observer gain for h = {cap.h * 1e3:g} ms: Lbar = "
                f"{np.array2string(so.Lbar, precision=4, separator=', ')} (predicted fault MAE "
                f"at most {so.ratio:.3g} x the scenario's Lbar's; {so.evaluations} evaluations, "
                f"{so.wall:.1f} s)"]
    gains = "that Lbar and the scenario's P1, P2" if chosen else "the scenario's Lbar, P1, P2"
    return head + [
        f"Sampled loop at h = {cap.h * 1e3:g} ms ({comm.scheme}, feedthrough "
        f"{'honoured' if comm.feedthrough else 'not honoured'}), {gains}:",
        f"  c*(h) = {star} (uniform gain where rho = 1: no cap above it can be certified)",
        f"  certified c_max = {cap.c_max:.6g} (written: {designed.gains.c_max:g}): every gain "
        f"sequence with c_i in [c_i(0), c_max] keeps the loop stable, every mode decaying at "
        f">= {cap.sigma:.4g} /s (the loop at c_i(0): {cap.sigma0:.4g} /s), the alternating ones "
        f"at >= {cap.sigma_alt:.4g} /s",
        (f"  certificate: a common quadratic Lyapunov function of the {ct.n_vertices} vertex step "
         f"maps ({ct.dim} states, {ct.reduced_dim} essential), re-checked in numpy at every "
         f"vertex: margin {ct.reduced_margin:.3g} (essential), {ct.margin:.3g} (the state); "
         f"{len(cap.tried)} boxes tried, {cap.wall:.1f} s"
         if ct.settings.get("method") != "small-gain" else
         f"  certificate: small-gain with {multiplier_words(ct)} (the S-procedure; {ct.dim} "
         f"states, {ct.reduced_dim} essential), its LMI re-checked in numpy: margin "
         f"{ct.reduced_margin:.3g}; {ct.status}; {len(cap.tried)} boxes tried, {cap.wall:.1f} s"),
    ]


@contextlib.contextmanager
def design_errors(scenario: str):
    """The LMI design of ``bipcons design``: numpy warnings silenced (the numpy re-check of
    every certificate decides), any failure one line naming the scenario and [gains.design]."""
    import numpy as np
    try:
        with np.errstate(all="ignore"):
            yield
    except BipconsError as e:   # infeasible, not certified
        raise DesignError(f"{scenario}: gains.design: {e}") from None
    except (ValueError, ArithmeticError) as e:   # cvxpy refusing NaN/inf data, overflow
        why = e.args[1] if isinstance(e, OverflowError) and len(e.args) == 2 else e
        raise DesignError(f"{scenario}: gains.design: the LMIs cannot be posed with these "
                          f"settings ({why})") from None


class Bar:
    """A tqdm progress bar as an engine's ``progress(done, total)`` callback (on a terminal)."""

    def __init__(self, desc: str, enabled: bool):
        self.desc, self.enabled = desc, enabled and sys.stderr.isatty()
        self.bar: Any = None   # a tqdm bar, made on the first call

    def __call__(self, done: int, total: int):
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm.auto import tqdm
            self.bar = tqdm(total=total, unit="step", unit_scale=True, desc=self.desc,
                            leave=False)
        self.bar.update(done - self.bar.n)

    def __enter__(self):
        return self if self.enabled else None

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()


def guard(run, out: OutputDir, *, fmt: str, plots: bool, label: str):
    """Run, then write results; on a stop or a signal write what exists and exit non-zero.

    Called inside :func:`bipcons.interrupt.deferred` (entered by :func:`main` for
    :data:`LONG_COMMANDS`):
    signals (SIGINT, SIGTERM, SIGHUP) are only recorded; the run stops at its next
    communication point or chunk and the partial result is written as a whole, so a second
    signal never interrupts the write. Exit status 128 + the signal number.
    """
    try:
        result = run()
    except Interrupted as e:
        status = interrupt.exit_status(e.signal or signal.SIGINT)
        if e.result is None:
            fail(f"{e}; nothing was written", status)
        finish_run(e.result, out, fmt=fmt, plots=False, label=label)
        t_last = f"{e.result.t[-1]:.3f} s" if len(e.result.t) else "none"
        fail(f"{e}; partial results (last sample t = {t_last}) written to {out.path}",
              status)
    except SimulationError as e:
        partial = e.result
        if partial is None:  # refused before anything ran (a bad step, horizon or scheme)
            fail(str(e), EXIT_USAGE)
        finish_run(partial, out, fmt=fmt, plots=plots, label=label)
        fail(str(e), EXIT_STOPPED)
    except KeyboardInterrupt as e:   # the third signal, or no handler could be installed
        partial = getattr(e, "result", None)
        if partial is not None:
            finish_run(partial, out, fmt=fmt, plots=False, label=label)
        sig = interrupt.requested()
        fail(f"interrupted; partial results written to {out.path}" if partial is not None
              else "interrupted; nothing was written",
              interrupt.exit_status(sig) if sig else EXIT_INTERRUPTED)
    m = finish_run(result, out, fmt=fmt, plots=plots, label=label)
    sig = interrupt.requested()
    if sig is not None:   # came after the last step, while writing
        fail(f"interrupted by {interrupt.signal_name(sig)} while writing; the complete "
              f"results were written to {out.path}", interrupt.exit_status(sig))
    if m is not None:
        click.echo(summary(m))
    return m


def announce(est, what: str) -> None:
    """Print a long run's estimate (time, memory, disk) before it starts."""
    if est.announce:
        click.echo(est.line(what), err=True)


def after_write(what: str) -> None:
    """A signal that came while the results were written (shielded): exit 128 + signal."""
    sig = interrupt.requested()
    if sig is not None:
        fail(f"interrupted by {interrupt.signal_name(sig)} while writing; {what}",
              interrupt.exit_status(sig))


def h_option(help: str):
    """The option ``--h`` (the communication step [s]) of a command; ``--step``, its old name,
    is still accepted with a warning on stderr (both at once: a usage error)."""
    def decorate(command):
        @functools.wraps(command)
        def call(*args, h=None, old_h=None, **kw):
            if old_h is not None:
                if h is not None:
                    fail("give --h only (--step is its old name)")
                click.echo("bipcons: warning: --step is deprecated: use --h", err=True)
                h = old_h
            return command(*args, h=h, **kw)
        call = click.option("--step", "old_h", type=SECONDS, default=None, hidden=True)(call)
        return click.option("--h", "h", type=SECONDS, default=None, help=help)(call)
    return decorate


MAX_GRID = 10_000          # values of one grid option (counted before they are expanded)
MAX_GRID_POINTS = 100_000  # points of a chart (h x c), each an eigenvalue problem


class Grid(click.ParamType):
    """A list of numbers > 0: ``0.001,0.002`` or ``start:stop:count`` (linear), of at most
    :data:`MAX_GRID` values, counted before anything is expanded."""

    name = "grid"

    def convert(self, value, param, ctx):
        if not isinstance(value, str):
            return value
        try:
            if ":" in value:
                a, b, k = value.split(":")
                count = int(k)
            else:
                count = sum(1 for v in value.split(",") if v.strip())
            if count > MAX_GRID:
                self.fail(f"{value!r} is {count:,} values; at most {MAX_GRID:,} are allowed",
                          param, ctx)
            if ":" in value:
                vals = list(np.linspace(float(a), float(b), count))
            else:
                vals = [float(v) for v in value.split(",") if v.strip()]
        except ValueError:
            self.fail(f"{value!r} is not a comma-separated list or start:stop:count", param, ctx)
        if not vals or not all(np.isfinite(v) and v > 0 for v in vals):
            self.fail(f"{value!r}: expected finite numbers > 0", param, ctx)
        return vals


def reference_estimate(scenario, *, t_end=None, dt=None, fmt: str = "parquet",
                       plots: bool = False) -> "Estimate":
    """Check a reference run before it starts, as the simulator will (its grid and the memory
    of its recording; :class:`SimulationError`), and estimate it."""
    from .budget import REFERENCE_S_PER_FOLLOWER_STEP, Estimate, check_recording, estimate_seconds, recorded_columns
    from .outdir import estimate_bytes
    from .reference import grid  # the simulator's own rules
    t_end, dt, every_t, n_steps, every = grid(scenario, t_end, dt, None)
    n_samples = n_steps // every + 1
    columns = recorded_columns(scenario)
    memory = check_recording(n_samples, columns, t_end=t_end, output_interval=every_t,
                             interval_option="communication.output_interval in the scenario")
    N = scenario.n_followers
    return Estimate(estimate_seconds("reference", steps=n_steps, agents=N), memory,
                    estimate_bytes(n_samples, columns, fmt=fmt, plots=plots),
                    f"{n_steps:,} RK4 steps x {N} followers x "
                    f"{REFERENCE_S_PER_FOLLOWER_STEP * 1e6:.3g} us, measured by "
                    "bench/reference.py")
