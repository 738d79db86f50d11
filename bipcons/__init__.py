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

from .version import __version__

# The front door, listed once: name -> the module that defines it (imported on first use).
_EXPORTS = {
    "load": "scenario", "loads": "scenario", "from_data": "scenario", "Scenario": "scenario",
    "design": "api", "simulate": "api", "cosimulate": "api", "Design": "api",
    "SimResult": "results", "Dims": "signals", "SERIES": "signals",
    "analyse_stability": "mss:analyse", "analyse_worst_case": "worstcase:analyse",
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

