"""One self-contained HTML page for a result folder: ``bipcons report DIR``.

The folder is recognised by what it holds:

* a **sweep** (``sweep.json`` / ``sweep.csv`` of :mod:`bipcons.sweep`): its settings and engine,
  the paper's claims beside the range over its complete points, the largest stable step per
  setting, ``figures/*.png`` and the table of points;
* a **stability analysis** (``stability.json``): its grids, the critical gain ``c*(h)`` per step,
  the predictions per run, and every PNG in the folder;
* a **run** (``meta.json`` with ``metrics.json``, from ``bipcons run`` or ``reference``): its
  settings, the paper's claims beside its metrics, ``plots/*.png`` (drawn from the time series
  when the run was written with ``--no-plots``).

Figures are embedded as base64 PNG, so the page can be sent on its own. Every file is read
through the validated loaders of :mod:`bipcons.results`: a damaged one (truncated, binary, the
wrong types) is one line naming it (:class:`~bipcons.results.ResultFileError`). The page is
written like every output (:class:`bipcons.outdir.OutputFile`): the target checked before any
work, the folder read locked against a concurrent writer, the file written aside and renamed.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from datetime import UTC, datetime
from pathlib import Path

from . import interrupt
from .errors import BipconsError
from .results import ENGINE, META, METRICS, STABILITY, SWEEP, ResultFileError, read_csv_rows, read_json
from .tomlfile import read_bytes_file
from .version import __version__

__all__ = ["write_report", "render", "kind_of", "PAPER_CLAIMS", "ReportError"]


class ReportError(BipconsError, ValueError):
    """The folder holds nothing a report can be written for."""


# (label, the paper's claim, metrics key, index into a list metric, claimed bound or None)
PAPER_CLAIMS = (
    ("bipartite consensus: max_i ||delta_i|| < 0.05 from", "\"within 25 s\"", "t_settle_0.05",
     None, 25.0, "s"),
    ("max_i ||delta_i|| < 0.01 from", "—", "t_settle_0.01", None, None, "s"),
    ("max_i ||delta_i|| over the last 20 s", "—", "delta_max_last20s", None, None, ""),
    ("fault-estimation MAE f2 (t >= 10 s)", "0.05", "mae_f", 1, 0.05, ""),
    ("fault-estimation MAE f3 (t >= 15 s)", "0.04", "mae_f", 2, 0.04, ""),
)
_SOURCE = ("Liu et al., Sensors 2025, 25(5), 1556, Section 4 (SPEC.md section 7); the claims "
           "refer to the paper's example with its horizon of 100 s")

_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em;
       color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; margin-top: 2em; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: left; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.diverged td { background: #fde8e8; } tr.stopped td, tr.failed td, tr.error td
{ background: #fff3d6; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.85em; color: #555; } .note { color: #555; font-size: 0.9em; }
.scroll { overflow-x: auto; }
"""


def kind_of(folder: Path) -> str:
    """``"sweep"``, ``"stability"`` or ``"run"``."""
    folder = Path(folder)

    def there(name):   # any entry of the name (a FIFO too: the guarded reader then names it)
        return os.path.lexists(folder / name) and not (folder / name).is_dir()
    if there("sweep.json") or there("sweep.csv"):
        return "sweep"
    if there("stability.json"):
        return "stability"
    if there("meta.json") and there("metrics.json"):
        return "run"
    raise ReportError(f"{folder}: not a run (meta.json + metrics.json), a stability analysis "
                      "(stability.json) or a sweep (sweep.json) folder")


# --------------------------------------------------------------------------- html pieces
def _e(v) -> str:
    return html.escape(str(v))


def _fmt(v) -> str:
    if v is None or v == "":
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "—" if not math.isfinite(v) else f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return json.dumps(v)
    return str(v)


def _table(header, rows, *, row_class=None) -> str:
    out = ["<div class='scroll'><table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in header)
           + "</tr>"]
    for k, r in enumerate(rows):
        cls = f" class='{_e(row_class(k))}'" if row_class else ""
        cells = []
        for v in r:
            num = isinstance(v, (int, float)) and not isinstance(v, bool)
            cells.append(f"<td{' class=num' if num else ''}>{_e(_fmt(v))}</td>")
        out.append(f"<tr{cls}>" + "".join(cells) + "</tr>")
    return "\n".join(out) + "</table></div>"


