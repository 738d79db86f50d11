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
   concurrent writer fail at once; a temporary sibling ``.DIR.tmp-<pid>-<random>`` is created,
   marked as bipcons' (:data:`MARKER` inside) and a probe file written and synced into it (a
   read-only or full file system fails here, before any work); the free space must hold the
   estimated size of the results (:meth:`OutputDir.reserve`). An entry that is a symbolic link is
   never bipcons' (it is refused, never written through).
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

3. :meth:`OutputDir.close` removes what is left of the temporaries and releases the lock; a
   command that wrote nothing leaves nothing (the folder, the parents and the lock file it
   created are removed). Temporaries left by a killed process are removed by the next one (it
   holds the lock) only if they carry the marker: a sibling bipcons did not create is never
   deleted, whatever its name.

The same rule for one file (:class:`OutputFile`: ``report --out``, ``design --write``): an
existing file bipcons did not write is refused with one line naming it, a symbolic link or a
special file is never written through, the files given as ``protect`` (the source scenario)
are never overwritten, and the file is replaced atomically (written aside, synced, renamed).

Every I/O failure raises :class:`~bipcons.errors.OutputError` naming the path.
:func:`safe_name` turns a scenario's name into a file name that stays inside ``DIR``.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import fnmatch
import os
import re
import secrets
import shutil
import stat
import zipfile
from dataclasses import dataclass, field
from glob import escape as glob_escape
from pathlib import Path
from typing import Callable

from . import interrupt
from .errors import OutputError
from .tomlfile import kind_of, load_json, read_bytes_file

__all__ = ["OutputDir", "OutputFile", "Layout", "RUN", "STABILITY", "SWEEP", "EXPORT", "FMUS",
           "RESULT_NAMES", "KEPT_NAMES", "estimate_bytes", "write_atomic", "safe_name",
           "folder_lock", "part_file", "MARKER"]

PLOTS_BYTES = 4 << 20    # six PNG figures, generously
PROBE_BYTES = 64 << 10
SIGNATURE_BYTES = 64 << 20    # an identifying JSON file larger than this is not ours
ZIP_MEMBER_BYTES = 16 << 20   # the identifying member of an archive is read only up to this
MARKER = ".bipcons-temporary"  # inside every temporary folder bipcons creates

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
# our hidden temporaries inside a folder: .NAME.part-<pid>-<8 hex>, .NAME.tmp-<pid>-<8 hex>
_TEMP = re.compile(r"^\..+\.(part|tmp)-\d+-[0-9a-f]{8}$")


def _unique() -> str:
    """The tail of a temporary's name: the pid and 8 random hex digits."""
    return f"{os.getpid()}-{secrets.token_hex(4)}"


def _mark(folder: Path) -> None:
    """Mark ``folder`` as a temporary bipcons created (removed before it is swapped in)."""
    (folder / MARKER).write_bytes(b"")


def _marked(folder: Path) -> bool:
    try:
        return (not folder.is_symlink() and folder.is_dir()
                and stat.S_ISREG(os.lstat(folder / MARKER).st_mode))
    except OSError:
        return False


