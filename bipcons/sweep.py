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
             "communication.step" = [0.001, 0.002] }   # cartesian product, last key fastest
    zip = { ... }                      # arrays of one length, taken together (point k: entry k)
    points = [{ "gains.tau2" = 0.0 }, { ... }]         # an explicit list of points

    [output]                           # optional
    format = "parquet"                 # or "csv": each point's time series
    plots = false                      # each point's figures (plots/*.png)

A block's points are the product of its grid, its zip rows and its points (each absent one counts
as one empty point); no block means one point. A **setting** is a dotted path into the scenario
TOML, with 0-based ``[i]`` indices into arrays (``communication.step``, ``communication.scheme``,
``gains.tau2``, ``gains.c0``, ``gains.leader_observer``, ``initial.x[2]``), or a run setting
(``run.t_end``, ``run.output_interval``: the keywords of :func:`bipcons.orchestrator.run`).
Nested tables are read as more path components (``grid.communication.step = [...]`` is
``grid."communication.step"``). Later settings of the same path win (file ``set``, block ``set``,
grid, zip, points). Every point's scenario is the base file's data with its settings applied,
validated by :func:`bipcons.scenario.from_data`, so a bad setting gets the loader's field-path
message; the whole sweep is checked before anything runs.

Outputs in ``DIR``: ``sweep.json`` (the expanded points), ``sweep.csv`` (one row per finished
point, rewritten atomically as points finish), ``points/pNNN-KEY/`` (each point's time series,
``meta.json``, ``metrics.json``, ``row.json``), ``fmus/`` (built once), ``figures/*.png``. A
point that fails or diverges is a row (``status`` complete / diverged / stopped / failed /
error). Re-running the same sweep into ``DIR`` skips every point whose ``row.json`` exists
(matched by a key over its settings and the base scenario's text), except ``error`` rows (an
unexpected exception, a crashed child process, a lost worker), which are run again. Status
``failed``: the master refused the point's run settings before stepping.

Engine: an embedded :class:`distributed.LocalCluster` (processes, one thread each, one worker per
core) by default, an existing Dask scheduler by address, or ``workers=0``: in-process, one point
after the other (for debugging; the same rows except ``wall_s``). On Dask each task is one whole
co-simulation, run in a **fresh child process** of the worker: pythonfmu loads FMUs into the
interpreter of the process that runs them, is not thread-safe, and pythonfmu 0.7 can corrupt the
heap at interpreter exit (NTNU-IHB/PythonFMU#228); a child per point isolates each point (a crash
is an ``error`` row, never a lost worker) and leaves through ``os._exit`` after its files are
written. It costs 0.45-0.7 s per point (start-up and imports, measured by ``bench/sweep.py``
on a shared 2-core machine), against 4-12 s for a 40-100 s paper co-simulation at 1 ms. The FMUs are built
once in the calling process and shipped to every worker as bytes (so workers need no shared
file system); each point's output files come back as bytes and are written by the caller.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import difflib
import hashlib
import io
import json
import math
import os
import pickle
import re
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from . import interrupt
from .errors import Interrupted, ScenarioError, SimulationError
from .outdir import SWEEP, OutputDir, write_atomic

__all__ = ["SweepSpec", "Point", "SweepTable", "SweepError", "load", "loads", "run_sweep",
           "processes_under",
           "run_point", "make_row", "write_csv", "write_figures", "write_stability",
           "stability_summary", "stability_chart", "STATUSES", "H_PATH"]

STATUSES = ("complete", "diverged", "stopped", "failed", "error", "interrupted")
RERUN = ("error", "interrupted")   # statuses a resumed sweep runs again
H_PATH = "communication.step"
RUN_SETTINGS = ("t_end", "output_interval")
PREDICTION_COLUMNS = ("c_star", "t_cross_predicted", "predicted", "prediction_agrees", "chart")
METRIC_COLUMNS = ("status", "diverged", "t_diverged", "t_settle_0.05", "t_settle_0.01",
                  "delta_max_last20s")
TAIL_COLUMNS = ("c_max", "t_reached", "wall_s", "message", "folder")


class SweepError(ScenarioError):
    """A sweep file is malformed or one of its points is not a valid scenario."""


# =========================================================================== file schema
class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True,
                              populate_by_name=True)


class _BlockT(_Strict):
    label: str | None = None
    set_: dict[str, Any] = Field(default_factory=dict, alias="set")
    grid: dict[str, Any] = Field(default_factory=dict)
    zip_: dict[str, Any] = Field(default_factory=dict, alias="zip")
    points: list[dict[str, Any]] = Field(default_factory=list)


class _OutputT(_Strict):
    format: Literal["parquet", "csv"] = "parquet"
    plots: bool = False
    stability: bool = True


class _FileT(_Strict):
    name: str | None = None
    description: str = ""
    scenario: str
    set_: dict[str, Any] = Field(default_factory=dict, alias="set")
    sweep: list[_BlockT] = Field(default_factory=list)
    output: _OutputT = Field(default_factory=_OutputT)


class _RunT(_Strict):
    t_end: float | None = Field(default=None, gt=0)
    output_interval: float | None = Field(default=None, gt=0)


_KEYS = {_FileT: "name, description, scenario, set, sweep, output",
         _BlockT: "label, set, grid, zip, points", _OutputT: "format, plots, stability",
         _RunT: ", ".join(RUN_SETTINGS)}


def _loc_text(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            part = {"set_": "set", "zip_": "zip"}.get(part, part)
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", part):
                part = json.dumps(part)
            out += f".{part}" if out else part
    return out


def _pydantic_line(e: ValidationError, model) -> str:
    msgs = []
    for x in e.errors():
        loc, kind = x["loc"], x["type"]
        where = _loc_text(loc)
        if kind == "extra_forbidden":
            owner = model
            if model is _FileT and len(loc) > 1:
                owner = _OutputT if loc[0] == "output" else _BlockT
            near = difflib.get_close_matches(str(loc[-1]), _KEYS[owner].split(", "), n=1)
            hint = f"; did you mean {near[0]}?" if near else ""
            msgs.append(f"{where}: unknown key{hint} (allowed: {_KEYS[owner]})")
        elif kind == "missing":
            msgs.append(f"{where}: missing (required)")
        else:
            got = x.get("input")
            msgs.append(f"{where}: {x['msg'].lower()}, got {json.dumps(got, default=str)}")
    return "; ".join(msgs)


# =========================================================================== points
@dataclass(frozen=True)
class Point:
    """One point of a sweep: its settings (path -> value) and where each came from."""

    index: int
    block: str
    settings: dict
    where: dict = field(default_factory=dict, compare=False)
    key: str = ""
    values: dict = field(default_factory=dict, compare=False)  # every swept path: its value here

    @property
    def folder(self) -> str:
        return f"p{self.index:03d}-{self.key[:8]}"

    @property
    def run_settings(self) -> dict:
        return {k[4:]: v for k, v in self.settings.items() if k.startswith("run.")}

    @property
    def scenario_settings(self) -> dict:
        return {k: v for k, v in self.settings.items() if not k.startswith("run.")}

    def text(self) -> str:
        return ", ".join(f"{k} = {json.dumps(v)}" for k, v in self.settings.items()) or "base"


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file: the base scenario's data and the expanded points."""

    name: str
    path: str
    description: str
    scenario_path: str
    scenario_data: dict
    scenario_text: str
    points: tuple[Point, ...]
    format: str = "parquet"
    plots: bool = False
    stability: bool = True       # stability charts (bipcons.stability) with every point on them
    scenarios: tuple = ()        # the validated Scenario of each point
    duplicates: tuple = ()       # ((file-order number, the earlier one it repeats, text), ...)
    seconds: tuple = ()          # the estimated wall time of each point (bipcons.budget)

    @property
    def setting_paths(self) -> list[str]:
        seen: dict[str, None] = {}
        for p in self.points:
            seen.update(dict.fromkeys(p.settings))
        return list(seen)

    def to_dict(self) -> dict:
        return {"name": self.name, "path": self.path, "description": self.description,
                "scenario": self.scenario_path, "format": self.format, "plots": self.plots,
                "settings": self.setting_paths,
                "points": [{"point": p.index, "key": p.key, "folder": p.folder,
                            "block": p.block, "settings": p.settings} for p in self.points],
                "duplicates": [{"point": a, "repeats": b, "settings": t}
                               for a, b, t in self.duplicates]}

    def duplicates_line(self) -> str:
        """One line saying which points of the file repeat earlier ones ('' if none)."""
        if not self.duplicates:
            return ""
        listed = "; ".join(f"point {a} = point {b} ({t})" for a, b, t in self.duplicates[:3])
        more = f" and {len(self.duplicates) - 3} more" if len(self.duplicates) > 3 else ""
        n = len(self.duplicates)
        return (f"{self.path}: {n} point{'s' if n > 1 else ''} of the file repeat{'' if n > 1 else 's'} "
                f"an earlier one and {'run' if n > 1 else 'runs'} once ({listed}{more}); "
                f"{len(self.points)} distinct points")


_PATHLIKE = re.compile(r'[."\[]')   # a top-level key that is already a dotted path


def _flatten(table: dict, prefix: str, where: str, out: dict, locs: dict, *, leaf_lists: bool):
    """Nested tables -> dotted paths. With ``leaf_lists`` the leaves are arrays (grid, zip)."""
    for k, v in table.items():
        path = _join(prefix, k) if prefix or not _PATHLIKE.search(k) else k
        loc = f"{where}.{json.dumps(path) if not _BARE.fullmatch(path) else path}"
        if isinstance(v, dict):
            _flatten(v, path, where, out, locs, leaf_lists=leaf_lists)
            continue
        if leaf_lists and not (isinstance(v, list) and v):
            raise SweepError(f"{loc}: expected a non-empty array of values, got "
                             f"{json.dumps(v, default=str)}")
        out[path] = v
        locs[path] = loc


_PART = re.compile(r'(?:"([^"]+)"|([A-Za-z0-9_-]+))((?:\[\d+\])*)(\.|$)')
_BARE = re.compile(r"[A-Za-z0-9_-]+")


def _join(prefix: str, key: str) -> str:
    """``prefix.key``, the key quoted unless bare (``links."follower2->follower1"``)."""
    key = key if _BARE.fullmatch(key) else json.dumps(key)
    return f"{prefix}.{key}" if prefix else key


def _parse_path(path: str) -> list:
    """``'a.b[2]."x->y".c'`` -> ``['a', 'b', 2, 'x->y', 'c']``."""
    parts: list = []
    pos = 0
    while True:
        m = _PART.match(path, pos)
        if not m or m.end() == pos:
            raise ValueError(f"{json.dumps(path)} is not a dotted path of keys with optional [i] "
                             "indices")
        parts.append(m.group(1) or m.group(2))
        parts += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(3))]
        pos = m.end()
        if not m.group(4):
            if pos != len(path):
                raise ValueError(f"{json.dumps(path)} is not a dotted path")
            return parts


def _apply(data: dict, path: str, value) -> None:
    """Set ``path`` (dotted, with [i]) in the TOML data; missing tables are created."""
    parts = _parse_path(path)
    node: Any = data
    for k, part in enumerate(parts[:-1]):
        here = ".".join(str(p) for p in parts[:k + 1])
        if isinstance(part, int):
            if not isinstance(node, list) or part >= len(node):
                raise ValueError(f"{here}: index {part} is out of range "
                                 f"({len(node) if isinstance(node, list) else 0} entries)")
            node = node[part]
        else:
            if not isinstance(node, dict):
                raise ValueError(f"{here}: not a table")
            node = node.setdefault(part, {} if isinstance(parts[k + 1], str) else [])
    last = parts[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise ValueError(f"index {last} is out of range "
                             f"({len(node) if isinstance(node, list) else 0} entries)")
        node[last] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ValueError(f"{path}: the parent is not a table")


def _block_size(b: int, blk: _BlockT) -> tuple[int, str]:
    """The number of points of a block, counted before expanding it, and how ('grid 100 x
    100', 'zip 5', 'points 3')."""
    where = f"sweep[{b}]"
    grid, zipped, at = {}, {}, {}
    _flatten(blk.grid, "", f"{where}.grid", grid, at, leaf_lists=True)
    _flatten(blk.zip_, "", f"{where}.zip", zipped, at, leaf_lists=True)
    n, parts = 1, []
    if grid:
        n *= math.prod(len(v) for v in grid.values())
        parts.append("grid " + " x ".join(str(len(v)) for v in grid.values()))
    if zipped:
        n *= max(len(v) for v in zipped.values())
        parts.append(f"zip {max(len(v) for v in zipped.values())}")
    if blk.points:
        n *= len(blk.points)
        parts.append(f"points {len(blk.points)}")
    return n, f"{where}: {' x '.join(parts) if parts else 'one point'}"


def _block_points(b: int, blk: _BlockT, common: dict, common_at: dict):
    where = f"sweep[{b}]"
    fixed, fixed_at = dict(common), dict(common_at)
    _flatten(blk.set_, "", f"{where}.set", fixed, fixed_at, leaf_lists=False)
    grid, grid_at = {}, {}
    _flatten(blk.grid, "", f"{where}.grid", grid, grid_at, leaf_lists=True)
    zipped, zip_at = {}, {}
    _flatten(blk.zip_, "", f"{where}.zip", zipped, zip_at, leaf_lists=True)
    lengths = {len(v) for v in zipped.values()}
    if len(lengths) > 1:
        raise SweepError(f"{where}.zip: arrays of different lengths "
                         f"({', '.join(f'{k}: {len(v)}' for k, v in zipped.items())})")
    combos: list[tuple[dict, dict]] = [({}, {})]
    for path, values in grid.items():
        combos = [({**s, path: v}, {**w, path: f"{grid_at[path]}[{i}]"})
                  for s, w in combos for i, v in enumerate(values)]
    if zipped:
        n = lengths.pop()
        rows = [({p: zipped[p][i] for p in zipped}, {p: f"{zip_at[p]}[{i}]" for p in zipped})
                for i in range(n)]
        combos = [({**s, **zs}, {**w, **zw}) for s, w in combos for zs, zw in rows]
    if blk.points:
        rows = []
        for i, pt in enumerate(blk.points):
            s, w = {}, {}
            _flatten(pt, "", f"{where}.points[{i}]", s, w, leaf_lists=False)
            rows.append((s, w))
        combos = [({**s, **ps}, {**w, **pw}) for s, w in combos for ps, pw in rows]
    label = blk.label if blk.label is not None else where
    for s, w in combos:
        yield label, {**fixed, **s}, {**fixed_at, **w}


MAX_POINTS = 10_000   # default of --max-points: loading checks each point (~5 ms a point)


def loads(text: str, *, path: str = "<sweep>", max_points: int | None = MAX_POINTS) -> SweepSpec:
    """Parse, expand and validate a sweep from TOML text (``path`` names it in errors; the
    base scenario is found relative to it).

    The points are counted before they are expanded: more than ``max_points`` (``None``: no
    limit) is refused with the count. Points with the same settings run once
    (:attr:`SweepSpec.duplicates`). Every point's scenario is validated and its run settings
    checked as the master will (:func:`bipcons.budget.preflight`), so a bad value is one
    line before anything runs."""
    from . import scenario as S
    path = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: invalid TOML: {e}") from None
    try:
        f = _FileT.model_validate(data)
    except ValidationError as e:
        raise SweepError(f"{path}: {_pydantic_line(e, _FileT)}") from None
    base = Path(f.scenario)
    if not base.is_absolute():
        base = Path(path).parent / base
    try:
        base_text = S.read_text_file(base, what="scenario file", error=SweepError)
    except SweepError as e:
        raise SweepError(f"{path}: scenario: {e}") from None
    S.loads(base_text, path=str(base))       # the base itself must be valid
    base_data = tomllib.loads(base_text)
    try:
        sizes = [_block_size(b, blk) for b, blk in enumerate(f.sweep)]
        total = sum(n for n, _ in sizes) if sizes else 1
        if max_points is not None and total > max_points:
            how = "; ".join(t for _, t in sizes[:4]) + ("; ..." if len(sizes) > 4 else "")
            raise SweepError(f"the sweep has {total:,} points ({how}), more than the limit of "
                             f"{max_points:,}: split it into several sweeps or raise "
                             "--max-points")
        common, common_at = {}, {}
        _flatten(f.set_, "", "set", common, common_at, leaf_lists=False)
        raw = []
        for b, blk in enumerate(f.sweep):
            raw += list(_block_points(b, blk, common, common_at))
        if not f.sweep:
            raw = [("base", common, common_at)]
    except SweepError as e:
        raise SweepError(f"{path}: {e}") from None
    digest = hashlib.sha256(base_text.encode()).hexdigest()
    first: dict[str, int] = {}
    unique, duplicates = [], []
    for k, (label, settings, where) in enumerate(raw):
        key = _key(digest, settings, f.output)
        if key in first:
            text = Point(index=k, block=label, settings=settings).text()
            duplicates.append((k, first[key], text))
            continue
        first[key] = k
        unique.append((label, settings, where, key))
    swept = list(dict.fromkeys(p for _, settings, _, _ in unique for p in settings))
    points, scenarios, seconds = [], [], []
    for k, (label, settings, where, key) in enumerate(unique):
        pt = Point(index=k, block=label, settings=settings, where=where, key=key)
        sc, data = _point_scenario(path, base, base_data, pt)
        seconds.append(_preflight(path, sc, pt, f.output))
        values = {p: settings[p] if p in settings else _lookup(data, sc, p) for p in swept}
        scenarios.append(sc)
        points.append(Point(index=k, block=label, settings=settings, where=where, key=key,
                            values=values))
    return SweepSpec(name=f.name if f.name is not None else Path(path).stem, path=path,
                     description=f.description, scenario_path=str(base),
                     scenario_data=base_data, scenario_text=base_text, points=tuple(points),
                     format=f.output.format, plots=f.output.plots,
                     stability=f.output.stability, scenarios=tuple(scenarios),
                     duplicates=tuple(duplicates), seconds=tuple(seconds))


def _preflight(path: str, scenario, pt: Point, output: _OutputT) -> float:
    """The master's checks of one point's run (settings, memory of the recording and of the
    link delays) before anything runs; returns its estimated wall time."""
    from .budget import preflight
    names = {"delay": "communication.delay",
             "t_end": "run.t_end" if "run.t_end" in pt.settings else "reference.t_end",
             "output_interval": "run.output_interval" if "run.output_interval" in pt.settings
             else "communication.output_interval"}
    try:
        return preflight(scenario, fmt=output.format, plots=output.plots, options=names,
                         **pt.run_settings).seconds
    except (SimulationError, ValueError) as e:
        raise SweepError(f"{path}: point {pt.index} ({pt.text()}): {e}") from None


def _key(digest: str, settings: dict, output: _OutputT) -> str:
    blob = json.dumps({"scenario": digest, "settings": settings, "format": output.format,
                       "plots": output.plots}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _point_scenario(path: str, base: Path, base_data: dict, pt: Point):
    """The validated scenario of a point; a bad setting is one line naming both files."""
    from .scenario import from_data
    data = copy.deepcopy(base_data)
    for p in pt.settings:
        if p == "run" or p.startswith("run.") and p[4:] not in RUN_SETTINGS:
            raise SweepError(f"{path}: {pt.where.get(p, p)}: unknown run setting {p} "
                             f"(allowed: {', '.join('run.' + k for k in RUN_SETTINGS)})")
    for p, v in pt.scenario_settings.items():
        try:
            _apply(data, p, v)
        except ValueError as e:
            raise SweepError(f"{path}: {pt.where[p]}: {p} is not a setting of {base}: {e}"
                             ) from None
    try:
        _RunT.model_validate(pt.run_settings)
    except ValidationError as e:
        raise SweepError(f"{path}: point {pt.index} ({pt.text()}): run."
                         f"{_pydantic_line(e, _RunT)}") from None
    try:
        return from_data(data, path=str(base)), data
    except ScenarioError as e:
        raise SweepError(f"{path}: point {pt.index} ({pt.text()}): {e}") from None


def _lookup(data: dict, scenario, path: str):
    """The value of a swept path at a point that does not set it: the scenario file's, or the
    scenario's for run settings; None when the file leaves it to a default."""
    if path == "run.t_end":
        return scenario.t_end
    if path == "run.output_interval":
        return scenario.communication.output_interval
    node: Any = data
    for part in _parse_path(path):
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def load(path, *, max_points: int | None = MAX_POINTS) -> SweepSpec:
    """Read (as guarded as a scenario file: a regular file of at most 10 MiB), expand and
    validate a sweep file (see :func:`loads`)."""
    from .scenario import read_text_file
    return loads(read_text_file(path, what="sweep file", error=SweepError), path=str(path),
                 max_points=max_points)


# =========================================================================== one point
def run_point(scenario, point: Point, out_dir, *, fmu_dir, fmt: str = "parquet",
              plots: bool = False) -> dict:
    """Co-simulate one point into ``out_dir`` and return its row; never raises for a failed
    or diverged run (the row says so). Writes ``metrics.json`` and, last, ``row.json``."""
    from . import metrics
    from .api import cosimulate
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall = time.perf_counter()
    result, status, message, t_div = None, "complete", "", None
    try:
        result = cosimulate(scenario, fmu_dir=fmu_dir, **point.run_settings)
    except SimulationError as e:
        result = e.result
        status = result.status if result is not None else "failed"
        message = str(e)
        if status == "diverged":
            t_div = e.time
    except Exception as e:  # noqa: BLE001 - any other failure of one point is its row
        status, message = "error", f"{type(e).__name__}: {e}"
    m = {}
    if result is not None:
        result.write(out, fmt=fmt)
    if result is not None and len(result.t):
        m = metrics.write(result, out)
        m["c_max"] = float(result.c.max())
        if plots and len(result.t) > 1:
            from .plot import write_all
            write_all(result, out / "plots")
    row = make_row(point, scenario, status=status, message=message, t_diverged=t_div,
                   metrics=m, wall_s=time.perf_counter() - wall)
    write_atomic(out / "row.json", json.dumps(row, indent=1, allow_nan=False) + "\n")
    return row


def make_row(point: Point, scenario, *, status: str, message: str = "", t_diverged=None,
             metrics: dict | None = None, wall_s: float = 0.0) -> dict:
    """A row of ``sweep.csv``: settings, outcome, metrics (None where not computed)."""
    m = metrics or {}
    row: dict = {"point": point.index, "key": point.key, "block": point.block}
    row.update(point.values or point.settings)
    row["h"] = float(scenario.communication.step) if scenario is not None else None
    row["status"] = status
    row["diverged"] = status == "diverged"
    row["t_diverged"] = t_diverged
    for k in ("t_settle_0.05", "t_settle_0.01", "delta_max_last20s"):
        row[k] = m.get(k)
    n = scenario.n_followers if scenario is not None else len(m.get("mae_f") or [])
    mae = m.get("mae_f") or [None] * n
    for i, v in enumerate(mae):
        row[f"mae_f{i + 1}"] = v
    row["c_max"] = m.get("c_max")
    row["t_reached"] = m.get("t_end")
    row["wall_s"] = wall_s
    row["message"] = message.replace("\n", " ")
    row["folder"] = f"points/{point.folder}"
    return {k: (v if not (isinstance(v, float) and not math.isfinite(v)) else None)
            for k, v in row.items()}


# =========================================================================== engines
def _child_main(argv=None) -> None:
    """Entry of the child process that runs one point: ``TASK.pkl OUT FMU_DIR``.

    A watchdog thread ends the child (and removes its task folder, which also holds its
    ``TMPDIR``) as soon as its parent, the worker, is gone: a killed worker leaves no orphan
    running and no temporary folder behind."""
    task_path, out, fmu_dir = (argv or sys.argv[1:])[:3]
    parent = os.getppid()
    folder = Path(task_path).parent

    def watch():
        while True:
            time.sleep(WATCH_S)
            if os.getppid() != parent:
                shutil.rmtree(folder, ignore_errors=True)
                os._exit(3)
    threading.Thread(target=watch, daemon=True, name="bipcons-parent-watch").start()
    code = 0
    try:
        task = pickle.loads(Path(task_path).read_bytes())
        run_point(task["scenario"], task["point"], out, fmu_dir=fmu_dir, fmt=task["format"],
                  plots=task["plots"])
    except BaseException as e:  # noqa: BLE001 - reported by the parent as an error row
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # skip interpreter teardown after FMUs were loaded (PythonFMU#228)


_CHILD = [sys.executable, "-c", "from bipcons.sweep import _child_main; _child_main()"]
WATCH_S = 0.2    # [s] how often a point's child checks its parent, and a task the stop event


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _private_fmus(folder: Path, blob: dict, hashes: dict) -> Path | str:
    """Write the shipped FMUs into ``folder/fmus`` (inside the task's private temporary
    folder, mode 0700, checked to be ours) with sidecars holding the hashes sent with the task:
    the child loads them only if their bytes match (:func:`bipcons.fmus.build.verify`).
    Returns the folder, or why the shipped bytes cannot be used."""
    st = os.stat(folder)
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        return (f"the temporary folder {folder} is not private (owner {st.st_uid}, mode "
                f"{stat.S_IMODE(st.st_mode):o})")
    d = folder / "fmus"
    d.mkdir(mode=0o700)
    for name, data in blob.items():
        want = hashes.get(name)
        got = _sha256(data)
        if want != got:
            return (f"the FMU {name} shipped to the worker has SHA-256 {got[:12]}, the task "
                    f"expects {str(want)[:12]}")
        (d / name).write_bytes(data)
        (d / f"{name}.sha256").write_text(f"{want}  {name}\n")
    return d


def _stop_set(stop: str | None) -> bool:
    """Has the sweep that sent this task been stopped (its Dask event set)?"""
    if not stop:
        return False
    try:
        from distributed import Event
        ev = _EVENTS.get(stop)
        if ev is None:
            ev = _EVENTS[stop] = Event(stop)
        return bool(ev.is_set())
    except Exception:  # noqa: BLE001 - the scheduler is gone: the sweep is over
        return True


_EVENTS: dict = {}


def _kill(proc) -> None:
    """Stop a point's child process and its process group, and reap it."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(ProcessLookupError):
        proc.kill()
    proc.wait()


def _remote_point(task: bytes, blob: dict, hashes: dict | None = None,
                  stop: str | None = None) -> tuple[dict | None, dict]:
    """A Dask task: one point in a fresh child process; returns (row, {relpath: bytes}), or
    ``(None, {})`` when the sweep was stopped (``stop``: the name of its Dask event) while
    the point ran: the child (its own process group) is killed and reaped, and the task's
    temporary folder removed."""
    hashes = {n: _sha256(d) for n, d in blob.items()} if hashes is None else hashes
    if _stop_set(stop):        # queued before the stop: nothing to do
        return None, {}
    with tempfile.TemporaryDirectory(prefix="bipcons_point_") as tmp:
        tmp = Path(tmp)
        t = pickle.loads(task)
        wall = time.perf_counter()
        fmu_dir = _private_fmus(tmp, blob, hashes)
        if isinstance(fmu_dir, str):
            return make_row(t["point"], t["scenario"], status="error", message=fmu_dir), {}
        (tmp / "task.pkl").write_bytes(task)
        out = tmp / "out"
        (tmp / "tmp").mkdir()
        env = dict(os.environ, TMPDIR=str(tmp / "tmp"))   # the child's temporaries in here too
        with open(tmp / "child.log", "wb") as log:
            # own process group and session: a terminal's Ctrl-C goes to the sweep's process
            # only, which stops the sweep; a point in flight is killed and runs again on resume
            proc = subprocess.Popen(_CHILD + [str(tmp / "task.pkl"), str(out), str(fmu_dir)],
                                    stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env,
                                    start_new_session=True)
            try:
                while True:
                    try:
                        proc.wait(timeout=WATCH_S)
                        break
                    except subprocess.TimeoutExpired:
                        if _stop_set(stop):
                            _kill(proc)
                            return None, {}
            finally:
                if proc.poll() is None:
                    _kill(proc)
        rowfile = out / "row.json"
        row = None
        if rowfile.is_file():
            with contextlib.suppress(ValueError, OSError):
                row = json.loads(rowfile.read_text())
        if not isinstance(row, dict):
            err = (tmp / "child.log").read_text(errors="replace").strip().splitlines()
            why = err[-1] if err else ""
            row = make_row(t["point"], t["scenario"], status="error",
                           message=f"the child process exited with status {proc.returncode}"
                                   f"{': ' + why if why else ''}",
                           wall_s=time.perf_counter() - wall)
        files = {str(p.relative_to(out)): p.read_bytes()
                 for p in sorted(out.rglob("*")) if p.is_file()} if out.is_dir() else {}
    return row, files


def _task(spec: SweepSpec, k: int) -> bytes:
    return pickle.dumps({"scenario": spec.scenarios[k], "point": spec.points[k],
                         "format": spec.format, "plots": spec.plots})


def _stop_if_requested(done: int, total: int) -> None:
    """Between points: a signal recorded by :func:`bipcons.interrupt.deferred` ends the sweep
    (the finished points are on disk; a resumed sweep runs the rest)."""
    sig = interrupt.requested()
    if sig is not None:
        raise Interrupted(f"sweep interrupted by {interrupt.signal_name(sig)} after {done} of "
                          f"{total} points to run; run the same command again to resume",
                          signal=sig)


def _serial(spec, todo, od: OutputDir, fmu_dir: Path, on_row):
    for n, k in enumerate(todo):
        _stop_if_requested(n, len(todo))
        pt = spec.points[k]
        # the point is written aside and swapped in; the master polls for signals
        row = od.replace_dir(f"points/{pt.folder}", lambda d, k=k, pt=pt: run_point(
            spec.scenarios[k], pt, d, fmu_dir=fmu_dir, fmt=spec.format, plots=spec.plots),
            during=contextlib.nullcontext)
        on_row(row)
    _stop_if_requested(len(todo), len(todo))   # a signal in the last point


def _cores() -> int:
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:
        return max(os.cpu_count() or 1, 1)


def _store_remote(spec, k: int, result, od: OutputDir, on_row) -> bool:
    """Write a finished Dask point's files and row into its folder (``result``: what the task
    returned, or the exception of a lost worker). False for a point the stop cut short."""
    pt = spec.points[k]
    if isinstance(result, BaseException):
        row, files = make_row(pt, spec.scenarios[k], status="error",
                              message=f"{type(result).__name__}: {result}"), {}
    else:
        row, files = result
        if row is None:
            return False

    def write(folder: Path):
        for rel, data in files.items():
            if rel != "row.json" and ".." not in Path(rel).parts and not Path(rel).is_absolute():
                (folder / rel).parent.mkdir(parents=True, exist_ok=True)
                (folder / rel).write_bytes(data)
        (folder / "row.json").write_text(json.dumps(row, indent=1, allow_nan=False) + "\n")
    od.replace_dir(f"points/{pt.folder}", write)
    on_row(row)
    return True


STOP_WAIT = 1.0   # [s] after a signal: how long the points of a remote cluster get to stop


class _Workers:
    """The worker processes of the embedded cluster: ``python -m distributed.cli.dask_worker``
    without a nanny, each in its own session (a terminal's Ctrl-C never reaches them), with its
    ``TMPDIR`` and scratch space inside the sweep's private folder; started and ended by us."""

    def __init__(self, address: str, n: int, scratch: Path, cred: dict, *, dashboard: bool):
        env = dict(os.environ, TMPDIR=str(scratch / "tmp"),
                   DASK_TEMPORARY_DIRECTORY=str(scratch / "tmp"))
        if not dashboard:
            env["DASK_DISTRIBUTED__WORKER__HTTP__ROUTES"] = '["distributed.http.health"]'
        (scratch / "tmp").mkdir(mode=0o700, exist_ok=True)
        self.scratch, self.procs, self.logs = scratch, [], []
        for i in range(n):
            log = scratch / f"worker{i}.log"
            self.logs.append(log)
            with open(log, "wb") as fh:
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_worker", address, "--no-nanny",
                     "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard",
                     "--dashboard-address", "127.0.0.1:0",   # its HTTP server (/health)
                     "--memory-limit", "0", "--name", f"bipcons-{i}",
                     "--local-directory", str(scratch / f"w{i}"), "--death-timeout", "60",
                     "--tls-ca-file", str(cred["ca"]), "--tls-cert", str(cred["cert"]),
                     "--tls-key", str(cred["key"])],
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=fh, env=env,
                    start_new_session=True))

    def alive(self) -> bool:
        return any(p.poll() is None for p in self.procs)

    def why(self) -> str:
        """The last line a worker logged (why it exited)."""
        for log in self.logs:
            lines = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
            if lines:
                return lines[-1]
        return ""

    def _points(self) -> list:
        """The point processes started from this sweep's folder (their task file is in it)."""
        return processes_under(self.scratch / "tmp" / "bipcons_point_", environ=False)

    def stop(self, *, fast: bool) -> None:
        """End the workers (``fast``: at once) and every point process still running from
        this sweep's folder; reap them all. The points go first, while their workers live to
        reap them (a point runs in its own session: killing a worker does not end it)."""
        import psutil
        if fast:
            kids = self._points()
            for q in kids:
                with contextlib.suppress(psutil.Error):
                    q.kill()
            psutil.wait_procs(kids, timeout=1)       # reaped by their workers
        sig = signal.SIGKILL if fast else signal.SIGTERM
        for p in self.procs:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, sig)
        deadline = time.monotonic() + (0 if fast else 3.0)
        for p in self.procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for q in self._points():       # one started meanwhile (its watchdog would end it)
            with contextlib.suppress(psutil.Error):
                q.kill()


def processes_under(path, *, environ: bool = True) -> list:
    """The running processes started from ``path``: a path starting with it on their command
    line, or (``environ``) their ``TMPDIR`` inside it (``psutil.Process`` objects). What a
    stopped sweep must not leave behind; the benchmarks and tests look for the same."""
    import psutil
    marker = str(path)
    out = []
    for q in psutil.process_iter(["cmdline", "environ"] if environ else ["cmdline"]):
        try:
            cmd = q.info.get("cmdline") or ()
            env = (q.info.get("environ") or {}) if environ else {}
        except psutil.Error:
            continue
        if any(marker in str(a) for a in cmd) or env.get("TMPDIR", "").startswith(marker):
            out.append(q)
    return out


def _pem_files(scratch: Path, security) -> dict:
    """The temporary TLS credentials as files only this user can read."""
    out = {}
    for name, pem in (("ca", security.tls_ca_file), ("cert", security.tls_worker_cert),
                      ("key", security.tls_worker_key)):
        path = scratch / f"{name}.pem"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(pem)
        out[name] = path
    return out


@contextlib.contextmanager
def _client(*, workers, scheduler, security, dashboard, notice):
    """A Dask client, with ``alive()`` (are its workers still there) and ``fast`` (the
    embedded cluster: a stop kills its workers, no need to wait for the points).

    The embedded cluster: a scheduler in this process bound to 127.0.0.1, TLS with temporary
    credentials (only this process and its workers can connect), no dashboard unless asked
    (its HTTP server then answers only ``/health``), and :class:`_Workers` whose temporary
    files all live in one private folder (mode 0700) removed at the end. Or an existing
    scheduler (``security``: a :class:`distributed.security.Security`, else Dask's
    configuration ``distributed.comm.tls.*``)."""
    import logging

    import dask
    from distributed import Client, LocalCluster
    if scheduler:
        client = Client(scheduler, security=security, timeout="20s")
        try:
            yield client, {"engine": "dask", "scheduler": scheduler}, (lambda: True), False
        finally:
            with contextlib.suppress(Exception):
                client.close(timeout=5)
        return
    from distributed.security import Security
    n = workers or _cores()
    scratch = Path(tempfile.mkdtemp(prefix="bipcons_dask_"))
    config = {"temporary-directory": str(scratch / "tmp")}
    if not dashboard:
        config["distributed.scheduler.http.routes"] = ["distributed.http.health"]
    cluster = client = procs = None
    stopping = False
    try:
        # the scheduler (in this process, no worker yet: nothing to leave behind if a signal
        # cuts it short)
        with interrupt.immediate(), dask.config.set(config):
            sec = Security.temporary()
            cluster = LocalCluster(n_workers=0, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0",
                                   scheduler_kwargs={"dashboard": bool(dashboard)},
                                   security=sec, silence_logs=logging.ERROR)
            client = Client(cluster)
        procs = _Workers(cluster.scheduler_address, n, scratch, _pem_files(scratch, sec),
                         dashboard=dashboard)
        # the workers start (seconds on a loaded machine) while signals are polled
        while len(client.scheduler_info(n_workers=-1)["workers"]) < n:
            interrupt.checkpoint("while the Dask workers started", who="sweep")
            if not procs.alive():
                raise SweepError(f"the Dask workers could not start: {procs.why()}")
            time.sleep(0.05)
        engine = {"engine": "dask", "scheduler": "LocalCluster", "workers": n}
        if dashboard:
            engine["dashboard"] = cluster.dashboard_link
            if notice:
                notice(f"sweep: the Dask dashboard is at {cluster.dashboard_link} (this host "
                       "only)")
        yield client, engine, procs.alive, True
    except BaseException:
        stopping = True
        raise
    finally:
        if stopping:   # nothing more to hear from Dask: the sweep says why it stopped
            for name in ["distributed", "tornado", "asyncio", *logging.root.manager.loggerDict]:
                if name.split(".")[0] in ("distributed", "tornado", "asyncio"):
                    logging.getLogger(name).setLevel(logging.CRITICAL + 1)
        if procs is not None:
            procs.stop(fast=stopping)
        with contextlib.suppress(BaseException):
            if client is not None:
                client.close(timeout=1 if stopping else 5)
        with contextlib.suppress(BaseException):
            if cluster is not None:
                cluster.close(timeout=1 if stopping else 5)
        shutil.rmtree(scratch, ignore_errors=True)


def _dask(spec, todo, od: OutputDir, blob: dict, on_row, *, workers, scheduler, security=None,
          dashboard=False, notice=None) -> dict:
    import uuid

    from distributed import Event, as_completed
    run_id = uuid.uuid4().hex[:12]
    hashes = {name: _sha256(data) for name, data in blob.items()}
    with _client(workers=workers, scheduler=scheduler, security=security,
                 dashboard=dashboard, notice=notice) as (client, engine, alive, local):
        # (starting the cluster polls for signals while the workers start)
        engine["isolation"] = "child process per point"
        stop = f"bipcons-stop-{run_id}"
        event = Event(stop, client=client)
        [shipped] = client.scatter([blob], broadcast=True)
        futures = {client.submit(_remote_point, _task(spec, k), shipped, hashes, stop,
                                 pure=False, key=f"bipcons-point-{spec.points[k].key}-{run_id}"): k
                   for k in todo}
        stored: set = set()

        def store(fut, result=None) -> bool:
            if fut.key in stored:
                return False
            stored.add(fut.key)
            if result is None:
                try:
                    result = fut.result()
                except Exception as e:  # noqa: BLE001 - a lost worker: an error row
                    result = e
            return _store_remote(spec, futures[fut], result, od, on_row)
        finished = 0
        pending = as_completed(futures)
        while not pending.is_empty():
            batch = pending.next_batch(block=False)
            if not batch:       # poll: a signal stops the sweep without waiting for a point
                if interrupt.requested() is not None:
                    event.set()            # the running points kill their children
                    finished += _wind_down(client, futures, store,
                                           wait=0.0 if local else STOP_WAIT)
                    _stop_if_requested(finished, len(todo))
                if not alive():            # every worker process exited: say so per point
                    why = SweepError(f"every Dask worker exited; the last said: {_why(alive)}")
                    for fut in futures:
                        if fut.status == "pending":
                            finished += store(fut, why)
                    break
                time.sleep(0.05)
                continue
            for fut in batch:
                finished += store(fut)
    return engine


def _why(alive) -> str:
    owner = getattr(alive, "__self__", None)
    return owner.why() if owner is not None else ""


def _wind_down(client, futures, store, *, wait: float) -> int:
    """After the stop event is set: keep the points that finished, cancel the queued ones,
    give the running ones ``wait`` s to kill their children and return (a remote cluster;
    the embedded one kills its workers instead)."""
    from distributed import wait as dask_wait
    n = sum(store(f) for f in futures if f.status == "finished")
    if wait > 0:
        try:
            running = {k for keys in client.processing().values() for k in keys}
        except Exception:  # noqa: BLE001 - the scheduler is gone
            running = set()
        queued = [f for f in futures if f.status == "pending" and f.key not in running]
        if queued:
            client.cancel(queued)
        with contextlib.suppress(Exception):
            dask_wait([f for f in futures if f.key in running], timeout=wait)
        n += sum(store(f) for f in futures if f.status == "finished")
    with contextlib.suppress(Exception):
        client.cancel([f for f in futures if f.status == "pending"])
    return n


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
    from .results import ROW, ResultFileError, read_json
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
              output: OutputDir | None = None) -> SweepTable:
    """Run a sweep (a :class:`SweepSpec` or a sweep file) into ``out_dir``; return its table.

    ``workers``: Dask workers of the embedded LocalCluster (default: one per core); ``0`` runs
    in this process, one point after the other. ``scheduler``: the address of an existing Dask
    scheduler instead (``workers`` is then ignored; ``security``: its
    :class:`distributed.security.Security`, e.g. TLS, else Dask's configuration).
    ``dashboard``: serve the embedded cluster's dashboard (on 127.0.0.1). ``progress``:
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
    od = OutputDir(out_dir, SWEEP) if own else output
    if own:
        od.open()
    try:
        return _run_sweep(spec_or_path, od, workers=workers, scheduler=scheduler,
                          progress=progress, figures=figures, max_points=max_points,
                          security=security, dashboard=dashboard, notice=notice)
    except (KeyboardInterrupt, interrupt.Stop):   # a signal in work that does not poll
        sig = interrupt.requested() or interrupt.last_signal() or signal.SIGINT
        raise Interrupted(f"sweep interrupted by {interrupt.signal_name(sig)}; run the same "
                          "command again to resume", signal=sig) from None
    finally:
        if own:
            od.close()


def _run_sweep(spec_or_path, od: OutputDir, *, workers, scheduler, progress, figures,
               max_points, security, dashboard, notice) -> SweepTable:
    from .orchestrator import build_fmus
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    with interrupt.immediate():     # expanding and checking the points does not poll
        spec = spec_or_path if isinstance(spec_or_path, SweepSpec) else load(
            spec_or_path, max_points=max_points)
    if notice and spec.duplicates:
        notice(spec.duplicates_line())
    out = od.real
    od.ensure("points")
    od.write_file("sweep.json", json.dumps(spec.to_dict(), indent=1, default=str) + "\n")
    columns = _columns(spec)
    rows = _finished(spec, out)
    od.write_file("sweep.csv", _csv_text(list(rows.values()), columns))
    todo = [pt.index for pt in spec.points if pt.index not in rows]
    n_workers = 1 if workers == 0 and not scheduler else (None if scheduler else
                                                           workers or _cores())
    _announce(spec, todo, n_workers, notice)

    fmu_dir = out / "fmus"
    paths = {}
    distinct = {json.dumps(spec.points[k].scenario_settings, sort_keys=True, default=str):
                spec.scenarios[k] for k in todo}   # points that differ in run settings only
    with interrupt.immediate():     # an FMU build does not poll
        for sc in distinct.values():
            paths.update({p.name: p for p in build_fmus(sc, od.ensure("fmus")).values()})

    bar = None
    if progress is True:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(spec.points), initial=len(rows), unit="point", desc="sweep")

    def on_row(row):
        rows[row["point"]] = row
        od.write_file("sweep.csv", _csv_text(list(rows.values()), columns))
        if bar is not None:
            bar.update(1)
        elif callable(progress):
            progress(row)

    wall = time.perf_counter()
    try:
        if not todo:
            engine = {"engine": "none (every point was finished)"}
        elif workers == 0 and not scheduler:
            engine = {"engine": "serial", "isolation": "in-process"}
            _serial(spec, todo, od, fmu_dir, on_row)
        else:
            blob = {name: p.read_bytes() for name, p in paths.items()}
            engine = _dask(spec, todo, od, blob, on_row, workers=workers, scheduler=scheduler,
                           security=security, dashboard=dashboard, notice=notice)
    finally:
        if bar is not None:
            bar.close()
    engine.update(points_run=len(todo), points_skipped=len(spec.points) - len(todo),
                  wall_s=time.perf_counter() - wall)
    ordered = [rows[k] for k in sorted(rows)]
    if todo or not (out / "engine.json").is_file():   # keep the engine that ran the points
        od.write_file("engine.json", json.dumps(engine, indent=1) + "\n")
    if figures:
        interrupt.checkpoint("after every point ran, before the figures", who="sweep")
        preds = {}
        with interrupt.immediate():   # the charts' analyses do not poll
            charts = _stability_analyses(ordered, spec, out) if spec.stability else []

        def draw(folder: Path):
            write_figures(ordered, folder, spec=spec)
            for slug, label, res, _rs in charts:
                if not isinstance(res, Exception):
                    stability_chart(res, f"{spec.name}: {label}",
                                    folder / f"stability_{slug}.png")
        od.replace_dir("figures", draw, during=interrupt.immediate)
        if spec.stability:
            od.replace_dir("stability", lambda folder: [
                res.write(folder / slug) for slug, _, res, _ in charts
                if not isinstance(res, Exception)], during=interrupt.immediate)
            preds = _predictions(ordered, charts)
            columns = columns + list(PREDICTION_COLUMNS)
            ordered = [{**r, **preds.get(r["point"], {})} for r in ordered]
            od.write_file("sweep.csv", _csv_text(ordered, columns))
    return SweepTable(ordered, columns, out / "sweep.csv", engine, spec)


def _announce(spec: SweepSpec, todo: list[int], workers: int | None, notice) -> None:
    """Tell the estimated wall time of the points to run when it exceeds
    :data:`bipcons.budget.ANNOUNCE_AFTER` (per point: its co-simulation and its child)."""
    from .budget import ANNOUNCE_AFTER, SWEEP_S_PER_POINT, format_duration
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


def stability_summary(rows: list[dict], spec: SweepSpec) -> list[dict]:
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
    per setting. Only figures the sweep has data for are drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    groups = _groups(rows, spec)
    hs = {r.get("h") for r in rows}
    if len(hs) < 2:
        return written
    for name, keys, ylabel, title, log in (
            ("residual_vs_h", ("delta_max_last20s",),
             "max$_i\\,\\|\\delta_i\\|$ over the last 20 s",
             "residual consensus error", True),
            ("settling_vs_h", ("t_settle_0.05", "t_settle_0.01"),
             "settling time [s] (max$_i\\,\\|\\delta_i\\|$ below 0.05 / 0.01 from)",
             "settling time", False)):
        fig, ax = plt.subplots(figsize=(10.5, 4.8))
        for gi, (label, rs) in enumerate(groups.items()):
            rs = sorted(rs, key=lambda r: r["h"])
            color = f"C{gi % 10}"
            for ki, k in enumerate(keys):
                ok = [r for r in rs if r["status"] == "complete" and r.get(k) is not None]
                ax.plot([r["h"] * 1e3 for r in ok], [r[k] for r in ok], "o-" if ki == 0 else "s--",
                        color=color, ms=4, lw=1.2, label=label if ki == 0 else None)
                never = [r["h"] * 1e3 for r in rs if r["status"] == "complete" and r.get(k) is None]
                if never:   # complete, but never settled within the run: a triangle on top
                    ax.scatter(never, [0.9] * len(never), marker="^", s=30, color=color,
                               transform=ax.get_xaxis_transform(), zorder=5)
            bad = [r for r in rs if r["status"] != "complete"]
            if bad:
                _mark_bad(ax, [r["h"] * 1e3 for r in bad], color, gi)
        ax.set_xlabel("communication step h [ms]")
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3, which="both")
        ax.set_title(f"{spec.name}: {title} against h")
        ax.scatter([], [], marker="x", color="k", label="diverged or stopped (top)")
        if len(keys) > 1:
            ax.plot([], [], "ko-", ms=4, label="below 0.05 from")
            ax.plot([], [], "ks--", ms=4, label="below 0.01 from")
            ax.scatter([], [], marker="^", color="k", label="never below 0.01 (top)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    summ = stability_summary(rows, spec)
    top = max(hs) * 1e3
    fig, ax = plt.subplots(figsize=(9, 0.5 * len(summ) + 1.6))
    for i, s in enumerate(summ):
        if s["largest_stable_h"] is not None:
            open_ended = s["first_diverged_h"] is None
            v = s["largest_stable_h"] * 1e3
            ax.barh(i, v, color="C2", alpha=0.45 if open_ended else 0.8,
                    hatch="//" if open_ended else None)
            text = (f" >= {v:g} ms" if open_ended else
                    f"  {v:g} ms stable, {s['first_diverged_h'] * 1e3:g} ms diverged")
            ax.text(v if open_ended else s["first_diverged_h"] * 1e3, i, text, va="center",
                    fontsize=8)
        if s["first_diverged_h"] is not None:
            ax.plot(s["first_diverged_h"] * 1e3, i, "rx", ms=9, mew=2)
    ax.set_yticks(range(len(summ)), [s["setting"] for s in summ], fontsize=8)
    ax.set_xlim(0, top * 1.35)
    ax.set_xlabel("h [ms]: bar = stable at every sampled h up to it (hatched: none diverged), "
                  "x = first diverged")
    ax.set_title(f"{spec.name}: largest stable communication step per setting")
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    path = out / "largest_stable_h.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def _mark_bad(ax, hs, color, gi):
    """Diverged points: crosses along the top edge (their metrics are not comparable)."""
    trans = ax.get_xaxis_transform()
    ax.scatter(hs, [0.97 - 0.03 * (gi % 5)] * len(hs), marker="x", s=60, color=color,
               transform=trans, zorder=5)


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

    from . import stability as ST
    from .budget import check_stability
    out = Path(out_dir)
    groups: dict[str, tuple] = {}
    for r in rows:
        folder = out / r["folder"]
        if not any((folder / f"timeseries.{e}").is_file() for e in ("parquet", "csv")):
            continue
        sc = spec.scenarios[r["point"]]
        ls = ST.LoopSettings.of(sc)
        key = json.dumps(dataclasses.asdict(ls), sort_keys=True, default=str)
        groups.setdefault(key, (sc, ls, []))[2].append(r)
    charts = []
    for sc, ls, rs in groups.values():
        label = _loop_label(ls)
        slug = re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")
        try:
            check_stability(sc, ls.delays)
            res = ST.analyse(sc, h=list(h or H_GRID), c=list(c or C_GRID),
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
        stability_chart(res, f"{spec.name}: {label}", out / "figures" / f"stability_{slug}.png")
    return _predictions(rows, charts)


def stability_chart(res, title: str, path=None):
    """The stability chart of a sweep group: ``rho(h, c)`` of the frozen-c loop, the critical
    gain ``c*(h)``, and every point's trajectory ``max_i c_i(t)`` (a stroke at its ``h`` from
    ``c(0)`` to the largest value reached; points at the same ``h`` side by side), a cross where
    it crosses ``c*(h)``. The details per point are in ``sweep.csv`` (without a text box over
    the chart, unlike :meth:`bipcons.stability.StabilityResult.plot`, which labels each run)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import TwoSlopeNorm

    h_ms, c, rho = np.asarray(res.h) * 1e3, np.asarray(res.c), np.asarray(res.rho)
    fig, ax = plt.subplots(figsize=(8.5, 5.2))
    norm = TwoSlopeNorm(vmin=min(float(rho.min()), 0.999), vcenter=1.0,
                        vmax=max(min(float(rho.max()), 2.0), 1.001))
    mesh = ax.pcolormesh(h_ms, c, np.clip(rho.T, None, 2.0), shading="nearest",
                         cmap="RdYlGn_r", norm=norm, alpha=0.85)
    fig.colorbar(mesh, ax=ax, label=r"spectral radius $\rho(h, c)$ of one step (clipped at 2)")
    cs = [(hh, v) for hh, v in zip(h_ms, res.c_star) if v is not None]
    if cs:
        ax.plot(*zip(*cs), "k-", lw=2, label=r"$c^*(h)$: $\rho = 1$ (refined)")
    top = float(c.max())
    by_h: dict[float, list] = {}
    for p in res.predictions:
        if p["c_max_start"] is not None:
            by_h.setdefault(round(p["h"] * 1e3, 9), []).append(p)
    width = 0.6 * float(np.min(np.diff(h_ms))) if len(h_ms) > 1 else 0.2
    for hx, ps in by_h.items():
        for j, p in enumerate(ps):
            x = hx + (j - (len(ps) - 1) / 2) * width / max(len(ps), 1)
            col = "tab:blue" if p["observed"] == "stable" else "tab:red"
            ax.plot([x, x], [p["c_max_start"], min(p["c_max_end"], top)], "-", color=col,
                    lw=2.5, solid_capstyle="butt")
            if p["t_cross_predicted"] is not None:
                ax.plot(x, p["c_star"], "x", color="k", ms=8, mew=2)
    ax.plot([], [], "-", color="tab:blue", lw=3, label=r"point: $\max_i c_i(t)$, stable")
    ax.plot([], [], "-", color="tab:red", lw=3, label=r"point: $\max_i c_i(t)$, diverged")
    ax.plot([], [], "x", color="k", ms=8, mew=2, label=r"predicted: crosses $c^*(h)$")
    ax.set_yscale("log")
    ax.set_xlabel("communication step h [ms]")
    ax.set_ylabel("uniform coupling gain c (all $c_i$ = c)")
    ax.set_title(f"{title}: stability chart, {len(res.predictions)} points", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig
