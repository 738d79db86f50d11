"""TOML files: a user's file read with guards, parsed with one-line errors, data written back.

:func:`read_text_file` reads only a regular file of at most :data:`MAX_BYTES` (a FIFO or a device
is refused before it is opened for reading); :func:`parse` turns ``tomllib``'s errors into one line
naming the file, the line and the column (scenario and sweep files read through both).
:func:`dumps` turns the data of a scenario file (:meth:`bipcons.scenario.Scenario.to_data`:
nested dicts, lists, strings, numbers, booleans) into TOML text that ``tomllib`` reads back as
the same data: top-level tables become ``[table]`` sections (their sub-tables ``[table.sub]``),
top-level lists of tables ``[[list]]``, anything deeper inline. ``None`` values are left out
(TOML has no null; the scenario schema reads a missing optional key as its default).
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import tomllib

__all__ = ["dumps", "parse", "read_text_file", "MAX_BYTES", "MAX_DEPTH"]

MAX_BYTES = 10 * 2**20      # an input file is at most 10 MiB
MAX_DEPTH = 32              # arrays and tables nested at most this deep (bipcons.schema.scan)

_TOML_AT = re.compile(r"^(.*?)\s*\(at line (\d+), column (\d+)\)$")


def _kind(mode: int) -> str:
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def read_text_file(path, *, what: str = "scenario file", error=ValueError, limit: int = MAX_BYTES,
                   not_text: str = "") -> str:
    """The UTF-8 text of a user's input file; problems raise ``error`` naming ``path``.

    Only a regular file of at most ``limit`` bytes is read (a FIFO or a device is refused
    before it is opened for reading, so neither blocks nor streams forever). ``what`` names
    the kind of file in messages (``"scenario file"``, ``"sweep file"``, ``"results file"``);
    ``not_text`` is added to the message about a file that is not UTF-8."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: is {_kind(st.st_mode)}, not a {what}")
        if st.st_size > limit:
            raise error(f"{path}: is {st.st_size / 2**20:.1f} MiB; a {what} may "
                        f"be at most {limit // 2**20} MiB")
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fd).st_mode):   # replaced since the stat
                raise error(f"{path}: is {_kind(os.fstat(fd).st_mode)}, not a {what}")
            raw = fh.read(limit + 1)
        if len(raw) > limit:
            raise error(f"{path}: is larger than {limit // 2**20} MiB, the limit for "
                        f"a {what}")
    except OSError as e:
        raise error(f"{path}: cannot read the file: {e.strerror}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}){not_text}") from None


def parse(text: str, path: str, *, error=ValueError) -> dict:
    """``tomllib.loads(text)``; invalid TOML raises ``error`` as one line naming ``path``, the
    line and the column."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = _TOML_AT.match(str(e))
        where = f"line {m.group(2)}, column {m.group(3)}: " if m else ""
        raise error(f"{path}: {where}invalid TOML: {m.group(1) if m else e}") from None
    except RecursionError:
        raise error(f"{path}: invalid TOML: arrays or tables nested too deeply to "
                    f"parse (at most {MAX_DEPTH} levels are allowed)") from None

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
