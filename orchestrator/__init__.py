"""The co-simulation master: bipcons' FMUs stepped by fmpy (SPEC section 8).

Shaped like libcosim: an :class:`~.execution.Execution` owns time (integer step counter) and
the slaves; an algorithm (:class:`~.algorithm.Jacobi`, :class:`~.algorithm.GaussSeidel`)
steps them; observers (:mod:`.observers`) record and watch for divergence; manipulators
(:mod:`.manipulators`) drive the fault inputs. :func:`run` and :func:`build_fmus` are the
entry points (see :mod:`.run` for the exact contract).
"""

from .algorithm import GaussSeidel, Jacobi
from .execution import Connection, Execution
from .run import build_fmus, run

__all__ = ["run", "build_fmus", "Execution", "Connection", "Jacobi", "GaussSeidel"]
