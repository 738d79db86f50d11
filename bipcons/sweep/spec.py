"""A sweep file: its schema, its points expanded and every point checked before anything runs.

See :mod:`bipcons.sweep` for the file format. :func:`load` / :func:`loads` return a
:class:`SweepSpec` (the base scenario's data and text, and the distinct :class:`Point` s with
their validated scenarios and estimated wall times) or raise :class:`SweepError`, one line naming
the sweep file, the place in it and, for a bad setting, the scenario loader's field-path message.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import RenamedKeyWarning, ScenarioError, SimulationError
from ..fieldpath import pydantic_problems
from ..renames import FILE_KEYS, file_keys
from ..tomlfile import parse, read_text_file

__all__ = ["SweepSpec", "Point", "SweepError", "load", "loads", "STATUSES", "RERUN", "H_PATH",
           "RUN_SETTINGS", "MAX_POINTS"]

STATUSES = ("complete", "diverged", "stopped", "failed", "error", "interrupted")
RERUN = ("error", "interrupted")   # statuses a resumed sweep runs again
H_PATH = "communication.h"
RUN_SETTINGS = ("t_end", "output_interval")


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
# a link key whose value may be a table (a delay pmf, a loss model, a schedule, a quantizer):
# a table there is one value, set whole, not a set of keys to merge into the base scenario's
_VALUE_TABLE = re.compile(r'communication(\.links\.("[^"]+"|[A-Za-z0-9_-]+))?\.'
                          r'(delay|loss|schedule|quantizer)')


def _flatten(table: dict, prefix: str, where: str, out: dict, locs: dict, *, leaf_lists: bool):
    """Nested tables -> dotted paths. With ``leaf_lists`` the leaves are arrays (grid, zip)."""
    for k, v in table.items():
        path = _join(prefix, k) if prefix or not _PATHLIKE.search(k) else k
        loc = f"{where}.{json.dumps(path) if not _BARE.fullmatch(path) else path}"
        if isinstance(v, dict) and not _VALUE_TABLE.fullmatch(path):
            _flatten(v, path, where, out, locs, leaf_lists=leaf_lists)
            continue
        if leaf_lists and not (isinstance(v, list) and v):
            raise SweepError(f"{loc}: expected a non-empty array of values, got "
                             f"{json.dumps(v, default=str)}")
        if path in FILE_KEYS:   # a scenario key under its old name
            warnings.warn(f"{loc}: {path}: renamed {FILE_KEYS[path]}; read as {FILE_KEYS[path]}",
                          RenamedKeyWarning, stacklevel=2)
            path = FILE_KEYS[path]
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
    grid: dict[str, list] = {}     # dotted path -> its values
    zipped: dict[str, list] = {}
    at: dict[str, str] = {}        # dotted path -> where in the file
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
    grid: dict[str, list] = {}     # dotted path -> its values
    grid_at: dict[str, str] = {}   # dotted path -> where in the file
    _flatten(blk.grid, "", f"{where}.grid", grid, grid_at, leaf_lists=True)
    zipped: dict[str, list] = {}
    zip_at: dict[str, str] = {}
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
            s: dict[str, object] = {}
            w: dict[str, str] = {}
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
    from ..scenario import loads as load_scenario
    path = str(path)
    data = parse(text, path, error=SweepError)
    try:
        f = _FileT.model_validate(data)
    except ValidationError as e:
        raise SweepError(f"{path}: " + "; ".join(pydantic_problems(e, _FileT))) from None
    base = Path(f.scenario)
    if not base.is_absolute():
        base = Path(path).parent / base
    try:
        base_text = read_text_file(base, what="scenario file", error=SweepError)
    except SweepError as e:
        raise SweepError(f"{path}: scenario: {e}") from None
    load_scenario(base_text, path=str(base))       # the base itself must be valid
    with warnings.catch_warnings():   # said once already, by the load of the base above
        warnings.simplefilter("ignore", RenamedKeyWarning)
        base_data = file_keys(tomllib.loads(base_text), str(base))   # the new names, as the points'
    try:
        raw = _expand(f, max_points)
    except SweepError as e:
        raise SweepError(f"{path}: {e}") from None
    unique, duplicates = _distinct(raw, hashlib.sha256(base_text.encode()).hexdigest(), f.output)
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


def _expand(f: _FileT, max_points: int | None) -> list:
    """Every point of the file as ``(block label, settings, where each was set)``, counted
    before it is expanded (more than ``max_points`` is refused with the count)."""
    sizes = [_block_size(b, blk) for b, blk in enumerate(f.sweep)]
    total = sum(n for n, _ in sizes) if sizes else 1
    if max_points is not None and total > max_points:
        how = "; ".join(t for _, t in sizes[:4]) + ("; ..." if len(sizes) > 4 else "")
        raise SweepError(f"the sweep has {total:,} points ({how}), more than the limit of "
                         f"{max_points:,}: split it into several sweeps or raise "
                         "--max-points")
    common: dict = {}
    common_at: dict = {}
    _flatten(f.set_, "", "set", common, common_at, leaf_lists=False)
    raw = []
    for b, blk in enumerate(f.sweep):
        raw += list(_block_points(b, blk, common, common_at))
    return raw if f.sweep else [("base", common, common_at)]


def _distinct(raw: list, digest: str, output: _OutputT) -> tuple[list, list]:
    """The points with distinct settings ``(label, settings, where, key)``, and the repeats
    ``(index, index of the first, text)`` (a repeat runs once)."""
    first: dict[str, int] = {}
    unique, duplicates = [], []
    for k, (label, settings, where) in enumerate(raw):
        key = _key(digest, settings, output)
        if key in first:
            text = Point(index=k, block=label, settings=settings).text()
            duplicates.append((k, first[key], text))
            continue
        first[key] = k
        unique.append((label, settings, where, key))
    return unique, duplicates


def _preflight(path: str, scenario, pt: Point, output: _OutputT) -> float:
    """The master's checks of one point's run (settings, memory of the recording and of the
    link delays) before anything runs; returns its estimated wall time."""
    from ..budget import preflight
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
    from ..scenario import from_data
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
        raise SweepError(f"{path}: point {pt.index} ({pt.text()}): "
                         + "; ".join(pydantic_problems(e, _RunT, prefix=("run",)))) from None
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
    return loads(read_text_file(path, what="sweep file", error=SweepError), path=str(path),
                 max_points=max_points)
