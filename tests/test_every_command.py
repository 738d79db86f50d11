"""Every command held to the run's standard (issue 14): stability, report, export and build-fmus
check and lock ``--out`` before any work, refuse foreign files, write aside and swap in, name
the path of every failure, stop on SIGINT/SIGTERM/SIGHUP with 128 + the signal and one line,
leave no temporary folder, refuse late-found bad values (a delay of 1e9 steps) up front, and
announce long runs with an estimate. Each case of the issue, with its exact message."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bipcons.errors import OutputError
from bipcons.outdir import EXPORT, FMUS, STABILITY, SWEEP, OutputDir, folder_lock, safe_name

ROOT = Path(__file__).resolve().parents[1]
P = ROOT / "scenarios" / "paper.toml"
GIB = 2**30


@pytest.fixture()
def bipcons(cli_inprocess, monkeypatch):
    monkeypatch.chdir(ROOT)
    return cli_inprocess


def _scenario(tmp_path, name="s.toml", **replace) -> Path:
    text = P.read_text()
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new, 1)
    path = tmp_path / name
    path.write_text(text)
    return path


def _with_name(tmp_path, name: str) -> Path:
    return _scenario(tmp_path, **{'name = "paper"': f"name = {name}"})


def _files(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


# --------------------------------------------------------------------------- safe names
@pytest.mark.parametrize("name, file", [
    ("paper", "paper"), ("../../escaped", "_.._escaped"), ("/abs/path", "_abs_path"),
    ("a\\b", "a_b"), ("...hidden", "hidden"), ("Versuch ä (2)", "Versuch_ä_2_"),
    ("x" * 300, "x" * 100)])
def test_safe_name_never_leaves_the_folder(name, file):
    assert safe_name(name) == file
    assert "/" not in safe_name(name) and not safe_name(name).startswith(".")


@pytest.mark.parametrize("name, message", [
    ("pa\x00per", "s.toml: name: 'pa\\x00per' holds the control character U+0000; it cannot "
                  "name a file: use letters, digits and . _ -"),
    ("a\x1fb", "s.toml: name: 'a\\x1fb' holds the control character U+001F; it cannot name a "
               "file: use letters, digits and . _ -"),
    ("../..", "s.toml: name: '../..' has no letter or digit to name a file with")])
def test_unsafe_names_are_refused_in_one_line(name, message):
    with pytest.raises(OutputError) as e:
        safe_name(name, where="s.toml: name")
    assert str(e.value) == message


@pytest.mark.parametrize("toml_name, file", [('"../../escaped"', "_.._escaped.ssp"),
                                              ('"/abs/path"', "_abs_path.ssp")])
def test_export_writes_inside_out_whatever_the_name(toml_name, file, tmp_path, bipcons):
    """The issue: ``name = "../../escaped"`` wrote ``../../escaped.ssp``, ``"/abs/path"``
    wrote there. Now the archive is ``OUT/<safe name>.ssp`` and nothing else appears."""
    scen = _with_name(tmp_path, toml_name)
    out = tmp_path / "a" / "b" / "out"
    before = sorted(p for p in tmp_path.rglob("*") if p.suffix == ".ssp")
    assert bipcons("export", scen, "--out", out) == (0, [])
    after = sorted(p for p in tmp_path.rglob("*") if p.suffix == ".ssp")
    assert before == [] and after == [out / file]
    assert not Path("/abs/path.ssp").exists()
    assert sorted(p.name for p in out.iterdir()) == [file]    # no temporary left beside it


def test_export_of_a_name_holding_nul_is_one_line_before_any_work(tmp_path, bipcons,
                                                                   monkeypatch):
    import bipcons.fmus.build as B
    monkeypatch.setattr(B, "build_fmu", lambda *a, **k: pytest.fail("built an FMU"))
    scen = _with_name(tmp_path, '"pa\\u0000per"')
    code, lines = bipcons("export", scen, "--out", tmp_path / "out")
    assert (code, lines) == (2, [f"bipcons: error: {scen}: name: 'pa\\x00per' holds the control "
                                 "character U+0000; it cannot name a file: use letters, digits "
                                 "and . _ -"])
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- --out checked first
def test_stability_out_in_proc_fails_before_computing(bipcons, monkeypatch):
    """The issue: ``stability --out /proc/x`` computed for 286 s, then exited 2."""
    import bipcons.stability as S
    monkeypatch.setattr(S, "analyse", lambda *a, **k: pytest.fail("computed"))
    code, lines = bipcons("stability", P, "--out", "/proc/x")
    assert (code, lines) == (2, ["bipcons: error: --out /proc/x: cannot create the lock file "
                                 "/proc/.x.lock: No such file or directory"])


@pytest.mark.parametrize("command, layout, planted, listed", [
    ("stability", STABILITY, {"stability.json": '{"mine": true}'},
     "stability.json: no h, c, rho"),
    ("stability", STABILITY, {"notes.txt": "mine"}, "notes.txt"),
    ("export", EXPORT, {"paper.ssp": "not a zip"}, "paper.ssp: not a zip archive"),
    ("build-fmus", FMUS, {"thesis.tex": "mine"}, "thesis.tex")])
def test_foreign_files_are_refused_and_kept(command, layout, planted, listed, tmp_path,
                                            bipcons):
    out = tmp_path / "out"
    out.mkdir()
    for name, text in planted.items():
        (out / name).write_text(text)
    before = _files(out)
    code, lines = bipcons(command, P, "--out", out)
    how = ("bipcons replaces its output folder as a whole" if not layout.in_place else
           f"bipcons {layout.what} writes only its own files there")
    assert (code, lines) == (2, [f"bipcons: error: --out {out}: holds files bipcons did not "
                                 f"write ({listed}); {how}: choose a new or empty folder"])
    assert _files(out) == before


def test_a_second_writer_of_a_stability_folder_fails_at_once(tmp_path, bipcons):
    out = tmp_path / "st"
    with OutputDir(out, STABILITY):
        t0 = time.monotonic()
        code, lines = bipcons("stability", P, "--out", out, "--h", "0.001", "--c", "1")
        assert time.monotonic() - t0 < 10
    assert (code, lines) == (2, [f"bipcons: error: --out {out}: another bipcons process is "
                                 f"writing there (it holds {tmp_path / '.st.lock'}); wait for "
                                 "it or choose another folder"])


def test_stability_replaces_its_folder_as_a_whole(tmp_path, bipcons):
    """The issue: ``stability --no-plots`` into an old folder left the old chart beside the
    new json."""
    out = tmp_path / "st"
    assert bipcons("stability", P, "--out", out, "--h", "0.001,0.002", "--c", "1,2")[0] == 0
    assert sorted(p.name for p in out.iterdir()) == ["stability.json", "stability_chart.png"]
    assert bipcons("stability", P, "--out", out, "--h", "0.003", "--c", "1",
                   "--no-plots")[0] == 0
    assert sorted(p.name for p in out.iterdir()) == ["stability.json"]
    assert json.loads((out / "stability.json").read_text())["h"] == [0.003]


def test_a_failed_stability_write_names_the_path_and_keeps_the_previous(tmp_path, bipcons,
                                                                        monkeypatch):
    """The issue: on a full disk ``stability.json`` became 4096 bytes of broken JSON and the
    message had no path."""
    import bipcons.stability as S
    out = tmp_path / "st"
    assert bipcons("stability", P, "--out", out, "--h", "0.001", "--c", "1", "--no-plots")[0] == 0
    before = _files(out)

    def full(self, folder, *, plot=True):
        (Path(folder) / "stability.json").write_text('{"h": [0.0')
        raise OSError(errno.ENOSPC, "No space left on device", str(Path(folder) / "stability.json"))
    monkeypatch.setattr(S.StabilityResult, "write", full)
    import bipcons.outdir as O
    monkeypatch.setattr(O, "_unique", lambda: f"{os.getpid()}-0000abcd")
    code, lines = bipcons("stability", P, "--out", out, "--h", "0.002", "--c", "1")
    tmp = tmp_path / f".st.tmp-{os.getpid()}-0000abcd"
    assert (code, lines) == (2, [f"bipcons: error: cannot write the results to {out} "
                                 f"({tmp / 'stability.json'}): No space left on device; {out} was "
                                 "left as it was"])
    assert _files(out) == before and not tmp.exists()


def test_a_failed_report_write_names_the_path_and_keeps_the_previous(tmp_path, bipcons,
                                                                     monkeypatch):
    import bipcons.outdir as O
    out = tmp_path / "st"
    assert bipcons("stability", P, "--out", out, "--h", "0.001", "--c", "1", "--no-plots")[0] == 0
    assert bipcons("report", out)[0] == 0
    page = (out / "report.html").read_bytes()

    def full(path, data):
        O._part(Path(path)).write_text(str(data)[:100])
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(O, "write_atomic", full)
    code, lines = bipcons("report", out)
    assert (code, lines) == (2, [f"bipcons: error: cannot write {out / 'report.html'}: No space "
                                 "left on device; the previous file (if any) was left as it was"])
    assert (out / "report.html").read_bytes() == page
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "stability.json"]


def test_report_refuses_to_overwrite_a_file_it_did_not_write(tmp_path, bipcons):
    out = tmp_path / "st"
    assert bipcons("stability", P, "--out", out, "--h", "0.001", "--c", "1", "--no-plots")[0] == 0
    mine = tmp_path / "notes.html"
    mine.write_text("<html>my notes</html>")
    code, lines = bipcons("report", out, "--out", mine)
    assert (code, lines) == (2, [f"bipcons: error: --out {mine}: exists and bipcons did not write "
                                 "it (not a page bipcons wrote); choose another file name"])
    assert mine.read_text() == "<html>my notes</html>"


def test_build_fmus_writes_only_fmus_and_their_sidecars(tmp_path, bipcons):
    out = tmp_path / "fmus"
    code, lines = bipcons("build-fmus", P, "--out", out)
    assert code == 0 and lines == []
    names = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    fmus = [n for n in names if n.endswith(".fmu")]    # leader, plant, follower with 1 and 2
    assert len(fmus) == 4 and names == sorted(fmus + [f + ".sha256" for f in fmus])
    assert bipcons("build-fmus", P, "--out", out)[0] == 0          # a second time: reused


# --------------------------------------------------------------------------- late checks up front
def test_run_delay_two_to_the_63_is_one_line(tmp_path, bipcons, monkeypatch):
    """The issue: ``run --delay 9223372036854775807`` ended in ``ValueError: array is too
    big``."""
    from bipcons import budget
    monkeypatch.setattr(budget, "available_memory", lambda: 10**9)
    code, lines = bipcons("run", P, "--out", tmp_path / "o", "--delay", "9223372036854775807")
    assert (code, lines) == (2, [
        "bipcons: error: --delay 9223372036854775807 steps: the delayed links would need about "
        "1.33e+09 TB of memory (18 connections x 9,223,372,036,854,775,807 steps x 8 bytes) but "
        "about 1 GB is available; a delay counts whole communication steps"])
    assert not (tmp_path / "o").exists()


def test_run_delay_1e9_blames_the_delay_not_the_horizon(tmp_path, bipcons, monkeypatch):
    """The issue: ``--delay 1e9`` blamed ``--t-end``/``--output-interval``."""
    from bipcons import budget
    monkeypatch.setattr(budget, "available_memory", lambda: 10**9)
    code, lines = bipcons("run", P, "--out", tmp_path / "o", "--delay", "1000000000",
                          "--t-end", "1")
    assert (code, lines) == (2, [
        "bipcons: error: --delay 1000000000 steps: the delayed links would need about 144 GB of "
        "memory (18 connections x 1,000,000,000 steps x 8 bytes) but about 1 GB is available; a "
        "delay counts whole communication steps"])


def test_stability_with_a_delay_of_1e9_steps_is_refused_before_computing(tmp_path, bipcons,
                                                                          monkeypatch):
    import bipcons.stability as S
    from bipcons import budget
    monkeypatch.setattr(budget, "available_memory", lambda: 10**9)
    monkeypatch.setattr(S, "analyse", lambda *a, **k: pytest.fail("computed"))
    scen = _scenario(tmp_path, **{"divergence_bound = 1e6": "divergence_bound = 1e6\n"
                                                           "delay = 1000000000"})
    code, lines = bipcons("stability", scen, "--out", tmp_path / "st")
    assert (code, lines) == (2, [
        "bipcons: error: communication.delay = 1000000000 steps: the stability analysis' step "
        "map would have 10,000,000,030 states (one per delayed sample) and need about "
        "2.4e+09 TB of memory but about 1 GB is available; a delay counts whole communication "
        "steps"])
    assert not (tmp_path / "st").exists()


def test_a_delay_that_fits_still_runs(tmp_path, bipcons):
    code, _ = bipcons("run", P, "--out", tmp_path / "o", "--delay", "3", "--t-end", "0.05",
                      "--no-plots")
    assert code == 0
    assert json.loads((tmp_path / "o" / "meta.json").read_text())["links"]


# --------------------------------------------------------------------------- time estimates
def _ring(tmp_path, n: int) -> Path:
    """The paper's agents on a ring of ``n`` followers (no faults)."""
    import re
    src = P.read_text()
    head, rest = src.split("\n[graph]\n")[0], src.split("\n[gains]\n")[1]
    graph = (f"[graph]\nn_followers = {n}\nedges = ["
             + ", ".join(f"{{from = {i}, to = {i % n + 1}, weight = 1.0}}" for i in range(1, n + 1))
             + "]\npinning = [" + ", ".join("1.0" if i == 0 else "0.0" for i in range(n)) + "]\n")
    rest = re.sub(r"\[\[faults\]\].*?(?=\[initial\])", "", "[gains]\n" + rest, flags=re.S)
    rest = re.sub(r"x = \[\[2.0.*\]\]", "x = [" + ", ".join("[1.0, -1.0]" for _ in range(n)) + "]",
                  rest)
    path = tmp_path / f"ring{n}.toml"
    path.write_text(head + "\n" + graph + "\n" + rest)
    return path


