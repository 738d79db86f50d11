"""The version of bipcons and of the numerical stack it runs on (written into every result's
meta.json, the design's JSON and the CLI's ``--version``), so that a result can be reproduced:
install the same versions (``requirements.lock`` holds the tested set; see the README)."""

from __future__ import annotations

import platform

__version__ = "0.2.0"

# the packages whose versions can change a number bipcons computes or a file it writes
STACK = ("numpy", "scipy", "cvxpy", "clarabel", "fmpy", "pythonfmu", "pythonfmu3", "numba")


def versions() -> dict[str, str]:
    """``{"bipcons": ..., "python": ..., "numpy": ..., ...}``: this interpreter and the installed
    distributions of :data:`STACK` (read from their metadata: nothing is imported); a package
    that is not installed is ``"missing"``."""
    import importlib.metadata as md

    out = {"bipcons": __version__, "python": platform.python_version()}
    for name in STACK:
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "missing"
    return out


def version_text() -> str:
    """What ``bipcons --version`` prints: bipcons' version, then one line per package."""
    v = versions()
    lines = [f"bipcons {v.pop('bipcons')}"] + [f"  {k} {val}" for k, val in v.items()]
    return "\n".join(lines)
