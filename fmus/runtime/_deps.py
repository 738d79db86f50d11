"""The equations: the bundled copies inside an FMU, bipcons' own in the source tree.

Inside an FMU the package holds ``dynamics.py`` and ``profiles.py`` (copied at build time), so
the relative import always succeeds there and an installed ``bipcons`` is never used. In the
source tree (the slave classes tested directly, without an FMU) the folder has no copies and
the installed/checked-out ``bipcons`` provides them.
"""

try:  # pragma: no cover - which branch runs depends on where this package lives
    from . import dynamics, profiles  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover
    from bipcons import dynamics, profiles  # noqa: F401

__all__ = ["dynamics", "profiles"]
