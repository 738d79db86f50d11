"""Interrupts (issue 7): signals only set a flag; the master stops at a recorded communication
point, the reference between chunks; the CLI writes the partial results as a whole and exits
128 + the signal. Unit tests of the mechanism, the master with mock slaves, the reference, then
timed signals at random moments of short ``bipcons run`` / ``reference`` processes."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bipcons import interrupt
from bipcons.errors import Interrupted, SimulationError
from bipcons.orchestrator.execution import Execution
from bipcons.orchestrator.observers import Recorder


# --------------------------------------------------------------------------- the mechanism
def test_deferred_records_signals_and_restores_the_handlers():
    before = {s: signal.getsignal(s) for s in interrupt.SIGNALS}
    with interrupt.deferred():
        assert interrupt.requested() is None
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        assert interrupt.requested() == signal.SIGTERM        # the first one counts
    assert {s: signal.getsignal(s) for s in interrupt.SIGNALS} == before
    assert interrupt.requested() is None and interrupt.last_signal() == signal.SIGTERM
    with interrupt.deferred():
        assert interrupt.requested() is None                  # cleared on entry


def test_an_ignored_signal_stays_ignored():
    saved = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with interrupt.deferred():
            os.kill(os.getpid(), signal.SIGHUP)
            assert interrupt.requested() is None
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, saved)


def test_third_signal_escapes_only_when_nothing_polls_and_nothing_is_written():
    with interrupt.deferred():
        for _ in range(5):                     # polled just now: only recorded
            interrupt.requested()
            os.kill(os.getpid(), signal.SIGINT)
        assert interrupt.requested() == signal.SIGINT
    with interrupt.deferred():
        with interrupt.shielded():             # a write: only recorded
            for _ in range(5):
                os.kill(os.getpid(), signal.SIGINT)
    with interrupt.deferred():                 # seen by a poll: the run is stopping
        os.kill(os.getpid(), signal.SIGINT)
        assert interrupt.requested() == signal.SIGINT
        time.sleep(interrupt.STALE_POLL + 0.1)
        for _ in range(5):
            os.kill(os.getpid(), signal.SIGINT)
    with interrupt.deferred():                 # no poll yet, no write: the third one escapes
        with pytest.raises(KeyboardInterrupt):
            for _ in range(3):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)


@pytest.mark.parametrize("where", ["made", "inside"])
def test_a_temporary_directory_of_immediate_work_is_gone_whenever_the_signal_comes(where, tmp_path, monkeypatch):
    """A signal right after ``mkdtemp`` returned (before the ``with`` that removes the folder;
    SIGTERM during build-fmus left bipcons_build_* behind so) or inside the block: Stop is
    raised and the folder is gone, while the traceback (which keeps a TemporaryDirectory made
    outside the shield, and its finalizer, alive) is still held."""
    import tempfile
    real = tempfile.mkdtemp

    def mkdtemp(*a, **kw):
        name = real(*a, **kw)
        if where == "made":
            os.kill(os.getpid(), signal.SIGTERM)
        return name
    monkeypatch.setattr(tempfile, "mkdtemp", mkdtemp)
    with interrupt.deferred(), interrupt.immediate():
        with pytest.raises(interrupt.Stop) as stopped:
            with interrupt.temporary_directory(prefix="bipcons_t_", dir=tmp_path) as d:
                assert os.path.isdir(d)
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1)
        assert stopped.value.signal == signal.SIGTERM
        assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    with interrupt.temporary_directory(dir=tmp_path) as d:      # outside deferred: a plain one
        assert os.path.isdir(d)
    assert list(tmp_path.iterdir()) == []


def test_exit_status_and_names():
    assert [interrupt.exit_status(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)] \
        == [130, 143, 129]
    assert interrupt.signal_name(signal.SIGTERM) == "SIGTERM"


# --------------------------------------------------------------------------- the master
class Counter:
    """A mock slave: output ``y`` = steps done; sends itself a signal at step ``signal_at``."""

    name, inputs, outputs, n_feedthrough = "src", (), ("y",), 0

    def __init__(self, signal_at):
        self.k, self.signal_at = 0, signal_at

    def instantiate(self): ...
    def enter_initialization(self, t0): ...
    def exit_initialization(self): ...
    def terminate(self): ...
    def free(self): ...
    def log_tail(self): return ""
    def set_inputs(self): return 0
    def get_feedthrough(self): return 0

    def bind(self, outputs, inputs):
        self.out = outputs

    def get_outputs(self):
        self.out[0] = self.k
        return 0

    def do_step(self, t, h, _flag):
        self.k += 1
        if self.k == self.signal_at:
            os.kill(os.getpid(), signal.SIGINT)
        return 0


@pytest.mark.parametrize("signal_at, every", [(37, 10), (40, 10), (1, 7), (5, 1)])
def test_master_stops_at_the_next_recorded_point(signal_at, every):
    rec = Recorder(["src.y"], every=every, capacity=1000)
    ex = Execution([Counter(signal_at)], [], h=0.01, observers=[rec])
    with interrupt.deferred(), ex, pytest.raises(Interrupted) as info:
        ex.run_until(1000)
    e = info.value
    k_stop = -(-signal_at // every) * every             # the next multiple of every
    assert (e.signal, ex.k) == (signal.SIGINT, k_stop)
    assert e.time == pytest.approx(k_stop * 0.01, abs=1e-12)
    assert str(e) == f"interrupted by SIGINT at t = {k_stop * 0.01:.3f} s"
    assert rec.t[rec.n - 1] == e.time and rec.column("src.y")[-1] == k_stop
    assert isinstance(e, SimulationError)


# --------------------------------------------------------------------------- the reference
def test_reference_stops_between_chunks(paper_scenario, monkeypatch):
    from bipcons import reference as R
    calls = {"n": 0}

    def fake():
        calls["n"] += 1
        return signal.SIGTERM if calls["n"] > 2 else None
    monkeypatch.setattr(interrupt, "requested", fake)
    with pytest.raises(Interrupted) as info:
        R.simulate(paper_scenario, t_end=30.0)
    res = info.value.result
    assert res.status == "interrupted" and info.value.signal == signal.SIGTERM
    assert 0 < res.t[-1] < 30.0 and res.t[-1] == info.value.time == res.meta["t_reached"]
    assert res.message == f"interrupted by SIGTERM at t = {res.t[-1]:.3f} s"
    monkeypatch.undo()
    full = R.simulate(paper_scenario, t_end=res.t[-1])      # the samples are the run's own
    np.testing.assert_array_equal(res.x, full.x)


def test_reference_chunks_aim_at_a_quarter_second():
    from bipcons.reference import CHUNK_WALL, _next_chunk
    assert _next_chunk(2000, CHUNK_WALL / 2, 10, 20000) == 4000
    assert _next_chunk(2000, CHUNK_WALL * 4, 10, 20000) == 500
    assert _next_chunk(2000, 0.0, 10, 20000) == 8000
    assert _next_chunk(2000, 100.0, 10, 20000) == 10            # never below one interval
    assert _next_chunk(10000, 1e-6, 10, 20000) == 20000         # never above the cap


# --------------------------------------------------------------------------- timed signals
def _run_and_signal(root, tmp_path, args, signum, delay, extra=0, *, after=None):
    """Start ``bipcons ARGS``, send ``signum`` ``delay`` s later (counted from when a file
    matching ``after`` appears in its TMPDIR, if given: the co-simulation's folder of extracted
    FMUs, so a slow start on a loaded machine cannot move the signal before the run), then
    ``extra`` more 0.05 s apart; (exit code, stderr)."""
    env = dict(os.environ, TMPDIR=str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir(exist_ok=True)
    p = subprocess.Popen([sys.executable, "-m", "bipcons.cli", *args], cwd=root, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if after is not None:
        deadline = time.monotonic() + 120
        while not list((tmp_path / "tmp").glob(after)) and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    time.sleep(delay)
    p.send_signal(signum)
    for _ in range(extra):                  # more signals while it stops and writes
        time.sleep(0.05)
        if p.poll() is None:
            p.send_signal(signum)
    err = p.communicate(timeout=120)[1]
    return p.returncode, err


def _check_partial(out, tmp_path, code, err, signum):
    import pyarrow.parquet as pq
    assert code == 128 + signum, err
    assert "Traceback" not in err
    meta = json.loads((out / "meta.json").read_text())
    t = pq.read_table(out / "timeseries.parquet").column("time").to_numpy()
    assert meta["status"] == "interrupted"
    assert len(t) == meta["n_samples"] and t[-1] == pytest.approx(meta["t_reached"], abs=1e-9)
    name = interrupt.signal_name(signum)
    assert err.strip().splitlines()[-1] == (
        f"bipcons: error: interrupted by {name} at t = {meta['t_reached']:.3f} s; partial "
        f"results (last sample t = {t[-1]:.3f} s) written to {out}")
    assert json.loads((out / "metrics.json").read_text())["status"] == "interrupted"
    assert not list((tmp_path / "tmp").glob("bipcons_run_*"))
    assert sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")) \
        == [f".{out.name}.lock"]                  # no temporary sibling left


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory, root):
    """Build the paper's FMUs once (so the timed runs start stepping quickly)."""
    from bipcons import orchestrator
    from bipcons.scenario import load
    d = tmp_path_factory.mktemp("fmus")
    orchestrator.build_fmus(load(root / "scenarios" / "paper.toml"), d)
    return d


