"""Write scenario data as TOML (the reader is the standard library's ``tomllib``).

:func:`dumps` turns the data of a scenario file (:meth:`bipcons.scenario.Scenario.to_data`:
nested dicts, lists, strings, numbers, booleans) into TOML text that ``tomllib`` reads back as
the same data: top-level tables become ``[table]`` sections (their sub-tables ``[table.sub]``),
top-level lists of tables ``[[list]]``, anything deeper inline. ``None`` values are left out
(TOML has no null; the scenario schema reads a missing optional key as its default).
"""

from __future__ import annotations

import json
import math
import re

__all__ = ["dumps"]

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k) -> str:
    k = str(k)
    return k if _BARE.match(k) else json.dumps(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML value {v!r}: scenario numbers must be finite")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None) + "}"
    if hasattr(v, "item"):          # numpy scalars
        return _value(v.item())
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _is_table_list(v) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def _section(path: str, table: dict, out: list[str], *, array: bool = False) -> None:
    out.append(f"\n[[{path}]]" if array else f"\n[{path}]")
    subs = []
    for k, v in table.items():
        if v is None:
            continue
        if isinstance(v, dict) and not array and v:
            subs.append((k, v))
        else:
            out.append(f"{_key(k)} = {_value(v)}")
    for k, v in subs:
        _section(f"{path}.{_key(k)}", v, out)


def dumps(data: dict, *, header: str = "") -> str:
    """``data`` as TOML text, after ``header`` (each of its lines written as a ``#`` comment)."""
    out = [f"# {line}".rstrip() for line in header.splitlines()]
    tables = []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict) or _is_table_list(v):
            tables.append((k, v))
        else:
            out.append(f"{_key(k)} = {_value(v)}")
    for k, v in tables:
        if isinstance(v, dict):
            _section(_key(k), v, out)
        else:
            for item in v:
                _section(_key(k), item, out, array=True)
    return "\n".join(out) + "\n"
