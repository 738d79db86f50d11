"""The process each sweep point runs in on a Dask worker, forked from a warm template.

The template knows nothing of sweeps: it runs the entry it is given (``"module:function"``),
here :func:`bipcons.sweep.engine.child_main`.

A point needs a fresh process: pythonfmu's FMUs share the interpreter they are loaded into, so a
point that crashes or leaves state behind must take nothing down with it. Starting that process
as a new interpreter costs the imports of numpy, fmpy, pydantic and bipcons for every point.
Instead the owner of the points (a sweep that runs them itself, or a Dask worker) keeps one
*template* process (:class:`Template`; a worker's starts with the worker, :func:`dask_setup`)
that has imported those modules once, has never loaded an FMU and runs no thread of its own
(only the idle native pools of the libraries it imports: numpy's and scipy's BLAS, pyarrow's
allocator; ``fork`` copies the calling thread alone); each point is a ``fork`` of it. A point
whose run uses the master's compiled step anyway forks from a second template that has also
imported numba and loaded the compiled step's machine code (``Template(compiled=True)``,
:data:`WARM_COMPILED`): numba, once imported, switches every run to the compiled step, so the
others must not see it. The point
starts with the modules in memory and an interpreter that has not seen an FMU: the state a new
interpreter would give it, without the imports.

:func:`start` returns a handle with the part of :class:`subprocess.Popen`'s interface that the
sweep uses (``pid``, ``poll``, ``wait``, ``kill``, ``returncode``). The point is the leader of
its own session (a terminal's Ctrl-C reaches only the sweep), writes its output to the point's
log file and keeps its temporary files in the point's folder. The template is in its owner's
process group (it ignores SIGINT: a terminal's Ctrl-C is the sweep's to handle) and ends when
its owner does (its request pipe closes) or closes it; a point whose template is gone ends
itself (its watchdog follows its parent).

``BIPCONS_SWEEP_CHILD=exec`` starts each point as a new interpreter instead (slower; for
comparison, and where ``fork`` does not exist).
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Mapping

__all__ = ["start", "forking", "dask_setup", "Template", "PRELOAD", "PRELOAD_COMPILED", "WARM_COMPILED",
           "MODE_VARIABLE", "EXEC"]

MODE_VARIABLE = "BIPCONS_SWEEP_CHILD"
# what a point imports, loaded once into the template (never an FMU)
PRELOAD = ("numpy", "pandas", "fmpy", "fmpy.fmi2", "pyarrow.parquet", "bipcons.sweep", "bipcons.api",
           "bipcons.metrics", "bipcons.orchestrator.run", "bipcons.results")
# not numba: the master uses its compiled step for any run once numba is imported
# (orchestrator.algorithm._worth_compiling), so a preloaded numba would change short points' path;
# the points that use the compiled step anyway fork from a second template that has it
PRELOAD_COMPILED = PRELOAD + ("numba", "bipcons.orchestrator.compiled")
# then called once in that template ("module:function"): the compiled step's machine code loaded
# from numba's cache for the argument types the master passes (no FMU called), which each point
# loaded for itself before: 0.40-0.44 s of CPU a point, measured 25 December
WARM_COMPILED = ("bipcons.orchestrator.compiled:warm",)
# the command line of a point as a new interpreter (``exec`` mode), when set (tests); else
# ``python -c "from MODULE import FUNCTION; FUNCTION()"`` for the entry, its arguments after it
EXEC: list[str] | None = None
_POLL_S = 0.02       # [s] how often the template reaps its points


def _point_main(entry: str, argv: list[str], log: str, tmpdir: str, parent: int) -> None:
    """In the forked point: its own session, its output into ``log``, its temporaries in
    ``tmpdir``, then the point itself (which ends the process with its exit status, and ends
    it early once ``parent``, its template, is gone)."""
    os.setsid()
    signal.signal(signal.SIGINT, signal.default_int_handler)   # as a new interpreter has them
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD):
        signal.signal(sig, signal.SIG_DFL)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.environ["TMPDIR"] = tmpdir
    tempfile.tempdir = None
    module, function = entry.split(":")
    getattr(importlib.import_module(module), function)(argv, parent=parent)


def _preload(compiled: bool) -> None:
    """In the template: import :data:`PRELOAD` (``compiled``: :data:`PRELOAD_COMPILED`, then
    call :data:`WARM_COMPILED`, whose failure leaves the work to each point, as before); what is
    imported already costs nothing."""
    for name in PRELOAD_COMPILED if compiled else PRELOAD:
        importlib.import_module(name)
    for entry in WARM_COMPILED if compiled else ():
        module, function = entry.split(":")
        try:
            getattr(importlib.import_module(module), function)()
        except Exception:  # noqa: BLE001 - only a saving: each point then does it itself, and says why it fails in its row
            pass


def _template(compiled: bool = False) -> None:
    """The template: :func:`_preload`, then fork one point per request line read from stdin
    (``{"entry", "argv", "log", "tmpdir"}``), answering ``started PID`` and, once reaped,
    ``exited PID CODE`` (``-N``: killed by signal N) on stdout; the line
    ``{"preload": "compiled"}`` (:meth:`Template.upgrade`) makes it the template with numba
    from then on, without an answer. Ends at the end of its input.
    A terminal's Ctrl-C is the sweep's to handle (it stops the points): the template, in the
    sweep's process group when the sweep runs its points itself, ignores SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _preload(compiled)
    answer = os.dup(1)                       # the protocol's channel; prints go elsewhere
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 1)

    def say(text: str) -> None:
        os.write(answer, (text + "\n").encode())

    buf = b""
    while True:
        ready, _, _ = select.select([0], [], [], _POLL_S)
        if ready:
            chunk = os.read(0, 1 << 16)
            if not chunk:                    # the worker is gone: end at once (no teardown
                os._exit(0)                  # of the imported modules; the points end themselves)
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                req = json.loads(line)
                if req.get("preload") == "compiled":     # Template.upgrade: no answer
                    _preload(True)
                    continue
                me = os.getpid()
                pid = os.fork()
                if pid == 0:                 # the point
                    code = 70
                    try:
                        os.close(answer)
                        os.dup2(devnull, 0)
                        _point_main(req["entry"], req["argv"], req["log"], req["tmpdir"], me)
                    except BaseException:  # noqa: BLE001 - said in the point's log
                        import traceback
                        traceback.print_exc()
                    finally:
                        os._exit(code)
                say(f"started {pid}")
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            say(f"exited {pid} {os.waitstatus_to_exitcode(status)}")


class Template:
    """The owner's side of a template (a Dask worker's, or a sweep's that runs its points
    itself): one request at a time, a thread reading the answers. ``env``: the template's
    environment (default this process's); :meth:`close` ends it."""

    def __init__(self, env: Mapping[str, str] | None = None, *, compiled: bool = False):
        self.compiled = compiled     # numba preloaded (PRELOAD_COMPILED): for the compiled step's points
        self.proc = subprocess.Popen([sys.executable, "-c",
                                      f"from bipcons.sweep.pointproc import _template; _template({compiled})"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0,
                                     env=None if env is None else dict(env))
        self.lock = threading.Lock()
        self.started: list[int] = []
        self.cv = threading.Condition()
        self.points: dict[int, _Forked] = {}
        self.alive = True
        threading.Thread(target=self._read, daemon=True, name="bipcons-template").start()

    def _read(self) -> None:
        answers = self.proc.stdout
        assert answers is not None           # opened with stdout=PIPE
        for line in answers:
            what, *rest = line.decode().split()
            with self.cv:
                if what == "started":
                    self.started.append(int(rest[0]))
                elif what == "exited":
                    pid, code = int(rest[0]), int(rest[1])
                    p = self.points.pop(pid, None)
                    if p is not None:
                        p._done(code)
                self.cv.notify_all()
        with self.cv:                        # the template is gone: so are its answers
            self.alive = False
            for p in self.points.values():
                p._done(-signal.SIGKILL)   # its exit is unknown: reported as killed
            self.points.clear()
            self.cv.notify_all()

    def close(self) -> None:
        """End the template and reap it: its input closes, on which an idle template exits at
        once; one still importing (a sweep refused or stopped while it loaded its points) is
        killed after 0.2 s, nothing of it being worth the wait. Its points end themselves when
        it is gone (their watchdogs), so the owner stops them first."""
        with contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=0.2)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def upgrade(self) -> None:
        """Make this template the one with numba (:data:`PRELOAD_COMPILED`, :data:`WARM_COMPILED`)
        for the points forked from now on: it imports what it lacks once its own imports are
        done, instead of a second template importing everything again (a sweep whose every
        point uses the compiled step). No answer: the next fork waits behind it."""
        with self.lock:
            if self.compiled:
                return
            requests = self.proc.stdin
            assert requests is not None      # opened with stdin=PIPE
            try:
                requests.write(b'{"preload": "compiled"}\n')
            except OSError:                  # the template is gone: its next fork says so
                pass
            self.compiled = True

    def kill(self) -> None:
        """End the template at once (a stopped sweep): a fork waiting for it fails with
        :class:`OSError`; its points, in sessions of their own, are their owner's to kill."""
        with contextlib.suppress(OSError):
            self.proc.kill()

    def fork(self, entry: str, argv: list[str], log: str, tmpdir: str) -> _Forked:
        with self.lock:
            with self.cv:
                if not self.alive:
                    raise OSError("the sweep's point template has exited")
            req = json.dumps({"entry": entry, "argv": argv, "log": log, "tmpdir": tmpdir}) + "\n"
            requests = self.proc.stdin
            assert requests is not None      # opened with stdin=PIPE
            requests.write(req.encode())
            with self.cv:
                self.cv.wait_for(lambda: self.started or not self.alive)
                if not self.started:
                    raise OSError("the sweep's point template exited before it forked")
                pid = self.started.pop(0)
                p = self.points[pid] = _Forked(pid, self.cv)
                return p


