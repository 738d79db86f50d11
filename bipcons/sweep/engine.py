"""Running a sweep's points: in this process, or each in a fresh child process on Dask.

:func:`run_point` co-simulates one point into a folder and returns its row (:func:`make_row`);
:func:`run_serial` runs points one after the other in this process; :func:`run_dask` on an
embedded :class:`distributed.LocalCluster` (:func:`dask_client`: TLS with temporary credentials,
workers started and ended here, every temporary file in one private folder) or an existing
scheduler, each point in a child process (:func:`remote_point`) whose files come back as bytes
(see :mod:`bipcons.sweep` for why). A signal stops either within about 2 s
(:func:`stop_if_requested`); :func:`processes_under` finds what a stopped sweep must not leave
running.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import pickle
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from .. import interrupt
from ..errors import Interrupted, SimulationError
from ..outdir import OutputDir, write_atomic
from . import pointproc
from .spec import Point, SweepError, SweepSpec

__all__ = ["run_point", "make_row", "engine_path", "run_local", "LocalPool", "run_serial", "run_dask", "remote_point",
           "point_job", "point_task", "compiled_step", "private_fmus", "dask_client", "processes_under",
           "stop_if_requested", "cores", "child_main", "WATCH_S", "STOP_WAIT"]


# =========================================================================== one point
def run_point(scenario, point: Point, out_dir, *, fmu_dir, fmt: str = "parquet",
              plots: bool = False) -> dict:
    """Co-simulate one point into ``out_dir`` and return its row; never raises for a failed
    or diverged run (the row says so). Writes ``metrics.json`` and, last, ``row.json``."""
    from .. import metrics
    from ..api import cosimulate
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall = time.perf_counter()
    result, status, message, t_div = None, "complete", "", None
    try:
        result = cosimulate(scenario, fmu_dir=fmu_dir, **point.run_settings)
    except SimulationError as e:
        result = e.result
        status = result.status if result is not None else "failed"
        message = str(e)
        if status == "diverged":
            t_div = e.time
    except Exception as e:  # noqa: BLE001 - any other failure of one point is its row
        status, message = "error", f"{type(e).__name__}: {e}"
    m = {}
    if result is not None:
        result.write(out, fmt=fmt)
    if result is not None and len(result.t):
        m = metrics.write(result, out)
        m["c_max"] = float(result.c.max())
        if plots and len(result.t) > 1:
            from ..plot import write_all
            write_all(result, out / "plots")
    row = make_row(point, scenario, status=status, message=message, t_diverged=t_div,
                   metrics=m, wall_s=time.perf_counter() - wall)
    write_atomic(out / "row.json", json.dumps(row, indent=1, allow_nan=False) + "\n")
    return row


def make_row(point: Point, scenario, *, status: str, message: str = "", t_diverged=None,
             metrics: dict | None = None, wall_s: float = 0.0) -> dict:
    """A row of ``sweep.csv``: settings, outcome, metrics (None where not computed)."""
    m = metrics or {}
    row: dict = {"point": point.index, "key": point.key, "block": point.block}
    row.update(point.values or point.settings)
    row["h"] = float(scenario.communication.h) if scenario is not None else None
    row["status"] = status
    row["diverged"] = status == "diverged"
    row["t_diverged"] = t_diverged
    for k in ("t_settle_0.05", "t_settle_0.01", "delta_max_last20s"):
        row[k] = m.get(k)
    n = scenario.n_followers if scenario is not None else len(m.get("mae_f") or [])
    mae = m.get("mae_f") or [None] * n
    for i, v in enumerate(mae):
        row[f"mae_f{i + 1}"] = v
    row["c_max"] = m.get("c_max")
    row["t_reached"] = m.get("t_end")
    row["wall_s"] = wall_s
    row["message"] = message.replace("\n", " ")
    row["folder"] = f"points/{point.folder}"
    return {k: (v if not (isinstance(v, float) and not math.isfinite(v)) else None)
            for k, v in row.items()}


# =========================================================================== engines
CHILD_ENTRY = "bipcons.sweep.engine:child_main"   # a point's process runs this


def child_main(argv=None, *, parent: int | None = None) -> None:
    """Entry of the child process that runs one point: ``TASK.pkl OUT FMU_DIR``.

    A watchdog thread ends the child (and removes its task folder, which also holds its
    ``TMPDIR``) as soon as its parent, the worker, is gone: a killed worker leaves no orphan
    running and no temporary folder behind. ``parent``: the process to follow (default the
    parent now; a forked point is given its template's, which may be gone already)."""
    task_path, out, fmu_dir = (argv or sys.argv[1:])[:3]
    parent = os.getppid() if parent is None else parent
    folder = Path(task_path).parent

    def watch():
        while True:
            time.sleep(WATCH_S)
            if os.getppid() != parent:
                shutil.rmtree(folder, ignore_errors=True)
                os._exit(3)
    threading.Thread(target=watch, daemon=True, name="bipcons-parent-watch").start()
    code = 0
    start = time.time()
    try:
        task = pickle.loads(Path(task_path).read_bytes())
        run_point(task["scenario"], task["point"], out, fmu_dir=fmu_dir, fmt=task["format"],
                  plots=task["plots"])
    except BaseException as e:  # noqa: BLE001 - reported by the parent as an error row
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        code = 1
    with contextlib.suppress(OSError):     # the point's own timings (:func:`remote_point`)
        cpu = os.times()
        (folder / PHASES).write_text(json.dumps({"child_start": start, "child_end": time.time(),
                                                 "child_cpu_s": cpu.user + cpu.system}))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # skip interpreter teardown after FMUs were loaded (PythonFMU#228)


WATCH_S = 0.2    # [s] how often a point's child checks its parent, and a task the stop event
PHASES = "phases.json"   # the child's timings, in the task's folder (not one of the point's files)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def private_fmus(folder: Path, blob: dict, hashes: dict) -> Path | str:
    """Write the shipped FMUs into ``folder/fmus`` (inside the task's private temporary
    folder, mode 0700, checked to be ours) with sidecars holding the hashes sent with the task:
    the child loads them only if their bytes match (:func:`bipcons.fmus.build.verify`).
    Returns the folder, or why the shipped bytes cannot be used."""
    st = os.stat(folder)
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        return (f"the temporary folder {folder} is not private (owner {st.st_uid}, mode "
                f"{stat.S_IMODE(st.st_mode):o})")
    d = folder / "fmus"
    d.mkdir(mode=0o700)
    for name, data in blob.items():
        want = hashes.get(name)
        got = _sha256(data)
        if want != got:
            return (f"the FMU {name} shipped to the worker has SHA-256 {got[:12]}, the task "
                    f"expects {str(want)[:12]}")
        (d / name).write_bytes(data)
        (d / f"{name}.sha256").write_text(f"{want}  {name}\n")
    return d


def _stop_set(stop) -> bool:
    """Has the sweep that sent this task been stopped (its Dask event, named ``stop``, or the
    :class:`threading.Event` of a sweep that runs its points itself, set)?"""
    if not stop:
        return False
    if isinstance(stop, threading.Event):
        return stop.is_set()
    try:
        from distributed import Event
        ev = _EVENTS.get(stop)
        if ev is None:
            ev = _EVENTS[stop] = Event(stop)
        return bool(ev.is_set())
    except Exception:  # noqa: BLE001 - the scheduler is gone: the sweep is over
        return True


_EVENTS: dict = {}


def _kill(proc) -> None:
    """Stop a point's child process and its process group, and reap it."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(ProcessLookupError):
        proc.kill()
    proc.wait()


def remote_point(task: bytes, blob: dict, hashes: dict | None = None,
                  stop: str | threading.Event | None = None, phases: dict | None = None, *,
                  folder: Path | None = None, template=None) -> tuple[dict | None, dict]:
    """A Dask task: one point in a fresh child process; returns (row, {relpath: bytes}), or
    ``(None, {})`` when the sweep was stopped (``stop``: the name of its Dask event) while
    the point ran: the child (its own process group) is killed and reaped, and the task's
    temporary folder removed. ``phases``, a dict, receives the wall-clock times
    (``time.time()``) of the task's phases and the child's CPU seconds (:func:`point_job`).
    ``folder``: where the task's temporary folder goes (default ``TMPDIR``); ``template``: the
    :class:`pointproc.Template` to fork from, or a function of the task's ``compiled`` giving
    it (default this process's own two, :func:`compiled_step`)."""
    ph = {} if phases is None else phases
    ph.update(worker=os.getpid(), task_start=time.time())
    hashes = {n: _sha256(d) for n, d in blob.items()} if hashes is None else hashes
    if _stop_set(stop):        # queued before the stop: nothing to do
        return None, {}
    with tempfile.TemporaryDirectory(prefix="bipcons_point_", dir=folder) as tmp_name:
        tmp = Path(tmp_name)
        t = pickle.loads(task)
        wall = time.perf_counter()
        fmu_dir = private_fmus(tmp, blob, hashes)
        ph["fmus_written"] = time.time()
        if isinstance(fmu_dir, str):
            return make_row(t["point"], t["scenario"], status="error", message=fmu_dir), {}
        (tmp / "task.pkl").write_bytes(task)
        out = tmp / "out"
        (tmp / "tmp").mkdir()
        # own process group and session: a terminal's Ctrl-C goes to the sweep's process only,
        # which stops the sweep; a point in flight is killed and runs again on resume. Its
        # temporaries go into the task's folder too. Forked from the worker's template
        # (bipcons.sweep.pointproc), or a new interpreter with BIPCONS_SWEEP_CHILD=exec.
        try:
            proc = pointproc.start(CHILD_ENTRY, [str(tmp / "task.pkl"), str(out), str(fmu_dir)],
                                   log=tmp / "child.log", tmpdir=str(tmp / "tmp"), env=os.environ,
                                   template=template(bool(t.get("compiled"))) if callable(template) else template,
                                   compiled=bool(t.get("compiled")))
        except OSError:
            if _stop_set(stop):       # the sweep ended the template while this point waited
                return None, {}
            raise
        ph["child_started"] = time.time()
        try:
            while True:
                try:
                    proc.wait(timeout=WATCH_S)
                    break
                except subprocess.TimeoutExpired:
                    if _stop_set(stop):
                        _kill(proc)
                        return None, {}
        finally:
            if proc.poll() is None:
                _kill(proc)
        if _stop_set(stop):           # it ended because the sweep stopped: it runs again on resume
            return None, {}
        ph["child_exited"] = time.time()
        with contextlib.suppress(OSError, ValueError):
            child = json.loads((tmp / PHASES).read_text())
            ph.update({k: float(child[k]) for k in ("child_start", "child_end", "child_cpu_s")})
        rowfile = out / "row.json"
        row = None
        if rowfile.is_file():
            from ..results import ROW, ResultFileError, read_json
            with contextlib.suppress(ResultFileError):     # the guarded reader (issue 26)
                row = read_json(rowfile, ROW, what="sweep row")
        if not isinstance(row, dict):
            err = (tmp / "child.log").read_text(errors="replace").strip().splitlines()
            why = err[-1] if err else ""
            row = make_row(t["point"], t["scenario"], status="error",
                           message=f"the child process exited with status {proc.returncode}"
                                   f"{': ' + why if why else ''}",
                           wall_s=time.perf_counter() - wall)
        files = {str(p.relative_to(out)): p.read_bytes()
                 for p in sorted(out.rglob("*")) if p.is_file()} if out.is_dir() else {}
    ph["task_end"] = time.time()
    return row, files


def point_job(task: bytes, blob: dict, hashes: dict, stop: str | None) -> tuple:
    """The Dask task of a point: :func:`remote_point` and its phases, ``(row, files, phases)``."""
    phases: dict = {}
    row, files = remote_point(task, blob, hashes, stop, phases)
    return row, files, phases


def point_task(spec: SweepSpec, k: int) -> bytes:
    return pickle.dumps({"scenario": spec.scenarios[k], "point": spec.points[k],
                         "format": spec.format, "plots": spec.plots, "compiled": compiled_step(spec, k)})


def compiled_step(spec: SweepSpec, k: int) -> bool:
    """Does point ``k``'s run use the master's compiled step whatever is imported (at least
    :data:`bipcons.orchestrator.algorithm.AUTO_MIN_FMU_STEPS` FMU-steps, from its estimate)?
    Such a point forks from the template with numba preloaded (saving it the import, 0.54 s);
    any other from the one without, whose runs numba would switch to the compiled step."""
    from ..budget import COSIM_S_PER_FMU_STEP
    from ..orchestrator.algorithm import AUTO_MIN_FMU_STEPS
    return spec.seconds[k] >= AUTO_MIN_FMU_STEPS * COSIM_S_PER_FMU_STEP * (1 + 1e-9)


def stop_if_requested(done: int, total: int) -> None:
    """Between points: a signal recorded by :func:`bipcons.interrupt.deferred` ends the sweep
    (the finished points are on disk; a resumed sweep runs the rest)."""
    sig = interrupt.requested()
    if sig is not None:
        raise Interrupted(f"sweep interrupted by {interrupt.signal_name(sig)} after {done} of "
                          f"{total} points to run; run the same command again to resume",
                          signal=sig)


def run_serial(spec, todo, od: OutputDir, fmu_dir: Path, on_row):
    for n, k in enumerate(todo):
        stop_if_requested(n, len(todo))
        pt = spec.points[k]
        # the point is written aside and swapped in; the master polls for signals
        row = od.replace_dir(f"points/{pt.folder}", lambda d, k=k, pt=pt: run_point(
            spec.scenarios[k], pt, d, fmu_dir=fmu_dir, fmt=spec.format, plots=spec.plots),
            during=contextlib.nullcontext)
        on_row(row)
    stop_if_requested(len(todo), len(todo))   # a signal in the last point


def cores() -> int:
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:
        return max(os.cpu_count() or 1, 1)


WORKER_BYTES = 768 << 20   # a Dask worker, its point process and an FMU network, generously


def capped_workers(requested: int | None, notice=None) -> int:
    """The embedded cluster's workers: ``requested`` (default: one per core) reduced to the
    cores and to what the available memory holds (:data:`WORKER_BYTES` each), with a notice
    saying so; never below 1."""
    from ..budget import available_memory
    n = requested or cores()
    free = available_memory()
    by_memory = max(int(free // WORKER_BYTES), 1) if free else n
    cap = max(min(cores(), by_memory), 1)
    if n > cap and notice is not None:
        why = (f"the {cores()} cores" if cap == cores() else
               f"what {(free or 0) / 2**30:.1f} GiB of free memory holds ({WORKER_BYTES >> 20} MiB a worker)")
        notice(f"bipcons: --workers {n} is more than {why}: using {cap}")
    return min(n, cap)


def check_scheduler(address: str, security, *, timeout: float = 3.0) -> None:
    """Refuse, before any work, a ``--scheduler`` address that is not ``tcp://HOST:PORT`` or
    ``tls://HOST:PORT``, a ``tls://`` one without TLS credentials, unreadable or garbage PEM
    files, or one where nothing answers within ``timeout`` s: :class:`SweepError` naming the
    option (and the file)."""
    import ssl

    from distributed.comm.addressing import parse_address, parse_host_port
    try:
        scheme, loc = parse_address(address)
        host, port = parse_host_port(loc)
    except (ValueError, TypeError) as e:
        raise SweepError(f"--scheduler {address!r}: not a scheduler address ({e}); expected "
                         "tcp://HOST:PORT or tls://HOST:PORT") from None
    if scheme not in ("tcp", "tls"):
        raise SweepError(f"--scheduler {address!r}: the protocol {scheme}:// is not supported; "
                         "expected tcp://HOST:PORT or tls://HOST:PORT")
    if not isinstance(port, int) or not 0 < port < 65536:
        raise SweepError(f"--scheduler {address!r}: the port must be in 1..65535")
    if scheme == "tls":
        import dask
        ca = security.tls_ca_file if security is not None else dask.config.get("distributed.comm.tls.ca-file", None)
        cert = (security.tls_client_cert if security is not None
                else dask.config.get("distributed.comm.tls.client.cert", None))
        key = (security.tls_client_key if security is not None
               else dask.config.get("distributed.comm.tls.client.key", None))
        if not ca or not cert:
            raise SweepError(f"--scheduler {address}: a tls:// scheduler needs --tls-ca-file and "
                             "--tls-cert (or Dask's distributed.comm.tls.* configuration)")
        from ..tomlfile import read_bytes_file
        for option, path in (("--tls-ca-file", ca), ("--tls-cert", cert), ("--tls-key", key)):
            if path:                  # a FIFO or a device would block the TLS setup
                try:
                    read_bytes_file(path, what="PEM file", error=SweepError, limit=1 << 20)
                except SweepError as e:
                    raise SweepError(f"{option} {e}") from None
        try:
            ctx = ssl.create_default_context(cafile=ca)
        except (ssl.SSLError, OSError, ValueError) as e:
            raise SweepError(f"--tls-ca-file {ca}: not a CA certificate in PEM ({e})") from None
        try:
            ctx.load_cert_chain(cert, key)
        except (ssl.SSLError, OSError, ValueError) as e:
            raise SweepError(f"--tls-cert {cert}{f' / --tls-key {key}' if key else ''}: not a "
                             f"certificate and its private key in PEM ({e})") from None
    why = _identity(address, security, timeout)
    if why:
        raise SweepError(f"--scheduler {address}: no Dask scheduler answers there within "
                         f"{timeout:g} s ({why})")


def _identity(address: str, security, timeout: float) -> str:
    """'' if a Dask scheduler at ``address`` answers its ``identity`` call within ``timeout``
    s, else why not (a port that accepts connections is not a scheduler)."""
    import asyncio

    from distributed.comm import connect
    from distributed.security import Security

    async def ask():
        args = (security or Security()).get_connection_args("client")
        comm = await connect(address, timeout=timeout, **args)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    try:
        reply = asyncio.run(asyncio.wait_for(ask(), timeout))
    except (TimeoutError, asyncio.TimeoutError):
        return "no answer"
    except MemoryError:       # garbage read as a frame length
        return "something answered, but not as a Dask scheduler"
    except Exception as e:  # noqa: BLE001 - refused, reset, TLS, garbage: all say "not one"
        return (str(e).splitlines() or [type(e).__name__])[0][:200] or type(e).__name__
    if not (isinstance(reply, dict) and reply.get("type") == "Scheduler"):
        return "something answered, but not as a Dask scheduler"
    return ""


def _store_remote(spec, k: int, result, od: OutputDir, on_row) -> bool:
    """Write a finished Dask point's files and row into its folder (``result``: what the task
    returned, or the exception of a lost worker). False for a point the stop cut short."""
    pt = spec.points[k]
    if isinstance(result, BaseException):
        row, files = make_row(pt, spec.scenarios[k], status="error",
                              message=f"{type(result).__name__}: {result}"), {}
    else:
        row, files = result[:2]
        if row is None:
            return False

    def write(folder: Path):
        for rel, data in files.items():
            if rel != "row.json" and ".." not in Path(rel).parts and not Path(rel).is_absolute():
                (folder / rel).parent.mkdir(parents=True, exist_ok=True)
                (folder / rel).write_bytes(data)
        (folder / "row.json").write_text(json.dumps(row, indent=1, allow_nan=False) + "\n")
    od.replace_dir(f"points/{pt.folder}", write)
    on_row(row)
    return True


STOP_WAIT = 1.0   # [s] after a signal: how long the points of a remote cluster get to stop


class _Workers:
    """The worker processes of the embedded cluster: ``python -m distributed.cli.dask_worker``
    without a nanny, each in its own session (a terminal's Ctrl-C never reaches them), with its
    ``TMPDIR`` and scratch space inside the sweep's private folder; started and ended by us."""

    def __init__(self, address: str, n: int, scratch: Path, cred: dict, *, dashboard: bool):
        env = dict(os.environ, TMPDIR=str(scratch / "tmp"),
                   DASK_TEMPORARY_DIRECTORY=str(scratch / "tmp"))
        if not dashboard:
            env["DASK_DISTRIBUTED__WORKER__HTTP__ROUTES"] = '["distributed.http.health"]'
        (scratch / "tmp").mkdir(mode=0o700, exist_ok=True)
        self.scratch, self.procs, self.logs = scratch, [], []
        for i in range(n):
            log = scratch / f"worker{i}.log"
            self.logs.append(log)
            with open(log, "wb") as fh:
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_worker", address, "--no-nanny",
                     "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard",
                     "--dashboard-address", "127.0.0.1:0",   # its HTTP server (/health)
                     "--memory-limit", "0", "--name", f"bipcons-{i}",
                     "--preload", "bipcons.sweep.pointproc",     # its point template starts now
                     "--local-directory", str(scratch / f"w{i}"), "--death-timeout", "60",
                     "--tls-ca-file", str(cred["ca"]), "--tls-cert", str(cred["cert"]),
                     "--tls-key", str(cred["key"])],
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=fh, env=env,
                    start_new_session=True))

    def alive(self) -> bool:
        return any(p.poll() is None for p in self.procs)

    def why(self) -> str:
        """The last line a worker logged (why it exited)."""
        for log in self.logs:
            lines = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
            if lines:
                return lines[-1]
        return ""

    def _points(self) -> list:
        """The point processes of this sweep's workers (forked from each worker's template, or
        started from a task file in this sweep's folder) and the templates."""
        import psutil
        out = []
        for p in self.procs:
            with contextlib.suppress(psutil.Error):
                out += psutil.Process(p.pid).children(recursive=True)
        seen = {q.pid for q in out}
        return out + [q for q in processes_under(self.scratch / "tmp" / "bipcons_point_",
                                                 environ=False) if q.pid not in seen]

    def stop(self, *, fast: bool) -> None:
        """End the workers (``fast``: at once) and every point process still running from
        this sweep's folder; reap them all. The points go first, while their workers live to
        reap them (a point runs in its own session: killing a worker does not end it)."""
        import psutil
        if fast:
            kids = self._points()
            for q in kids:
                with contextlib.suppress(psutil.Error):
                    q.kill()
            _wait_dead(kids, timeout=1.0)       # reaped by their templates, or zombies
        sig = signal.SIGKILL if fast else signal.SIGTERM
        for p in self.procs:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, sig)
        deadline = time.monotonic() + (0 if fast else 3.0)
        for p in self.procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for q in processes_under(self.scratch):   # one started meanwhile (its watchdog would
            with contextlib.suppress(psutil.Error):  # end it), a template left by a worker
                q.kill()


