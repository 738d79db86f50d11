"""Field-path messages: where in a file a problem is, and what was expected, written one way.

A problem is a field path and a message (``faults[2].t0``, ``must be >= 0, got -1.0``); a file's
problems read ``FILE: FIELD: MESSAGE; FIELD: MESSAGE``. Paths follow the TOML structure: keys
joined by dots, 0-based ``[i]`` array indices, a key quoted only when it holds a dot, a bracket,
a quote or a space (``set."communication.h"``; ``links.follower2->follower1`` stays bare).
Scenario files (:mod:`bipcons.schema`, :mod:`bipcons.validate`), Python-built settings and sweep
files all report through the functions here, so a message means the same wherever it comes
from. :func:`pydantic_problems` turns pydantic's findings into such lines, naming the allowed
keys of a table and the closest one for an unknown key.
"""

from __future__ import annotations

import difflib
import json
import re
import typing

from pydantic import BaseModel, ValidationError

__all__ = ["FieldError", "describe", "path_text", "problem_text", "joined", "unknown_key",
           "pydantic_problems", "keys", "check_field_path"]


class FieldError(Exception):
    """A problem at a field path, raised inside a loader and reported with the file's name
    (never escapes it: the loaders turn it into their :class:`~bipcons.errors.ScenarioError`)."""

    def __init__(self, field: str | None, message: str):
        super().__init__(message)
        self.field = field
        self.message = message


def describe(v) -> str:
    """A value as TOML would spell it, for "got ..." in messages."""
    if isinstance(v, bool):
        return f"boolean {'true' if v else 'false'}"
    if isinstance(v, str):
        return f"string {json.dumps(v if len(v) <= 60 else v[:57] + '...')}"
    if isinstance(v, int) and abs(v) > 10**15:
        return f"an integer of {len(str(abs(v)))} digits"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return f"a {type(v).__name__}"


_AMBIGUOUS = re.compile(r'[.\[\]"\s]')


def path_text(loc) -> str:
    """``("faults", 2, "t0")`` -> ``faults[2].t0`` (a key is quoted when it would be ambiguous)."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            continue
        part = json.dumps(part) if _AMBIGUOUS.search(part) else part
        out += f".{part}" if out else part
    return out


def problem_text(field: str | None, message: str) -> str:
    """``FIELD: MESSAGE`` (the message alone when the problem has no field)."""
    return f"{field}: {message}" if field else message


def joined(path: str, problems) -> str:
    """``FILE: FIELD: MESSAGE; ...`` of ``(field, message)`` pairs."""
    return f"{path}: " + "; ".join(problem_text(f, m) for f, m in problems)


def unknown_key(key: str, allowed: list[str]) -> str:
    """The message of an unknown key: the closest allowed one and the whole list."""
    near = difflib.get_close_matches(str(key), allowed, n=1)
    hint = f"; did you mean {near[0]}?" if near else ""
    return f"unknown key{hint} (allowed: {', '.join(allowed)})"


# --------------------------------------------------------------------------- tables
def _table_of(annotation):
    """The table model inside an annotation (``X``, ``X | None``, ``list[X]``), or None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _table_of(arg)
        if found is not None:
            return found
    return None


def keys(model) -> list[str]:
    """The keys a table model allows, as a file spells them (aliases included)."""
    return [f.alias or name for name, f in model.model_fields.items()]


def _field(model, key: str):
    for name, f in model.model_fields.items():
        if (f.alias or name) == key:
            return f
    return None


def _model_at(root, loc) -> type[BaseModel] | None:
    model = root
    key_next = False          # the part after a dict-valued field is a key: skip it
    for part in loc:
        if isinstance(part, int) or key_next:
            key_next = False
            continue
        f = _field(model, part) if model is not None else None
        model = _table_of(f.annotation) if f is not None else None
        key_next = f is not None and typing.get_origin(f.annotation) is dict
    return model


_EXPECTED = {"float_type": "a number", "int_type": "an integer", "string_type": "a string",
             "list_type": "an array", "model_type": "a table", "dict_type": "a table",
             "bool_type": "true or false"}
_BOUNDS = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
           "less_than_equal": "<="}


def _pydantic_line(e: typing.Any, root, prefix: tuple) -> str:
    loc, kind, ctx, got = e["loc"], e["type"], e.get("ctx") or {}, e.get("input")
    field = path_text(prefix + tuple(loc))
    if kind == "bipcons":          # a value parser of bipcons.schema: its own words
        return f"{field}{ctx['sub']}: {ctx['detail']}"
    if kind == "extra_forbidden":
        return f"{field}: {unknown_key(str(loc[-1]), keys(_model_at(root, loc[:-1])))}"
    if kind == "missing":
        return f"{field}: missing (required)"
    if kind in _EXPECTED:
        return f"{field}: expected {_EXPECTED[kind]}, got {describe(got)}"
    if kind == "finite_number":
        return f"{field}: expected a finite number, got {describe(got)}"
    if kind == "literal_error":
        f = _field(_model_at(root, loc[:-1]), loc[-1])
        words = [json.dumps(a) for a in typing.get_args(f.annotation)] if f else [ctx["expected"]]
        return f"{field}: expected {' or '.join(words)}, got {describe(got)}"
    if kind in _BOUNDS:
        bound = next(iter(ctx.values()))
        return f"{field}: must be {_BOUNDS[kind]} {bound:g}, got {describe(got)}"
    return f"{field}: {e['msg']}"


def pydantic_problems(error: ValidationError, root, *, prefix: tuple = ()) -> list[str]:
    """Every finding of ``error`` (validating the table model ``root``, found at ``prefix``
    in the file) as one ``FIELD: MESSAGE`` line."""
    return [_pydantic_line(e, root, tuple(prefix)) for e in error.errors()]


_PATH_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def check_field_path(text: str, root) -> str | None:
    """Why ``text`` is not a field path of a file of the table model ``root`` (None if it is).
    Below a matrix or a free-form value the path is not checked further."""
    model, parts = root, text.split(".")
    for k, part in enumerate(parts):
        m = _PATH_PART.match(part)
        if not m:
            return f"{json.dumps(part)} is not a key with optional [i] indices"
        if model is None:
            continue
        f = _field(model, m.group(1))
        if f is None:
            where = f"[{'.'.join(parts[:k])}]" if k else "the top level"
            return f"{where} has no key {m.group(1)}"
        model = _table_of(f.annotation)
    return None