def _unmark(folder: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(folder / MARKER)


def estimate_bytes(n_samples: int, n_columns: int, *, fmt: str, plots: bool) -> int:
    """A generous estimate of the size of a result folder."""
    per_value = 8 if fmt == "parquet" else 25     # CSV: up to ~25 characters a number
    return int(n_samples) * int(n_columns) * per_value + (PLOTS_BYTES if plots else 0) + (1 << 20)


def _why(e: OSError) -> str:
    return e.strerror or str(e)


# =========================================================================== what is ours
class _Why(Exception):
    pass


def _json_object(path: Path, keys: tuple) -> str:
    """'' if ``path`` is a JSON object holding ``keys``, else why not (read through the guarded
    reader: a FIFO, a device, a huge or deeply nested file is not ours)."""
    try:
        raw = read_bytes_file(path, what="file bipcons writes", error=_Why, limit=SIGNATURE_BYTES)
        data = load_json(raw.decode("utf-8"), path, error=_Why)
    except _Why as e:
        return str(e).removeprefix(f"{path}: ")
    except UnicodeDecodeError:
        return "not UTF-8 text"
    if not isinstance(data, dict):
        return f"a JSON {type(data).__name__}, not an object"
    missing = [k for k in keys if k not in data]
    return f"no {', '.join(missing)}" if missing else ""


def _zip_with(path: Path, member: str, signature: bytes) -> str:
    """'' if ``path`` is a zip archive bipcons wrote: its ``member`` holds ``signature`` in its
    first 64 KiB. Only a regular file is opened; the member is read only if it claims at most
    :data:`ZIP_MEMBER_BYTES` (no archive is decompressed beyond that)."""
    try:
        st = os.lstat(path)
        if not stat.S_ISREG(st.st_mode):
            return f"{kind_of(st.st_mode)}, not an archive"
        with zipfile.ZipFile(path) as z:
            try:
                info = z.getinfo(member)
            except KeyError:
                return f"a zip without {member}"
            if info.file_size > ZIP_MEMBER_BYTES or info.compress_size > ZIP_MEMBER_BYTES:
                return f"its {member} is larger than {ZIP_MEMBER_BYTES >> 20} MiB"
            with z.open(info) as fh:
                head = fh.read(64 << 10)
    except OSError as e:
        return _why(e)
    except Exception:  # noqa: BLE001 - zipfile raises many types on a foreign archive
        return "not a zip archive"
    return "" if signature in head else f"its {member} was not written by bipcons"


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
        """The entries of ``folder`` this command did not write (with why, where known); a
        symbolic link is never one bipcons wrote (bipcons never writes through one)."""
        entries = [n for n in sorted(os.listdir(folder)) if not _TEMP.match(n)]
        bad = [n for n in entries if not self.owns(n)]
        bad += [f"{n}: a symbolic link" for n in entries
                if n not in bad and n not in self.kept and os.path.islink(folder / n)]
        for n in entries:
            if any(b == n or b.startswith(f"{n}: ") for b in bad):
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
# a folder holding names bipcons writes must hold the file that identifies it too (needs=):
# a user's own timeseries.csv or report.html is not taken for bipcons'
RUN = Layout("run", RESULT_NAMES, kept=KEPT_NAMES,
             signatures=(("meta.json", lambda p: _json_object(p, ("engine", "versions"))),),
             needs="meta.json")
STABILITY = Layout("stability", frozenset({"stability.json", "stability_chart.png",
                                           "report.html", "mss_chart.png"}),
                   patterns=("worst_case_*.toml",),
                   signatures=(("stability.json",
                                lambda p: _json_object(p, ("h", "c", "rho"))),),
                   needs="stability.json")
SWEEP = Layout("sweep", frozenset({"sweep.json", "sweep.csv", "engine.json", "points",
                                   "figures", "stability", "report.html"}), kept=("fmus",),
               signatures=(("sweep.json", lambda p: _json_object(p, ("points", "settings"))),),
               needs="sweep.json", in_place=True)
# an archive bipcons wrote: its .ssd says generationTool="bipcons", its FMU's model is named
# bipcons_* (an export, or the FMU cache when --fmu-dir is the same folder: its sidecars and
# build locks are then there too)
EXPORT = Layout("export", patterns=("*.ssp", "*.fmu", "*.fmu.sha256", ".*.lock"),
                signatures=(("*.ssp", lambda p: _zip_with(p, "SystemStructure.ssd",
                                                          b'generationTool="bipcons"')),
                            ("*.fmu", lambda p: _zip_with(p, "modelDescription.xml",
                                                          b'"bipcons_'))),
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
def _part(target: Path) -> Path:
    """A hidden part file beside ``target``, named uniquely (never a file of someone else)."""
    return target.with_name(f".{target.name}.part-{_unique()}")


def write_atomic(path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a hidden sibling and ``os.replace``: a reader sees the
    old file or the whole new one, never a part (the sibling is named uniquely and created
    exclusively, so it is never someone else's file); the sibling is removed when the write
    fails."""
    path = Path(path)
    part = _part(path)
    try:
        raw = data.encode("utf-8") if isinstance(data, str) else data
        fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        with os.fdopen(fd, "wb") as fh:
            fh.write(raw)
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
    part = _part(target)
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
    ``target`` moved across first; :data:`MARKER` removed from ``tmp``); the previous one is
    removed."""
    _unmark(tmp)
    if target.is_dir():
        for name in kept:
            if (target / name).exists() and not (tmp / name).exists():
                os.rename(target / name, tmp / name)
    if not target.exists():
        os.rename(tmp, target)
    elif _exchange(tmp, target):
        shutil.rmtree(tmp, ignore_errors=True)       # tmp now holds the previous folder
    else:
        old = target.parent / f".{target.name}.old-{_unique()}"
        os.rename(target, old)
        with contextlib.suppress(OSError):
            _mark(old)                    # a leftover (killed here) is ours to remove later
        os.rename(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    _fsync(target.parent)


def folder_lock(folder) -> Path:
    """The lock file of an output folder: ``.NAME.lock`` beside it."""
    real = Path(os.path.realpath(folder))
    return real.parent / f".{real.name}.lock"


def _flock(path: Path, shown, *, shared: bool = False, create_ok: bool = True) -> int | None:
    """An fcntl lock on ``path`` (exclusive, or shared for readers), taken at once or refused
    with one line; ``None`` when a reader cannot create the lock file (a read-only folder).
    The lock must be on the file still at ``path`` (a writer that wrote nothing removes the
    lock file it created, while it holds it)."""
    if os.path.islink(path):
        raise OutputError(f"{shown}: the lock file {path} is a symbolic link; bipcons never "
                          "writes through one: remove it")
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
    try:
        same = os.fstat(fd).st_ino == os.stat(path).st_ino
    except OSError:
        same = False
    if not same:        # removed by the writer that held it: another one may hold its successor
        os.close(fd)
        raise OutputError(f"{shown}: another bipcons process is writing there (it holds "
                          f"{path}); wait for it or choose another folder")
    return fd


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; return the ones created (deepest last)."""
    missing = []
    p = folder
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    folder.mkdir(parents=True, exist_ok=True)
    return missing[::-1]


def _remove_created(created: list[Path]) -> None:
    """Remove the folders :func:`_make_parents` created, deepest first, if still empty."""
    for p in reversed(created):
        try:
            p.rmdir()
        except OSError:
            return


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
        self._created: list[Path] = []     # parents created by open()
        self._lock_made: Path | None = None   # the lock file, when open() created it
        self.wrote = False                 # anything written into the folder

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "OutputDir":
        real, shown = self.real, self.shown
        if not real.name:
            raise OutputError(f"{shown}: cannot be the root of the file system")
        parent = real.parent
        try:
            self._created = _make_parents(parent)
        except OSError as e:
            raise OutputError(f"{shown}: cannot create the folder {e.filename or parent}: "
                              f"{_why(e)}") from None
        if real.exists() and not real.is_dir():
            raise OutputError(f"{shown}: exists and is not a folder")
        cwd = Path(os.path.realpath(os.getcwd()))
        if not self.layout.in_place and (cwd == real or real in cwd.parents):
            raise OutputError(f"{shown}: is the current folder or contains it; bipcons "
                              "replaces its output folder as a whole: give a subfolder")
        try:
            self._check_entries()
        except OutputError:
            _remove_created(self._created)
            raise
        self._existed = real.exists()
        lock = parent / f".{real.name}.lock"
        made = not os.path.lexists(lock)
        try:
            self._lock_fd = _flock(lock, shown)
        except OutputError:
            _remove_created(self._created)
            raise
        self._lock_made = lock if made else None
        self._clean_stale(parent)
        self.tmp = parent / f".{real.name}.tmp-{_unique()}"
        probe = self.tmp / ".probe"
        try:
            self.tmp.mkdir()
            _mark(self.tmp)
            with open(probe, "wb") as fh:
                fh.write(b"\0" * PROBE_BYTES)
                fh.flush()
                os.fsync(fh.fileno())
            probe.unlink()
            if self.layout.in_place:     # written file by file: the sibling was only a probe
                _unmark(self.tmp)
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
        """Temporaries left by a killed process (we hold the lock: nobody else is writing):
        only folders that carry :data:`MARKER` (a sibling of the same name that bipcons did not
        create is left alone) and, inside a folder written in place, part files."""
        for prefix in (f".{self.real.name}.tmp-", f".{self.real.name}.old-"):
            for p in parent.glob(glob_escape(prefix) + "*"):
                if _marked(p):
                    shutil.rmtree(p, ignore_errors=True)
        if self.layout.in_place and self.real.is_dir():
            for dirpath, dirs, files in os.walk(self.real):
                for name in [n for n in dirs if _TEMP.match(n)]:
                    dirs.remove(name)
                    if _marked(Path(dirpath, name)):
                        shutil.rmtree(os.path.join(dirpath, name), ignore_errors=True)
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
        left = self.wrote or (not self._existed and self.real.exists())
        if self._lock_fd is not None:
            if self._lock_made is not None and not left:   # removed while we hold it
                with contextlib.suppress(OSError):
                    os.unlink(self._lock_made)
            os.close(self._lock_fd)   # releases the flock
            self._lock_fd = None
        if not left:
            _remove_created(self._created)
        self._created, self._lock_made = [], None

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
        self.wrote = True
        with interrupt.shielded():
            try:
                out = write(self.tmp)
                _unmark(self.tmp)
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
        self.wrote = True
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
        part = _part(target)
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
        tmp = target.with_name(f".{target.name}.tmp-{_unique()}")
        try:
            tmp.mkdir()
            _mark(tmp)
            with (during or interrupt.shielded)():
                out = write(tmp)
            with interrupt.shielded():
                _unmark(tmp)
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
    """One output file (``bipcons report --out FILE``, ``bipcons design --write FILE``): checked
    before any work, locked, written aside and renamed into place.

    * an empty name, a folder, a symbolic link (never written through) or a special file (a
      FIFO, a device) is refused; so is any of the files ``protect`` (the source scenario);
    * an existing file must be one bipcons wrote (``check(path) == ''``, read through the
      guarded reader);
    * its folder is created (and removed again when the command writes nothing) and
      test-written; the folder the command reads is locked against a concurrent writer
      (shared: readers may overlap; ``source``);
    * :meth:`write` replaces the file atomically (a part file synced, then renamed): a reader,
      or a full disk, sees the old file or the whole new one."""

    def __init__(self, path, *, check: Callable[[Path], str] = _is_report,
                 source=None, option: str = "--out", protect=()):
        self.path = Path(path)
        self.given = str(path)
        self.real = Path(os.path.realpath(path)) if self.given else Path()
        self.check, self.source = check, source
        self.protect = [Path(p) for p in protect]
        self.shown = f"{option} {path if self.given else repr('')}" if option else str(path)
        self._fds: list[int] = []
        self._created: list[Path] = []
        self._written = False

    def _refuse(self, why: str):
        self.close()
        return OutputError(f"{self.shown}: {why}")

    def open(self) -> "OutputFile":
        real, shown = self.real, self.shown
        if not self.given:
            raise OutputError(f"{shown}: is not a file name")
        if self.source is not None:
            fd = _flock(folder_lock(self.source), self.source, shared=True)
            if fd is not None:
                self._fds.append(fd)
        try:
            st = os.lstat(self.path)
        except OSError:
            st = None
        if st is not None:
            if stat.S_ISLNK(st.st_mode):
                raise self._refuse(f"is a symbolic link (to {os.readlink(self.path)}); bipcons "
                                   "never writes through one: give the file's own name")
            if stat.S_ISDIR(st.st_mode):
                raise self._refuse("is a folder; give a file name")
            if not stat.S_ISREG(st.st_mode):
                raise self._refuse(f"is {kind_of(st.st_mode)}; bipcons writes only regular files")
            for p in self.protect:
                try:
                    same = os.path.samefile(p, self.path)
                except OSError:
                    same = False
                if same:
                    raise self._refuse(f"is the scenario file {p} this command reads; "
                                           "bipcons never overwrites its input: give another "
                                           "file name")
            why = self.check(real)
            if why:
                raise self._refuse(f"exists and bipcons did not write it ({why}); choose "
                                   "another file name")
        try:
            self._created = _make_parents(real.parent)
        except OSError as e:
            self.close()
            raise OutputError(f"{shown}: cannot create the folder {e.filename or real.parent}: "
                              f"{_why(e)}") from None
        probe = _part(real)
        try:
            fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            with os.fdopen(fd, "wb") as fh:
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
        self._written = True
        with interrupt.shielded():
            try:
                write_atomic(self.real, data)
                _fsync(self.real)
                _fsync(self.real.parent)
            except OSError as e:
                for part in self.real.parent.glob(glob_escape(f".{self.real.name}.part-{os.getpid()}") + "*"):
                    with contextlib.suppress(OSError):
                        part.unlink()
                raise OutputError(f"cannot write {self.path}: {_why(e)}; the previous file "
                                  "(if any) was left as it was") from None
        return self.path

    def close(self) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds = []
        if not self._written:
            _remove_created(self._created)
        self._created = []

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
        return False
