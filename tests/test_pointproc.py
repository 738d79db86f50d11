"""A sweep point's process on a Dask worker: forked from the worker's warm template, or (exec
mode) a new interpreter. Both give the same row; a crash in either is an error row; the point is
its own session with its own TMPDIR; a point outlives neither its template nor its worker."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import time

import psutil
import pytest

from bipcons import sweep as W
from bipcons.sweep import pointproc

SHORT = """
name = "short"
scenario = "{base}"
[set]
"reference.t_end" = 0.05
[[sweep]]
grid = {{ "communication.scheme" = ["jacobi", "gauss-seidel"] }}
"""


class _Code:
    """A task whose unpickling runs ``code`` inside the point (a crash, a long sleep)."""

    def __init__(self, code: str):
        self.code = code

    def __reduce__(self):
        return (exec, (self.code,))


@pytest.fixture
def short(tmp_path, root):
    path = tmp_path / "short.toml"
    path.write_text(SHORT.format(base=root / "scenarios" / "paper.toml"))
    spec = W.load(path)
    from bipcons.orchestrator.run import run_fmus
    blob = {n: p.read_bytes() for n, p in run_fmus(spec.scenarios[0], tmp_path / "fmus").items()}
    return spec, blob


@pytest.mark.parametrize("mode", ["fork", "exec"])
def test_a_point_runs_the_same_forked_or_as_a_new_interpreter(short, mode, monkeypatch):
    spec, blob = short
    rows = {}
    for m in ("fork", mode):
        monkeypatch.setenv(pointproc.MODE_VARIABLE, m)
        row, files = W.remote_point(W.engine.point_task(spec, 1), blob)
        assert row["status"] == "complete", row
        assert "row.json" in files and "metrics.json" in files
        rows[m] = {k: v for k, v in row.items() if k != "wall_s"}
    assert rows["fork"] == rows[mode]


@pytest.mark.parametrize("mode", ["fork", "exec"])
def test_a_crashed_point_is_an_error_row_with_its_last_words(short, mode, monkeypatch):
    spec, _ = short
    monkeypatch.setenv(pointproc.MODE_VARIABLE, mode)
    # the task unpickles in the sweep's process too (its point and scenario): crash elsewhere
    crash = _Code(f"import os, sys\nif os.getpid() != {os.getpid()}:\n"
                  "    print('boom', file=sys.stderr); sys.stderr.flush(); os._exit(3)")
    task = pickle.dumps(dict(pickle.loads(W.engine.point_task(spec, 1)), crash=crash))
    row, files = W.remote_point(task, {})
    assert row["status"] == "error" and files == {}
    assert row["message"] == "the child process exited with status 3: boom"


def test_a_forked_point_is_its_own_session_with_the_tasks_tmpdir(tmp_path):
    marker = tmp_path / "said"
    task = tmp_path / "task.pkl"
    task.write_bytes(pickle.dumps(_Code(
        f"import os, tempfile; open({str(marker)!r}, 'w').write("
        "f'{os.getsid(0) == os.getpid()} {tempfile.gettempdir()}'); os._exit(0)")))
    (tmp_path / "tmp").mkdir()
    p = pointproc.start(W.engine.CHILD_ENTRY, [task, tmp_path / "out", tmp_path], log=tmp_path / "log",
                        tmpdir=str(tmp_path / "tmp"), env=dict(os.environ))
    assert p.wait(timeout=30) == 0
    assert marker.read_text() == f"True {tmp_path / 'tmp'}"


def test_a_point_of_the_compiled_step_forks_from_the_template_with_numba(tmp_path, root):
    """numba switches the master to its compiled step for any run once imported, so only the
    points that use it anyway (>= 60,000 FMU-steps, from the sweep's estimate) fork from the
    template that preloads it; the others from the one without (their path unchanged)."""
    path = tmp_path / "two.toml"
    path.write_text(f'scenario = "{root / "scenarios" / "paper.toml"}"\n[[sweep]]\n'
                    'points = [{ "run.t_end" = 0.05 }, { "run.t_end" = 7.0 }]\n')
    spec = W.load(path)
    assert [W.engine.compiled_step(spec, k) for k in range(2)] == [False, True]   # 9 FMUs x 7,000 steps
    pool = W.engine.LocalPool()
    try:
        seen = {}
        for compiled in (False, True):
            marker = tmp_path / f"said{compiled}"
            task = tmp_path / f"task{compiled}.pkl"
            task.write_bytes(pickle.dumps(_Code(
                f"import os, sys; c = sys.modules.get('bipcons.orchestrator.compiled'); open({str(marker)!r}, 'w')"
                ".write(f\"{'numba' in sys.modules} {c and len(c._run.signatures)}\"); os._exit(0)")))
            p = pointproc.start(W.engine.CHILD_ENTRY, [task, tmp_path / "out", tmp_path], log=tmp_path / "log",
                                tmpdir=str(pool.scratch / "tmp"), env=dict(os.environ),
                                template=pool.template_for(compiled))
            assert p.wait(timeout=60) == 0
            seen[compiled] = marker.read_text()
        assert seen == {False: "False None", True: "True 1"}    # True: the compiled step loaded (WARM_COMPILED)
    finally:
        pool.close()
    assert not pool.scratch.exists()


def test_a_point_of_the_compiled_step_finds_its_machine_code_loaded(short, tmp_path, root):
    """The template with numba has loaded the compiled step for the argument types the master
    passes (pointproc.WARM_COMPILED): a real compiled run in a point forked from it uses that
    specialisation and loads or compiles no other (before, every point loaded it: 0.4 s). When
    every point needs it, the sweep's template becomes that template (Template.upgrade) rather
    than a second one starting."""
    spec, blob = short
    fmus = tmp_path / "fmus"          # written by the fixture (run_fmus)
    marker, task = tmp_path / "said.json", tmp_path / "task.pkl"
    task.write_bytes(pickle.dumps(_Code(f"""
import json, os, bipcons
from bipcons.orchestrator import compiled as C
made, init = [], C.CompiledStep.__init__     # (exec's locals: bound as defaults, not closed over)
C.CompiledStep.__init__ = lambda self, *a, made=made, init=init: (made.append(1), init(self, *a))[1]
before = [str(s) for s in C._run.signatures]
sc = bipcons.load({str(root / "scenarios" / "paper.toml")!r})
r = bipcons.cosimulate(sc.replace(t_end=0.05), h=1e-3, fmu_dir={str(fmus)!r})
open({str(marker)!r}, "w").write(json.dumps([before, [str(s) for s in C._run.signatures], len(made), len(r.t)]))
os._exit(0)""")))
    pool = W.engine.LocalPool()
    try:
        first = pool.template.proc.pid
        pool.prepare([True, True])      # every point compiled: the template started becomes the one with numba
        assert pool.template_for(True).proc.pid == first and pool.template is pool.compiled
        p = pointproc.start(W.engine.CHILD_ENTRY, [task, tmp_path / "out", tmp_path], log=tmp_path / "log",
                            tmpdir=str(pool.scratch / "tmp"), env=dict(os.environ), template=pool.template_for(True))
        assert p.wait(timeout=120) == 0, (tmp_path / "log").read_text()
        with pytest.raises(OSError, match="every point was to use the compiled step"):
            pool.template_for(False)
    finally:
        pool.close()
    import json
    before, after, made, samples = json.loads(marker.read_text())
    assert made == 1 and samples > 1               # the run used the compiled step
    assert len(before) == 1 and after == before    # loaded in the template, the one the step used


def test_a_point_ends_when_its_template_does(tmp_path):
    """The worker is gone (its template's input closes): the template exits, and the point in
    flight ends itself (its watchdog follows its parent), as a killed worker's child does."""
    task = tmp_path / "t" / "task.pkl"      # the point removes this folder when it ends
    task.parent.mkdir()
    task.write_bytes(pickle.dumps(_Code("import time; time.sleep(60)")))
    helper = subprocess.Popen([sys.executable, "-c", f"""
import sys, time
from bipcons.sweep import pointproc
p = pointproc.start("bipcons.sweep.engine:child_main", [{str(task)!r}, {str(tmp_path / 'out')!r}, {str(tmp_path)!r}],
                    log={str(tmp_path / 'log')!r}, tmpdir={str(tmp_path)!r}, env={{}})
print(p.pid, pointproc._templates[0].proc.pid, flush=True)
time.sleep(60)
"""], stdout=subprocess.PIPE, text=True)
    try:
        point, template = map(int, helper.stdout.readline().split())
        assert psutil.pid_exists(point) and psutil.pid_exists(template)
    finally:
        helper.kill()          # as a worker is killed: no clean-up code runs in it
        helper.wait()
    t0 = time.monotonic()
    for pid in (template, point):
        try:
            psutil.Process(pid).wait(timeout=5)
        except psutil.NoSuchProcess:
            pass
        except psutil.TimeoutExpired:
            q = psutil.Process(pid)
            pytest.fail(f"process {pid} ({'template' if pid == template else 'point'}, "
                        f"{q.status()}, parent {q.ppid()}, threads {q.num_threads()}) still "
                        f"runs after its worker was killed")
    assert time.monotonic() - t0 < 3.0     # its watchdog looks every 0.2 s; a loaded machine
