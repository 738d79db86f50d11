"""Renamed names, in one place: the keywords of the Python API and the keys of scenario files
that changed name, each still accepted for now with a warning naming the new one.

One name per quantity: ``h`` is the communication step (API, CLI, scenario files, meta.json);
``dt`` only the fixed RK4 step of the reference. A renamed keyword raises a
:class:`DeprecationWarning` (a caller's code changes); a renamed key of a scenario file a
:class:`~bipcons.errors.RenamedKeyWarning` (a ``FutureWarning``, shown by default: the file's
author changes it). Giving both the old and the new name is an error.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any

from .errors import InputError, RenamedKeyWarning
from .fieldpath import FieldError

__all__ = ["FILE_KEYS", "keywords", "file_keys"]

# old dotted path of a scenario file -> the new one
FILE_KEYS = {
    "communication.step": "communication.h",
    "initial.th": "initial.theta_hat",
}


def keywords(**renamed: str):
    """Decorate a function (or a class: its ``__init__``) so that each old keyword of
    ``renamed`` (``old="new"``) is still accepted, with a :class:`DeprecationWarning` naming
    the new one; both at once raise :class:`~bipcons.errors.InputError`."""
    def wrap(target):
        is_class = isinstance(target, type)
        # a class of any kind, whose own __init__ is replaced (mypy types `type.__init__` only)
        cls: Any = target
        fn = cls.__init__ if is_class else target
        what = target.__qualname__

        @functools.wraps(fn)
        def call(*args, **kw):
            for old, new in renamed.items():
                if old in kw:
                    if new in kw:
                        raise InputError(f"{what}: give {new}= only ({old}= is its old name)",
                                         argument=old)
                    warnings.warn(f"{what}({old}=...) is deprecated: use {new}=",
                                  DeprecationWarning, stacklevel=2)
                    kw[new] = kw.pop(old)
            return fn(*args, **kw)
        if is_class:
            cls.__init__ = call
            return cls
        return call
    return wrap


def file_keys(data: dict, path: str) -> dict:
    """``data`` (a scenario file's tables) with every renamed key of :data:`FILE_KEYS` moved to
    its new name, each with a :class:`~bipcons.errors.RenamedKeyWarning`; a file that gives
    both names raises :class:`~bipcons.fieldpath.FieldError`. Returns a copy when it renames."""
    for old, new in FILE_KEYS.items():
        table, _, key = old.rpartition(".")
        new_key = new.rpartition(".")[2]
        sub = data.get(table) if isinstance(data, dict) else None
        if not isinstance(sub, dict) or key not in sub:
            continue
        if new_key in sub:
            raise FieldError(old, f"renamed {new}, which is given too: keep only {new}")
        warnings.warn(f"{path}: {old}: renamed {new}; read as {new} (write {new} = ...)",
                      RenamedKeyWarning, stacklevel=3)
        sub = {(new_key if k == key else k): v for k, v in sub.items()}
        data = {**data, table: sub}
    return data
