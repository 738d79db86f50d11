"""Output folders that never lose a result: checked first, locked, written aside, swapped in.

Every command that writes goes through this module, with a :class:`Layout` saying what it
writes: ``run``/``reference`` (:data:`RUN`), ``stability`` (:data:`STABILITY`), ``sweep``
(:data:`SWEEP`), ``export`` (:data:`EXPORT`), ``build-fmus`` (:data:`FMUS`); ``report`` writes
one file (:class:`OutputFile`).

1. :meth:`OutputDir.open`, before any work: the parent of ``DIR`` is created; ``DIR``, if it
   exists, must be a folder holding only what that command writes there (the layout's names and
   patterns; a file that identifies a kind of folder, such as ``meta.json`` or ``sweep.json``,
   must be one bipcons wrote), so a typo such as ``--out .`` never replaces or mixes into a
   folder of other files; a lock (``.DIR.lock`` beside it, ``fcntl.flock``) makes a second
   concurrent writer fail at once; a temporary sibling ``.DIR.tmp-<pid>`` is created and a probe
   file written and synced into it (a read-only or full file system fails here, before any
   work); the free space must hold the estimated size of the results (:meth:`OutputDir.reserve`).
2. Writing, inside :func:`bipcons.interrupt.shielded` (a signal never interrupts it):

   * a layout replaced as a whole (run, reference, stability): :meth:`OutputDir.commit` writes
     the results into the sibling, syncs them, moves the kept entries of the previous folder
     across (the FMU cache ``fmus/``), and swaps the sibling into place with one atomic
     ``renameat2(RENAME_EXCHANGE)`` (two renames where the file system lacks it): a reader sees
     the old folder or the new one, never a mix; a failed write leaves the old folder untouched;
   * a layout written in place (a sweep, which resumes; export and build-fmus, whose folder
     holds several archives or FMUs): :meth:`OutputDir.write_file` writes one file through a
     hidden part file and ``os.replace``, :meth:`OutputDir.replace_dir` one subfolder
     (``figures/``, a point's folder) through a hidden sibling swapped in as a whole.

3. :meth:`OutputDir.close` removes what is left of the temporaries and releases the lock.
   Temporaries left by a killed process are removed by the next one (it holds the lock).

Every I/O failure raises :class:`~bipcons.errors.OutputError` naming the path.
:func:`safe_name` turns a scenario's name into a file name that stays inside ``DIR``.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import fnmatch
import json
import os
import re
import shutil
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from . import interrupt
from .errors import OutputError

__all__ = ["OutputDir", "OutputFile", "Layout", "RUN", "STABILITY", "SWEEP", "EXPORT", "FMUS",
           "RESULT_NAMES", "KEPT_NAMES", "estimate_bytes", "write_atomic", "safe_name",
           "folder_lock", "part_file"]

PLOTS_BYTES = 4 << 20    # six PNG figures, generously
PROBE_BYTES = 64 << 10
SIGNATURE_BYTES = 256 << 20   # an identifying JSON file larger than this is not ours

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_TEMP = re.compile(r"^\..+\.(part|tmp)-\d+$")   # our hidden temporaries inside a folder


def estimate_bytes(n_samples: int, n_columns: int, *, fmt: str, plots: bool) -> int:
    """A generous estimate of the size of a result folder."""
    per_value = 8 if fmt == "parquet" else 25     # CSV: up to ~25 characters a number
    return int(n_samples) * int(n_columns) * per_value + (PLOTS_BYTES if plots else 0) + (1 << 20)


def _why(e: OSError) -> str:
    return e.strerror or str(e)


# =========================================================================== what is ours
def _json_object(path: Path, keys: tuple) -> str:
    """'' if ``path`` is a JSON object holding ``keys``, else why not."""
    try:
        if path.stat().st_size > SIGNATURE_BYTES:
            return "too large"
        data = json.loads(path.read_bytes())
    except OSError as e:
        return _why(e)
    except ValueError:
        return "not JSON"
    if not isinstance(data, dict):
        return f"a JSON {type(data).__name__}, not an object"
    missing = [k for k in keys if k not in data]
    return f"no {', '.join(missing)}" if missing else ""


def _zip_with(path: Path, member: str) -> str:
    try:
        with zipfile.ZipFile(path) as z:
            return "" if member in z.namelist() else f"a zip without {member}"
    except (OSError, zipfile.BadZipFile):
        return "not a zip archive"


@dataclass(frozen=True)
class Layout:
    """What one command writes into its output folder.

    ``names``/``patterns``: the entries it writes (exact names, ``fnmatch`` patterns);
    ``kept``: entries carried across a replacement; ``signatures``: (name or pattern, check) —
    an existing entry of that name must pass ``check(path) == ''`` (it identifies the kind of
    folder, e.g. ``meta.json``); ``needs``: when the folder holds anything, this entry must be
    there too (a sweep folder has its ``sweep.json``); ``in_place``: written file by file
    (:meth:`OutputDir.write_file`, :meth:`OutputDir.replace_dir`) instead of replaced whole."""

    what: str
    names: frozenset = frozenset()
    patterns: tuple = ()
    kept: tuple = ()
    signatures: tuple = ()
    needs: str | None = None
    in_place: bool = False
    probes: tuple = field(default=(), compare=False)

    def owns(self, name: str) -> bool:
        return (name in self.names or name in self.kept
                or any(fnmatch.fnmatchcase(name, p) for p in self.patterns))

    def check(self, folder: Path) -> list[str]:
        """The entries of ``folder`` this command did not write (with why, where known)."""
        entries = [n for n in sorted(os.listdir(folder)) if not _TEMP.match(n)]
        bad = [n for n in entries if not self.owns(n)]
        for n in entries:
            if n in bad:
                continue
            for pat, check in self.signatures:
                if fnmatch.fnmatchcase(n, pat):
                    why = check(folder / n)
                    if why:
                        bad.append(f"{n}: {why}")
                    break
        if self.needs and entries and self.needs not in entries:
            ours = [n for n in entries if n not in bad and n not in self.kept]
            if ours:
                bad.append(f"{', '.join(ours[:3])} without {self.needs}")
        return bad


# what `run`/`reference` write, and `bipcons report DIR`'s page (stale once they are replaced)
RESULT_NAMES = frozenset({"timeseries.parquet", "timeseries.csv", "meta.json", "metrics.json",
                          "plots", "report.html"})
KEPT_NAMES = ("fmus",)   # carried over into the new folder (the default FMU cache of `run`)
RUN = Layout("run", RESULT_NAMES, kept=KEPT_NAMES,
             signatures=(("meta.json", lambda p: _json_object(p, ("engine", "versions"))),))
STABILITY = Layout("stability", frozenset({"stability.json", "stability_chart.png",
                                           "report.html"}),
                   signatures=(("stability.json",
                                lambda p: _json_object(p, ("h", "c", "rho"))),))
SWEEP = Layout("sweep", frozenset({"sweep.json", "sweep.csv", "engine.json", "points",
                                   "figures", "stability", "report.html"}), kept=("fmus",),
               signatures=(("sweep.json", lambda p: _json_object(p, ("points", "settings"))),),
               needs="sweep.json", in_place=True)
EXPORT = Layout("export", patterns=("*.ssp", "*.fmu"),
                signatures=(("*.ssp", lambda p: _zip_with(p, "SystemStructure.ssd")),
                            ("*.fmu", lambda p: _zip_with(p, "modelDescription.xml"))),
                in_place=True)
# an FMU folder is a build cache: a damaged FMU or sidecar is rebuilt with a notice
# (bipcons.fmus.build.verify), so only the names are checked
FMUS = Layout("build-fmus", patterns=("*.fmu", "*.fmu.sha256", ".*.lock"), in_place=True)


# =========================================================================== names
_NOT_XML = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f\ud800-\udfff\ufffe\uffff]")
_NOT_FILE = re.compile(r"[^\w.+=@,-]+")
MAX_NAME = 100


def safe_name(name: str, *, where: str = "name") -> str:
    """A file name made from ``name`` (a scenario's), which never leaves its folder.

    Characters that no file name or XML document may hold (control characters, NUL) are
    refused (:class:`OutputError` naming ``where``); every run of other characters outside
    letters, digits and ``. _ - + = @ ,`` becomes ``_`` (so ``/``, ``\\`` and ``..`` cannot
    climb out), leading dots are dropped, and at most :data:`MAX_NAME` characters are kept."""
    bad = _NOT_XML.search(name)
    if bad:
        raise OutputError(f"{where}: {name!r} holds the control character U+{ord(bad.group()):04X}"
                          "; it cannot name a file: use letters, digits and . _ -")
    out = _NOT_FILE.sub("_", name).lstrip(".")[:MAX_NAME]
    if not any(c.isalnum() for c in out):
        raise OutputError(f"{where}: {name!r} has no letter or digit to name a file with")
    return out


# =========================================================================== low level
def write_atomic(path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a hidden sibling and ``os.replace``: a reader sees the
    old file or the whole new one, never a part (one writer per process: the sibling is named
    by the pid); the sibling is removed when the write fails."""
    path = Path(path)
    part = path.with_name(f".{path.name}.part-{os.getpid()}")
    try:
        if isinstance(data, str):
            part.write_text(data, encoding="utf-8")
        else:
            part.write_bytes(data)
        os.replace(part, path)
    except BaseException:
        with contextlib.suppress(OSError):
            part.unlink()
        raise
    return path


@contextlib.contextmanager
def part_file(target):
    """The hidden part file beside ``target`` to write it through (``os.replace`` it onto
    ``target`` at the end); removed if the block fails or leaves it behind."""
    target = Path(target)
    part = target.with_name(f".{target.name}.part-{os.getpid()}")
    try:
        yield part
    finally:
        with contextlib.suppress(OSError):
            part.unlink()


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2``); False if the system cannot."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    if root.is_file():
        _fsync(root)
        return
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            _fsync(os.path.join(dirpath, name))
        _fsync(dirpath)


