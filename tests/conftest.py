import os
import signal
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
# numba's LLVM at -O1, as the bipcons command runs it (docs/performance.md: half the compile, the
# same bits); set before anything imports numba, and inherited by the commands the tests start
os.environ.setdefault("NUMBA_OPT", "1")
ROOT = Path(__file__).resolve().parents[1]

# The tests send SIGINT/SIGTERM/SIGHUP to bipcons (in this process and in the commands they
# start) and expect an interactive shell's dispositions. A test session started in the
# background without job control (`cmd &`, nohup, some CI runners) inherits SIGINT and SIGHUP
# *ignored*, and bipcons keeps an inherited ignore as documented (tests/test_every_command.py
# checks that case explicitly), so give the session and its children the usual dispositions.
signal.signal(signal.SIGINT, signal.default_int_handler)
for _sig in (signal.SIGTERM, signal.SIGHUP):
    signal.signal(_sig, signal.SIG_DFL)


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def paper_scenario():
    from bipcons.scenario import load
    return load(ROOT / "scenarios" / "paper.toml")


@pytest.fixture(scope="session")
def paper_reference(paper_scenario):
    """The full T = 100 s, dt = 1 ms reference run of the paper scenario (about 2 s)."""
    from bipcons.reference import simulate
    return simulate(paper_scenario)


@pytest.fixture(scope="session")
def fmi3_fmu_cache(tmp_path_factory):
    """One FMU cache for the FMI 3.0 tests (test_fmi3*.py, test_verify.py): each FMU built once."""
    return tmp_path_factory.mktemp("fmi3_fmus")


@pytest.fixture()
def cli_inprocess(capsys, monkeypatch):
    """``cli(*argv) -> (exit status, stderr lines)``: ``bipcons.cli.main`` run in this process
    (its ``leave`` made a plain ``sys.exit``); a traceback on stderr fails the test."""
    import sys

    import bipcons.cli as cli_module
    monkeypatch.setattr(cli_module, "leave", lambda code, **_: sys.exit(code))

    def cli(*argv):
        capsys.readouterr()
        with pytest.raises(SystemExit) as info:
            cli_module.main([str(a) for a in argv])
        err = capsys.readouterr().err
        assert "Traceback" not in err, err
        return info.value.code, err.strip().splitlines()
    return cli


_EXIT = {}


@pytest.fixture()
def forced_cosim(monkeypatch):
    """``forced_cosim(compiled, *args, **kw)``: ``bipcons.cosimulate`` with the master's compiled
    step forced on (True), off (False) or left to the master (None); returns the result (or the
    SimulationError) and whether the compiled step ran."""
    import importlib

    import bipcons
    from bipcons.errors import SimulationError
    run_module = importlib.import_module("bipcons.orchestrator.run")

    def cosim(compiled, *args, **kw):
        real = run_module.algorithm
        used = []

        def algorithm(net, comm, order=None):
            algo = real(net, comm, order)
            algo.compiled = compiled
            used.append(algo)
            return algo
        monkeypatch.setattr(run_module, "algorithm", algorithm)
        try:
            out = bipcons.cosimulate(*args, **kw)
        except SimulationError as e:
            out = e
        finally:
            monkeypatch.setattr(run_module, "algorithm", real)
        return out, used[0].uses_compiled
    return cosim


@pytest.fixture(scope="session")
def compile_host(tmp_path_factory):
    """``compile_host(name)``: the C program ``tests/hosts/<name>.c`` compiled once per session with
    the machine's C compiler against FMPy's FMI headers, warnings as errors (skips without a
    compiler)."""
    import subprocess

    import fmpy

    from bipcons.fmus import loader
    cc = loader.compiler()
    if cc is None:
        pytest.skip("no C compiler")
    out = tmp_path_factory.mktemp("programs")
    headers = Path(fmpy.__file__).parent / "c-code"
    built: dict = {}

    def compile_(name: str) -> Path:
        if name not in built:
            cmd = [cc, "-O2", "-Wall", "-Wextra", "-Werror", "-I", str(headers),
                   str(Path(__file__).resolve().parent / "hosts" / f"{name}.c"), "-o", str(out / name), "-ldl"]
            p = subprocess.run(cmd, capture_output=True, text=True, check=False)
            assert p.returncode == 0, p.stderr
            built[name] = out / name
        return built[name]
    return compile_


def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """After the report, leave without interpreter teardown when FMUs were loaded in-process:
    pythonfmu 0.7's C++ wrapper can corrupt the heap at finalisation after its instances were
    freed (NTNU-IHB/PythonFMU#228), which would turn a green run into a crash."""
    import sys
    if "bipcons.orchestrator" in sys.modules and "status" in _EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT["status"])
