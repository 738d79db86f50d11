"""Simulation results: one container for the reference simulator and the co-simulation.

A :class:`SimResult` holds the sampled time series of every state and estimate, the partition
gauge ``d`` and a JSON-able ``meta`` dict (scenario, step, scheme, versions...). It pickles, and
:meth:`SimResult.write` stores it as Parquet (metadata in the schema) or CSV, plus ``meta.json``.

What is recorded, with its shapes and column names, is the table :data:`bipcons.signals.SERIES`:
columns follow the FMU variables of the co-simulation (``leader.x0[1]``, ``plant2.x[1]``,
``follower2.theta_hat[1,1]``, ``follower2.c``; 1-based, FMI style).

Reading back goes through validated loaders: :meth:`SimResult.read`, :func:`read_json` (with
the schemas :data:`META`, :data:`METRICS`, :data:`STABILITY`, :data:`SWEEP`, :data:`ROW`,
:data:`ENGINE`) and :func:`read_csv_rows`. A damaged file (truncated, binary, a JSON array
where an object belongs, a field of the wrong type) raises :class:`ResultFileError`, one line
naming the file and what is wrong, never a traceback from the parser.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import stat
from pathlib import Path

import numpy as np

from . import signals
from .dynamics import consensus_error, reference_error
from .errors import BipconsError
from .tomlfile import kind_of, load_json, read_text_file
from .version import versions

__all__ = ["SimResult", "versions", "ResultFileError", "read_json", "read_csv_rows",
           "read_text", "META", "METRICS", "STABILITY", "SWEEP", "ROW", "ENGINE"]

MAX_FILE_BYTES = 1 << 30     # a results file larger than this is not one bipcons wrote
MAX_JSON_BYTES = 64 << 20    # a JSON file bipcons writes is at most a few MB (a chart of 1e5 points)
MAX_CSV_BYTES = 256 << 20    # sweep.csv: 1e4 rows of a few hundred bytes


class ResultFileError(BipconsError, ValueError):
    """A results file is damaged or not one bipcons writes; the message names it."""


# =========================================================================== validated loaders
def read_text(path, *, limit: int = MAX_FILE_BYTES) -> str:
    """The UTF-8 text of a results file: only a regular file of at most ``limit`` bytes."""
    return read_text_file(Path(path), what="results file", error=ResultFileError, limit=limit,
                          not_text=": damaged or not written by bipcons")


_NUM = (int, float)


def _kind(v) -> str:
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean",
            type(None): "null", int: "a number", float: "a number"}.get(type(v), type(v).__name__)


def _is(v, want) -> bool:
    """``want``: a type, a tuple of types, ``"number"`` (finite, not bool), ``"numbers"``
    (a list of them), ``"numbers?"`` (a list of numbers or null), ``"matrix"`` (a list of
    lists of numbers), ``"objects"`` (a list of objects), ``"strings"``."""
    def num(x):
        return isinstance(x, _NUM) and not isinstance(x, bool) and math.isfinite(x)
    if want == "number":
        return num(v)
    if want == "number?":
        return v is None or num(v)
    if want == "numbers":
        return isinstance(v, list) and all(num(x) for x in v)
    if want == "numbers?":
        return isinstance(v, list) and all(x is None or num(x) for x in v)
    if want == "matrix":
        return isinstance(v, list) and all(isinstance(r, list) and all(num(x) for x in r)
                                           for r in v)
    if want == "objects":
        return isinstance(v, list) and all(isinstance(x, dict) for x in v)
    if want == "strings":
        return isinstance(v, list) and all(isinstance(x, str) for x in v)
    return isinstance(v, want) and not (want is int and isinstance(v, bool))


_WANT = {"number": "a finite number", "number?": "a finite number or null",
         "numbers": "an array of numbers", "numbers?": "an array of numbers or nulls",
         "matrix": "an array of arrays of numbers", "objects": "an array of objects",
         "strings": "an array of strings", str: "a string", int: "an integer", dict: "an object",
         list: "an array", bool: "true or false"}

# schemas: key -> (expected, required)
META = {"status": (str, True), "message": (str, True), "d": ("numbers", True),
        "shapes": (dict, True), "n_samples": (int, True), "engine": (str, False),
        "scenario": (str, False), "versions": (dict, False)}
METRICS = {"t_settle_0.05": ("number?", False), "t_settle_0.01": ("number?", False),
           "delta_max_last20s": ("number?", False), "mae_f": ("numbers?", False),
           "t_end": ("number?", False)}
STABILITY = {"h": ("numbers", True), "c": ("numbers", True), "rho": ("matrix", True),
             "c_star": ("numbers?", True), "h_star": ("numbers?", False),
             "predictions": ("objects", False), "settings": (dict, False)}
SWEEP = {"name": (str, True), "settings": ("strings", True), "points": ("objects", True),
         "path": (str, False), "description": (str, False), "scenario": (str, False)}
ROW = {"point": (int, True), "key": (str, True), "status": (str, True), "folder": (str, False)}
ENGINE = {"engine": (str, False)}


def _reject_constant(name):
    raise ValueError(f"{name} is not a number bipcons writes")


def read_json(path, schema: dict | None = None, *, what: str = "file") -> dict:
    """A JSON object read from ``path`` and checked against ``schema`` (see :data:`META`):
    :class:`ResultFileError` naming the file, the field and what was expected."""
    path = Path(path)
    data = load_json(read_text(path, limit=MAX_JSON_BYTES), path, error=ResultFileError,
                     parse_constant=_reject_constant)
    if not isinstance(data, dict):
        raise ResultFileError(f"{path}: {_kind(data)}, expected the JSON object of a bipcons "
                              f"{what}")
    for key, (want, required) in (schema or {}).items():
        if key not in data:
            if required:
                raise ResultFileError(f"{path}: no {key!r}: not a bipcons {what}")
            continue
        if not _is(data[key], want):
            raise ResultFileError(f"{path}: {key}: expected {_WANT.get(want, want)}, got "
                                  f"{_kind(data[key])}")
    return data


def read_csv_rows(path, *, required: tuple = ()) -> tuple[list[str], list[dict]]:
    """The header and rows (strings) of a CSV file bipcons wrote: UTF-8, well formed, every
    row as long as the header, the ``required`` columns present."""
    path = Path(path)
    text = read_text(path, limit=MAX_CSV_BYTES)
    if "\0" in text:
        raise ResultFileError(f"{path}: holds NUL bytes: damaged or not written by bipcons")
    try:
        rows = list(csv.reader(io.StringIO(text, newline=""), strict=True))
    except csv.Error as e:
        raise ResultFileError(f"{path}: not a well-formed CSV table ({e})") from None
    if not rows:
        raise ResultFileError(f"{path}: empty, expected a header line")
    header, body = rows[0], rows[1:]
    missing = [c for c in required if c not in header]
    if missing:
        raise ResultFileError(f"{path}: no column {', '.join(missing)} in the header: not a "
                              "table bipcons wrote")
    for k, r in enumerate(body):
        if len(r) != len(header):
            raise ResultFileError(f"{path}: line {k + 2} has {len(r)} fields, the header "
                                  f"{len(header)}")
    return header, [dict(zip(header, r)) for r in body]


def _regular(path: Path) -> None:
    """A results table must be a regular file (a FIFO or a device would block or never end)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ResultFileError(f"{path}: no such file") from None
    except OSError as e:
        raise ResultFileError(f"{path}: cannot read the file: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ResultFileError(f"{path}: is {kind_of(st.st_mode)}, not a results file")
    if st.st_size > MAX_FILE_BYTES:
        raise ResultFileError(f"{path}: is {st.st_size / 2**20:.1f} MiB; a results file may be "
                              f"at most {MAX_FILE_BYTES // 2**20} MiB")


class SimResult:
    """Time series of a closed-loop run, sampled at ``t``: one array per series of
    :data:`bipcons.signals.SERIES` (``result.x``, ``result.theta_hat``, ...).

    Shapes (dimension letters of :mod:`bipcons.signals`): t (K,), x0 (K, n), x/xh/xh0 (K, N, n),
    f/fh (K, N, q), theta_hat (K, N, r, m), c (K, N), u (K, N, m), d (N,). ``status`` is
    ``"complete"``, ``"diverged"`` (a state left the bound or became non-finite),
    ``"interrupted"`` or ``"stopped"`` (any other failure); then ``message`` says when, where and
    why. ``meta`` holds the settings (engine, step, scheme, scenario, versions...).

    Build one with every series as a keyword: ``SimResult(t=..., d=..., x0=..., x=..., ...)``;
    a missing or unknown series, or a shape that disagrees with the others, is a ``ValueError``.
    """

    def __init__(self, *, t, d, meta=None, status: str = "complete", message: str = "",
                 **series):
        self.t = np.asarray(t, dtype=float)
        self.d = np.asarray(d)
        self.meta = dict(meta or {})
        self.status = status
        self.message = message
        known = [s.name for s in signals.SERIES]
        unknown = sorted(set(series) - set(known))
        missing = [k for k in known if k not in series]
        if unknown or missing:
            raise ValueError("SimResult: " + "; ".join(
                ([f"unknown series {', '.join(unknown)}"] if unknown else []) +
                ([f"missing series {', '.join(missing)}"] if missing else [])))
        self.series = {k: np.asarray(series[k]) for k in known}
        K = len(self.t)
        for k, a in self.series.items():
            if a.shape[:1] != (K,):
                raise ValueError(f"SimResult: series {k} has {a.shape[0] if a.ndim else 0} "
                                 f"samples, t has {K}")

    def __getattr__(self, name):
        if not name.startswith("_"):
            series = self.__dict__.get("series")
            if series is not None and name in series:
                return series[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __repr__(self) -> str:
        span = f"t = {self.t[0]:g}..{self.t[-1]:g} s" if len(self.t) else "no samples"
        return (f"<SimResult {self.meta.get('engine', '?')} {self.meta.get('scenario', '')!r}: "
                f"{len(self.t)} samples, {span}, N = {self.n_followers}, {self.status}>")

    # ------------------------------------------------------------------ dimensions
    @property
    def n_followers(self) -> int:
        return int(self.series["x"].shape[1])

    # ------------------------------------------------------------------ derived errors (SPEC 5)
    @property
    def delta(self) -> np.ndarray:
        """Consensus error ``delta_i = x_i - d_i x_0``, (K, N, n)."""
        return consensus_error(self.x, self.d, self.x0)

    @property
    def e_x0(self) -> np.ndarray:
        """Leader-observer error ``e_x0i = x_0 - xh0_i``, (K, N, n)."""
        return self.x0[:, None, :] - self.xh0

    @property
    def e_x(self) -> np.ndarray:
        """State-estimation error ``e_xi = x_i - xh_i``."""
        return self.x - self.xh

    @property
    def e_f(self) -> np.ndarray:
        """Fault-estimation error ``e_fi = f_i - fh_i``."""
        return self.f - self.fh

    @property
    def r(self) -> np.ndarray:
        """``r_i = x_i - d_i xh0_i``."""
        return reference_error(self.x, self.d, self.xh0)

    @classmethod
    def from_flat(cls, t, data, *, dims: signals.Dims, d, meta=None, status: str = "complete",
                  message: str = "") -> "SimResult":
        """A result from samples ``data`` (K, columns) whose columns are every series of
        :data:`~bipcons.signals.SERIES` in table order, each flattened row-major (what the
        master and other hosts record)."""
        K = len(t)
        data = np.asarray(data, dtype=float)
        series, o = {}, 0
        for s in signals.SERIES:
            shape = s.array_shape(dims, K)
            size = int(np.prod(shape[1:], dtype=int))
            series[s.name] = data[:, o:o + size].reshape(shape).copy()
            o += size
        if o != data.shape[1]:
            raise ValueError(f"SimResult.from_flat: {data.shape[1]} columns, the series of the "
                             f"table need {o}")
        return cls(t=np.array(t, dtype=float), d=d, meta=meta, status=status, message=message,
                   **series)

    def truncated(self, k: int, *, status: str = "stopped", message: str = "") -> "SimResult":
        """The first ``k`` samples (a run that stopped part-way)."""
        return SimResult(t=self.t[:k], d=self.d, meta=self.meta, status=status, message=message,
                         **{name: a[:k] for name, a in self.series.items()})

    # ------------------------------------------------------------------ analysis
    def metrics(self) -> dict:
        """Settling times, residual, fault MAE, final estimates (:func:`bipcons.metrics.compute`)."""
        from . import metrics
        return metrics.compute(self)

    def plot(self, which: str = "consensus", *, ax=None):
        """Draw one of the paper's figures and return its matplotlib ``Figure``: ``which`` is
        ``"states"`` (Fig. 2), ``"faults"`` (3), ``"leader_estimates"`` (4), ``"leader_errors"``
        (5), ``"state_errors"`` (6), ``"reference_errors"`` (7) or ``"consensus"``. ``ax``: the
        axes to draw into (one per panel: per component, or per follower for ``"faults"``;
        see :mod:`bipcons.plot`)."""
        from . import plot
        return plot.figure(self, which, ax=ax)

    # ------------------------------------------------------------------ tables
    def columns(self) -> dict[str, np.ndarray]:
        """Flat named columns ``time``, then every series of the table (see :mod:`.signals`)."""
        K = len(self.t)
        cols: dict[str, np.ndarray] = {"time": self.t}
        for s in signals.SERIES:
            a = self.series[s.name]
            flat = a.reshape(K, int(np.prod(a.shape[1:], dtype=int)))
            for j, name in enumerate(s.columns(s.dims_of(a.shape, self.n_followers))):
                cols[name] = flat[:, j]
        return cols

    def to_pandas(self):
        """A ``pandas.DataFrame`` indexed by ``time``, one column per recorded scalar (the
        names of :meth:`columns`); ``df.attrs`` holds ``meta``, ``status``, ``message``, ``d``."""
        import pandas as pd
        cols = self.columns()
        df = pd.DataFrame({k: v for k, v in cols.items() if k != "time"},
                          index=pd.Index(cols["time"], name="time"))
        df.attrs.update(self.full_meta())
        return df

    def full_meta(self) -> dict:
        return {**self.meta, "status": self.status, "message": self.message,
                "d": [int(v) for v in self.d], "n_samples": int(len(self.t)),
                "shapes": {name: list(a.shape[1:]) for name, a in self.series.items()}}

    def write(self, out_dir, *, fmt: str = "parquet", stem: str = "timeseries") -> Path:
        """Write ``<stem>.parquet`` (or ``.csv``) and ``meta.json`` into ``out_dir``; return the table path."""
        import pyarrow as pa

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        meta = self.full_meta()
        table = pa.table(self.columns())
        if fmt == "parquet":
            import pyarrow.parquet as pq
            table = table.replace_schema_metadata({"bipcons": json.dumps(meta)})
            path = out / f"{stem}.parquet"
            pq.write_table(table, path)
        elif fmt == "csv":
            import pyarrow.csv as pcsv
            path = out / f"{stem}.csv"
            pcsv.write_csv(table, path)
        else:
            raise ValueError(f"unknown result format {fmt!r}; expected 'parquet' or 'csv'")
        (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        return path

    @classmethod
    def read(cls, path) -> "SimResult":
        """Read back a table written by :meth:`write` (``meta.json`` beside it); a damaged or
        foreign file raises :class:`ResultFileError` naming it."""
        import pyarrow as pa
        import pyarrow.csv as pcsv
        import pyarrow.parquet as pq

        path = Path(path)
        meta = read_json(path.parent / "meta.json", META, what="meta.json")
        _regular(path)
        try:
            table = pq.read_table(path) if path.suffix == ".parquet" else pcsv.read_csv(path)
        except (pa.ArrowException, OSError) as e:
            why = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise ResultFileError(f"{path}: cannot be read as a "
                                  f"{'Parquet' if path.suffix == '.parquet' else 'CSV'} table "
                                  f"({why})") from None
        try:
            cols = {name: table.column(name).to_numpy().astype(float)
                    for name in table.column_names}
        except (pa.ArrowException, ValueError, TypeError) as e:
            raise ResultFileError(f"{path}: a column is not numeric ({e})") from None
        if "time" not in cols:
            raise ResultFileError(f"{path}: no column 'time': not a bipcons results table")
        K = len(cols["time"])
        if K != meta["n_samples"]:
            raise ResultFileError(f"{path}: {K} rows, but {path.parent / 'meta.json'} says "
                                  f"n_samples = {meta['n_samples']}")
        status, message = str(meta.pop("status")), str(meta.pop("message"))
        d = np.asarray(meta.pop("d"))
        shapes = meta.pop("shapes")
        meta.pop("n_samples")
        series = {}
        for s in signals.SERIES:
            shape = shapes.get(s.name)
            if not (isinstance(shape, list) and shape
                    and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in shape)):
                raise ResultFileError(f"{path.parent / 'meta.json'}: shapes.{s.name}: expected "
                                      "a non-empty array of positive integers")
            # checked against the table before any column name is made
            if math.prod(shape) > len(cols):
                raise ResultFileError(f"{path.parent / 'meta.json'}: shapes.{s.name} = {shape} "
                                      f"asks for {math.prod(shape):,} columns but {path} has "
                                      f"{len(cols):,}")
            shape = (K,) + tuple(shape)
            try:
                names = s.columns(s.dims_of(shape, len(d)))
            except (ValueError, IndexError, KeyError) as e:
                raise ResultFileError(f"{path.parent / 'meta.json'}: shapes.{s.name} = "
                                      f"{list(shape[1:])} does not fit the series ({e})") from None
            missing = [c for c in names if c not in cols]
            if missing:
                raise ResultFileError(f"{path}: no column {missing[0]!r}"
                                      f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}")
            series[s.name] = np.stack([cols[c] for c in names], axis=1).reshape(shape)
        return cls(t=cols["time"], d=d, meta=meta, status=status, message=message, **series)