def test_a_long_run_prints_its_estimate_before_it_starts(tmp_path, bipcons, monkeypatch):
    """The issue: 500 followers over 100 s (about 80 minutes) started with no estimate."""
    import bipcons.api as A
    from bipcons.errors import SimulationError

    def stop(*a, **k):
        raise SimulationError("stopped by the test before anything ran")
    monkeypatch.setattr(A, "cosimulate", stop)
    code, lines = bipcons("run", _ring(tmp_path, 500), "--out", tmp_path / "o")
    assert code == 2 and lines == [
        "run: estimated 24 min (100,000 steps x 1001 FMUs x 14.1 us per FMU-step, measured by "
        "bench/cosim.py), memory about 1.92 GB, disk about 486 MB",
        "bipcons: error: stopped by the test before anything ran"]


def test_a_short_run_prints_no_estimate(tmp_path, bipcons, monkeypatch):
    import bipcons.api as A
    from bipcons.errors import SimulationError
    monkeypatch.setattr(A, "cosimulate", lambda *a, **k: (_ for _ in ()).throw(
        SimulationError("stopped")))
    assert bipcons("run", P, "--out", tmp_path / "o") == (2, ["bipcons: error: stopped"])


def test_a_long_reference_prints_its_estimate(tmp_path, bipcons, monkeypatch):
    """The issue: ``t_end = 1e5`` (hours, 16 GB) started with no estimate of the time."""
    import bipcons.api as A
    from bipcons import budget
    from bipcons.errors import SimulationError
    monkeypatch.setattr(budget, "available_memory", lambda: 64 * GIB)
    monkeypatch.setattr(A, "simulate", lambda *a, **k: (_ for _ in ()).throw(
        SimulationError("stopped")))
    scen = _scenario(tmp_path, **{"t_end = 100.0 ": "t_end = 1e5 "})
    code, lines = bipcons("reference", scen, "--out", tmp_path / "o")
    assert code == 2 and lines == [
        "reference: estimated 14 min (100,000,000 RK4 steps x 4 followers x 2.1 us, measured by "
        "bench/reference.py), memory about 16.3 GB, disk about 4.09 GB",
        "bipcons: error: stopped"]