class _Forked:
    """A forked point with the :class:`subprocess.Popen` calls the sweep makes."""

    def __init__(self, pid: int, cv: threading.Condition):
        self.pid, self._cv = pid, cv
        self.returncode: int | None = None

    def _done(self, code: int) -> None:          # under the condition's lock
        self.returncode = code

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        with self._cv:
            if not self._cv.wait_for(lambda: self.returncode is not None, timeout):
                raise subprocess.TimeoutExpired("sweep point", timeout or 0.0)
            code = self.returncode
        assert code is not None
        return code

    def kill(self) -> None:
        if self.returncode is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(self.pid, signal.SIGKILL)


_lock = threading.Lock()
_templates: dict[bool, Template] = {}


def _template_of_this_process(compiled: bool = False) -> Template:
    with _lock:
        if compiled not in _templates or not _templates[compiled].alive:
            _templates[compiled] = Template(compiled=compiled)
        return _templates[compiled]


def forking() -> bool:
    """Are points forked from a template here (else each is a new interpreter)?"""
    return os.environ.get(MODE_VARIABLE, "fork") != "exec" and hasattr(os, "fork")


def dask_setup(worker=None) -> None:
    """A Dask worker's ``--preload`` hook: start the template as the worker starts, so that its
    imports run while the cluster comes up rather than in the worker's first point."""
    if forking():
        _template_of_this_process()


def start(entry: str, argv: list[str], *, log, tmpdir: str, env: Mapping[str, str],
          template: Template | None = None, compiled: bool = False):
    """Start one point's process running ``entry`` (``"module:function"``): forked, it calls
    ``function(argv, parent=TEMPLATE_PID)``; as a new interpreter, ``function()`` with ``argv``
    as its arguments. ``log`` is the path of its output file, ``tmpdir`` its ``TMPDIR``, ``env``
    the environment of a new interpreter (in ``exec`` mode; a fork has its template's, which is
    the worker's). ``template``: the one to fork from (default this process's own, started on
    first use; ``compiled``: the one with numba preloaded, for a point whose run uses the
    master's compiled step anyway)."""
    argv = [str(a) for a in argv]
    if not forking():
        module, function = entry.split(":")
        command = list(EXEC) if EXEC is not None else [
            sys.executable, "-c", f"from {module} import {function}; {function}()"]
        with open(log, "ab") as fh:
            return subprocess.Popen(command + argv, stdin=subprocess.DEVNULL, stdout=fh, stderr=fh,
                                    env=dict(env, TMPDIR=tmpdir), start_new_session=True)
    return (template or _template_of_this_process(compiled)).fork(entry, argv, str(log), str(tmpdir))
