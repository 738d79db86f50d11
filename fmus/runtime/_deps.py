"""The equations: the bundled copies inside an FMU, bipcons' own in the source tree.

Inside an FMU the package holds ``dynamics.py``, ``errors.py``, ``profiles.py`` and
``timing.py`` (copied at build time), so the relative import always succeeds there and an
installed ``bipcons`` is never used. In the source tree (the slave classes tested directly,
without an FMU) the folder has no copies and the installed/checked-out ``bipcons`` provides
them.
"""

try:  # pragma: no cover - which branch runs depends on where this package lives
    from . import dynamics, errors, profiles, timing  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover
    from bipcons import dynamics, errors, profiles, timing  # noqa: F401

# the bundled modules: keep in step with bipcons.fmus.build.BUNDLED_MODULES (a test checks it)
__all__ = ["dynamics", "errors", "profiles", "timing"]