def _figure(png: bytes, caption: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f"<figure><img alt='{_e(caption)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{_e(caption)}</figcaption></figure>")


MAX_PNG_BYTES = 64 << 20   # a figure bipcons draws is well under 1 MiB


def _pngs(folder: Path) -> str:
    """The figures of a folder, each read through the guarded reader (a regular file of at most
    :data:`MAX_PNG_BYTES`: a FIFO or ``/dev/zero`` under a figure's name is refused)."""
    return "\n".join(_figure(read_bytes_file(p, what="figure", error=ResultFileError,
                                             limit=MAX_PNG_BYTES), p.stem)
                     for p in sorted(Path(folder).glob("*.png")))


def _page(title: str, sections: list[tuple[str, str]]) -> str:
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    body = "\n".join(f"<h2>{_e(h)}</h2>\n{content}" for h, content in sections if content)
    return (f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<meta name='generator' content='bipcons {_e(__version__)}'>"
            f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>\n"
            f"<h1>{_e(title)}</h1>\n<p class='note'>bipcons {_e(__version__)}, written {now}</p>\n"
            f"{body}\n</body></html>\n")


def _value(m: dict, key: str, idx):
    v = m.get(key)
    if idx is not None:
        v = v[idx] if isinstance(v, list) and len(v) > idx else None
    return v


def _verdict(v, bound) -> str:
    if bound is None or v is None:
        return ""
    if v <= bound:
        return f"meets the claim ({bound / v:.2g}x below)" if v > 0 else "meets the claim"
    return f"does not meet the claim ({v / bound:.2g}x above)"


def _claims_run(m: dict, scenario: str) -> str:
    rows = []
    for label, claim, key, idx, bound, unit in PAPER_CLAIMS:
        v = _value(m, key, idx)
        ours = "never (within the run)" if v is None and key.startswith("t_settle") else v
        rows.append([label, claim, ours if not unit or v is None else f"{v:.3g} {unit}",
                     _verdict(v, bound)])
    note = (f"<p class='note'>{_e(_SOURCE)}. This run: scenario {_e(scenario)!s}, horizon "
            f"{_fmt(m.get('t_end'))} s.</p>")
    return note + _table(["quantity", "the paper claims", "this run", ""], rows)


def _claims_sweep(rows: list[dict]) -> str:
    ok = [r for r in rows if r.get("status") == "complete"]
    if not ok:
        return "<p class='note'>No complete point to compare with the paper's claims.</p>"
    out = []
    for label, claim, key, idx, bound, unit in PAPER_CLAIMS:
        col = f"mae_f{idx + 1}" if idx is not None else key
        vals = [r.get(col) for r in ok]
        got = [v for v in vals if v is not None]
        never = len(vals) - len(got)
        text = "—" if not got else (f"{min(got):.3g} .. {max(got):.3g} {unit}".strip())
        if never:
            text += f" (never in {never} points)"
        meet = sum(v <= bound for v in got) if bound is not None else None
        out.append([label, claim, text, "" if meet is None else f"{meet} of {len(ok)} points "
                    "meet the claim"])
    return (f"<p class='note'>{_e(_SOURCE)}. Range over the {len(ok)} complete points of the "
            f"sweep (each at its own horizon and settings).</p>"
            + _table(["quantity", "the paper claims", "the sweep's complete points", ""], out))