def _wait_dead(procs: list, *, timeout: float) -> None:
    """Wait until each process is gone or a zombie (dead; reaped by its parent, or by init once
    its worker is killed). ``psutil.wait_procs`` waits for a zombie of another parent until
    the timeout: a template, whose worker never reaps it, cost 1 s at every stop."""
    deadline = time.monotonic() + timeout
    left = list(procs)
    while left and time.monotonic() < deadline:
        left = [q for q in left if _running(q)]
        if left:
            time.sleep(0.01)


def _running(q) -> bool:
    import psutil
    try:
        return q.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:        # gone
        return False


def processes_under(path, *, environ: bool = True) -> list:
    """The running processes started from ``path``: a path starting with it on their command
    line, or (``environ``) their ``TMPDIR`` inside it (``psutil.Process`` objects). What a
    stopped sweep must not leave behind; the benchmarks and tests look for the same."""
    import psutil
    marker = str(path)
    out = []
    for q in psutil.process_iter(["cmdline", "environ"] if environ else ["cmdline"]):
        try:
            cmd = q.info.get("cmdline") or ()
            env = (q.info.get("environ") or {}) if environ else {}
        except psutil.Error:
            continue
        if any(marker in str(a) for a in cmd) or env.get("TMPDIR", "").startswith(marker):
            out.append(q)
    return out


