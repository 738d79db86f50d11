"""bipcons: bipartite fault-tolerant consensus over signed digraphs, as co-simulation software.

The method is Liu et al., Sensors 2025, 25, 1556, with the signs restored in ``SPEC.md``.

The front door (everything is imported on first use, so ``import bipcons`` stays fast)::

    import bipcons
    paper = bipcons.load("scenarios/paper.toml")
    result = bipcons.cosimulate(paper, t_end=20)      # or bipcons.simulate (the RK4 reference)
    df = result.to_pandas()

See :mod:`bipcons.api` for the calls and :mod:`bipcons.signals` for what a result holds.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.2.0"

# name -> module that defines it
_EXPORTS = {
    "load": "scenario", "loads": "scenario", "from_data": "scenario", "Scenario": "scenario",
    "design": "api", "simulate": "api", "cosimulate": "api", "Design": "api",
    "SimResult": "results", "Dims": "signals", "SERIES": "signals",
    "analyse_stability": "stability:analyse",
    "BipconsError": "errors", "ScenarioError": "errors", "GraphError": "errors",
    "AssumptionError": "errors", "DesignError": "errors", "InfeasibleError": "errors",
    "SimulationError": "errors", "DivergenceError": "errors", "BuildError": "errors",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'bipcons' has no attribute {name!r}")
    module, _, attr = module.partition(":")
    value = getattr(importlib.import_module(f".{module}", __name__), attr or name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:  # for type checkers and IDEs
    from .api import Design as Design
    from .api import cosimulate as cosimulate
    from .api import design as design
    from .api import simulate as simulate
    from .errors import AssumptionError as AssumptionError
    from .errors import BipconsError as BipconsError
    from .errors import BuildError as BuildError
    from .errors import DesignError as DesignError
    from .errors import DivergenceError as DivergenceError
    from .errors import GraphError as GraphError
    from .errors import InfeasibleError as InfeasibleError
    from .errors import ScenarioError as ScenarioError
    from .errors import SimulationError as SimulationError
    from .results import SimResult as SimResult
    from .scenario import Scenario as Scenario
    from .scenario import from_data as from_data
    from .scenario import load as load
    from .scenario import loads as loads
    from .signals import SERIES as SERIES
    from .signals import Dims as Dims
    from .stability import analyse as analyse_stability  # noqa: F401 - in __all__ via _EXPORTS
