"""Output folders that never lose a result: checked first, written aside, swapped in whole.

``bipcons run/reference --out DIR`` go through :class:`OutputDir`:

1. :meth:`OutputDir.open`, before any work: the parent of ``DIR`` is created; ``DIR``, if it
   exists, must be a folder holding only what bipcons writes there (:data:`RESULT_NAMES`, and
   the FMU cache ``fmus/``), so a typo such as ``--out .`` never replaces a folder of other
   files; a lock (``.DIR.lock`` beside it, ``fcntl.flock``) makes a second concurrent writer
   fail at once; a temporary sibling ``.DIR.tmp-<pid>`` is created and a probe file written and
   synced into it (a read-only or full file system fails here, before the simulation); the free
   space must hold the estimated size of the results.
2. :meth:`OutputDir.commit` writes the results into the temporary sibling (signals are only
   recorded meanwhile: :func:`bipcons.interrupt.shielded`), syncs them, moves the FMU cache of
   the previous folder across, and swaps the sibling into place with one atomic
   ``renameat2(RENAME_EXCHANGE)`` (two renames where the file system lacks it): a reader sees the
   old folder or the new one, never a mix, and a failed write leaves the old folder untouched.
   Re-using ``DIR`` therefore replaces its results as a whole (no stale plots or tables).
3. :meth:`OutputDir.close` removes what is left of the sibling and releases the lock.

Every I/O failure raises :class:`~bipcons.errors.OutputError` naming the path.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import shutil
from pathlib import Path

from . import interrupt
from .errors import OutputError

__all__ = ["OutputDir", "RESULT_NAMES", "KEPT_NAMES", "estimate_bytes", "write_atomic"]

# what a run writes, and `bipcons report DIR`'s page about it (stale once the run is replaced)
RESULT_NAMES = frozenset({"timeseries.parquet", "timeseries.csv", "meta.json", "metrics.json",
                          "plots", "report.html"})
KEPT_NAMES = ("fmus",)   # carried over into the new folder (the default FMU cache of `run`)
PLOTS_BYTES = 4 << 20    # six PNG figures, generously
PROBE_BYTES = 64 << 10

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def estimate_bytes(n_samples: int, n_columns: int, *, fmt: str, plots: bool) -> int:
    """A generous estimate of the size of a result folder."""
    per_value = 8 if fmt == "parquet" else 25     # CSV: up to ~25 characters a number
    return int(n_samples) * int(n_columns) * per_value + (PLOTS_BYTES if plots else 0) + (1 << 20)


def _why(e: OSError) -> str:
    return e.strerror or str(e)


def write_atomic(path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a hidden sibling and ``os.replace``: a reader sees the
    old file or the whole new one, never a part (one writer per process: the sibling is named
    by the pid)."""
    path = Path(path)
    part = path.with_name(f".{path.name}.{os.getpid()}.part")
    if isinstance(data, str):
        part.write_text(data)
    else:
        part.write_bytes(data)
    os.replace(part, path)
    return path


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


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fd = os.open(dirpath, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class OutputDir:
    """A result folder, replaced as a whole (see the module docstring). A context manager."""

    def __init__(self, path):
        self.path = Path(path)                   # as given: for messages
        self.real = Path(os.path.realpath(path))  # where it is: for the work
        self.tmp: Path | None = None
        self._lock_fd: int | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "OutputDir":
        real, shown = self.real, self.path
        if not real.name:
            raise OutputError(f"--out {shown}: cannot be the root of the file system")
        parent = real.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"--out {shown}: cannot create the folder {e.filename or parent}: "
                              f"{_why(e)}") from None
        if real.exists() and not real.is_dir():
            raise OutputError(f"--out {shown}: exists and is not a folder")
        cwd = Path(os.path.realpath(os.getcwd()))
        if cwd == real or real in cwd.parents:
            raise OutputError(f"--out {shown}: is the current folder or contains it; bipcons "
                              "replaces its output folder as a whole: give a subfolder")
        if real.is_dir():
            try:
                foreign = sorted(n for n in os.listdir(real)
                                 if n not in RESULT_NAMES and n not in KEPT_NAMES)
            except OSError as e:
                raise OutputError(f"--out {shown}: cannot list the folder: {_why(e)}") from None
            if foreign:
                more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
                raise OutputError(
                    f"--out {shown}: holds files bipcons did not write ({', '.join(foreign[:3])}"
                    f"{more}); bipcons replaces its output folder as a whole: choose a new or "
                    "empty folder")
        self._lock(parent / f".{real.name}.lock")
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
        except OSError as e:
            self.close()
            raise OutputError(f"--out {shown}: cannot write in {parent}: {_why(e)}") from None
        return self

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
            raise OutputError(f"--out {self.path}: the results need about {n_bytes / 1e6:.3g} MB "
                              f"but only {free / 1e6:.3g} MB are free in {parent}")

    def _lock(self, path: Path) -> None:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise OutputError(f"--out {self.path}: cannot create the lock file {path}: "
                              f"{_why(e)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise OutputError(f"--out {self.path}: another bipcons process is writing there "
                              f"(it holds {path}); wait for it or choose another folder") from None
        self._lock_fd = fd

    def _clean_stale(self, parent: Path) -> None:
        """Siblings left by a killed run (we hold the lock, so nobody else is writing)."""
        for prefix in (f".{self.real.name}.tmp-", f".{self.real.name}.old-"):
            for p in parent.glob(prefix + "*"):
                shutil.rmtree(p, ignore_errors=True)

    def close(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)   # releases the flock
            self._lock_fd = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
        return False

    # ------------------------------------------------------------------ writing
    def commit(self, write):
        """Call ``write(folder)`` on the temporary sibling, then swap it into place; returns
        what ``write`` returns. On failure the previous folder is left as it was."""
        if self.tmp is None:
            raise RuntimeError("OutputDir.commit before open")
        with interrupt.shielded():
            try:
                out = write(self.tmp)
                _fsync_tree(self.tmp)
            except OSError as e:
                where = e.filename or self._newest()
                shutil.rmtree(self.tmp, ignore_errors=True)
                raise OutputError(f"cannot write the results to {self.path}"
                                  f"{f' ({where})' if where else ''}: {_why(e)}; "
                                  f"{self.path} was left as it was") from None
            try:
                self._swap()
            except OSError as e:
                raise OutputError(f"cannot move the results into {self.path} "
                                  f"({e.filename or self.tmp}): {_why(e)}") from None
        return out

    def _newest(self) -> str:
        files = [p for p in self.tmp.rglob("*") if p.is_file()]
        return str(max(files, key=lambda p: p.stat().st_mtime)) if files else ""

    def _swap(self) -> None:
        real, tmp = self.real, self.tmp
        if real.is_dir():
            for name in KEPT_NAMES:
                if (real / name).exists() and not (tmp / name).exists():
                    os.rename(real / name, tmp / name)
        if not real.exists():
            os.rename(tmp, real)
        elif _exchange(tmp, real):
            shutil.rmtree(tmp, ignore_errors=True)       # tmp now holds the previous folder
        else:
            old = real.parent / f".{real.name}.old-{os.getpid()}"
            os.rename(real, old)
            os.rename(tmp, real)
            shutil.rmtree(old, ignore_errors=True)
        fd = os.open(real.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        self.tmp = None