# --------------------------------------------------------------------------- per kind
def _run_sections(folder: Path) -> tuple[str, list]:
    meta = read_json(folder / "meta.json", META, what="meta.json")
    m = read_json(folder / "metrics.json", METRICS, what="metrics.json")
    keys = ("scenario", "scenario_path", "engine", "scheme", "step", "dt", "t_end",
            "output_interval", "leader_observer", "observer_sign", "divergence_bound", "status",
            "message", "wall_s")
    settings = [[k, meta[k]] for k in keys if k in meta]
    settings += [[k, v] for k, v in meta.items() if k not in keys and k not in
                 ("versions", "fmus", "shapes", "order", "d", "n_samples", "fmu_sources")]
    settings.append(["versions", meta.get("versions", {})])
    figs = _pngs(folder / "plots") if (folder / "plots").is_dir() else ""
    if not figs:
        figs = _drawn_figures(folder)
    metrics = _table(["metric", "value"], [[k, v] for k, v in m.items()])
    title = f"bipcons {meta.get('engine', 'run')}: {meta.get('scenario', folder.name)}"
    return title, [("Settings", _table(["setting", "value"], settings)),
                   ("The paper's claims beside this run", _claims_run(m, meta.get("scenario", ""))),
                   ("Metrics", metrics), ("Figures", figs)]


def _drawn_figures(folder: Path) -> str:
    """Figures of a run written without plots, drawn from its time series."""
    from .plot import FIGURES, save
    from .results import SimResult
    table = next((p for p in (folder / "timeseries.parquet", folder / "timeseries.csv")
                  if os.path.lexists(p)), None)    # a FIFO too: SimResult.read names it
    if table is None:
        return "<p class='note'>No plots/ and no time series in this folder.</p>"
    result = SimResult.read(table)
    if len(result.t) < 2:
        return "<p class='note'>Too few samples to draw.</p>"
    out = []
    for name, make in FIGURES.items():
        buf = io.BytesIO()
        save(make(result), buf, dpi=90)
        out.append(_figure(buf.getvalue(), name))
    return "\n".join(out)


_NUMERIC = ("t_diverged", "t_settle_0.05", "t_settle_0.01", "delta_max_last20s", "c_max",
            "t_reached", "wall_s")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _read_csv(path: Path) -> tuple[list[str], list[dict]]:
    """The rows of a sweep.csv, parsed and checked (point a whole number, h a number)."""
    header, raw = read_csv_rows(path, required=("point", "status"))
    rows = []
    for k, r in enumerate(raw):
        row = {c: _parse(v) for c, v in r.items()}
        if not isinstance(row["point"], int) or isinstance(row["point"], bool):
            raise ResultFileError(f"{path}: line {k + 2}: point = {r['point']!r} is not a "
                                  "point number")
        h = row.get("h")
        if h is not None and not (_number(h) and h > 0):
            raise ResultFileError(f"{path}: line {k + 2}: h = {r['h']!r} is not a step > 0")
        for c, v in row.items():
            if v is not None and (c in _NUMERIC or c.startswith("mae_f")) and not _number(v):
                raise ResultFileError(f"{path}: line {k + 2}: {c} = {r[c]!r} is not a number")
        rows.append(row)
    return header, rows


def _parse(v: str):
    if v == "":
        return None
    if v in ("true", "false"):
        return v == "true"
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


def _sweep_sections(folder: Path) -> tuple[str, list]:
    spec, engine = (read_json(folder / name, schema, what=name) if (folder / name).exists()
                    else {} for name, schema in (("sweep.json", SWEEP), ("engine.json", ENGINE)))
    columns, rows = _read_csv(folder / "sweep.csv") if (folder / "sweep.csv").is_file() \
        else ([], [])
    varying = [c for c in spec.get("settings", []) if len({json.dumps(r.get(c)) for r in rows}) > 1]
    fixed = [c for c in spec.get("settings", []) if c not in varying]
    settings = [["sweep file", spec.get("path")], ["base scenario", spec.get("scenario")],
                ["description", spec.get("description")],
                ["points", f"{len(rows)} finished of {len(spec.get('points', []))}"],
                ["varied", ", ".join(varying)]]
    settings += [[f"fixed: {c}", rows[0].get(c) if rows else None] for c in fixed]
    settings += [[f"engine: {k}", v] for k, v in engine.items()]
    counts: dict = {}
    for r in rows:
        counts[r.get("status")] = counts.get(r.get("status"), 0) + 1
    settings.append(["outcome", ", ".join(f"{n} {s}" for s, n in counts.items())])
    summary = ""
    if rows and spec:
        from .sweep import stability_summary
        summ = stability_summary(rows, _SpecView(spec))
        summary = _table(["setting", "largest stable h [ms]", "first diverged h [ms]", "points"],
                         [[s["setting"], None if s["largest_stable_h"] is None else
                           s["largest_stable_h"] * 1e3, None if s["first_diverged_h"] is None
                           else s["first_diverged_h"] * 1e3, s["points"]] for s in summ])
    show = [c for c in columns if c not in ("key", "folder") and c not in fixed]
    points = _table(show, [[r.get(c) for c in show] for r in rows],
                    row_class=lambda k: str(rows[k].get("status")))
    figs = _pngs(folder / "figures") if (folder / "figures").is_dir() else ""
    return (f"bipcons sweep: {spec.get('name', folder.name)}",
            [("Settings", _table(["setting", "value"], settings)),
             ("Largest stable communication step", summary),
             ("The paper's claims beside the sweep", _claims_sweep(rows)),
             ("Figures", figs), ("Points (one co-simulation each)", points)])