# --------------------------------------------------------------------------- signals
_SLOW = {   # what a command does for a long time, made long and observable
    "stability": "import bipcons.stability as M; name = 'analyse'",
    "report": "import bipcons.report as M; name = 'render'",
    "export": "import bipcons.export as M; name = 'system'",
}


def _slow_command(tmp_path, command: str, argv: list) -> subprocess.Popen:
    """``bipcons COMMAND ARGV`` in a child whose long step (``_SLOW``) first touches a file
    and then sleeps: the test signals it there, in the middle of its work."""
    ready = tmp_path / "ready"
    code = textwrap.dedent(f"""
        import pathlib, time
        {_SLOW[command]}
        real = getattr(M, name)
        def slow(*a, **k):
            pathlib.Path({str(ready)!r}).touch()
            time.sleep(60)
            return real(*a, **k)
        setattr(M, name, slow)
        from bipcons.cli import main
        main({[command, *map(str, argv)]!r})
    """)
    p = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, TMPDIR=str(tmp_path / "tmp")))
    (tmp_path / "tmp").mkdir(exist_ok=True)
    deadline = time.monotonic() + 120
    while not ready.exists():
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.02)
    return p


@pytest.mark.parametrize("command, sig", [("stability", signal.SIGTERM),
                                          ("report", signal.SIGTERM),
                                          ("export", signal.SIGTERM),
                                          ("stability", signal.SIGINT),
                                          ("report", signal.SIGHUP)])
