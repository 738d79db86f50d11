"""Sweeps: one co-simulation per point of a grid or list of settings, on Dask distributed.

A sweep file (TOML) names a base scenario and the settings that vary::

    name = "paper-sweep"               # optional, default: the file's stem
    description = "..."                # optional
    scenario = "paper.toml"            # the base scenario, relative to this file

    [set]                              # settings of every point (optional)
    "run.t_end" = 40.0

    [[sweep]]                          # a block of points; the sweep is all blocks in order
    label = "step"                     # optional name of the block
    set = { ... }                      # settings of every point of this block
    grid = { "communication.scheme" = ["jacobi", "gauss-seidel"],
             "communication.h" = [0.001, 0.002] }   # cartesian product, last key fastest
    zip = { ... }                      # arrays of one length, taken together (point k: entry k)
    points = [{ "gains.tau2" = 0.0 }, { ... }]         # an explicit list of points

    [output]                           # optional
    format = "parquet"                 # or "csv": each point's time series
    plots = false                      # each point's figures (plots/*.png)

A block's points are the product of its grid, its zip rows and its points (each absent one counts
as one empty point); no block means one point. A **setting** is a dotted path into the scenario
TOML, with 0-based ``[i]`` indices into arrays (``communication.h``, ``communication.scheme``,
``gains.tau2``, ``gains.c0``, ``gains.leader_observer``, ``initial.x[2]``), or a run setting
(``run.t_end``, ``run.output_interval``: the keywords of :func:`bipcons.orchestrator.run`).
Nested tables are read as more path components (``grid.communication.h = [...]`` is
``grid."communication.h"``), except the table value of a link key (a delay pmf, a loss model, a
schedule, a quantizer: ``set.communication.delay = {0 = 0.7, 1 = 0.3}``), which is one value, set
whole. ``grid."communication.seed" = [0, 1, ...]`` is a Monte Carlo over the seeds of the link
draws. Later settings of the same path win (file ``set``, block ``set``, grid, zip, points).
Every point's scenario is the base file's data with its settings applied, validated by
:func:`bipcons.scenario.from_data`, so a bad setting gets the loader's field-path message; the
whole sweep is checked before anything runs.

Outputs in ``DIR``: ``sweep.json`` (the expanded points), ``sweep.csv`` (one row per finished
point, rewritten atomically as points finish), ``points/pNNN-KEY/`` (each point's time series,
``meta.json``, ``metrics.json``, ``row.json``), ``fmus/`` (built once), ``figures/*.png``. A
point that fails or diverges is a row (``status`` complete / diverged / stopped / failed /
error). Re-running the same sweep into ``DIR`` skips every point whose ``row.json`` exists
(matched by a key over its settings and the base scenario's text), except ``error`` rows (an
unexpected exception, a crashed child process, a lost worker), which are run again. Status
``failed``: the master refused the point's run settings before stepping.

The file's schema and the expansion of its points: :mod:`bipcons.sweep.spec`; running them:
:mod:`bipcons.sweep.engine`; the figures: :mod:`bipcons.plot` (``table.plot(which)``).

Engine: on one machine (the default) ``workers`` points at a time (one per core by default, no
more than points to run), each in a process forked from one template of the sweep
(:func:`bipcons.sweep.engine.run_local`: no cluster, nothing listening); an embedded
:class:`distributed.LocalCluster` (``engine="dask"`` or ``dashboard``: processes, one thread
each, TLS); an existing Dask scheduler by address; or ``workers=0``: in-process, one point
after the other (for debugging; the same rows except ``wall_s``). The sweep's first line (a
notice) and ``engine.json``'s ``path`` say which. Each task is one whole co-simulation, run in
a **fresh child process**: pythonfmu loads FMUs into the interpreter of the process that runs
them, is not thread-safe, and pythonfmu 0.7 can corrupt the heap at interpreter exit
(NTNU-IHB/PythonFMU#228); a child per point isolates each point (a crash is an ``error`` row,
never a lost worker) and leaves through ``os._exit`` after its files are written. The child is
a fork of a template that has imported what a point needs and never loaded an FMU
(:mod:`bipcons.sweep.pointproc`). The FMUs come from the user's FMU cache into ``DIR/fmus``
(checked by hash) and are given to each point as bytes (on Dask shipped to the workers, so
they need no shared file system); each point's output files come back as bytes and are
written by the caller. ``engine.json``'s ``timing`` has each point's phases.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import re
import shutil
import signal
import time
from pathlib import Path

from .. import interrupt
from ..errors import Interrupted
from ..outdir import SWEEP, OutputDir, write_atomic
from .engine import (
    LocalPool,
    compiled_step,
    cores,
    engine_path,
    make_row,
    processes_under,
    remote_point,
    run_dask,
    run_local,
    run_point,
    run_serial,
)
from .spec import H_PATH, MAX_POINTS, RERUN, STATUSES, Point, SweepError, SweepSpec, load, loads

__all__ = ["SweepSpec", "Point", "SweepTable", "SweepError", "load", "loads", "run_sweep",
           "processes_under", "run_point", "remote_point", "make_row", "write_csv",
           "write_figures", "write_stability", "stability_summary", "STATUSES", "H_PATH",
           "MAX_POINTS"]

PREDICTION_COLUMNS = ("c_star", "t_cross_predicted", "predicted", "prediction_agrees", "chart")
METRIC_COLUMNS = ("status", "diverged", "t_diverged", "t_settle_0.05", "t_settle_0.01",
                  "delta_max_last20s")
TAIL_COLUMNS = ("c_max", "t_reached", "wall_s", "message", "folder")


# =========================================================================== the table
class SweepTable:
    """The rows of a sweep (one dict per point, in point order) and the CSV they are in."""

    def __init__(self, rows: list[dict], columns: list[str], path: Path | None = None,
                 engine: dict | None = None, spec: SweepSpec | None = None):
        self.rows, self.columns, self.path = rows, columns, path
        self.engine = engine or {}
        self.spec = spec

    def __len__(self):
        return len(self.rows)

    def __iter__(self):
        return iter(self.rows)

    def __getitem__(self, column: str) -> list:
        return [r.get(column) for r in self.rows]

    def to_pandas(self):
        import pandas as pd
        return pd.DataFrame(self.rows, columns=self.columns)

    def __repr__(self):
        done = sum(r["status"] == "complete" for r in self.rows)
        return f"<SweepTable {len(self.rows)} points, {done} complete, {self.path}>"

    def groups(self) -> dict[str, list[dict]]:
        """The rows grouped by every varying setting except h and the recording interval."""
        return _groups(self.rows, self._spec())

    def summary(self) -> list[dict]:
        """:func:`stability_summary` of the rows."""
        return stability_summary(self.rows, self._spec())

    def _spec(self) -> SweepSpec:
        if self.spec is None:
            raise ValueError("a SweepTable built without its SweepSpec cannot group its rows")
        return self.spec

    def plot(self, which: str = "residual_vs_h", *, ax=None):
        """Draw ``"residual_vs_h"``, ``"settling_vs_h"`` or ``"largest_stable_h"``
        (:mod:`bipcons.plot`) and return its matplotlib ``Figure``."""
        from ..plot import sweep_figure
        return sweep_figure(self, which, ax=ax)


def _columns(spec: SweepSpec) -> list[str]:
    n = max((s.n_followers for s in spec.scenarios), default=0)
    return (["point", "key", "block", *spec.setting_paths, "h", *METRIC_COLUMNS,
             *(f"mae_f{i + 1}" for i in range(n)), *TAIL_COLUMNS])


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def _csv_text(rows: list[dict], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in sorted(rows, key=lambda r: r["point"]):
        w.writerow([_cell(r.get(c)) for c in columns])
    return buf.getvalue()


def write_csv(rows: list[dict], columns: list[str], path) -> Path:
    """Write the rows (sorted by point) as CSV, atomically; empty cells for None."""
    write_atomic(Path(path), _csv_text(rows, columns))
    return Path(path)


def _finished(spec: SweepSpec, out: Path) -> dict[int, dict]:
    """Rows of points already on disk (matched by key), except those run again
    (:data:`RERUN`). Each ``row.json`` is read through the validated loader: a damaged one is
    one line naming it (:class:`~bipcons.results.ResultFileError`)."""
    from ..results import ROW, ResultFileError, read_json
    by_key = {}
    for f in sorted((out / "points").glob("*/row.json")):
        try:
            row = read_json(f, ROW, what="sweep row")
        except ResultFileError as e:
            raise ResultFileError(f"{e}; remove {f.parent} to run that point again") from None
        if row["status"] not in STATUSES:
            raise ResultFileError(f"{f}: status {row['status']!r} is not one of "
                                  f"{', '.join(STATUSES)}; remove {f.parent} to run that point "
                                  "again")
        if row["status"] not in RERUN:
            by_key[row["key"]] = (row, f.parent)
    done = {}
    for pt in spec.points:
        if pt.key in by_key:
            row, folder = by_key.pop(pt.key)
            if folder.name != pt.folder:     # the sweep file gained or lost points before it
                target = out / "points" / pt.folder
                shutil.rmtree(target, ignore_errors=True)
                folder.rename(target)
            done[pt.index] = {**row, "point": pt.index, "folder": f"points/{pt.folder}"}
    return done


def run_sweep(spec_or_path, out_dir, *, workers: int | None = None, scheduler: str | None = None,
              progress=None, figures: bool = True, max_points: int | None = MAX_POINTS,
              security=None, dashboard: bool = False, notice=None,
              output: OutputDir | None = None, engine: str | None = None) -> SweepTable:
    """Run a sweep (a :class:`SweepSpec` or a sweep file) into ``out_dir``; return its table.

    ``workers``: points run at once on this machine (default: one per core, and no more than
    points to run), each in a process of its own forked from the sweep's template
    (:func:`bipcons.sweep.engine.run_local`); ``0`` runs them in this process, one after the
    other. ``engine="dask"`` (or ``dashboard``) runs them on an embedded Dask LocalCluster of
    ``workers`` workers instead. ``scheduler``: the address of an existing Dask scheduler
    (``workers`` is then ignored; ``security``: its :class:`distributed.security.Security`,
    e.g. TLS, else Dask's configuration). ``dashboard``: serve the embedded cluster's
    dashboard (on 127.0.0.1). ``progress``:
    ``True`` for a tqdm bar over points, or a callable given each finished row. ``notice``: a
    callable given lines worth telling (repeated points, a long estimate). Finished points
    (``row.json`` present) are not run again.

    ``out_dir`` is an output folder (:data:`bipcons.outdir.SWEEP`): checked and locked before
    anything is read (``output``: one the caller has opened already), written file by file.
    A signal (inside :func:`bipcons.interrupt.deferred`) stops the sweep within about 2 s with
    :class:`~bipcons.errors.Interrupted`: running points are killed (their process groups,
    reaped) and run again on resume; finished points stay in ``sweep.csv``.
    """
    own = output is None
    if output is None:
        od = OutputDir(out_dir, SWEEP)
        od.open()
    else:
        od = output
    try:
        return _run_sweep(spec_or_path, od, workers=workers, scheduler=scheduler, engine=engine,
                          progress=progress, figures=figures, max_points=max_points,
                          security=security, dashboard=dashboard, notice=notice)
    except (KeyboardInterrupt, interrupt.Stop):   # a signal in work that does not poll
        sig = interrupt.requested() or interrupt.last_signal() or signal.SIGINT
        raise Interrupted(f"sweep interrupted by {interrupt.signal_name(sig)}; run the same "
                          "command again to resume", signal=sig) from None
    finally:
        if own:
            od.close()


def _run_sweep(spec_or_path, od: OutputDir, *, workers, scheduler, engine, progress, figures,
               max_points, security, dashboard, notice) -> SweepTable:
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if engine not in (None, "local", "dask"):
        raise ValueError(f"engine must be 'local' or 'dask', got {engine!r}")
    use_dask = bool(scheduler or dashboard or engine == "dask")
    # on one machine the points' template starts first: its imports overlap what follows
    pool = LocalPool() if workers != 0 and not use_dask else None
    try:
        return _run_points(spec_or_path, od, pool, workers=workers, scheduler=scheduler, use_dask=use_dask,
                           progress=progress, figures=figures, max_points=max_points, security=security,
                           dashboard=dashboard, notice=notice)
    finally:
        if pool is not None:
            pool.close()


def _run_points(spec_or_path, od: OutputDir, pool, *, workers, scheduler, use_dask, progress, figures,
                max_points, security, dashboard, notice) -> SweepTable:
    with interrupt.immediate():     # expanding and checking the points does not poll
        spec = spec_or_path if isinstance(spec_or_path, SweepSpec) else load(
            spec_or_path, max_points=max_points)
    out = od.real
    od.ensure("points")
    od.write_file("sweep.json", json.dumps(spec.to_dict(), indent=1, default=str) + "\n")
    columns = _columns(spec)
    rows = _finished(spec, out)
    od.write_file("sweep.csv", _csv_text(list(rows.values()), columns))
    todo = [pt.index for pt in spec.points if pt.index not in rows]
    if pool is not None and not todo:      # every point is finished: the template is not needed
        pool.close()
    elif pool is not None:                 # the template(s) the points fork from
        pool.prepare([compiled_step(spec, k) for k in todo])
    if workers != 0 and not scheduler:     # no worker without a point to run
        workers = max(min(workers or cores(), len(todo)), 1)
    n_workers = 1 if workers == 0 and not scheduler else (None if scheduler else workers)
    path = engine_path(len(todo), workers=workers, scheduler=scheduler, dask=use_dask)
    if notice:       # the first line: how the points run
        notice(f"sweep {spec.name}: {len(todo)} of {len(spec.points)} points to run {path}")
        if spec.duplicates:
            notice(spec.duplicates_line())
    _announce(spec, todo, n_workers, notice)
    paths = _build_fmus(spec, todo, od)

    def on_row(row):
        rows[row["point"]] = row
        od.write_file("sweep.csv", _csv_text(list(rows.values()), columns))

    wall = time.perf_counter()
    ran: dict[str, object]
    with _progress(progress, len(spec.points), len(rows), on_row) as report:
        if not todo:
            ran = {"engine": "none (every point was finished)"}
        elif workers == 0 and not scheduler:
            ran = {"engine": "serial", "isolation": "in-process"}
            run_serial(spec, todo, od, out / "fmus", report)
        elif not use_dask:
            blob = {name: p.read_bytes() for name, p in paths.items()}
            ran = run_local(spec, todo, od, blob, report, workers=workers, pool=pool)
        else:
            blob = {name: p.read_bytes() for name, p in paths.items()}
            ran = run_dask(spec, todo, od, blob, report, workers=workers, scheduler=scheduler,
                           security=security, dashboard=dashboard, notice=notice)
    ran["path"] = path
    ran.update(points_run=len(todo), points_skipped=len(spec.points) - len(todo),
               wall_s=time.perf_counter() - wall)
    if pool is not None:      # before the figures and charts: nothing of the points is left running
        pool.close()
    ordered = [rows[k] for k in sorted(rows)]
    if todo or not (out / "engine.json").is_file():   # keep the engine that ran the points
        od.write_file("engine.json", json.dumps(ran, indent=1) + "\n")
    if figures:
        ordered, columns = _draw(ordered, columns, spec, od)
    return SweepTable(ordered, columns, out / "sweep.csv", ran, spec)


def _build_fmus(spec: SweepSpec, todo: list[int], od: OutputDir) -> dict:
    """The FMUs the points' runs step, in ``DIR/fmus``, once per distinct scenario (points that
    differ in run settings only share them; scenarios of the same shapes share the files too);
    ``{file name: path}``. They come from the user's FMU cache (the one ``bipcons run`` uses,
    :func:`bipcons.fmus.build.default_cache_dir`; built there if missing), copied with the hash
    of the bytes copied, so a sweep does not rebuild what an earlier command built (2-8 s for the
    paper's four: the C loader compiled, each FMU validated); straight into ``DIR/fmus`` if that
    cache cannot be written."""
    from ..orchestrator.run import run_fmus
    paths: dict = {}
    distinct = {json.dumps(spec.points[k].scenario_settings, sort_keys=True, default=str):
                spec.scenarios[k] for k in todo}
    folder = od.ensure("fmus")
    with interrupt.immediate():     # an FMU build does not poll
        for sc in distinct.values():
            try:
                cached = run_fmus(sc)
            except OSError:         # no writable cache: build here
                paths.update(run_fmus(sc, folder))
                continue
            for name, src in cached.items():
                paths[name] = _copy_fmu(src, folder / name)
    return paths


def _copy_fmu(src: Path, dst: Path) -> Path:
    """``dst``: the cached FMU ``src``, unless ``dst`` already holds a verified FMU (a resumed
    sweep); its sidecar is the hash of the bytes written, so a change of ``src`` meanwhile makes
    the run rebuild it rather than use unverified bytes (:func:`bipcons.fmus.build.verify`)."""
    import hashlib

    from ..fmus.build import sidecar, verify
    if not verify(dst):
        return dst
    data = src.read_bytes()
    write_atomic(dst, data)
    write_atomic(sidecar(dst), f"{hashlib.sha256(data).hexdigest()}  {dst.name}\n")
    return dst


@contextlib.contextmanager
def _progress(progress, total: int, done: int, on_row):
    """``on_row`` followed by the progress report of a finished row: ``progress`` ``True`` is a
    tqdm bar over points, a callable is given each row."""
    bar = None
    if progress is True:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, initial=done, unit="point", desc="sweep")

    def report(row):
        on_row(row)
        if bar is not None:
            bar.update(1)
        elif callable(progress):
            progress(row)
    try:
        yield report
    finally:
        if bar is not None:
            bar.close()


def _draw(ordered: list[dict], columns: list[str], spec: SweepSpec, od: OutputDir):
    """The figures and, with ``[output] stability``, the stability charts of every group with
    each point predicted on them (``sweep.csv`` gains the prediction columns); returns the
    rows and columns."""
    interrupt.checkpoint("after every point ran, before the figures", who="sweep")
    with interrupt.immediate():   # the charts' analyses do not poll
        charts = _stability_analyses(ordered, spec, od.real) if spec.stability else []

    def draw(folder: Path):
        write_figures(ordered, folder, spec=spec)
        for slug, label, res, _rs in charts:
            if not isinstance(res, Exception):
                _chart(res, spec, label, folder / f"stability_{slug}.png")
    od.replace_dir("figures", draw, during=interrupt.immediate)
    if not spec.stability:
        return ordered, columns
    od.replace_dir("stability", lambda folder: [
        res.write(folder / slug) for slug, _, res, _ in charts
        if not isinstance(res, Exception)], during=interrupt.immediate)
    preds = _predictions(ordered, charts)
    columns = columns + list(PREDICTION_COLUMNS)
    ordered = [{**r, **preds.get(r["point"], {})} for r in ordered]
    od.write_file("sweep.csv", _csv_text(ordered, columns))
    return ordered, columns


def _announce(spec: SweepSpec, todo: list[int], workers: int | None, notice) -> None:
    """Tell the estimated wall time of the points to run when it exceeds
    :data:`bipcons.budget.ANNOUNCE_AFTER` (per point: its co-simulation and its child)."""
    from ..budget import ANNOUNCE_AFTER, SWEEP_S_PER_POINT, format_duration
    if not notice or not todo:
        return
    total = sum(spec.seconds[k] for k in todo) + SWEEP_S_PER_POINT * len(todo)
    seconds = total / (workers or 1)
    if seconds > ANNOUNCE_AFTER:
        on = f"on {workers} worker{'s' if workers != 1 else ''}" if workers else \
            "on one worker (the scheduler's cluster may have more)"
        notice(f"sweep: estimated {format_duration(seconds)} {on} for {len(todo)} points "
               f"({format_duration(total)} of co-simulation from bench/cosim.py's cost per FMU-step, "
               f"{SWEEP_S_PER_POINT:g} s per point to start its process)")


# =========================================================================== figures
RECORDING = ("communication.output_interval", "run.output_interval")  # not the dynamics


def _groups(rows: list[dict], spec: SweepSpec) -> dict[str, list[dict]]:
    """Rows grouped by every varying setting except h and the recording interval."""
    varying = [p for p in spec.setting_paths if p != H_PATH and p not in RECORDING and len(
        {json.dumps(r.get(p), sort_keys=True) for r in rows}) > 1]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        parts = dict.fromkeys(f"{p.rsplit('.', 1)[-1]}={_short(r[p])}" for p in varying
                              if r.get(p) is not None)   # None: the file leaves it to a default
        groups.setdefault(", ".join(parts) or "all", []).append(r)
    return groups


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return json.dumps(v) if isinstance(v, (list, dict)) else str(v)


def stability_summary(rows: list[dict], spec) -> list[dict]:
    """Per group of settings: the largest h up to which every point is stable, the smallest
    h that diverged."""
    out = []
    for label, rs in _groups(rows, spec).items():
        rs = sorted((r for r in rs if r.get("h") is not None), key=lambda r: r["h"])
        stable, first_bad = None, None
        for r in rs:
            if r["status"] == "complete":
                if first_bad is None:
                    stable = r["h"]
            elif r["status"] == "diverged" and first_bad is None:
                first_bad = r["h"]
        out.append({"setting": label, "largest_stable_h": stable, "first_diverged_h": first_bad,
                    "points": len(rs)})
    return out


def write_figures(rows: list[dict], out_dir, *, spec: SweepSpec) -> list[Path]:
    """Residual and settling time against h (diverged points marked), the largest stable h
    per setting (:data:`bipcons.plot.SWEEP_FIGURES`) as PNG files. Only figures the sweep has
    data for are drawn (none without two values of h)."""
    from ..plot import SWEEP_FIGURES, save
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if len({r.get("h") for r in rows}) < 2:
        return []
    table = SweepTable(rows, [], spec=spec)
    written = []
    for name, make in SWEEP_FIGURES.items():
        save(make(table), out / f"{name}.png")
        written.append(out / f"{name}.png")
    return written


def _chart(res, spec: SweepSpec, label: str, path: Path) -> None:
    """A sweep group's stability chart (:func:`bipcons.plot.stability_chart`, every point's
    trajectory on it; the details per point are in ``sweep.csv``) as a PNG file."""
    from ..plot import save, stability_chart
    save(stability_chart(res, title=f"{spec.name}: {label}: stability chart, "
                                    f"{len(res.predictions)} points", run_lines=False),
         path, dpi=120)


# =========================================================================== stability charts
# Coarser than bipcons.stability's defaults (40 x 60), to keep a sweep's charts cheap: h every
# 0.5 ms to 10 ms, c log-spaced from 0.8 to 10 (c_i starts at c_i(0) and only grows); c*(h)
# is refined by bisection on each row.
H_GRID = tuple(round(5e-4 * (k + 1), 6) for k in range(20))
C_GRID = tuple(0.8 * 12.5 ** (k / 23) for k in range(24))


def _loop_label(ls) -> str:
    parts = [ls.scheme]
    if not ls.feedthrough:
        parts.append("no feedthrough")
    if ls.delays:
        parts.append("delay " + ", ".join(sorted({str(v) for v in ls.delays.values()}))
                     + f" step(s) on {len(ls.delays)} links")
    if ls.periods:
        parts.append("periods " + ", ".join(f"{k}={v}" for k, v in sorted(ls.periods.items())))
    if ls.weights:
        parts.append(f"{len(ls.weights)} weight events")
    return ", ".join(parts)


def _stability_analyses(rows: list[dict], spec: SweepSpec, out_dir, *, h=None,
                        c=None) -> list[tuple]:
    """The stability analysis (:func:`bipcons.stability.analyse`) of every group of points
    with the same loop settings (scheme, feedthrough, delays, periods, weights: what
    ``rho(h, c)`` depends on; packet loss does not enter it), every point's run predicted:
    ``[(slug, label, result or the exception that prevented it, rows), ...]``."""
    import dataclasses

    from .. import stability as S
    from ..budget import check_stability
    out = Path(out_dir)
    groups: dict[str, tuple] = {}
    for r in rows:
        folder = out / r["folder"]
        if not any((folder / f"timeseries.{e}").is_file() for e in ("parquet", "csv")):
            continue
        sc = spec.scenarios[r["point"]]
        ls = S.LoopSettings.of(sc)
        key = json.dumps(dataclasses.asdict(ls), sort_keys=True, default=str)
        groups.setdefault(key, (sc, ls, []))[2].append(r)
    charts = []
    for sc, ls, rs in groups.values():
        label = _loop_label(ls)
        slug = re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")
        res: S.StabilityResult | Exception
        try:
            check_stability(sc, ls.delays)
            res = S.analyse(sc, h=list(h or H_GRID), c=list(c or C_GRID),
                             runs=[out / r["folder"] for r in rs])
            res.settings["sweep_group"] = label
        except Exception as e:  # noqa: BLE001 - the points are done; say why there is no chart
            res = e
        charts.append((slug, label, res, rs))
    return charts


def _predictions(rows: list[dict], charts: list[tuple]) -> dict:
    """The prediction columns of ``sweep.csv`` per point index."""
    preds: dict[int, dict] = {}
    for slug, _label, res, rs in charts:
        if isinstance(res, Exception):
            for r in rs:
                preds[r["point"]] = {"chart": f"none: {type(res).__name__}: {res}"}
            continue
        for r, p in zip(rs, res.predictions):
            preds[r["point"]] = {"c_star": p["c_star"], "t_cross_predicted":
                                 p["t_cross_predicted"], "predicted": p["predicted"],
                                 "prediction_agrees": p["agrees"],
                                 "chart": f"stability/{slug}"}
    return preds


def write_stability(rows: list[dict], spec: SweepSpec, out_dir, *, h=None, c=None) -> dict:
    """The stability charts of a sweep's groups (:func:`_stability_analyses`), with every
    point's trajectory ``(h, max_i c_i(t))`` on them. Writes
    ``DIR/stability/<group>/stability.json`` and ``stability_chart.png``, a copy as
    ``DIR/figures/stability_<group>.png``; returns the prediction columns per point index.
    (``bipcons sweep`` writes the same through its output folder, each folder swapped in.)"""
    out = Path(out_dir)
    charts = _stability_analyses(rows, spec, out, h=h, c=c)
    for slug, label, res, _rs in charts:
        if isinstance(res, Exception):
            continue
        res.write(out / "stability" / slug)
        (out / "figures").mkdir(parents=True, exist_ok=True)
        _chart(res, spec, label, out / "figures" / f"stability_{slug}.png")
    return _predictions(rows, charts)