class _SpecView:
    """The part of a SweepSpec that :func:`bipcons.sweep.stability_summary` reads."""

    def __init__(self, d: dict):
        self.setting_paths = list(d.get("settings", []))


def _stability_sections(folder: Path) -> tuple[str, list]:
    path = folder / "stability.json"
    st = read_json(path, STABILITY, what="stability.json")
    nh, nc = len(st["h"]), len(st["c"])
    if len(st["c_star"]) != nh or len(st["rho"]) != nh or any(len(r) != nc for r in st["rho"]):
        raise ResultFileError(f"{path}: rho is not {nh} x {nc} or c_star not {nh} long, as its "
                              "h and c grids say")
    settings = [[k, v] for k, v in st.items() if not isinstance(v, (list, dict))]
    h, c = st.get("h") or [], st.get("c") or []
    settings += [["h grid", f"{len(h)} values, {_fmt(min(h))} .. {_fmt(max(h))} s" if h else None],
                 ["c grid", f"{len(c)} values, {_fmt(min(c))} .. {_fmt(max(c))}" if c else None]]
    crit = ""
    if h and st.get("c_star") is not None:
        crit = _table(["h [ms]", "c*(h)"], [[hv * 1e3, cs] for hv, cs in zip(h, st["c_star"])])
    preds = st.get("predictions") or st.get("runs") or []
    pred = ""
    if preds and isinstance(preds, list) and isinstance(preds[0], dict):
        keys = list(dict.fromkeys(k for p in preds for k in p))
        pred = _table(keys, [[p.get(k) for k in keys] for p in preds])
    figs = _pngs(folder) + (_pngs(folder / "figures") if (folder / "figures").is_dir() else "")
    return (f"bipcons stability: {st.get('scenario', folder.name)}",
            [("Settings", _table(["setting", "value"], settings)),
             ("Critical uniform gain c*(h)", crit), ("Predictions per run", pred),
             ("Figures", figs)])


_KINDS = {"run": _run_sections, "sweep": _sweep_sections, "stability": _stability_sections}


def render(folder) -> str:
    """The HTML page of ``folder`` (see the module docstring)."""
    folder = Path(folder)
    title, sections = _KINDS[kind_of(folder)](folder)
    return _page(title, sections)


def write_report(folder, out=None, *, option: str = "--out") -> Path:
    """Write ``render(folder)`` to ``out`` (default ``folder/report.html``); return the path.

    The target is checked first (its folder writable; an existing file must be a page bipcons
    wrote), ``folder`` is locked against a concurrent writer (a shared lock: reports may
    overlap), the page is rendered (a signal stops it at once inside
    :func:`bipcons.interrupt.deferred`) and written aside and renamed into place."""
    from .outdir import OutputFile
    folder = Path(folder)
    kind_of(folder)
    path = Path(out) if out is not None else folder / "report.html"
    with OutputFile(path, source=folder, option=option if out is not None else "") as of:
        with interrupt.immediate():
            page = render(folder)
        return of.write(page)