def _swap_in(tmp: Path, target: Path, kept=()) -> None:
    """Put the folder ``tmp`` at ``target`` as a whole (the ``kept`` entries of an existing
    ``target`` moved across first); the previous one is removed."""
    if target.is_dir():
        for name in kept:
            if (target / name).exists() and not (tmp / name).exists():
                os.rename(target / name, tmp / name)
    if not target.exists():
        os.rename(tmp, target)
    elif _exchange(tmp, target):
        shutil.rmtree(tmp, ignore_errors=True)       # tmp now holds the previous folder
    else:
        old = target.parent / f".{target.name}.old-{os.getpid()}"
        os.rename(target, old)
        os.rename(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    _fsync(target.parent)


def folder_lock(folder) -> Path:
    """The lock file of an output folder: ``.NAME.lock`` beside it."""
    real = Path(os.path.realpath(folder))
    return real.parent / f".{real.name}.lock"


def _flock(path: Path, shown, *, shared: bool = False, create_ok: bool = True) -> int | None:
    """An fcntl lock on ``path`` (exclusive, or shared for readers), taken at once or refused
    with one line; ``None`` when a reader cannot create the lock file (a read-only folder)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT if create_ok else os.O_RDONLY, 0o644)
    except OSError as e:
        if shared:
            return None
        raise OutputError(f"{shown}: cannot create the lock file {path}: {_why(e)}") from None
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise OutputError(f"{shown}: another bipcons process is writing there (it holds "
                          f"{path}); wait for it or choose another folder") from None
    return fd


# =========================================================================== the folder
class OutputDir:
    """An output folder of one command (see the module docstring). A context manager.

    ``layout`` says what the command writes (default :data:`RUN`); ``option`` names the
    folder in messages (``--out DIR``)."""

    def __init__(self, path, layout: Layout = RUN, *, option: str = "--out"):
        self.path = Path(path)                   # as given: for messages
        self.real = Path(os.path.realpath(path))  # where it is: for the work
        self.layout = layout
        self.shown = f"{option} {self.path}" if option else str(self.path)
        self.tmp: Path | None = None
        self._lock_fd: int | None = None
        self._existed = True

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "OutputDir":
        real, shown = self.real, self.shown
        if not real.name:
            raise OutputError(f"{shown}: cannot be the root of the file system")
        parent = real.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"{shown}: cannot create the folder {e.filename or parent}: "
                              f"{_why(e)}") from None
        if real.exists() and not real.is_dir():
            raise OutputError(f"{shown}: exists and is not a folder")
        cwd = Path(os.path.realpath(os.getcwd()))
        if not self.layout.in_place and (cwd == real or real in cwd.parents):
            raise OutputError(f"{shown}: is the current folder or contains it; bipcons "
                              "replaces its output folder as a whole: give a subfolder")
        self._check_entries()
        self._existed = real.exists()
        self._lock_fd = _flock(parent / f".{real.name}.lock", shown)
        self._clean_stale(parent)
        self.tmp = parent / f".{real.name}.tmp-{os.getpid()}"
        probe = self.tmp / ".probe"
        try:
            self.tmp.mkdir()
            with open(probe, "wb") as fh:
                fh.write(b"\0" * PROBE_BYTES)
                fh.flush()
                os.fsync(fh.fileno())
            probe.unlink()
            if self.layout.in_place:     # written file by file: the sibling was only a probe
                self.tmp.rmdir()
                self.tmp = None
        except OSError as e:
            self.close()
            raise OutputError(f"{shown}: cannot write in {parent}: {_why(e)}") from None
        return self

    def _check_entries(self) -> None:
        if not self.real.is_dir():
            return
        try:
            foreign = self.layout.check(self.real)
        except OSError as e:
            raise OutputError(f"{self.shown}: cannot list the folder: {_why(e)}") from None
        if foreign:
            more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
            how = ("bipcons replaces its output folder as a whole" if not self.layout.in_place
                   else f"bipcons {self.layout.what} writes only its own files there")
            raise OutputError(
                f"{self.shown}: holds files bipcons did not write "
                f"({', '.join(foreign[:3])}{more}); {how}: choose a new or empty folder")

    def reserve(self, n_bytes: int) -> None:
        """Refuse when the file system has less than ``n_bytes`` free (an estimate of the
        results: :func:`estimate_bytes`)."""
        parent = self.real.parent
        try:
            st = os.statvfs(parent)
        except OSError:
            return
        free = st.f_bavail * st.f_frsize
        if n_bytes > free:
            raise OutputError(f"{self.shown}: the results need about {n_bytes / 1e6:.3g} MB "
                              f"but only {free / 1e6:.3g} MB are free in {parent}")

    def _clean_stale(self, parent: Path) -> None:
        """Temporaries left by a killed process (we hold the lock: nobody else is writing)."""
        for prefix in (f".{self.real.name}.tmp-", f".{self.real.name}.old-"):
            for p in parent.glob(prefix + "*"):
                shutil.rmtree(p, ignore_errors=True)
        if self.layout.in_place and self.real.is_dir():
            for dirpath, dirs, files in os.walk(self.real):
                for name in [n for n in dirs if _TEMP.match(n)]:
                    shutil.rmtree(os.path.join(dirpath, name), ignore_errors=True)
                    dirs.remove(name)
                for name in files:
                    if _TEMP.match(name):
                        with contextlib.suppress(OSError):
                            os.unlink(os.path.join(dirpath, name))

    def close(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
        if not self._existed:        # created here and nothing written: leave no trace
            with contextlib.suppress(OSError):
                self.real.rmdir()
        if self._lock_fd is not None:
            os.close(self._lock_fd)   # releases the flock
            self._lock_fd = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
        return False

    # ------------------------------------------------------------------ a folder replaced whole
    def commit(self, write):
        """Call ``write(folder)`` on the temporary sibling, then swap it into place; returns
        what ``write`` returns. On failure the previous folder is left as it was."""
        if self.tmp is None:
            raise RuntimeError("OutputDir.commit before open (or on a folder written in place)")
        with interrupt.shielded():
            try:
                out = write(self.tmp)
                _fsync_tree(self.tmp)
            except OSError as e:
                where = e.filename or _newest(self.tmp)
                shutil.rmtree(self.tmp, ignore_errors=True)
                raise OutputError(f"cannot write the results to {self.path}"
                                  f"{f' ({where})' if where else ''}: {_why(e)}; "
                                  f"{self.path} was left as it was") from None
            try:
                _swap_in(self.tmp, self.real, self.layout.kept)
            except OSError as e:
                raise OutputError(f"cannot move the results into {self.path} "
                                  f"({e.filename or self.tmp}): {_why(e)}") from None
            self.tmp = None
        return out

    # ------------------------------------------------------------------ a folder written in place
    def ensure(self, rel: str = "") -> Path:
        """The folder (or its subfolder ``rel``), created if missing."""
        target = self.real / rel if rel else self.real
        try:
            target.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"cannot create {e.filename or target}: {_why(e)}") from None
        return target

    def write_file(self, rel: str, data) -> Path:
        """Write the file ``DIR/rel`` as a whole (a hidden part file, synced, then
        ``os.replace``): ``data`` is bytes, text, or a callable writing to the path it is
        given. Returns the path; on failure the previous file is left as it was."""
        target = self.real / rel
        self.ensure(str(Path(rel).parent) if Path(rel).parent != Path(".") else "")
        part = target.with_name(f".{target.name}.part-{os.getpid()}")
        with interrupt.shielded():
            try:
                if callable(data):
                    data(part)
                elif isinstance(data, str):
                    part.write_text(data, encoding="utf-8")
                else:
                    part.write_bytes(data)
                _fsync(part)
                os.replace(part, target)
                _fsync(target.parent)
            except OSError as e:
                with contextlib.suppress(OSError):
                    part.unlink()
                raise OutputError(f"cannot write {self.path / rel}: {_why(e)}; the previous "
                                  "file (if any) was left as it was") from None
        return target

    def replace_dir(self, rel: str, write, *, during=None):
        """Write the subfolder ``DIR/rel`` as a whole: ``write(folder)`` fills a hidden
        sibling, which is synced and swapped in. Returns what ``write`` returns.

        ``during``: the context ``write`` runs in: :func:`bipcons.interrupt.shielded` (the
        default: a signal is only recorded), :func:`bipcons.interrupt.immediate` (long drawing
        that a signal may cut short: the sibling is then removed) or
        :func:`contextlib.nullcontext` (work that polls, such as a co-simulation). The swap
        itself is always shielded."""
        target = self.real / rel
        self.ensure(str(Path(rel).parent) if Path(rel).parent != Path(".") else "")
        tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            tmp.mkdir()
            with (during or interrupt.shielded)():
                out = write(tmp)
            with interrupt.shielded():
                _fsync_tree(tmp)
                _swap_in(tmp, target)
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            raise OutputError(f"cannot write {self.path / rel} ({e.filename or tmp}): "
                              f"{_why(e)}; the previous one (if any) was left as it "
                              "was") from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return out


def _newest(folder: Path) -> str:
    files = [p for p in folder.rglob("*") if p.is_file()]
    return str(max(files, key=lambda p: p.stat().st_mtime)) if files else ""


# =========================================================================== one file
def _is_report(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError as e:
        return _why(e)
    return "" if head.startswith(b"<!DOCTYPE html>") and b"bipcons" in head else \
        "not a page bipcons wrote"


class OutputFile:
    """One output file (``bipcons report --out FILE``): its folder is checked (created,
    test-written) before any work, an existing file must be one bipcons wrote (``check``),
    the folder the command reads is locked against a concurrent writer (shared: readers may
    overlap; ``source``), and the file is written aside and renamed into place."""

    def __init__(self, path, *, check: Callable[[Path], str] = _is_report,
                 source=None, option: str = "--out"):
        self.path = Path(path)
        self.real = Path(os.path.realpath(path))
        self.check, self.source = check, source
        self.shown = f"{option} {self.path}" if option else str(self.path)
        self._fds: list[int] = []

    def open(self) -> "OutputFile":
        real, shown = self.real, self.shown
        if self.source is not None:
            fd = _flock(folder_lock(self.source), self.source, shared=True)
            if fd is not None:
                self._fds.append(fd)
        try:
            real.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            self.close()
            raise OutputError(f"{shown}: cannot create the folder {e.filename or real.parent}: "
                              f"{_why(e)}") from None
        if real.is_dir():
            self.close()
            raise OutputError(f"{shown}: is a folder; give a file name")
        if real.exists():
            why = self.check(real)
            if why:
                self.close()
                raise OutputError(f"{shown}: exists and bipcons did not write it ({why}); "
                                  "choose another file name")
        probe = real.with_name(f".{real.name}.part-{os.getpid()}")
        try:
            with open(probe, "wb") as fh:
                fh.write(b"\0" * PROBE_BYTES)
                fh.flush()
                os.fsync(fh.fileno())
            probe.unlink()
        except OSError as e:
            with contextlib.suppress(OSError):
                probe.unlink()
            self.close()
            raise OutputError(f"{shown}: cannot write in {real.parent}: {_why(e)}") from None
        return self

    def write(self, data: bytes | str) -> Path:
        part = self.real.with_name(f".{self.real.name}.part-{os.getpid()}")
        with interrupt.shielded():
            try:
                write_atomic(self.real, data)
                _fsync(self.real)
            except OSError as e:
                with contextlib.suppress(OSError):
                    part.unlink()
                raise OutputError(f"cannot write {self.path}: {_why(e)}; the previous file "
                                  "(if any) was left as it was") from None
        return self.path

    def close(self) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds = []

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
        return False