@pytest.mark.parametrize("signum, extra", [(signal.SIGINT, 0), (signal.SIGINT, 4),
                                           (signal.SIGTERM, 0), (signal.SIGTERM, 0),
                                           (signal.SIGHUP, 0)],
                         ids=["int", "int_repeated", "term", "term_again", "hup"])
def test_signal_at_a_random_moment_of_a_run(signum, extra, root, tmp_path, fmu_dir):
    out = tmp_path / "out"
    # a random moment of the stepping: 1-2.5 s after the FMUs are extracted (the 60 s run
    # steps for about 5 s here)
    delay = random.Random(hash((signum, extra)) & 0xFFFF).uniform(1.0, 2.5)
    code, err = _run_and_signal(root, tmp_path, ["run", "scenarios/paper.toml", "--out", out,
                                                 "--t-end", "60", "--no-plots", "--no-progress",
                                                 "--fmu-dir", fmu_dir], signum, delay, extra,
                                after="bipcons_run_*")
    _check_partial(out, tmp_path, code, err, signum)


def test_sigterm_during_a_reference_run_keeps_the_partial_results(root, tmp_path):
    out = tmp_path / "ref"
    code, err = _run_and_signal(root, tmp_path, ["reference", "scenarios/paper.toml", "--out",
                                                 out, "--t-end", "1000", "--no-plots"],
                                signal.SIGTERM, 4.0)
    _check_partial(out, tmp_path, code, err, signal.SIGTERM)
