"""bipcons: bipartite fault-tolerant consensus over signed digraphs, as co-simulation software.

The method is Liu et al., Sensors 2025, 25, 1556, with the signs restored in ``SPEC.md``.
"""

__version__ = "0.1.0"
