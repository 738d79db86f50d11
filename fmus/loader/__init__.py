"""The loader every bipcons FMU carries: ``loader.c``, compiled per FMU with the machine's C
compiler into ``binaries/linux64/<model identifier>.so`` (what hosts load), in front of
pythonfmu's own library (shipped beside it as ``<model identifier>.pythonfmu.so``).

What it does (the comment at the top of ``loader.c`` has the details): it brings up the Python
recorded here at build time (:func:`pyinfo.info`: libpython, its home, the folder that holds
numpy) when the host process has none, shares the host's interpreter when it has one, and guards
the FMI 2.0 contract (call order, freed and unknown handles, value references). The environment
variable :data:`ENV_PYTHON` names another Python when an FMU moves to another machine.

:func:`compile_loader` writes the per-FMU header (identifier, GUID, the recorded Python, the type
and causality of every value reference, from the model description) and compiles. Without a C
compiler (or on a platform other than Linux x86-64) :func:`unavailable` says why, and the FMUs
are built as pythonfmu makes them.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree as ET

from ... import interrupt
from ...errors import BuildError
from ..modeldesc import attribute, child, scalar_variables

__all__ = ["ENV_PYTHON", "PLATFORM", "compile_loader", "compiler", "fingerprint", "python_place",
           "unavailable"]

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "loader.c"          # FMI 2.0
SOURCE3 = HERE / "loader3.c"        # FMI 3.0
COMMON = HERE / "pystart.c"         # included by both: bringing up Python
REGISTRY = HERE / "registry.c"      # included by both: the live instances
PYINFO = HERE / "pyinfo.py"
ENV_PYTHON = "BIPCONS_FMU_PYTHON"
PLATFORM = "linux64"
NON_PYTHON_HOSTS = ("a host without Python must then preload libpython3.x and set PYTHONHOME and "
                    "PYTHONPATH itself (docs/toolchains.md)")

_TYPES = {"Real": 1, "Integer": 2, "Boolean": 3, "String": 4, "Enumeration": 2}
_SETTABLE = 8


def compiler() -> str | None:
    """The C compiler to use: ``$CC``, else ``cc``, else ``gcc`` (None: none found)."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name:
            path = shutil.which(name)
            if path:
                return path
    return None


def python_place() -> dict:
    """The values recorded in the loader: :func:`pyinfo.info` of this interpreter."""
    from . import pyinfo
    return pyinfo.info()


def unavailable() -> str:
    """Why the loader cannot be built here (``""``: it can)."""
    if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
        return f"the loader is for Linux x86-64 (this is {sys.platform} {platform.machine()})"
    if compiler() is None:
        return "no C compiler (cc or gcc; $CC to name one)"
    if not python_place()["library"]:
        return f"this Python ({sys.executable}) has no shared libpython"
    return ""


def fingerprint() -> bytes:
    """What the FMUs' cache key must cover: the loader's sources and the Python it records."""
    h = hashlib.sha256()
    why = unavailable()
    h.update(f"loader: {why or 'built'}\n".encode())
    if not why:
        for path in (SOURCE, SOURCE3, COMMON, REGISTRY, PYINFO, Path(__file__)):
            h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
        h.update(repr(sorted(python_place().items())).encode())
    return h.digest()


def _c_string(text: str) -> str:
    out = []
    for b in os.fsencode(text):
        c = chr(b)
        if c in '"\\':
            out.append("\\" + c)
        elif 32 <= b < 127 and c != "?":      # '?' would risk trigraphs
            out.append(c)
        else:
            out.append(f"\\{b:03o}")
    return '"' + "".join(out) + '"'


def _variables(md: bytes) -> tuple[str, list[tuple[int, str, int]]]:
    """(GUID, [(value reference, name, kind)]) of a model description."""
    root = ET.fromstring(md)
    out = []
    for v in scalar_variables(root):
        typ = next(iter(v)).tag
        kind = _TYPES.get(typ, 0)
        if v.get("causality") in ("parameter", "input"):
            kind |= _SETTABLE
        out.append((int(attribute(v, "valueReference")), attribute(v, "name"), kind))
    return attribute(root, "guid"), out


_TYPES3 = {"Float64": 1, "String": 4}


def _variables3(md: bytes) -> tuple[str, list[tuple[int, str, int, int]]]:
    """(instantiation token, [(value reference, name, kind, elements)]) of an FMI 3.0 model
    description: the independent variable is a Float64 that cannot be set."""
    root = ET.fromstring(md)
    out = []
    for v in child(root, "ModelVariables"):
        kind = _TYPES3.get(v.tag, 0)
        if v.get("causality") in ("parameter", "input"):
            kind |= _SETTABLE
        size = 1
        for d in v.findall("Dimension"):
            size *= int(attribute(d, "start"))
        out.append((int(attribute(v, "valueReference")), attribute(v, "name"), kind, size))
    return attribute(root, "instantiationToken"), out