def _pem_files(scratch: Path, security) -> dict:
    """The temporary TLS credentials as files only this user can read."""
    out = {}
    for name, pem in (("ca", security.tls_ca_file), ("cert", security.tls_worker_cert),
                      ("key", security.tls_worker_key)):
        path = scratch / f"{name}.pem"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(pem)
        out[name] = path
    return out


@contextlib.contextmanager
def dask_client(*, workers, scheduler, security, dashboard, notice):
    """A Dask client, with ``alive()`` (are its workers still there) and ``fast`` (the
    embedded cluster: a stop kills its workers, no need to wait for the points).

    The embedded cluster: a scheduler in this process bound to 127.0.0.1, TLS with temporary
    credentials (only this process and its workers can connect), no dashboard unless asked
    (its HTTP server then answers only ``/health``), and :class:`_Workers` whose temporary
    files all live in one private folder (mode 0700) removed at the end. Or an existing
    scheduler (``security``: a :class:`distributed.security.Security`, else Dask's
    configuration ``distributed.comm.tls.*``)."""
    import logging

    import dask
    from distributed import Client, LocalCluster
    if scheduler:
        with _remote_client(scheduler, security) as remote:
            yield remote
        return
    from distributed.security import Security
    n = workers or cores()
    scratch = Path(tempfile.mkdtemp(prefix="bipcons_dask_"))
    config: dict[str, object] = {"temporary-directory": str(scratch / "tmp")}
    if not dashboard:
        config["distributed.scheduler.http.routes"] = ["distributed.http.health"]
    cluster = client = procs = None
    stopping = False
    try:
        # the scheduler (in this process, no worker yet: nothing to leave behind if a signal
        # cuts it short)
        with interrupt.immediate(), dask.config.set(config):
            sec = Security.temporary()
            cluster = LocalCluster(n_workers=0, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0",
                                   scheduler_kwargs={"dashboard": bool(dashboard)},
                                   security=sec, silence_logs=logging.ERROR)
            client = Client(cluster)
        procs = _Workers(cluster.scheduler_address, n, scratch, _pem_files(scratch, sec),
                         dashboard=dashboard)
        # the workers start (seconds on a loaded machine) while signals are polled
        while len(client.scheduler_info(n_workers=-1)["workers"]) < n:
            interrupt.checkpoint("while the Dask workers started", who="sweep")
            if not procs.alive():
                raise SweepError(f"the Dask workers could not start: {procs.why()}")
            time.sleep(0.05)
        engine = {"engine": "dask", "scheduler": "LocalCluster", "workers": n}
        if dashboard:
            engine["dashboard"] = cluster.dashboard_link
            if notice:
                notice(f"sweep: the Dask dashboard is at {cluster.dashboard_link} (this host "
                       "only)")
        yield client, engine, procs.alive, True
    except BaseException:
        stopping = True
        raise
    finally:
        _close_cluster(procs, client, cluster, scratch, stopping=stopping)


