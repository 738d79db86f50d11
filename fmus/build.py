"""Build the bipcons FMUs (pythonfmu 0.7, FMI 2.0 co-simulation), cached by content.

One FMU per *kind and shape*: the dimensions ``n, m, p, q, r``, the number of neighbour slots
``k`` and the leader-observer form are fixed when an FMU is built; everything else (matrices,
gains, ``a_ij``, ``d_i``, ``g_i``, initial states, the regressor ``phi0``) is a parameter with a
start value, set by the master at instantiation. Steps of a build:

1. Generate a slave module ``<model identifier>.py`` that subclasses the runtime class with its
   ``CONFIG``. The model identifier (= module = class name) is unique per kind, shape and
   sources, e.g. ``bipcons_follower_n2m1p2q1r2_k1_central_1a2b3c4d``, so two FMUs in one
   process never collide.
2. Bundle :mod:`bipcons.fmus.runtime` with copies of ``bipcons/dynamics.py`` and ``bipcons/profiles.py``
   as the package ``bipcons_fmu_<hash>`` (see :mod:`bipcons.fmus.runtime`): the FMU runs anywhere
   with Python and numpy, without bipcons installed.
3. ``pythonfmu.builder.FmuBuilder.build_FMU`` with ``needsExecutionTool=false``.
4. Patch ``modelDescription.xml``: ``ModelStructure/Outputs`` get ``dependencies=""`` (every
   output is computed at the end of a step from the state and the inputs held over that step,
   so none depends directly on an input set afterwards), and ``InitialUnknowns`` lists every
   output (pythonfmu leaves it out; no ``dependencies`` attribute there = may depend on every
   known, which is right: at initialisation ``u`` depends on the neighbour inputs).
5. The loader (:mod:`bipcons.fmus.loader`): compiled with the machine's C compiler into
   ``binaries/linux64/<model identifier>.so``, pythonfmu's library moved beside it as
   ``<model identifier>.pythonfmu.so`` (stripped), the Windows binary dropped (it needs a Python
   the host provides, and is not guarded); every member compressed. The FMU then runs in any
   host, with or without Python in it. Without a C compiler the FMU stays as pythonfmu makes it
   (one line on stderr says what non-Python hosts then need).
6. ``fmpy.validation.validate_fmu`` must report zero problems, else :class:`BuildError`.

The cache key is the model identifier itself (kind, shape, source hash), so a cached file is
reused exactly when it would be rebuilt identically. Files are written atomically, each with a
sidecar ``<name>.fmu.sha256`` holding the SHA-256 of its bytes; a cached file is reused only if
it matches its sidecar (a file without one, from an older cache, must pass the zip's own CRC
check and gets one). A damaged file (truncated, empty, changed) is rebuilt with a one-line
notice on stderr. Builders of one FMU take turns (``fcntl.flock`` on ``.<name>.lock`` in the
cache), so concurrent runs sharing a cache build each file once and never see half of one.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path
from xml.etree import ElementTree as ET

from .. import interrupt
from ..errors import BuildError
from ..outdir import write_atomic
from . import loader
from .modeldesc import attribute, base_name, child, scalar_variables

__all__ = ["FMUSpec", "BuildError", "build_fmu", "verify", "sidecar", "source_hash",
           "default_cache_dir",
           "RUNTIME_DIR", "BUNDLED_MODULES", "bundled_sources"]

HERE = Path(__file__).resolve().parent
RUNTIME_DIR = HERE / "runtime"
# The modules of bipcons that every FMU carries (copied next to the runtime, imported there by
# ``runtime/_deps.py``): the equations, declared once. tests/test_fmus.py checks that this list,
# the names ``_deps`` imports and the files inside a built FMU agree.
BUNDLED_MODULES = ("bipcons.dynamics", "bipcons.errors", "bipcons.profiles", "bipcons.timing")
BUILD_FORMAT = "2"          # bump when the build step itself changes what it writes
KINDS = ("leader", "plant", "follower", "source", "consensus", "null")
FMI_VERSIONS = (2, 3)




def bundled_sources() -> list[tuple[str, Path]]:
    """(name inside the bundled package, file) for every bundled source."""
    files = [(p.name, p) for p in sorted(RUNTIME_DIR.glob("*.py"))]
    files += [(name.rsplit(".", 1)[1] + ".py", _module_file(name)) for name in BUNDLED_MODULES]
    return files


def _module_file(name: str) -> Path:
    """The source file of an importable module, found through the import system."""
    import importlib.util
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise BuildError(f"cannot find the source of {name}, which every FMU bundles")
    return Path(spec.origin)


def source_hash() -> str:
    """8 hex digits over the bundled sources, the pythonfmu version and the build format."""
    import importlib.metadata

    import pythonfmu
    try:
        fmu3 = importlib.metadata.version("pythonfmu3")
    except importlib.metadata.PackageNotFoundError:
        fmu3 = "none"
    h = hashlib.sha256(f"bipcons-fmu {BUILD_FORMAT} pythonfmu {pythonfmu.__version__} pythonfmu3 {fmu3}\n".encode())
    h.update(_MODULE.encode() + b"\0" + Path(__file__).read_bytes() + b"\0")
    for name in ("fmudoc.py", "build3.py"):
        h.update((HERE / name).read_bytes() + b"\0")
    h.update(loader.fingerprint())   # the loader's sources and the Python it records
    for name, path in bundled_sources():
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:8]


def default_cache_dir() -> Path:
    """``$BIPCONS_FMU_CACHE`` or ``~/.cache/bipcons/fmus``."""
    env = os.environ.get("BIPCONS_FMU_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "bipcons" / "fmus"


@dataclass(frozen=True)
class FMUSpec:
    """What an FMU is built for. ``dims``: follower n, m, p, q, r; plant n, m, p, q; leader
    n, m, r; source n; consensus N, n; null (benchmark floor) n_in, n_out, n_ft (outputs with
    direct feedthrough)."""

    kind: str
    dims: tuple = ()
    k: int = 0                     # neighbour slots (follower)
    distributed: bool = False      # leader-observer form (follower)
    # start values written into the FMU: ((parameter element name, value), ...) sorted; and a
    # DefaultExperiment (start, stop, step) or (). Both are part of the model identifier.
    start: tuple = ()
    experiment: tuple = ()
    fmi: int = 2                   # FMI version: 2 (pythonfmu) or 3 (pythonfmu3, :mod:`.build3`)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown FMU kind {self.kind!r}; expected one of {', '.join(KINDS)}")
        if self.fmi not in FMI_VERSIONS:
            raise ValueError(f"unknown FMI version {self.fmi!r}; expected 2 or 3")

    def with_start(self, parameters: dict, experiment=()) -> "FMUSpec":
        """The same FMU with ``parameters`` ({element name: value}) as start values."""
        start = tuple(sorted((k, v if isinstance(v, str) else float(v))
                             for k, v in parameters.items()))
        return replace(self, start=start, experiment=tuple(float(x) for x in experiment))

    def as_fmi(self, fmi: int) -> "FMUSpec":
        """The same FMU for FMI version ``fmi`` (2 or 3)."""
        return self if fmi == self.fmi else replace(self, fmi=int(fmi))

    def start_hash(self) -> str:
        """8 hex digits over the start values and the experiment ('' when there are none)."""
        if not self.start and not self.experiment:
            return ""
        return hashlib.sha256(repr((self.start, self.experiment)).encode()).hexdigest()[:8]

    @property
    def config(self) -> dict:
        if self.kind == "leader":
            return dict(zip(("n", "m", "r"), self.dims))
        if self.kind == "plant":
            return dict(zip(("n", "m", "p", "q"), self.dims))
        if self.kind == "null":
            return dict(zip(("n_in", "n_out", "n_ft"), self.dims))
        if self.kind == "source":
            return dict(zip(("n",), self.dims))
        if self.kind == "consensus":
            return dict(zip(("N", "n"), self.dims))
        return dict(zip(("n", "m", "p", "q", "r"), self.dims), k=self.k,
                    distributed=self.distributed)

    def model_identifier(self, src_hash: str | None = None) -> str:
        src_hash = src_hash or source_hash()
        c = self.config
        if self.kind == "null":
            shape = f"i{c['n_in']}o{c['n_out']}f{c.get('n_ft', 0)}"
        elif self.kind == "consensus":
            shape = f"N{c['N']}n{c['n']}"
        else:
            shape = "".join(f"{key}{c[key]}" for key in ("n", "m", "p", "q", "r") if key in c)
        if self.kind == "follower":
            shape += f"_k{self.k}_{'distributed' if self.distributed else 'central'}"
        start = self.start_hash()
        return (f"bipcons_{self.kind}_{shape}_{src_hash}" + ("_fmi3" if self.fmi == 3 else "")
                + (f"_s{start}" if start else ""))


# kind -> (runtime module, slave class)
_CLASS = {"leader": ("slaves", "Leader"), "plant": ("slaves", "Plant"),
          "follower": ("slaves", "Follower"), "source": ("slaves", "Source"),
          "consensus": ("monitors", "Consensus"), "null": ("slaves", "Null")}

_MODULE = '''"""bipcons {kind} FMU ({config}); generated by bipcons.fmus.build, sources {src_hash}."""

from {package}.{module} import {base} as _Base

# pythonfmu 0.7's C++ loader re-executes this file on every fmi2Instantiate with the module's
# namespace as globals, then releases a reference to that dict it never owned (borrowed from
# PyModule_GetDict). Each execution of the next line adds one plain reference, keeping the count
# balanced: without it the second instance of a module that defines no function of its own
# crashes. (A reference kept in a container would not do: the garbage collector subtracts
# references from containers it tracks and would then find the namespace unreachable.)
import ctypes as _ctypes  # noqa: E402
_ctypes.pythonapi.Py_IncRef(_ctypes.py_object(globals()))


class {ident}(_Base):
    CONFIG = {config!r}
    START = {start!r}
'''


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sidecar(target: Path) -> Path:
    """The file holding the SHA-256 of a cached FMU."""
    return target.with_name(target.name + ".sha256")


def verify(target: Path) -> str:
    """``""`` if the cached FMU ``target`` can be used, else why not (``"missing"``, ...).

    Only a regular file whose bytes hash to its sidecar (written by the build that made it) is
    used. An FMU without a valid sidecar is rebuilt: a zip check is no proof of where a file
    came from (a valid FMU of another model copied under the name passes it) and would
    decompress an untrusted archive; nothing in the file is opened before its hash matches.
    """
    try:
        st = os.lstat(target)
    except FileNotFoundError:
        return "missing"
    except OSError as e:
        return e.strerror or str(e)
    if not stat.S_ISREG(st.st_mode):
        return "it is not a regular file"
    side = sidecar(target)
    try:
        sst = os.lstat(side)
    except FileNotFoundError:
        return f"it has no {side.name} (the SHA-256 its build wrote)"
    except OSError as e:
        return e.strerror or str(e)
    if not stat.S_ISREG(sst.st_mode) or sst.st_size > 4096:
        return f"{side.name} is not a sidecar bipcons writes"
    try:
        words = side.read_text(errors="replace").split()
        want = words[0] if words else ""
        return "" if want == _sha256(target) else "its SHA-256 does not match " + side.name
    except OSError as e:
        return e.strerror or str(e)


@contextlib.contextmanager
def _build_lock(cache: Path, ident: str):
    fd = os.open(cache / f".{ident}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def build_fmu(spec: FMUSpec, cache_dir=None, *, force: bool = False) -> Path:
    """Build (or reuse from ``cache_dir``, if :func:`verify` passes) the FMU of ``spec``;
    return its path."""
    src_hash = source_hash()
    ident = spec.model_identifier(src_hash)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = cache / f"{ident}.fmu"
    if not force and not verify(target):
        return target
    cache.mkdir(parents=True, exist_ok=True)
    with _build_lock(cache, ident):
        why = verify(target)
        if not why and not force:      # another process built it while we waited
            return target
        if why != "missing":
            print(f"bipcons: the cached FMU {target} is damaged ({why}); rebuilding it",
                  file=sys.stderr)
        _build(spec, target, ident, src_hash)
    return target


def _remove_stale_builds() -> None:
    """Build folders (``bipcons_build_<pid>_*`` in TMPDIR) of our processes that no longer run:
    left by a SIGKILL (a signal the CLI can catch removes its folder itself)."""
    for d in Path(tempfile.gettempdir()).glob("bipcons_build_*_*"):
        pid = d.name.split("_")[2]
        try:
            if not pid.isdigit() or d.stat().st_uid != os.getuid():
                continue
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except OSError:
            continue


def _build(spec: FMUSpec, target: Path, ident: str, src_hash: str) -> None:
    if spec.fmi == 3:
        from . import build3
        return build3.build(spec, target, ident, src_hash)
    package = f"bipcons_fmu_{src_hash}"
    _remove_stale_builds()
    with interrupt.temporary_directory(prefix=f"bipcons_build_{os.getpid()}_") as tmp_name:
        tmp = Path(tmp_name)
        src = tmp / "src"
        pkg = src / package
        pkg.mkdir(parents=True)
        for name, path in bundled_sources():
            shutil.copy2(path, pkg / name)
        script = src / f"{ident}.py"
        script.write_text(_MODULE.format(kind=spec.kind, config=spec.config, src_hash=src_hash,
                                         package=package, module=_CLASS[spec.kind][0],
                                         base=_CLASS[spec.kind][1], ident=ident,
                                         start=dict(spec.start)))
        raw = tmp / f"{ident}.fmu"
        _pythonfmu_build(script, raw, pkg, ident, package)
        final = tmp / "final.fmu"
        _patch(raw, final, _slave_class(spec).feedthrough(spec.config), spec, ident=ident)
        problems = _validate(final)
        if problems:
            raise BuildError(f"{ident}.fmu fails fmpy.validate_fmu: " + "; ".join(problems))
        digest = _sha256(final)
        write_atomic(target, final.read_bytes())
        write_atomic(sidecar(target), f"{digest}  {target.name}\n".encode())


def _pythonfmu_build(script: Path, dest: Path, pkg: Path, ident: str, package: str, *,
                     builder=None, project_files=(), **options) -> None:
    """Run pythonfmu's builder (or pythonfmu3's, ``builder``) in-process, then undo what it
    leaves in sys.path/sys.modules."""
    if builder is None:
        from pythonfmu.builder import FmuBuilder
        builder = FmuBuilder
        options = {"needsExecutionTool": False}
    path_before = list(sys.path)
    ours = [name for name in sys.modules if name == package or name.startswith(package + ".")]
    # FMUs running in this process may have imported the package from their own folders:
    # aside while building (the builder must import it from the build's folder), back after
    running = {name: sys.modules.pop(name) for name in ours}
    mods_before = set(sys.modules)
    try:
        builder.build_FMU(script, dest=dest, project_files=[pkg, *project_files], **options)
    except Exception as e:  # noqa: BLE001 - any builder failure is a build error
        raise BuildError(f"{builder.__module__.split('.')[0]} could not build {ident}: {type(e).__name__}: {e}") from e
    finally:
        sys.path[:] = path_before
        for name in set(sys.modules) - mods_before:
            if name == ident or name == package or name.startswith(package + "."):
                del sys.modules[name]
        sys.modules.update(running)


def _slave_class(spec: FMUSpec):
    import importlib
    module, name = _CLASS[spec.kind]
    return getattr(importlib.import_module(f"{__package__}.runtime.{module}"), name)


_NOTICE: list[str] = []


def _loader_notice(why: str) -> None:
    """Once per process: what FMUs built without their loader need."""
    if not _NOTICE:
        _NOTICE.append(why)
        print(f"bipcons: {why}: the FMUs are built without their loader; "
              f"{loader.NON_PYTHON_HOSTS}", file=sys.stderr)


def _patch(src: Path, dst: Path, feedthrough: dict, spec: FMUSpec | None = None, *,
           ident: str | None = None) -> None:
    """Rewrite modelDescription.xml (ModelStructure, units, DefaultExperiment), add
    ``documentation/index.html`` and, with ``ident``, the loader in front of pythonfmu's
    library (step 5 of the module docstring); copy every other member, compressed."""
    from . import fmudoc
    why = loader.unavailable() if ident else "no model identifier"
    if ident and why:
        _loader_notice(why)
    with zipfile.ZipFile(src) as zin:
        members = {info.filename: zin.read(info.filename) for info in zin.infolist()}
    md = _patch_model_description(members["modelDescription.xml"], feedthrough)
    if spec is not None:
        md = fmudoc.annotate(md, spec, loader=not why)
    members["modelDescription.xml"] = md
    members = {k: v for k, v in members.items() if not k.startswith("documentation/")}
    if spec is not None:
        members["documentation/index.html"] = fmudoc.index_html(md, spec, loader=not why).encode()
    if ident and not why:   # (no ident: why says so)
        members = _with_loader(members, ident, md)
    with zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for name, data in members.items():
            zout.writestr(name, data)


def _with_loader(members: dict, ident: str, md: bytes, platform: str = loader.PLATFORM) -> dict:
    """pythonfmu's Linux library renamed (stripped), the loader compiled in its place, the other
    platforms' binaries dropped (``platform``: FMI 2.0's ``linux64``, FMI 3.0's ``x86_64-linux``;
    the model description says which loader)."""
    lib = f"binaries/{platform}/{ident}.so"
    if lib not in members:
        raise BuildError(f"pythonfmu's build of {ident} has no {lib}")
    with interrupt.temporary_directory(prefix="bipcons_bin_") as tmp:
        real = Path(tmp, f"{ident}.pythonfmu.so")
        real.write_bytes(members[lib])
        strip = shutil.which("strip")
        if strip:   # symbols only a debugger reads: a quarter of the file
            subprocess.run([strip, "--strip-unneeded", str(real)], capture_output=True, check=False)
        front = Path(tmp, f"{ident}.so")
        loader.compile_loader(ident, md, front)
        out = {k: v for k, v in members.items() if not k.startswith("binaries/")}
        out[lib] = front.read_bytes()
        out[f"binaries/{platform}/{real.name}"] = real.read_bytes()
    return out


def _matches(base: str, prefix: str) -> bool:
    return base == prefix or (base.startswith(prefix) and base[len(prefix):].isdigit())


def _patch_model_description(data: bytes, feedthrough: dict) -> bytes:
    """``Outputs``: ``dependencies`` = the inputs an output depends on directly (``""``: none);
    ``InitialUnknowns``: every output (no ``dependencies`` = may depend on every known)."""
    root = ET.fromstring(data)
    child(root, "CoSimulation").set("needsExecutionTool", "false")
    variables = scalar_variables(root)
    outputs = [i + 1 for i, v in enumerate(variables) if v.get("causality") == "output"]
    inputs = [(i + 1, base_name(attribute(v, "name"))) for i, v in enumerate(variables)
              if v.get("causality") == "input"]
    structure = child(root, "ModelStructure")
    for old in list(structure):
        structure.remove(old)
    if outputs:
        out = ET.SubElement(structure, "Outputs")
        for i in outputs:
            prefixes = feedthrough.get(base_name(attribute(variables[i - 1], "name")), ())
            deps = [j for j, b in inputs if any(_matches(b, p) for p in prefixes)]
            ET.SubElement(out, "Unknown", index=str(i), dependencies=" ".join(map(str, deps)))
        init = ET.SubElement(structure, "InitialUnknowns")
        for i in outputs:
            ET.SubElement(init, "Unknown", index=str(i))
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def _validate(path: Path) -> list[str]:
    import fmpy.model_description  # noqa: F401 - importing fmpy.validation first is circular
    from fmpy.validation import validate_fmu
    return list(validate_fmu(str(path)))
