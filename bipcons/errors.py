"""Typed errors of bipcons: one hierarchy, declared fields.

Every error bipcons raises on purpose derives from :class:`BipconsError`; the CLI turns any of
them into one clear line on stderr and a non-zero exit. Each also subclasses the builtin it
refines, so ``except ValueError`` keeps working for library users. Fields are declared keyword
arguments (never attached after the fact), and every error pickles with them (Dask).

This module needs the standard library only: it is bundled into the FMUs (with ``dynamics`` and
``profiles``), whose runtime raises :class:`StructureError` and :class:`ProfileSpecError`.
"""

from __future__ import annotations

__all__ = [
    "BipconsError",
    "GraphError",
    "AssumptionError",
    "DesignError",
    "InfeasibleError",
    "ScenarioError",
    "ProfileSpecError",
    "BuildError",
    "StructureError",
    "SimulationError",
    "DivergenceError",
    "Interrupted",
    "SlaveFailure",
    "InputError",
    "DimensionError",
    "OutputError",
    "RenamedKeyWarning",
]


class BipconsError(Exception):
    """Base class of every error bipcons raises on purpose."""

    _fields: tuple[str, ...] = ()  # the declared fields, kept through pickling

    def __reduce__(self):  # keep the keyword-only fields through pickling
        return (_rebuild, (type(self), str(self), {k: getattr(self, k) for k in self._fields}))


def _rebuild(cls, message, fields):
    err = cls.__new__(cls)
    Exception.__init__(err, message)
    for k, v in fields.items():
        setattr(err, k, v)
    return err


class GraphError(BipconsError, ValueError):
    """A signed digraph that the method cannot use (unbalanced, unreachable, malformed)."""


class AssumptionError(BipconsError, ValueError):
    """An assumption of SPEC section 2 fails (rank of E, matching condition, stabilisability...)."""


class DesignError(BipconsError, RuntimeError):
    """The LMI design could not produce a certified result."""


class InfeasibleError(DesignError):
    """An LMI is infeasible (or the solver failed) for the given scalars.

    Attributes
    ----------
    inequality : str
        Which inequality, e.g. ``"Theorem 1 (observer)"`` or ``"(40) corrected"``.
    scalars : dict
        The fixed scalars the problem was posed with.
    status : str
        The solver status.
    """

    _fields: tuple[str, ...] = ("inequality", "scalars", "status")

    def __init__(self, message: str, *, inequality: str, scalars: dict, status: str):
        super().__init__(message)
        self.inequality = inequality
        self.scalars = dict(scalars)
        self.status = status


class ScenarioError(BipconsError, ValueError):
    """A scenario (file or object) is invalid; the message names the file and the field path.

    ``problems`` lists every problem found as ``(field path, message)`` (the message shows them
    all, joined by ``'; '``)."""

    _fields: tuple[str, ...] = ("problems",)

    def __init__(self, message: str, *, problems: list | tuple = ()):
        super().__init__(message)
        self.problems = list(problems)


class ProfileSpecError(BipconsError, ValueError):
    """A profile spec is malformed; ``path`` is the dotted location inside the spec."""

    _fields: tuple[str, ...] = ("path", "detail")

    def __init__(self, path: str, detail: str):
        super().__init__(f"{path}: {detail}" if path else detail)
        self.path = path
        self.detail = detail


class BuildError(BipconsError, RuntimeError):
    """An FMU could not be built, or the built FMU fails validation."""


class StructureError(BipconsError, RuntimeError):
    """A dynamics function does not have the structure a compiled FMU step map assumes."""


class OutputError(BipconsError, OSError):
    """An output folder cannot be used or written; the message names the path."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


class SimulationError(BipconsError, RuntimeError):
    """A simulation (reference or co-simulation) stopped, or was refused before it started.

    Fields: ``time`` (s) the run reached, ``instance`` (FMU instance) and ``variable`` where it
    failed, and ``result``: the partial :class:`~bipcons.results.SimResult` up to the failure
    (``None`` when nothing ran: bad settings)."""

    _fields: tuple[str, ...] = ("time", "instance", "variable", "result")

    def __init__(self, message: str, *, time: float | None = None, instance: str | None = None,
                 variable: str | None = None, result=None):
        super().__init__(message)
        self.time = time
        self.instance = instance
        self.variable = variable
        self.result = result

    def with_result(self, result) -> "SimulationError":
        """The same error carrying ``result`` (the partial samples)."""
        self.result = result
        return self


class DivergenceError(SimulationError):
    """A state left the stated bound or became non-finite."""


class Interrupted(SimulationError):
    """A run stopped cleanly on a signal (SIGINT, SIGTERM, SIGHUP) at a communication point or
    between chunks; ``signal`` is its number, ``time`` the simulated time reached, ``result``
    the samples up to there (``status="interrupted"``), or ``None`` when nothing ran yet."""

    _fields: tuple[str, ...] = SimulationError._fields + ("signal",)

    def __init__(self, message: str, *, signal: int | None = None, **fields):
        super().__init__(message, **fields)
        self.signal = signal


class SlaveFailure(BipconsError, RuntimeError):
    """An FMU call returned an error status or raised, inside the master (which turns it into
    a :class:`SimulationError` naming the time); ``slave`` is the master's slave object."""

    _fields: tuple[str, ...] = ("instance", "call", "status")

    def __init__(self, slave, call: str, status: int = 3, *,
                 exception: BaseException | None = None):
        super().__init__(f"{slave.name} ({call})")
        self.slave, self.instance = slave, slave.name
        self.call, self.status, self.exception = call, status, exception


class InputError(BipconsError, ValueError):
    """A function argument that bipcons cannot use (not finite, not positive, not symmetric
    positive definite...); ``argument`` names it (``"W1"``, ``"gains.design.W1"``)."""

    _fields: tuple[str, ...] = ("argument",)

    def __init__(self, message: str, *, argument: str | None = None):
        super().__init__(message)
        self.argument = argument


class DimensionError(InputError):
    """An array argument of the wrong number of dimensions or shape (python-control's
    ``ControlDimension``); ``argument`` names it."""


class RenamedKeyWarning(FutureWarning):
    """A scenario file uses a key's old name (``communication.step``, now
    ``communication.h``): it is read as the new one; the message names both
    (:data:`bipcons.renames.FILE_KEYS`)."""