def _header3(ident: str, md: bytes, place: dict) -> str:
    from ..runtime.fmi3 import START_TIME_VR
    token, variables = _variables3(md)
    n = max((vr for vr, _, _, _ in variables), default=-1) + 1
    kinds, names, sizes = [0] * n, ['"(none)"'] * n, [0] * n
    for vr, name, kind, size in variables:
        kinds[vr], names[vr], sizes[vr] = kind, _c_string(name), size
    lines = [f"/* generated by bipcons.fmus.loader for {ident} (FMI 3.0): do not edit */",
             f"#define BIPCONS_IDENT {_c_string(ident)}",
             f"#define BIPCONS_GUID {_c_string(token)}",
             f"#define BIPCONS_START_TIME_VR {START_TIME_VR}u"]
    for key in ("library", "home", "program", "stdlib", "path"):
        lines.append(f"#define BIPCONS_PY_{key.upper()} {_c_string(place[key])}")
    lines.append(f"#define BIPCONS_PY_QUERY {_c_string(PYINFO.read_text())}")
    lines.append(f"#define BIPCONS_NVARS {max(n, 1)}u")
    lines.append("static const unsigned char bipcons_var_kind[] = {" + ", ".join(map(str, kinds or [0])) + "};")
    lines.append("static const size_t bipcons_var_size[] = {" + ", ".join(map(str, sizes or [0])) + "};")
    lines.append("static const char *const bipcons_var_name[] = {" + ", ".join(names or ['"(none)"']) + "};")
    return "\n".join(lines) + "\n"


def fmi_version(md: bytes) -> int:
    """The FMI major version of a model description (2 or 3)."""
    return int(attribute(ET.fromstring(md), "fmiVersion").split(".")[0])


def _header(ident: str, md: bytes, place: dict) -> str:
    guid, variables = _variables(md)
    n = max((vr for vr, _, _ in variables), default=-1) + 1
    kinds, names = [0] * n, ['"(none)"'] * n
    for vr, name, kind in variables:
        kinds[vr], names[vr] = kind, _c_string(name)
    lines = [f"/* generated by bipcons.fmus.loader for {ident}: do not edit */",
             f"#define BIPCONS_IDENT {_c_string(ident)}",
             f"#define BIPCONS_GUID {_c_string(guid)}"]
    for key in ("library", "home", "program", "stdlib", "path"):
        lines.append(f"#define BIPCONS_PY_{key.upper()} {_c_string(place[key])}")
    lines.append(f"#define BIPCONS_PY_QUERY {_c_string(PYINFO.read_text())}")
    lines.append(f"#define BIPCONS_NVARS {max(n, 1)}u")
    lines.append("static const unsigned char bipcons_var_kind[] = {"
                 + ", ".join(map(str, kinds or [0])) + "};")
    lines.append("static const char *const bipcons_var_name[] = {"
                 + ", ".join(names or ['"(none)"']) + "};")
    return "\n".join(lines) + "\n"


def run_tool(cmd: list, tmp: Path, *, what: str) -> tuple[int, str]:
    """Run a build tool (the C compiler) as bipcons' child: ``(exit status, stderr)``.

    Its temporary files (``cc*.s``, ``cc*.o``, ...) go to ``tmp`` (``TMPDIR``), a folder the
    caller owns and removes; it runs in a session of its own, so a Ctrl-C at the terminal
    reaches bipcons only. Inside :func:`bipcons.interrupt.immediate` a signal ends the tool's
    whole process group at once; in a polling command (``run``, a sweep) it is only recorded:
    the tool finishes (a second or so; its FMU is complete and cached) and the command stops at
    its next poll. A tool that fails because of a signal (killed, or failing with one recorded)
    is an interrupt (:class:`~bipcons.errors.Interrupted`, exit 128 + the signal), never a
    failed compile."""
    from ... import interrupt
    from ...errors import Interrupted
    env = dict(os.environ, TMPDIR=str(tmp), TMP=str(tmp), TEMP=str(tmp))
    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        _out, err = p.communicate()
    except BaseException:            # interrupt.Stop (immediate()), KeyboardInterrupt
        _end_group(p)
        raise
    if p.returncode != 0:            # failed: because of a signal, it is an interrupt
        sig = interrupt.requested()
        if sig is None and p.returncode < 0 and -p.returncode in interrupt.SIGNALS:
            sig = -p.returncode      # killed from outside its session
        if sig is not None:
            raise Interrupted(f"interrupted by {interrupt.signal_name(sig)} {what}", signal=sig)
    return p.returncode, err


def _end_group(p: subprocess.Popen) -> None:
    import signal
    for how, wait in ((signal.SIGTERM, 2.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(p.pid, how)
        except OSError:
            pass
        try:
            p.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def compile_loader(ident: str, md: bytes, dest: Path, *, place: dict | None = None) -> None:
    """Compile the loader of the FMU ``ident`` (model description ``md``) into ``dest``.

    ``place`` overrides the recorded Python (:func:`python_place`; tests use it to build an FMU
    whose recorded interpreter is missing)."""
    import fmpy
    cc = compiler()
    if cc is None:
        raise BuildError("cannot compile the FMU loader: " + unavailable())
    headers = Path(fmpy.__file__).parent / "c-code"
    three = fmi_version(md) == 3
    header = (_header3 if three else _header)(ident, md, place or python_place())
    with interrupt.temporary_directory(prefix="bipcons_loader_") as tmp:
        Path(tmp, "bipcons_loader_config.h").write_text(header)
        cmd = [cc, "-shared", "-fPIC", "-O2", "-std=gnu11", "-fvisibility=hidden", "-Wall", "-Wextra",
               "-I", tmp, "-I", str(headers), str(SOURCE3 if three else SOURCE), "-o", str(dest),
               "-ldl", "-lpthread"]
        code, err = run_tool(cmd, Path(tmp), what="while compiling the FMU loader")
    if code != 0 or not dest.is_file():
        tail = " | ".join(err.strip().splitlines()[-3:])
        raise BuildError(f"cannot compile the FMU loader for {ident} ({Path(cc).name} exit "
                         f"{code}): {tail}")