@contextlib.contextmanager
def _remote_client(scheduler: str, security):
    """:func:`dask_client` on an existing scheduler (its workers are not ours to watch)."""
    from distributed import Client
    client = Client(scheduler, security=security, timeout="5s")
    try:
        yield client, {"engine": "dask", "scheduler": scheduler}, (lambda: True), False
    finally:
        with contextlib.suppress(Exception):
            client.close(timeout=5)


def _close_cluster(procs, client, cluster, scratch: Path, *, stopping: bool) -> None:
    """Stop the embedded cluster's workers, client and scheduler and remove its folder;
    ``stopping`` (a signal or an error): quickly, and without Dask's last words."""
    import logging
    if stopping:   # nothing more to hear from Dask: the sweep says why it stopped
        for name in ["distributed", "tornado", "asyncio", *logging.root.manager.loggerDict]:
            if name.split(".")[0] in ("distributed", "tornado", "asyncio"):
                logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    # the client first: the scheduler forgets the data it scattered (the shipped FMUs) before
    # the workers holding it go, instead of logging that it was lost
    with contextlib.suppress(BaseException):
        if client is not None:
            client.close(timeout=1 if stopping else 5)
    if procs is not None:   # at the end too: every result is stored, the client closed, so the
        procs.stop(fast=True)   # workers hold nothing (their graceful exit took ~1 s; measured)
    with contextlib.suppress(BaseException):
        if cluster is not None:
            cluster.close(timeout=1 if stopping else 5)
    shutil.rmtree(scratch, ignore_errors=True)


