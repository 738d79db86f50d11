"""Typed errors of bipcons.

Every error a user can cause derives from :class:`BipconsError`; the CLI turns any of them into
one clear line on stderr and exit status 2. Each also subclasses the builtin it refines, so
``except ValueError`` keeps working for library users.
"""

from __future__ import annotations

__all__ = [
    "BipconsError",
    "GraphError",
    "AssumptionError",
    "DesignError",
    "InfeasibleError",
    "ScenarioError",
    "SimulationError",
    "DivergenceError",
    "Interrupted",
    "OutputError",
]


class BipconsError(Exception):
    """Base class of every error bipcons raises on purpose."""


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

    def __init__(self, message: str, *, inequality: str, scalars: dict, status: str):
        super().__init__(message)
        self.inequality = inequality
        self.scalars = dict(scalars)
        self.status = status

    def __reduce__(self):  # keep the keyword-only fields through pickling (Dask)
        return (_rebuild_infeasible, (str(self), self.inequality, self.scalars, self.status))


def _rebuild_infeasible(message, inequality, scalars, status):
    return InfeasibleError(message, inequality=inequality, scalars=scalars, status=status)


class ScenarioError(BipconsError, ValueError):
    """A scenario file is malformed; the message names the file and the field path."""


class OutputError(BipconsError, OSError):
    """An output folder cannot be used or written; the message names the path."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


class SimulationError(BipconsError, RuntimeError):
    """A simulation (reference or co-simulation) stopped; the message says when and why."""


class DivergenceError(SimulationError):
    """A state left the stated bound or became non-finite."""


class Interrupted(SimulationError):
    """A run stopped cleanly on a signal (SIGINT, SIGTERM, SIGHUP) at a communication point or
    between chunks; ``signal`` is its number, ``time`` the simulated time reached, ``result``
    the samples up to there (``status="interrupted"``), or ``None`` when nothing ran yet."""

    def __init__(self, message: str, *, signal: int, time: float | None = None, result=None):
        super().__init__(message)
        self.signal = int(signal)
        self.time = time
        self.result = result

    def __reduce__(self):
        return (_rebuild_interrupted, (str(self), self.signal, self.time, self.result))


def _rebuild_interrupted(message, signal, time, result):
    return Interrupted(message, signal=signal, time=time, result=result)
