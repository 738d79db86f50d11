"""Issue 26, "the last open doors": the hostile corpus as tests, each with its exact message.

* every file bipcons writes follows one rule (:mod:`bipcons.outdir`): an existing file bipcons
  did not write is refused with one line naming it, a symbolic link is never written through,
  the source scenario is never overwritten, a look-alike sibling is never deleted, ``--write``
  is atomic; a refused command leaves nothing (no folder, parent or lock file);
* option values: click's usage errors are one line naming the option, values named by the
  option the user typed;
* resources: the stability grid counted before expansion, ``--workers`` capped, a
  ``--scheduler`` checked (address, TLS files, a live scheduler) before any work;
* a signal while the C loader compiles is an interrupt, and the compiler's temporary files
  live (and die) in bipcons' build folder.

The read-back corpus (FIFOs, /dev/zero, deep JSON, absurd shapes, ``stability --run`` of
another scenario) is in ``test_loaders.py``; the FMU cache in ``test_fmu_cache.py``; the
getters before initialisation in ``test_hosts.py``.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from bipcons import outdir as O
from bipcons.errors import OutputError

ROOT = Path(__file__).resolve().parents[1]
P = ROOT / "scenarios" / "paper.toml"
SWEEP = ROOT / "scenarios" / "paper-sweep.toml"


@pytest.fixture()
def bipcons(cli_inprocess, monkeypatch):
    monkeypatch.chdir(ROOT)
    return cli_inprocess


def _hash(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _no_design(monkeypatch):
    import bipcons.api as api
    monkeypatch.setattr(api, "design", lambda *a, **k: pytest.fail("designed"))


# --------------------------------------------------------------------------- design --write
def _write_target(tmp_path, kind):
    if kind == "user_file":
        (tmp_path / "notes.txt").write_text("my notes\n")
        return "notes.txt"
    if kind == "source":
        return "paper.toml"
    if kind == "symlink":
        (tmp_path / "notes.txt").write_text("my notes\n")
        (tmp_path / "link.toml").symlink_to("notes.txt")
        return "link.toml"
    if kind == "fifo":
        os.mkfifo(tmp_path / "pipe.toml")
        return "pipe.toml"
    if kind == "device":
        return "/dev/full"
    if kind == "folder":
        (tmp_path / "sub").mkdir()
        return "sub"
    return ""


WRITE_CASES = [
    ("user_file", "--write notes.txt: exists and bipcons did not write it (its first line is not "
                  "the header bipcons design writes); choose another file name"),
    ("source", "--write paper.toml: is the scenario file paper.toml this command reads; bipcons "
               "never overwrites its input: give another file name"),
    ("symlink", "--write link.toml: is a symbolic link (to notes.txt); bipcons never writes "
                "through one: give the file's own name"),
    ("fifo", "--write pipe.toml: is a FIFO (named pipe); bipcons writes only regular files"),
    ("device", "--write /dev/full: is a character device; bipcons writes only regular files"),
    ("folder", "--write: File 'sub' is a directory (see bipcons design --help)"),
    ("empty", "--write '': is not a file name"),
]


@pytest.mark.parametrize("kind, message", WRITE_CASES, ids=[c[0] for c in WRITE_CASES])
def test_design_write_refuses_before_any_work(kind, message, tmp_path, cli_inprocess, monkeypatch):
    """The issue: --write replaced a user's file, the source scenario, wrote through a symlink,
    hung on a FIFO, said "No space left on device" or ". : Is a directory" without the path."""
    _no_design(monkeypatch)
    (tmp_path / "paper.toml").write_text(P.read_text())
    monkeypatch.chdir(tmp_path)
    target = _write_target(tmp_path, kind)
    before = {p.name: _hash(p) for p in tmp_path.iterdir() if p.is_file() and not p.is_symlink()}
    t0 = time.perf_counter()
    code, lines = cli_inprocess("design", "paper.toml", "--h", "0.002", "--write", target)
    assert (code, lines) == (2, [f"bipcons: error: {message}"])
    assert time.perf_counter() - t0 < 5
    assert {p.name: _hash(p) for p in tmp_path.iterdir() if p.is_file() and not p.is_symlink()} == before


def test_a_refused_write_creates_no_folder(tmp_path, cli_inprocess, monkeypatch):
    """A design that fails leaves no parent folder of --write behind."""
    import bipcons.api as api
    from bipcons.errors import DesignError

    def infeasible(*a, **k):
        raise DesignError("infeasible")
    monkeypatch.setattr(api, "design", infeasible)
    code, lines = cli_inprocess("design", P, "--h", "0.002", "--write", tmp_path / "a" / "b" / "x.toml")
    assert (code, lines) == (2, [f"bipcons: error: {P}: gains.design: infeasible"])
    assert list(tmp_path.iterdir()) == []


def _designed(tmp_path) -> Path:
    p = tmp_path / "mine.toml"
    p.write_text("# Scenario 'paper_h2ms' written by bipcons design from paper.toml:\nname = 'x'\n")
    return p


def test_a_file_design_wrote_is_replaced_atomically(tmp_path, monkeypatch):
    """Replacing a file design wrote is allowed; on a full disk the old file stays whole (was: a
    4096-byte fragment in its place) and no part file is left."""
    import errno

    from bipcons.api import written_by_design
    p = _designed(tmp_path)
    old = p.read_bytes()
    with O.OutputFile(p, check=written_by_design, option="--write") as f:
        f.write("# Scenario 'x' written by bipcons design from y:\nnew\n")
    assert p.read_text().endswith("new\n")
    p.write_bytes(old)

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(O.os, "replace", full)
    with O.OutputFile(p, check=written_by_design, option="--write") as f:
        with pytest.raises(OutputError) as e:
            f.write("x" * 10_000)
    assert str(e.value) == (f"cannot write {p}: No space left on device; the previous file (if "
                            "any) was left as it was")
    assert p.read_bytes() == old and sorted(q.name for q in tmp_path.iterdir()) == ["mine.toml"]


def test_report_out_never_writes_through_a_link_or_into_a_special_file(tmp_path):
    """`report --out FILE` follows the same rule as --write (bipcons.outdir.OutputFile)."""
    page = tmp_path / "page.html"
    page.write_text("<!DOCTYPE html><meta name='generator' content='bipcons 1'>")
    (tmp_path / "link.html").symlink_to(page)
    with pytest.raises(OutputError) as e:
        O.OutputFile(tmp_path / "link.html").open()
    assert str(e.value) == (f"--out {tmp_path / 'link.html'}: is a symbolic link (to {page}); "
                            "bipcons never writes through one: give the file's own name")
    with pytest.raises(OutputError) as e:
        O.OutputFile("/dev/null").open()
    assert str(e.value) == "--out /dev/null: is a character device; bipcons writes only regular files"
    with O.OutputFile(page) as f:                 # a page bipcons wrote: replaced
        f.write("<!DOCTYPE html>new")
    assert page.read_text() == "<!DOCTYPE html>new"


def test_a_large_json_result_is_refused_before_it_is_read(tmp_path):
    from bipcons.results import META, ResultFileError, read_json
    big = tmp_path / "meta.json"
    with open(big, "wb") as fh:
        fh.truncate((64 << 20) + 1)               # sparse: no disk used
    with pytest.raises(ResultFileError) as e:
        read_json(big, META, what="meta.json")
    assert str(e.value) == f"{big}: is 64.0 MiB; a results file may be at most 64 MiB"


# --------------------------------------------------------------------------- output folders
def test_a_lookalike_sibling_is_never_deleted(tmp_path):
    """The issue: `run --out DIR` removed the user's `.DIR.tmp-2024/` (a backup). Only marked
    temporaries of bipcons are removed, whatever the name."""
    user = tmp_path / ".r.tmp-2024"
    user.mkdir()
    (user / "backup.txt").write_text("precious")
    alike = tmp_path / ".r.tmp-999999-0123abcd"       # our name, but no marker
    alike.mkdir()
    (alike / "backup.txt").write_text("precious")
    ours = tmp_path / ".r.tmp-999998-0123abce"
    ours.mkdir()
    (ours / O.MARKER).write_bytes(b"")
    with O.OutputDir(tmp_path / "r") as od:
        assert od.tmp is not None and (od.tmp / O.MARKER).is_file()
        od.commit(lambda f: (f / "meta.json").write_text('{"engine": "x", "versions": {}}'))
    assert (user / "backup.txt").read_text() == "precious"
    assert (alike / "backup.txt").read_text() == "precious"
    assert not ours.exists()
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["meta.json"]   # no marker


def _foreign_zip(path: Path, member: str, text: str = "<x/>"):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(member, text)


def _not_utf8_names(path: Path):
    """A zip whose member name is flagged UTF-8 (bit 11) but is not (was: UnicodeDecodeError)."""
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("SystemStructure\u00e9.ssd", "<x/>")          # flagged UTF-8: c3 a9
    data = path.read_bytes()
    assert data.count(b"\xc3\xa9") == 2
    path.write_bytes(data.replace(b"\xc3\xa9", b"\xff\xfe"))
    with pytest.raises(UnicodeDecodeError):
        zipfile.ZipFile(path)


def _folder(tmp_path, kind) -> tuple[str, list, str]:
    """(command line, expected entries listed, what) for a folder holding someone else's files."""
    mine = tmp_path / "mine"
    mine.mkdir()
    if kind == "run_names":
        for name in ("timeseries.csv", "report.html", "metrics.json"):
            (mine / name).write_text("mine")
        (mine / "plots").mkdir()
        return "run", ["metrics.json, plots, report.html without meta.json"], "replace"
    if kind == "stability_chart":
        (mine / "stability_chart.png").write_bytes(b"\x89PNG mine")
        return "stability", ["stability_chart.png without stability.json"], "replace"
    if kind == "symlink":
        (tmp_path / "elsewhere.json").write_text('{"engine": "x", "versions": {}}')
        (mine / "meta.json").symlink_to(tmp_path / "elsewhere.json")
        return "run", ["meta.json: a symbolic link"], "replace"
    if kind == "fifo_meta":
        os.mkfifo(mine / "meta.json")
        return "run", ["meta.json: is a FIFO (named pipe), not a file bipcons writes"], "replace"
    if kind == "fifo_ssp":
        os.mkfifo(mine / "paper.ssp")
        return "export", ["paper.ssp: a FIFO (named pipe), not an archive"], "export"
    if kind == "zero_sweep_json":
        (mine / "sweep.json").symlink_to("/dev/zero")
        (mine / "sweep.csv").write_text("point,status\n")
        return "sweep", ["sweep.json: a symbolic link"], "sweep"
    if kind == "fifo_sweep_json":
        os.mkfifo(mine / "sweep.json")
        return "sweep", ["sweep.json: is a FIFO (named pipe), not a file bipcons writes"], "sweep"
    if kind == "foreign_ssp":
        _foreign_zip(mine / "paper.ssp", "SystemStructure.ssd", '<ssd generationTool="other"/>')
        return "export", ["paper.ssp: its SystemStructure.ssd was not written by bipcons"], "export"
    if kind == "foreign_fmu":
        _foreign_zip(mine / "paper.fmu", "modelDescription.xml", '<fmiModelDescription modelName="x"/>')
        return "export", ["paper.fmu: its modelDescription.xml was not written by bipcons"], "export"
    if kind == "big_member":
        with zipfile.ZipFile(mine / "paper.ssp", "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("SystemStructure.ssd", b"\0" * (17 << 20))     # 17 MiB of zeros, 17 KiB
        return "export", ["paper.ssp: its SystemStructure.ssd is larger than 16 MiB"], "export"
    if kind == "not_utf8_names":
        _not_utf8_names(mine / "paper.ssp")
        return "export", ["paper.ssp: not a zip archive"], "export"
    raise AssertionError(kind)


FOLDER_CASES = ["run_names", "stability_chart", "symlink", "fifo_meta", "fifo_ssp", "zero_sweep_json",
                "fifo_sweep_json", "foreign_ssp",
                "foreign_fmu", "big_member", "not_utf8_names"]


@pytest.mark.parametrize("kind", FOLDER_CASES)
def test_an_output_folder_of_someone_else_is_refused(kind, tmp_path, bipcons):
    """The issue: export replaced a user's paper.ssp/.fmu, stability their chart, run mixed its
    files in among a user's own timeseries.csv, plots/, report.html, metrics.json."""
    command, listed, how = _folder(tmp_path, kind)
    mine = tmp_path / "mine"
    before = {p.name: p.read_bytes() for p in mine.iterdir() if p.is_file() and not p.is_symlink()}
    args = [command, SWEEP if command == "sweep" else P, "--out", mine] + (
        ["--h", "0.001", "--c", "1"] if command == "stability" else [])
    t0 = time.perf_counter()
    code, lines = bipcons(*args)
    why = ("bipcons replaces its output folder as a whole" if how == "replace"
           else f"bipcons {how} writes only its own files there")
    assert (code, lines) == (2, [f"bipcons: error: --out {mine}: holds files bipcons did not write "
                                 f"({', '.join(listed)}); {why}: choose a new or empty folder"])
    assert time.perf_counter() - t0 < 5
    assert {p.name: p.read_bytes() for p in mine.iterdir() if p.is_file() and not p.is_symlink()} == before


def test_export_accepts_its_own_fmu_cache_in_the_folder(tmp_path):
    """`export --out D --fmu-dir D` a second time: D holds the cache's FMUs, their sidecars and
    build locks (was refused for them)."""
    d = tmp_path / "D"
    d.mkdir()
    _foreign_zip(d / "bipcons_plant_x.fmu", "modelDescription.xml",
                 '<fmiModelDescription modelName="bipcons_plant_x"/>')
    (d / "bipcons_plant_x.fmu.sha256").write_text("0  bipcons_plant_x.fmu\n")
    (d / ".bipcons_plant_x.lock").write_bytes(b"")
    _foreign_zip(d / "paper.ssp", "SystemStructure.ssd", '<ssd generationTool="bipcons"/>')
    assert O.EXPORT.check(d) == []


def test_a_refused_command_leaves_no_folder_and_no_lock(tmp_path, bipcons):
    """The issue: a command refused for a bad scenario created the parents of --out (and, on a
    full disk, left its lock file)."""
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 1\n")
    code, _ = bipcons("reference", bad, "--out", tmp_path / "a" / "b" / "out")
    assert code == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


# --------------------------------------------------------------------------- options
OPTION_CASES = [
    (["design", P, "--observer", "magic"],
     "--observer: 'magic' is not one of 'step', 'scenario' (see bipcons design --help)"),
    (["design", P, "--h", "0.002", "--sigma", "nan"],
     "--sigma: 'nan' is not a finite number >= 0 (see bipcons design --help)"),
    (["design", P, "--h", "0.002", "--sigma-alt", "inf"],
     "--sigma-alt: 'inf' is not a finite number >= 0 (see bipcons design --help)"),
    (["run", P, "--out", "{out}", "--loss", "nan"],
     "--loss: 'nan' is not a finite number in [0, 1) (see bipcons run --help)"),
    (["run", P, "--out", "{out}", "--h", "1e-300"],
     "--h 1e-300: t_end = 100 s with the communication step h = 1e-300 s is 1e+302 steps; at "
     "most 1e+09 are allowed: use a larger h or a shorter horizon"),
    (["validate", "/tmp"], "SCENARIO: File '/tmp' is a directory (see bipcons validate --help)"),
    (["run"], "Missing argument 'SCENARIO' (see bipcons run --help)"),
    (["stability", P, "--out", "{out}", "--h", "0"],
     "--h: '0': expected finite numbers > 0 (see bipcons stability --help)"),
    (["stability", P, "--out", "{out}", "--h", "0.001:0.002:100000000", "--c", "1"],
     "--h: '0.001:0.002:100000000' is 100,000,000 values; at most 10,000 are allowed (see "
     "bipcons stability --help)"),
    (["stability", P, "--out", "{out}", "--c", "0.5:10:50000000"],
     "--c: '0.5:10:50000000' is 50,000,000 values; at most 10,000 are allowed (see bipcons "
     "stability --help)"),
    (["stability", P, "--out", "{out}", "--c", "0.5:10:5000", "--h", "0.001:0.002:30"],
     "--h x --c: 30 x 5,000 = 150,000 points; at most 100,000 are allowed (each is an "
     "eigenvalue problem)"),
    (["sweep", SWEEP, "--out", "{out}", "--scheduler", "not a url"],
     "--scheduler 'not a url': not a scheduler address (missing port number in address 'not a "
     "url'); expected tcp://HOST:PORT or tls://HOST:PORT"),
    (["sweep", SWEEP, "--out", "{out}", "--scheduler", "udp://h:1"],
     "--scheduler 'udp://h:1': the protocol udp:// is not supported; expected tcp://HOST:PORT or "
     "tls://HOST:PORT"),
    (["sweep", SWEEP, "--out", "{out}", "--scheduler", "tls://127.0.0.1:8786"],
     "--scheduler tls://127.0.0.1:8786: a tls:// scheduler needs --tls-ca-file and --tls-cert "
     "(or Dask's distributed.comm.tls.* configuration)"),
    (["sweep", SWEEP, "--out", "{out}", "--scheduler", "tcp://127.0.0.1:8786",
      "--tls-ca-file", "{pem}", "--tls-cert", "{pem}"],
     "--tls-ca-file, --tls-cert and --tls-key go with a tls:// scheduler, not tcp://127.0.0.1:8786"),
    (["sweep", SWEEP, "--out", "{out}", "--scheduler", "tls://127.0.0.1:8786",
      "--tls-ca-file", "{fifo}", "--tls-cert", "{pem}"],
     "--tls-ca-file {fifo}: is a FIFO (named pipe), not a PEM file"),
    (["sweep", SWEEP, "--out", "{out}", "--scheduler", "tls://127.0.0.1:8786",
      "--tls-ca-file", "{pem}", "--tls-cert", "{pem}"],
     "--tls-ca-file {pem}: not a CA certificate in PEM ([X509: NO_CERTIFICATE_OR_CRL_FOUND] no "
     "certificate or crl found (_ssl.c:"),
]


@pytest.mark.parametrize("args, message", OPTION_CASES, ids=[f"{c[0][0]}-{k}" for k, c in enumerate(OPTION_CASES)])
def test_an_option_value_is_one_line_naming_the_option(args, message, tmp_path, bipcons):
    pem = tmp_path / "garbage.pem"
    pem.write_text("garbage\n")
    os.mkfifo(tmp_path / "ca.pem")
    out = tmp_path / "out"
    fill = {"out": out, "pem": pem, "fifo": tmp_path / "ca.pem"}
    code, lines = bipcons(*[str(a).format(**fill) for a in args])
    expected = f"bipcons: error: {message.format(**fill)}"
    assert code == 2 and len(lines) == 1, lines
    assert lines[0] == expected if not expected.endswith("(_ssl.c:") else lines[0].startswith(expected)
    assert not out.exists() and not (tmp_path / ".out.lock").exists()    # nothing created


def test_help_still_works(bipcons):
    code, lines = bipcons("run", "--help")
    assert code == 0


def test_a_dead_scheduler_is_refused_within_5_s(tmp_path, bipcons):
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.listen(1)             # accepts connections, never answers: not a scheduler
    t0 = time.perf_counter()
    try:
        code, lines = bipcons("sweep", SWEEP, "--out", tmp_path / "out", "--scheduler",
                              f"tcp://127.0.0.1:{port}")
    finally:
        s.close()
    assert (code, lines) == (2, [f"bipcons: error: --scheduler tcp://127.0.0.1:{port}: no Dask "
                                 "scheduler answers there within 3 s (no answer)"])
    assert time.perf_counter() - t0 < 5 and not (tmp_path / "out").exists()


def test_workers_are_capped_by_cores_and_memory(tmp_path, bipcons, monkeypatch):
    from bipcons import budget
    from bipcons.sweep import engine
    monkeypatch.setattr(engine, "cores", lambda: 2)
    monkeypatch.setattr(budget, "available_memory", lambda: 100 << 30)
    code, lines = bipcons("sweep", SWEEP, "--out", tmp_path / "out", "--workers", "1000",
                          "--max-points", "1")
    assert code == 2 and lines[0] == "bipcons: --workers 1000 is more than the 2 cores: using 2"
    monkeypatch.setattr(engine, "cores", lambda: 64)
    monkeypatch.setattr(budget, "available_memory", lambda: 3 << 30)
    assert engine.capped_workers(1000, lines.append) == 4
    assert lines[-1] == ("bipcons: --workers 1000 is more than what 3.0 GiB of free memory holds "
                         "(768 MiB a worker): using 4")
    assert not (tmp_path / "out").exists()


def test_a_long_integer_in_a_scenario_or_sweep_file_is_one_line(tmp_path, bipcons):
    """The issue: a 5,000-digit integer literal gave "ValueError: Exceeds the limit (4300
    digits)" with a traceback."""
    big = "1" + "0" * 5000
    s = tmp_path / "s.toml"
    s.write_text(P.read_text().replace("t_end = 100.0", f"t_end = {big}", 1))
    code, lines = bipcons("validate", s)
    line = P.read_text().split("t_end = 100.0")[0].count("\n") + 1
    assert (code, lines) == (2, [f"bipcons: error: {s}: line {line}: an integer of 5001 digits is "
                                 "out of range (at most 2^63 - 1 in magnitude; write a float such as "
                                 "1e20 for a large number)"])
    w = tmp_path / "w.toml"
    w.write_text(f'name = "w"\nscenario = "{P}"\nx = {big}\n')
    code, lines = bipcons("sweep", w, "--out", tmp_path / "out")
    assert (code, lines) == (2, [f"bipcons: error: {w}: line 3: an integer of 5001 digits is out of "
                                 "range (at most 2^63 - 1 in magnitude; write a float such as 1e20 "
                                 "for a large number)"])


def test_the_summary_says_never_without_a_unit():
    from bipcons.console import summary
    m = {"t_settle_0.05": 3.72, "t_settle_0.01": None, "delta_max_last20s": 0.1, "mae_f": [0.1],
         "theta_hat_final": [[1.0]]}
    assert summary(m).startswith("settling (max_i |delta_i| < 0.05 / 0.01): 3.72 s / never; ")


def test_a_signal_after_the_last_check_is_not_exit_0(monkeypatch, capsys):
    """The issue: SIGTERM into `reference` at one moment exited 0 (after the results were
    written, before the exit): the exit status is decided once, with the signals blocked."""
    from bipcons import cli, interrupt
    with interrupt.deferred():
        interrupt._handler(signal.SIGTERM, None)
        assert cli._last_word("reference", 0) == 143
        assert cli._last_word("reference", 2) == 2
    assert capsys.readouterr().err == ("bipcons: error: reference: interrupted by SIGTERM after its "
                                       "work was done; what it wrote is complete\n")


# --------------------------------------------------------------------------- signals in a compile
FAKE_CC = """#!/bin/sh
# a compiler that leaves its temporary files in $TMPDIR, takes its time and fails (as cc does
# when a signal reaches it)
echo $$ > "{pidfile}"
touch "$TMPDIR/ccFAKE.s" "$TMPDIR/ccFAKE.o"
sleep {sleep}
exit 1
"""


@pytest.mark.parametrize("command, signum", [("build-fmus", signal.SIGTERM), ("run", signal.SIGTERM),
                                             ("build-fmus", signal.SIGHUP)])
def test_a_signal_while_the_loader_compiles_is_an_interrupt(command, signum, tmp_path):
    """The issue: SIGINT while the first run compiled the loader exited 2 ("cannot compile the
    FMU loader ... (cc exit -2)"), and the compiler's cc*.s / cc*.o files stayed in TMPDIR."""
    from bipcons.fmus import loader
    if loader.unavailable():
        pytest.skip(loader.unavailable())
    cc, pidfile, tmp = tmp_path / "cc", tmp_path / "cc.pid", tmp_path / "tmp"
    # build-fmus (immediate): the signal ends the compiler at once; run (polling): the compile
    # finishes (here: fails), and that failure is reported as the interrupt it is
    cc.write_text(FAKE_CC.format(pidfile=pidfile, sleep=60 if command == "build-fmus" else 1))
    cc.chmod(0o755)
    tmp.mkdir()
    env = dict(os.environ, CC=str(cc), TMPDIR=str(tmp))
    out = tmp_path / "out"
    args = ["build-fmus", str(P), "--out", str(out)] if command == "build-fmus" else \
        ["run", str(P), "--out", str(out), "--t-end", "0.1", "--no-plots", "--no-progress"]
    p = subprocess.Popen([sys.executable, "-m", "bipcons.cli", *args], cwd=ROOT, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not pidfile.exists() and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    assert pidfile.exists(), p.communicate()[1]
    time.sleep(0.2)
    p.send_signal(signum)
    err = p.communicate(timeout=30)[1]
    name = signal.Signals(signum).name
    assert p.returncode == 128 + signum, err
    assert "Traceback" not in err and "cc exit" not in err
    assert err.strip().splitlines()[-1] == (
        f"bipcons: error: build-fmus: interrupted by {name}; every FMU in the folder is complete "
        "(the one being built was discarded)" if command == "build-fmus" else
        f"bipcons: error: interrupted by {name} while compiling the FMU loader; nothing was written")
    cc_pid = int(pidfile.read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(cc_pid, 0)                     # the compiler was ended with bipcons
    assert list(tmp.iterdir()) == []           # its temporary files went with the build folder
