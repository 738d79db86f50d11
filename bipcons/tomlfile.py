"""Files read with guards (a user's, or bipcons' own read back), parsed with one-line errors.

:func:`read_bytes_file` and :func:`read_text_file` read only a regular file of at most a size
cap (:data:`MAX_BYTES` by default; a FIFO, a device or a socket is refused before it is opened
for reading, so nothing blocks or streams forever; the size is checked before reading);
:func:`parse` turns ``tomllib``'s errors into one line naming the file, the line and the column
(scenario and sweep files read through both); :func:`load_json` parses JSON with a nesting cap
(:data:`MAX_JSON_DEPTH`) and a cap on integer literals (:data:`MAX_INT_DIGITS`), one line naming
the file (every JSON file bipcons reads back: :func:`bipcons.results.read_json`).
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

__all__ = ["dumps", "parse", "read_text_file", "read_bytes_file", "load_json", "kind_of",
           "MAX_BYTES", "MAX_DEPTH", "MAX_JSON_DEPTH", "MAX_INT_DIGITS"]

MAX_BYTES = 10 * 2**20      # an input file is at most 10 MiB
MAX_DEPTH = 32              # arrays and tables nested at most this deep (bipcons.schema.scan)
MAX_JSON_DEPTH = 64         # a JSON file bipcons writes nests 4 levels; 64 is generous
MAX_INT_DIGITS = 20         # an integer literal longer than 2^63 is not a number bipcons writes

_TOML_AT = re.compile(r"^(.*?)\s*\(at line (\d+), column (\d+)\)$")


def _kind(mode: int) -> str:
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def kind_of(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, for messages (``"a FIFO (named pipe)"``, ...)."""
    return _kind(mode)


def read_bytes_file(path, *, what: str = "file", error=ValueError, limit: int = MAX_BYTES) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; problems raise ``error`` naming
    ``path`` (see :func:`read_text_file`)."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: is {_kind(st.st_mode)}, not a {what}")
        if st.st_size > limit:
            raise error(f"{path}: is {_size(st.st_size)}; a {what} may "
                        f"be at most {_size(limit, limit=True)}")
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fd).st_mode):   # replaced since the stat
                raise error(f"{path}: is {_kind(os.fstat(fd).st_mode)}, not a {what}")
            raw = fh.read(limit + 1)
        if len(raw) > limit:
            raise error(f"{path}: is larger than {_size(limit, limit=True)}, the limit for "
                        f"a {what}")
    except OSError as e:
        raise error(f"{path}: cannot read the file: {e.strerror}") from None
    return raw


def read_text_file(path, *, what: str = "scenario file", error=ValueError, limit: int = MAX_BYTES,
                   not_text: str = "") -> str:
    """The UTF-8 text of a user's input file; problems raise ``error`` naming ``path``.

    Only a regular file of at most ``limit`` bytes is read (a FIFO or a device is refused
    before it is opened for reading, so neither blocks nor streams forever). ``what`` names
    the kind of file in messages (``"scenario file"``, ``"sweep file"``, ``"results file"``);
    ``not_text`` is added to the message about a file that is not UTF-8."""
    raw = read_bytes_file(path, what=what, error=error, limit=limit)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}){not_text}") from None


def _size(n: int, *, limit: bool = False) -> str:
    if n >= 2**20:
        return f"{n // 2**20} MiB" if limit and n % 2**20 == 0 else f"{n / 2**20:.1f} MiB"
    return f"{n:,} bytes"


_LONG_INT = re.compile(r"(?<![\w.])[+-]?\d{%d,}(?![\w.])" % 4300)


def _too_deep(value, limit: int) -> bool:
    """Do the arrays and objects of a parsed JSON value nest more than ``limit`` levels?"""
    level = [value]
    for _ in range(limit):
        level = [x for v in level for x in (v.values() if isinstance(v, dict) else v)
                 if isinstance(x, (dict, list))]
        if not level:
            return False
    return True


def _json_int(literal: str) -> int:
    if len(literal.lstrip("-")) > MAX_INT_DIGITS:
        raise _IntTooLong(len(literal.lstrip("-")))
    return int(literal)


class _IntTooLong(ValueError):
    pass


def load_json(text: str, path, *, error=ValueError, parse_constant=None):
    """``json.loads(text)`` with guards: nesting deeper than :data:`MAX_JSON_DEPTH` levels and
    an integer literal of more than :data:`MAX_INT_DIGITS` digits raise ``error`` naming
    ``path`` (before anything deep is built); invalid JSON too."""
    deep = error(f"{path}: arrays or objects nested more than {MAX_JSON_DEPTH} levels deep: "
                 "damaged or not written by bipcons")
    try:
        data = json.loads(text, parse_int=_json_int, parse_constant=parse_constant)
    except RecursionError:        # deeper than the interpreter's limit: refused as too deep
        raise deep from None
    except _IntTooLong as e:
        raise error(f"{path}: an integer literal of {e.args[0]} digits (at most "
                    f"{MAX_INT_DIGITS}): damaged or not written by bipcons") from None
    except ValueError as e:
        raise error(f"{path}: not valid JSON ({e}): damaged or not written by bipcons") from None
    if isinstance(data, (dict, list)) and _too_deep(data, MAX_JSON_DEPTH):
        raise deep
    return data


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
    except ValueError as e:    # int() of a literal beyond Python's 4300-digit limit
        m = _LONG_INT.search(text)
        if m is None:
            raise error(f"{path}: invalid TOML: {e}") from None
        line = text.count("\n", 0, m.start()) + 1
        digits = len(m.group().lstrip("+-"))
        raise error(f"{path}: line {line}: an integer of {digits} digits is out of range (at "
                    "most 2^63 - 1 in magnitude; write a float such as 1e20 for a large "
                    "number)") from None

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
