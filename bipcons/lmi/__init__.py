"""Gain design of bipcons: assumption checks, Theorem 1 (observer) and Theorem 2 (P1, P2) LMIs.

Everything here follows ``SPEC.md`` sections 2 and 6 (the authority on signs), not the printed paper
(Liu et al., Sensors 2025, 25, 1556), whose extracted text lost every minus sign. The LMIs are posed
with cvxpy and solved with CLARABEL; every solution is re-checked in numpy and reported with its
margins, so a returned design is a *certificate*, not just a set of gains.

One module per part:

* :mod:`.assumptions` -- SPEC section 2 (:func:`check_assumptions`);
* :mod:`.observer` -- Theorem 1, the observer gain (:func:`design_observer`);
* :mod:`.controller` -- Theorem 2, ``P1`` and ``P2`` (:func:`design_controller`);
* :mod:`.check` -- the check mode for given matrices (:func:`check_matrices`);
* :mod:`._common` -- shared helpers (solving, margins, JSON).

Conventions
-----------
Shapes, in the project's letters (:class:`bipcons.signals.Dims`): n states, m inputs, p outputs,
q faults; ``A`` is n x n, ``B`` n x m, ``C`` p x n, ``E`` n x q, so ``Lbar`` and ``S`` are n x p,
``W1`` m x m, ``Ebar`` m x q. A strict inequality ``X < 0`` is imposed as ``X <= -eps I``
(``eps`` ~ 1e-3) and re-checked as ``lambda_max(X) <= -eps/2``. ``Q = P^-1`` throughout Theorem 2.
Malformed arguments raise the typed errors of :mod:`bipcons.checks` (``ValueError`` subclasses
that name the argument).

Public API
----------
:func:`check_assumptions`, :func:`design_observer`, :func:`design_controller`,
:func:`check_matrices`, and the frozen result classes :class:`ObserverDesign`,
:class:`LMIReport`, :class:`ControllerDesign`, :class:`CheckResult` (each with ``to_dict()``).
"""

from __future__ import annotations

from .assumptions import check_assumptions
from .check import CheckResult, check_matrices
from .controller import ControllerDesign, LMIReport, design_controller
from .observer import ObserverDesign, design_observer, observer_error_matrix

__all__ = [
    "check_assumptions",
    "design_observer",
    "design_controller",
    "check_matrices",
    "observer_error_matrix",
    "ObserverDesign",
    "LMIReport",
    "ControllerDesign",
    "CheckResult",
]
