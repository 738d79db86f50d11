"""Where this Python's pieces are: what an FMU's loader needs to start this interpreter.

Imported by the FMU build (:func:`info`), it gives the values recorded in each FMU's loader.
Run as a script, it prints the same values as ``key=value`` lines: the loader runs it, with
``-I -c``, under the interpreter that ``BIPCONS_FMU_PYTHON`` names. Only the standard library and
numpy are imported.
"""

import os
import sys
import sysconfig


def libpython() -> str:
    """The shared libpython of this interpreter, or ``""`` when it has none (a static build)."""
    libdir = sysconfig.get_config_var("LIBDIR") or ""
    names = [sysconfig.get_config_var(k) for k in ("INSTSONAME", "LDLIBRARY")]
    names = [n for n in names if n and ".so" in n]
    multiarch = sysconfig.get_config_var("MULTIARCH") or ""
    dirs = [libdir, os.path.join(libdir, multiarch), os.path.join(sys.base_prefix, "lib")]
    for name in names:
        for d in dirs:
            path = os.path.join(d, name)
            if d and os.path.isfile(path):
                return os.path.realpath(path)
    return ""


def info() -> dict:
    """``library``, ``home``, ``program``, ``stdlib`` and ``path`` (the folder holding numpy)."""
    import numpy
    return {
        "library": libpython(),
        "home": sys.base_prefix,
        "program": sys.executable,
        "stdlib": sysconfig.get_paths()["stdlib"],
        "path": os.path.dirname(os.path.dirname(os.path.abspath(numpy.__file__))),
    }


if __name__ == "__main__":
    for key, value in info().items():
        print(f"{key}={value}")
