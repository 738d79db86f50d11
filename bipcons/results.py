"""Simulation results: one container for the reference simulator and the co-simulation.

A :class:`SimResult` holds the sampled time series of every state and estimate, the partition
gauge ``d`` and a JSON-able ``meta`` dict (scenario, step, scheme, versions...). It pickles, and
:meth:`SimResult.write` stores it as Parquet (metadata in the schema) or CSV, plus ``meta.json``.

Column names follow the FMU variables of the co-simulation: ``leader.x0[1]``, ``plant2.x[1]``,
``plant2.f[1]``, ``follower2.xh[1]``, ``follower2.fh[1]``, ``follower2.xh0[1]``,
``follower2.theta_hat[1,1]``, ``follower2.c``, ``follower2.u[1]`` (1-based, FMI style).
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import __version__
from .dynamics import consensus_error, reference_error

__all__ = ["SimResult", "versions"]

# (field, FMU instance prefix, FMU variable name)
_SERIES = (
    ("x", "plant", "x"), ("f", "plant", "f"),
    ("xh", "follower", "xh"), ("fh", "follower", "fh"), ("xh0", "follower", "xh0"),
    ("th", "follower", "theta_hat"), ("c", "follower", "c"), ("u", "follower", "u"),
)


def versions() -> dict:
    """Versions of the things that shape a result."""
    import importlib.metadata as md
    out = {"bipcons": __version__, "python": platform.python_version()}
    for name in ("numpy", "scipy", "fmpy", "pythonfmu", "numba"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


@dataclass(frozen=True, eq=False)
class SimResult:
    """Time series of a closed-loop run, sampled at ``t``.

    Shapes: t (K,), x0 (K, n), x/xh/xh0 (K, N, n), fh/f (K, N, q), th (K, N, r, m), c (K, N),
    u (K, N, m), d (N,). ``status`` is ``"complete"``, ``"diverged"`` (a state left the bound or
    became non-finite) or ``"stopped"`` (any other failure, or Ctrl-C); then ``message`` says
    when, where and why.
    """

    t: np.ndarray
    x0: np.ndarray
    x: np.ndarray
    xh: np.ndarray
    fh: np.ndarray
    f: np.ndarray
    xh0: np.ndarray
    th: np.ndarray
    c: np.ndarray
    u: np.ndarray
    d: np.ndarray
    meta: dict = field(default_factory=dict)
    status: str = "complete"
    message: str = ""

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

    @property
    def n_followers(self) -> int:
        return self.x.shape[1]

    def truncated(self, k: int, *, status: str = "stopped", message: str = "") -> "SimResult":
        """The first ``k`` samples (a run that stopped part-way)."""
        cut = {name: getattr(self, name)[:k] for name in
               ("t", "x0", "x", "xh", "fh", "f", "xh0", "th", "c", "u")}
        return replace(self, **cut, status=status, message=message)

    # ------------------------------------------------------------------ tables
    def columns(self) -> dict[str, np.ndarray]:
        """Flat named columns (see the module docstring)."""
        cols: dict[str, np.ndarray] = {"time": self.t}
        for k in range(self.x0.shape[1]):
            cols[f"leader.x0[{k + 1}]"] = self.x0[:, k]
        for i in range(self.n_followers):
            for name, prefix, var in _SERIES:
                a = getattr(self, name)[:, i]
                inst = f"{prefix}{i + 1}.{var}"
                if a.ndim == 1:
                    cols[inst] = a
                elif a.ndim == 2:
                    for k in range(a.shape[1]):
                        cols[f"{inst}[{k + 1}]"] = a[:, k]
                else:
                    for k in range(a.shape[1]):
                        for j in range(a.shape[2]):
                            cols[f"{inst}[{k + 1},{j + 1}]"] = a[:, k, j]
        return cols

    def full_meta(self) -> dict:
        return {**self.meta, "status": self.status, "message": self.message,
                "d": [int(v) for v in self.d], "n_samples": int(len(self.t)),
                "shapes": {n: list(getattr(self, n).shape[1:]) for n in
                           ("x0", "x", "fh", "th", "u")}}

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
        """Read back a table written by :meth:`write` (``meta.json`` beside it)."""
        import pyarrow.csv as pcsv
        import pyarrow.parquet as pq

        path = Path(path)
        table = pq.read_table(path) if path.suffix == ".parquet" else pcsv.read_csv(path)
        meta = json.loads((path.parent / "meta.json").read_text())
        cols = {name: table.column(name).to_numpy() for name in table.column_names}
        K, N = len(cols["time"]), len(meta["d"])
        n = meta["shapes"]["x0"][0]
        q = meta["shapes"]["fh"][1]
        r, m = meta["shapes"]["th"][1:]

        def grab(prefix, var, shape):
            out = np.empty((K, N) + shape)
            for i in range(N):
                inst = f"{prefix}{i + 1}.{var}"
                if not shape:
                    out[:, i] = cols[inst]
                    continue
                for idx in np.ndindex(*shape):
                    out[(slice(None), i) + idx] = cols[f"{inst}[{','.join(str(v + 1) for v in idx)}]"]
            return out

        extra = {k: meta.pop(k) for k in ("status", "message")}
        d = np.asarray(meta.pop("d"))
        for k in ("n_samples", "shapes"):
            meta.pop(k)
        return cls(
            t=cols["time"], x0=np.stack([cols[f"leader.x0[{k + 1}]"] for k in range(n)], axis=1),
            x=grab("plant", "x", (n,)), f=grab("plant", "f", (q,)), xh=grab("follower", "xh", (n,)),
            fh=grab("follower", "fh", (q,)), xh0=grab("follower", "xh0", (n,)),
            th=grab("follower", "theta_hat", (r, m)), c=grab("follower", "c", ()),
            u=grab("follower", "u", (m,)), d=d, meta=meta, **extra)