class LocalPool:
    """What :func:`run_local` runs its points from: one private folder (``bipcons_sweep_*``,
    mode 0700) and, unless each point is a new interpreter, the template they are forked from
    (:class:`pointproc.Template`), started at once so that its imports run while the sweep
    loads its points and prepares the FMUs. :meth:`close` (idempotent) ends what is left and
    removes the folder."""

    def __init__(self):
        self.scratch = Path(tempfile.mkdtemp(prefix="bipcons_sweep_"))
        self.template = None
        self.compiled = None       # the template with numba, started by the first point that needs it
        self.closed = False
        self._lock = threading.Lock()
        try:
            (self.scratch / "tmp").mkdir(mode=0o700)
            if pointproc.forking():
                self.template = pointproc.Template(env=self._env())
        except BaseException:
            self.close()
            raise

    def _env(self) -> dict:
        return dict(os.environ, TMPDIR=str(self.scratch / "tmp"))

    def template_for(self, compiled: bool):
        """The template a point forks from (:func:`compiled_step`); ``None`` in exec mode."""
        if self.template is None:
            return None
        if not compiled:
            if self.template is self.compiled:     # prepare() kept only the one with numba
                raise OSError("no template without numba: every point was to use the compiled step")
            return self.template
        with self._lock:
            if self.closed:
                raise OSError("the sweep's point templates are closed")
            if self.compiled is None:
                self.compiled = pointproc.Template(env=self._env(), compiled=True)
            return self.compiled

    def prepare(self, compiled: list[bool]) -> None:
        """Once the points to run are known (``compiled``: :func:`compiled_step` of each) and
        before any is forked: if every point needs the template with numba, the one started
        already becomes it (:meth:`pointproc.Template.upgrade`: it imports numba and loads the
        compiled step after its own imports, rather than a second template importing
        everything again beside it); if some do, the second one starts now (its imports
        overlap the FMUs' preparation)."""
        if self.template is None:
            return
        if compiled and all(compiled):
            with self._lock:
                if self.compiled is None:
                    self.template.upgrade()
                    self.compiled = self.template
                plain, self.template = self.template, self.compiled
            if plain is not self.template:
                plain.close()
        elif any(compiled):
            self.template_for(True)

    def kill(self) -> None:
        for t in (self.template, self.compiled):
            if t is not None:
                t.kill()       # (twice for one template: harmless)

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
        for t in {id(t): t for t in (self.template, self.compiled) if t is not None}.values():
            t.close()
        self.template = self.compiled = None
        for q in processes_under(self.scratch):     # a point left by a template that died
            with contextlib.suppress(Exception):
                q.kill()
        shutil.rmtree(self.scratch, ignore_errors=True)