def test_a_signal_stops_a_command_at_once_with_its_status(command, sig, tmp_path, root):
    """The issue: SIGTERM on stability, export, report died silently, with no status."""
    out = tmp_path / "out"
    if command == "report":
        subprocess.run([sys.executable, "-m", "bipcons.cli", "stability", str(P), "--out",
                        str(out), "--h", "0.001", "--c", "1", "--no-plots"], cwd=root,
                       check=True, capture_output=True)
        argv = [out]
    else:
        argv = [P, "--out", out]
    before = _files(out) if out.exists() else None
    p = _slow_command(tmp_path, command, argv)
    t0 = time.monotonic()
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    name = signal.Signals(sig).name
    assert p.returncode == 128 + sig and time.monotonic() - t0 < 2, err
    assert err.strip().splitlines() == [f"bipcons: error: {command}: interrupted by {name}; "
                                        "nothing was written"]
    assert (_files(out) if out.exists() else None) == before
    assert list((tmp_path / "tmp").iterdir()) == []


@pytest.mark.parametrize("command", ["build-fmus", "export"])
def test_sigterm_during_an_fmu_build_leaves_no_build_folder(command, tmp_path, root):
    """The issue: SIGTERM during export or build-fmus died silently and left bipcons_build_*
    in TMPDIR. The signal is sent while the build folder exists (a fresh FMU cache)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out, cache = tmp_path / "out", tmp_path / "cache"
    argv = [sys.executable, "-m", "bipcons.cli", command, str(P), "--out", str(out)]
    if command == "export":
        argv += ["--fmu-dir", str(cache)]
    p = subprocess.Popen(argv, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=dict(os.environ, TMPDIR=str(tmp),
                                             BIPCONS_FMU_CACHE=str(cache)))
    deadline = time.monotonic() + 120
    while not list(tmp.glob("bipcons_build_*")):
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    left = {"build-fmus": "every FMU in the folder is complete (the one being built was "
                          "discarded)", "export": "nothing was written"}[command]
    assert p.returncode == 143, err
    assert err.strip().splitlines()[-1] == (f"bipcons: error: {command}: interrupted by SIGTERM; "
                                            f"{left}")
    assert list(tmp.iterdir()) == []
    for folder in (out, cache):           # no part file; every FMU there is whole
        for f in (folder.iterdir() if folder.exists() else ()):
            assert not f.name.startswith(".") or f.name.endswith(".lock"), f
            if f.suffix == ".fmu":
                from bipcons.fmus.build import verify
                assert verify(f) == ""


def test_a_signal_while_writing_is_only_recorded_and_said(tmp_path, bipcons, monkeypatch):
    """A signal during the (shielded) write: the complete results are written, exit 128 +
    the signal, one line saying so."""
    import bipcons.stability as S
    from bipcons import interrupt
    real = S.StabilityResult.write

    def write(self, folder, *, plot=True):
        os.kill(os.getpid(), signal.SIGTERM)     # lands inside the shielded write
        return real(self, folder, plot=plot)
    monkeypatch.setattr(S.StabilityResult, "write", write)
    out = tmp_path / "st"
    code, lines = bipcons("stability", P, "--out", out, "--h", "0.001", "--c", "1", "--no-plots")
    assert code == 143 and lines[-1] == ("bipcons: error: interrupted by SIGTERM while writing; "
                                         f"the complete analysis was written to {out}")
    assert json.loads((out / "stability.json").read_text())["h"] == [0.001]
    assert interrupt.requested() is None


def test_folder_lock_is_the_lock_of_run_and_sweep(tmp_path):
    out = tmp_path / "o"
    with OutputDir(out, SWEEP):
        assert folder_lock(out) == tmp_path / ".o.lock"
        with pytest.raises(OutputError, match="another bipcons process is writing there"):
            OutputDir(out).open()


def test_a_signal_ignored_from_the_start_stays_ignored(root):
    """``nohup`` starts a process with SIGHUP ignored (a background job of a shell without job
    control: SIGINT too); the process sees that as the int 1, which ``deferred`` used to take
    for a handler of its own and replace: SIGHUP then stopped a run under nohup."""
    code = ("import os, signal\nfrom bipcons import interrupt\nwith interrupt.deferred():\n"
            "    os.kill(os.getpid(), signal.SIGHUP)\n    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    print(interrupt.requested(), signal.getsignal(signal.SIGHUP))")
    p = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                       preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN),
                       timeout=60)
    assert (p.returncode, p.stdout.split()) == (0, [str(int(signal.SIGTERM)), "1"]), p.stderr