def run_local(spec, todo, od: OutputDir, blob: dict, on_row, *, workers: int,
              pool: LocalPool | None = None) -> dict:
    """The points on this machine without a cluster, ``workers`` at a time: each in a process
    forked from one template of this sweep (``pool``, a :class:`LocalPool`, default one of its
    own; closed here), its FMUs written from ``blob`` into its private folder and checked by
    hash, its files read back and written here, exactly as on a Dask worker
    (:func:`remote_point`, on a thread of this process that only waits for the point's
    process). What it saves against the embedded Dask cluster: the scheduler, the TLS
    credentials, a worker process and a template per worker, shipping the FMUs, and their CPU
    while the points run. A signal kills the points in flight (their process groups), which run
    again on resume."""
    import concurrent.futures as cf
    n = max(min(workers, len(todo)), 1)
    hashes = {name: _sha256(data) for name, data in blob.items()}
    t_start = time.time()
    stop = threading.Event()
    executor = None
    timeline: dict[int, dict] = {}
    engine = {"engine": "local", "workers": n, "isolation": (
        "a process per point, forked from the sweep's template" if pointproc.forking()
        else "a new interpreter per point")}
    pool = LocalPool() if pool is None else pool
    scratch = pool.scratch
    try:
        t_ready = time.time()
        executor = cf.ThreadPoolExecutor(max_workers=n, thread_name_prefix="bipcons-point")

        def job(k: int) -> tuple:
            phases: dict = {}
            row, files = remote_point(point_task(spec, k), blob, hashes, stop, phases,
                                      folder=scratch, template=pool.template_for)
            return row, files, phases
        t_submitted = time.time()
        futures = {executor.submit(job, k): k for k in todo}
        finished = 0

        def store(fut) -> int:
            try:
                result = fut.result()
            except Exception as e:  # noqa: BLE001 - the point's thread failed: an error row
                result = e
            received = time.time()
            done = _store_remote(spec, futures[fut], result, od, on_row)
            if isinstance(result, tuple):
                timeline[futures[fut]] = dict(result[2], received=received, stored=time.time())
            return int(done)
        pending = set(futures)
        while pending:
            done, pending = cf.wait(pending, timeout=0.05, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                finished += store(fut)
            if interrupt.requested() is not None:
                stop.set()                 # the running points kill their children
                pool.kill()                # a point waiting for its fork waits no more
                for fut in pending:
                    fut.cancel()
                done, _ = cf.wait(pending, timeout=2 * WATCH_S + 0.5)
                finished += sum(store(f) for f in done if not f.cancelled())
                stop_if_requested(finished, len(todo))
        engine["timing"] = timing(t_start, t_ready, t_ready, t_submitted, timeline)
        return engine
    finally:
        stop.set()
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
        pool.close()


def engine_path(n: int, *, workers: int | None, scheduler: str | None, dask: bool = False) -> str:
    """How ``n`` points run, said in the sweep's first line and ``engine.json``'s ``path``: the
    cheapest way that keeps each point in a process of its own. On this machine that is
    :func:`run_local` (one template, a fork per point: no cluster to start, nothing to ship);
    ``dask``: the embedded Dask cluster instead (the dashboard), whose point processes are
    forked from each worker's template. ``BIPCONS_SWEEP_CHILD=exec``
    (:data:`pointproc.MODE_VARIABLE`): a new interpreter per point instead of a fork (about
    1-2 s more a point: the imports). No more workers than points."""
    if not n:
        return "(every point is finished)"
    if workers == 0 and not scheduler:
        return "in this process, one after the other (--workers 0: no process per point)"
    if scheduler:    # the worker's environment decides
        return (f"on the Dask scheduler {scheduler}, each in a process of its own (forked from its "
                f"worker's template, a new interpreter where the worker sets {pointproc.MODE_VARIABLE}=exec)")
    each = "s" if workers != 1 else ""
    if dask:
        child = ("each in a process forked from its worker's template" if pointproc.forking()
                 else f"each in a new interpreter ({pointproc.MODE_VARIABLE}=exec)")
        return f"on {workers} local Dask worker{each} (a LocalCluster on 127.0.0.1 over TLS), {child}"
    child = ("each in a process forked from the sweep's template" if pointproc.forking()
             else f"each in a new interpreter ({pointproc.MODE_VARIABLE}=exec)")
    return f"{workers} at a time on this machine, {child} (no cluster)"


def run_dask(spec, todo, od: OutputDir, blob: dict, on_row, *, workers, scheduler, security=None,
          dashboard=False, notice=None) -> dict:
    import uuid

    from distributed import Event, as_completed
    run_id = uuid.uuid4().hex[:12]
    hashes = {name: _sha256(data) for name, data in blob.items()}
    t_start = time.time()
    timeline: dict[int, dict] = {}
    with dask_client(workers=workers, scheduler=scheduler, security=security,
                 dashboard=dashboard, notice=notice) as (client, engine, alive, local):
        # (starting the cluster polls for signals while the workers start)
        t_ready = time.time()
        engine["isolation"] = ("a process per point" if scheduler else
                               "a process per point, forked from the worker's template" if pointproc.forking()
                               else "a new interpreter per point")
        stop = f"bipcons-stop-{run_id}"
        event = Event(stop, client=client)
        [shipped] = client.scatter([blob], broadcast=True)
        t_shipped = t_submitted = time.time()
        futures = {client.submit(point_job, point_task(spec, k), shipped, hashes, stop,
                                 pure=False, key=f"bipcons-point-{spec.points[k].key}-{run_id}"): k
                   for k in todo}
        stored: set = set()

        def store(fut, result=None) -> bool:
            if fut.key in stored:
                return False
            stored.add(fut.key)
            if result is None:
                try:
                    result = fut.result()
                except Exception as e:  # noqa: BLE001 - a lost worker: an error row
                    result = e
            received = time.time()
            done = _store_remote(spec, futures[fut], result, od, on_row)
            if isinstance(result, tuple) and len(result) == 3:
                timeline[futures[fut]] = dict(result[2], received=received, stored=time.time())
            return done
        finished = 0
        pending = as_completed(futures)
        while not pending.is_empty():
            batch = pending.next_batch(block=False)
            if not batch:       # poll: a signal stops the sweep without waiting for a point
                if interrupt.requested() is not None:
                    event.set()            # the running points kill their children
                    finished += _wind_down(client, futures, store,
                                           wait=0.0 if local else STOP_WAIT)
                    stop_if_requested(finished, len(todo))
                if not alive():            # every worker process exited: say so per point
                    why = SweepError(f"every Dask worker exited; the last said: {_why(alive)}")
                    for fut in futures:
                        if fut.status == "pending":
                            finished += store(fut, why)
                    break
                time.sleep(0.05)
                continue
            for fut in batch:
                finished += store(fut)
        engine["timing"] = timing(t_start, t_ready, t_shipped, t_submitted, timeline)
    return engine


def timing(t_start: float, t_ready: float, t_shipped: float, t_submitted: float,
           timeline: dict[int, dict]) -> dict:
    """``engine.json``'s ``timing``: the fixed costs of a parallel sweep (the Dask cluster's start
    and the FMUs' shipping; about 0 on one machine, where the template starts before the points
    are loaded and its imports show in the first points' ``fork``) and, per point, its phases
    in seconds from the sweep's start (:func:`remote_point`'s wall-clock times), so what keeps
    the workers idle can be read off: ``queued`` (submitted to started on a worker), ``fmus``
    (checking and writing the shipped FMUs), ``fork`` (until the child runs), ``run`` (the
    point in the child, of which ``cpu`` seconds on a CPU), ``exit`` (until the worker sees
    the child's end), ``collect`` (reading its files), ``return`` (to this process),
    ``store`` (writing them here)."""
    def r(x: float) -> float:
        return round(x, 3)
    points = []
    for k in sorted(timeline):
        ph = timeline[k]
        try:
            points.append({
                "point": k, "worker": ph["worker"], "start": r(ph["task_start"] - t_start),
                "queued": r(ph["task_start"] - t_submitted), "fmus": r(ph["fmus_written"] - ph["task_start"]),
                "fork": r(ph.get("child_start", ph["child_exited"]) - ph["fmus_written"]),
                "run": r(ph.get("child_end", ph["child_exited"]) - ph.get("child_start", ph["child_exited"])),
                "cpu": r(ph.get("child_cpu_s", 0.0)), "exit": r(ph["child_exited"] - ph.get("child_end", ph["child_exited"])),
                "collect": r(ph["task_end"] - ph["child_exited"]),
                "return": r(ph["received"] - ph["task_end"]), "store": r(ph["stored"] - ph["received"]),
                "end": r(ph["stored"] - t_start)})
        except KeyError:        # a point stopped before its child ran
            continue
    return {"cluster_start_s": r(t_ready - t_start), "ship_fmus_s": r(t_shipped - t_ready),
            "points": points}


def _why(alive) -> str:
    owner = getattr(alive, "__self__", None)
    return owner.why() if owner is not None else ""


def _wind_down(client, futures, store, *, wait: float) -> int:
    """After the stop event is set: keep the points that finished, cancel the queued ones,
    give the running ones ``wait`` s to kill their children and return (a remote cluster;
    the embedded one kills its workers instead)."""
    from distributed import wait as dask_wait
    n = sum(store(f) for f in futures if f.status == "finished")
    if wait > 0:
        try:
            running = {k for keys in client.processing().values() for k in keys}
        except Exception:  # noqa: BLE001 - the scheduler is gone
            running = set()
        queued = [f for f in futures if f.status == "pending" and f.key not in running]
        if queued:
            client.cancel(queued)
        with contextlib.suppress(Exception):
            dask_wait([f for f in futures if f.key in running], timeout=wait)
        n += sum(store(f) for f in futures if f.status == "finished")
    with contextlib.suppress(Exception):
        client.cancel([f for f in futures if f.status == "pending"])
    return n
