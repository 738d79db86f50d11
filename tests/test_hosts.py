"""Hosts that are not ours (issue 13): the exported FMUs in programs with no Python in them (a
small C host of our own, compiled here; ecos' command-line program; libcosim's C library called
from C), the archive in FMPy's SSP runner with no parameter set, the network as one FMU in
``fmpy.simulate_fmu``; and the FMU contract the loader guards, driven from a C program.

Every host runs in a subprocess. The programs without Python get an environment with ``PATH``
only (and ecos the folder of its TBB library): nothing says where Python is, the FMUs bring it up
themselves. Each result is compared with ``bipcons run --no-feedthrough`` (libcosim's order, which
all of these hosts use) on the same scenario.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from test_toolchains import _bipcons_run

from bipcons.errors import SimulationError
from bipcons.export import export_ssp, read_ssd, record_columns, unzip
from bipcons.fmus import loader
from bipcons.scenario import load
from bipcons.toolchains import BARE_ENV, run_c_host, run_cosim_c, run_ecos_cli, run_in_subprocess

HOSTS = Path(__file__).resolve().parent / "hosts"
BARE = BARE_ENV
# the hosts without Python need the FMUs' loader (a C compiler when they are built)
needs_loader = pytest.mark.skipif(bool(loader.unavailable()), reason=loader.unavailable() or "-")


def _columns(scenario) -> list[str]:
    return [c for v in record_columns(scenario).values() for c in v]


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus13")


@pytest.fixture(scope="module")
def six_scenario():
    return load(HOSTS / "six.toml")


def _archive(scenario, fmu_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"ssp_{scenario.name}")
    path = export_ssp(scenario, out, fmu_dir=fmu_dir)
    return path, unzip(path, out / scenario.name)


@pytest.fixture(scope="module")
def paper_archive(paper_scenario, fmu_dir, tmp_path_factory):
    return _archive(paper_scenario, fmu_dir, tmp_path_factory)


@pytest.fixture(scope="module")
def six_archive(six_scenario, fmu_dir, tmp_path_factory):
    return _archive(six_scenario, fmu_dir, tmp_path_factory)


@pytest.fixture(scope="module")
def programs(compile_host):
    """The C programs of tests/hosts, compiled with the machine's C compiler (warnings are
    errors)."""
    return {name: compile_host(name) for name in ("fmi2_host", "fmi2_calls")}


def _extract(fmu: Path, dest: Path):
    """Unzip an FMU; (folder, model identifier, GUID, {name: value reference})."""
    import fmpy
    with zipfile.ZipFile(fmu) as z:
        z.extractall(dest)
    md = fmpy.read_model_description(str(dest))
    return dest, md.coSimulation.modelIdentifier, md.guid, {v.name: v.valueReference
                                                            for v in md.modelVariables}


# --------------------------------------------------------------------------- the FMU itself
@needs_loader
def test_the_fmu_binary_is_the_loader_in_front_of_pythonfmu(paper_archive):
    """linux64 only: the loader as <id>.so, pythonfmu's library beside it; no Windows binary."""
    _, folder = paper_archive
    fmu = read_ssd(folder).components[0].spec
    names = zipfile.ZipFile(fmu).namelist()
    ident = fmu.stem
    binaries = sorted(n for n in names if n.startswith("binaries/"))
    assert binaries == [f"binaries/linux64/{ident}.pythonfmu.so", f"binaries/linux64/{ident}.so"]
    doc = zipfile.ZipFile(fmu).read("documentation/index.html").decode()
    assert "BIPCONS_FMU_PYTHON" in doc


@needs_loader
def test_the_loader_compiles_without_warnings(tmp_path, paper_archive):
    """-Wall -Wextra -Werror on the loader with a real FMU's header."""
    import fmpy
    _, folder = paper_archive
    fmu = read_ssd(folder).components[0].spec
    md = zipfile.ZipFile(fmu).read("modelDescription.xml")
    (tmp_path / "bipcons_loader_config.h").write_text(
        loader._header(fmu.stem, md, loader.python_place()))
    cmd = [loader.compiler(), "-shared", "-fPIC", "-O2", "-std=gnu11", "-Wall", "-Wextra", "-Werror",
           "-I", str(tmp_path), "-I", str(Path(fmpy.__file__).parent / "c-code"), str(loader.SOURCE),
           "-o", str(tmp_path / "x.so"), "-ldl", "-lpthread"]
    p = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert p.returncode == 0 and not p.stderr.strip(), p.stderr


def test_without_a_compiler_the_fmu_is_pythonfmus_and_one_line_says_so(tmp_path, monkeypatch,
                                                                       capsys):
    from bipcons.fmus import build
    monkeypatch.setattr(loader, "compiler", lambda: None)
    monkeypatch.setattr(build, "_NOTICE", [])
    a = build.build_fmu(build.FMUSpec("plant", (2, 1, 2, 1)), tmp_path)
    build.build_fmu(build.FMUSpec("leader", (2, 1, 2)), tmp_path)
    assert capsys.readouterr().err.splitlines() == [
        "bipcons: no C compiler (cc or gcc; $CC to name one): the FMUs are built without their "
        "loader; a host without Python must then preload libpython3.x and set PYTHONHOME and "
        "PYTHONPATH itself (docs/toolchains.md)"]
    names = zipfile.ZipFile(a).namelist()
    assert f"binaries/linux64/{a.stem}.so" in names and f"binaries/win64/{a.stem}.dll" in names
    assert not any(n.endswith(".pythonfmu.so") for n in names)


def test_the_cache_key_covers_the_loader(tmp_path, monkeypatch):
    from bipcons.fmus import build
    if loader.unavailable():
        pytest.skip(loader.unavailable())
    before = build.source_hash()
    changed = tmp_path / "loader.c"
    changed.write_text(loader.SOURCE.read_text() + "\n/* changed */\n")
    monkeypatch.setattr(loader, "SOURCE", changed)
    assert build.source_hash() != before


# --------------------------------------------------------------------------- (d) our C host
@needs_loader
def test_c_host_runs_the_archive_as_bipcons(paper_scenario, paper_archive, fmu_dir, programs,
                                            tmp_path):
    """A follower, a plant, the leader (all ten FMUs of the paper) dlopen'ed by a C program with
    PATH as its only environment (and OPENBLAS_* when the suite has them: BARE_ENV), no parameter
    set: 1000 steps, bit-identical to bipcons'
    master."""
    _, folder = paper_archive
    tc, C, _ = run_c_host(folder, _columns(paper_scenario), t_end=1.0,
                          program=programs["fmi2_host"], workdir=tmp_path)
    t, Y = _bipcons_run(paper_scenario, fmu_dir, 1.0, feedthrough=False)
    assert C.shape == Y.shape == (1001, 50)
    np.testing.assert_allclose(tc, t, rtol=0, atol=1e-15)
    assert np.abs(C - Y).max() == 0.0


# --------------------------------------------------------------------------- the contract
def _calls(programs, fmu: Path, tmp_path, script: str, env=None):
    d, ident, guid, vr = _extract(fmu, tmp_path / "fmu")
    p = subprocess.run([str(programs["fmi2_calls"]), str(d), ident, guid], input=script,
                       env=env or BARE, capture_output=True, text=True, timeout=300, check=False)
    return p, vr


def _status(stdout: str) -> dict:
    """{script line: status} of the fmi2_calls output (the last one for a repeated line)."""
    out = {}
    for line in stdout.splitlines():
        if " -> " in line and not line.startswith("log "):
            cmd, _, res = line.rpartition(" -> ")
            out[cmd] = int(res.split()[0])
    return out


def _component(folder, name):
    return next(c for c in read_ssd(folder).components if c.name == name).spec


@needs_loader
def test_getters_before_initialisation_are_refused(paper_archive, programs, tmp_path):
    """Issue 26: fmi2GetReal (and the other getters) in state 'instantiated' is refused, as the
    FMI 2.0 co-simulation state machine (section 4.2.4) and the Reference FMUs say; from
    initialisation mode on it is answered."""
    _, folder = paper_archive
    fmu = _component(folder, "plant_1")
    _, _, _, vr = _extract(fmu, tmp_path / "probe")
    x1 = vr["x[1]"]
    script = f"""instantiate 0 plant1
getreal 0 {x1}
setup 0 0
getreal 0 {x1}
enter 0
getreal 0 {x1}
free 0
"""
    p, _ = _calls(programs, fmu, tmp_path, script)
    assert p.returncode == 0, p.stderr
    lines = [line.split(" = ")[0] for line in p.stdout.splitlines()]
    refused = ("log plant1 3 plant1: fmi2GetReal is not allowed in state 'instantiated' (FMI 2.0 "
               "co-simulation state machine): call refused")
    assert lines[:7] == ["instantiate 0 plant1 -> 0", refused, f"getreal 0 {x1} -> 3",
                         "setup 0 0 -> 0", refused, f"getreal 0 {x1} -> 3", "enter 0 -> 0"], p.stdout
    assert lines[7].startswith(f"getreal 0 {x1} -> 0"), p.stdout


@needs_loader
def test_calls_out_of_order_are_refused_with_fmi2error(paper_archive, programs, tmp_path):
    _, folder = paper_archive
    fmu = _component(folder, "plant_1")
    _, _, _, vr = _extract(fmu, tmp_path / "probe")
    x1, u1, a11 = vr["x[1]"], vr["u[1]"], vr["A[1,1]"]
    script = f"""instantiate 0 plant1
step 0 0 0.001
exit 0
setup 0 0
enter 0
enter 0
setup 0 0
exit 0
step 0 0 0.001
getreal 0 {x1}
getreal 0 4294967295
setreal 0 {x1} 5
terminate 0
step 0 0.001 0.001
setreal 0 {u1} 1
getreal 0 {x1}
terminate 0
reset 0
setreal 0 {a11} -3
free 0
"""
    p, _ = _calls(programs, fmu, tmp_path, script)
    assert p.returncode == 0, p.stderr
    st = _status(p.stdout)
    assert st["instantiate 0 plant1"] == 0
    assert st["step 0 0 0.001"] == 0                    # the last one: in step mode
    assert st["exit 0"] == 0 and st["setup 0 0"] == 3 and st["enter 0"] == 3
    assert st[f"getreal 0 {x1}"] == 0                    # reading after terminate is allowed
    assert st["getreal 0 4294967295"] == 3
    assert st[f"setreal 0 {x1} 5"] == 3                  # an output
    assert st["step 0 0.001 0.001"] == 3 and st[f"setreal 0 {u1} 1"] == 3   # after terminate
    assert st["terminate 0"] == 3                        # twice
    assert st["reset 0"] == 0 and st[f"setreal 0 {a11} -3"] == 0
    lines = p.stdout.splitlines()
    first_step = lines.index("step 0 0 0.001 -> 3")
    assert lines[first_step - 1] == ("log plant1 3 plant1: fmi2DoStep is not allowed in state "
                                     "'instantiated' (FMI 2.0 co-simulation state machine): call refused")
    assert ("log plant1 3 plant1: fmi2GetReal: value reference 4294967295 is not a variable of "
            "this FMU") in p.stdout
    assert "x[1] is an output: only parameters and inputs can be set (nothing was set)" in p.stdout


@needs_loader
def test_freed_and_unknown_handles_are_refused_never_a_crash(paper_archive, programs, tmp_path):
    """doStep after fmi2FreeInstance and fmi2FreeInstance twice (a crash and an abort before)."""
    _, folder = paper_archive
    fmu = _component(folder, "leader")
    _, _, _, vr = _extract(fmu, tmp_path / "probe")
    script = f"""instantiate 0 lead
setup 0 0
enter 0
exit 0
step 0 0 0.001
getreal 0 {vr['phi0']}
free 0
step 0 0.001 0.001
getreal 0 0
free 0
instantiate 1 second
setup 1 0
"""
    p, _ = _calls(programs, fmu, tmp_path, script)
    assert p.returncode == 0 and p.stdout.rstrip().endswith("done"), (p.returncode, p.stderr)
    st = _status(p.stdout)
    assert st[f"getreal 0 {vr['phi0']}"] == 3          # a String variable read as Real
    assert (f"lead: fmi2GetReal: value reference {vr['phi0']} is phi0, a String variable, not "
            "Real: call refused (nothing was read)") in p.stdout
    assert st["step 0 0.001 0.001"] == 3 and st["getreal 0 0"] == 3
    assert st["instantiate 1 second"] == 0 and st["setup 1 0"] == 0
    assert ("fmi2DoStep: instance lead was freed by fmi2FreeInstance: call refused (fmi2Error)"
            in p.stderr)
    assert "fmi2FreeInstance: instance lead was freed by fmi2FreeInstance" in p.stderr


@needs_loader
def test_wrong_guid_is_refused(paper_archive, programs, tmp_path):
    _, folder = paper_archive
    p, _ = _calls(programs, _component(folder, "leader"), tmp_path,
                  "instantiate 0 lead 00000000-0000-0000-0000-000000000000\n")
    assert _status(p.stdout)["instantiate 0 lead 00000000-0000-0000-0000-000000000000"] == 99
    assert "GUID 00000000-0000-0000-0000-000000000000 does not match" in p.stdout


@needs_loader
def test_a_step_that_would_be_non_finite_is_refused(paper_archive, programs, tmp_path):
    """h = 1e300 on a follower (u = NaN with fmi2OK before): fmi2Discard, the outputs stay at
    t, the log names the instance, the variable and the time; the next step is refused."""
    _, folder = paper_archive
    fmu = _component(folder, "follower_1")
    _, _, _, vr = _extract(fmu, tmp_path / "probe")
    outs = " ".join(str(vr[k]) for k in ("u[1]", "xh[1]", "c"))
    script = f"""instantiate 0 f1
setup 0 0
enter 0
exit 0
getreal 0 {outs}
step 0 0 1e300
getreal 0 {outs}
lastsuccessfultime 0
step 0 0 0.001
terminate 0
"""
    p, _ = _calls(programs, fmu, tmp_path, script)
    assert p.returncode == 0, p.stderr
    st = _status(p.stdout)
    assert st["step 0 0 1e300"] == 2 and st["step 0 0 0.001"] == 3 and st["terminate 0"] == 0
    before, after = [line.split(" -> 0 ")[1] for line in p.stdout.splitlines()
                     if line.startswith(f"getreal 0 {outs} -> 0")]
    assert before == after and all(np.isfinite(float(x)) for x in after.split())
    assert "lastsuccessfultime 0 -> 0 0" in p.stdout
    assert ("log f1 3 f1: fmi2DoStep from t = 0.0 with h = 1e+300: xh[1] would be nan, not finite: "
            "step refused, the outputs stay at t = 0.0 (fmi2Discard)") in p.stdout


@needs_loader
def test_a_huge_parameter_is_refused_when_the_state_overflows(paper_archive, programs, tmp_path):
    """theta0 = 1.7e308 on both rows: u0 = theta0^T phi0 overflows once sin t + cos t > 1.06
    (t = 0.059 s), and that step is refused with the time and the variable in the log.
    (theta0 = 1e308 on one row keeps |x0| below 7e307 with the paper's A: finite.)"""
    _, folder = paper_archive
    fmu = _component(folder, "leader")
    _, _, _, vr = _extract(fmu, tmp_path / "probe")
    steps = "\n".join(f"step 0 {k * 1e-3!r} 0.001" for k in range(100))
    script = (f"instantiate 0 lead\nsetreal 0 {vr['theta0[1,1]']} 1.7e308 {vr['theta0[2,1]']} 1.7e308\n"
              f"setup 0 0\nenter 0\nexit 0\n{steps}\n")
    p, _ = _calls(programs, fmu, tmp_path, script)
    assert p.returncode == 0, p.stderr
    codes = [int(line.rsplit(" -> ", 1)[1]) for line in p.stdout.splitlines()
             if line.startswith("step ")]
    k = codes.index(2)
    assert k == 59 and set(codes[:k]) == {0} and set(codes[k + 1:]) == {3}
    assert (f"log lead 3 lead: fmi2DoStep from t = {k * 1e-3!r} with h = 0.001: x0[1] would be "
            "inf, not finite: step refused") in p.stdout


@needs_loader
def test_a_missing_interpreter_is_a_message_and_null_never_a_crash(paper_archive, programs,
                                                                    tmp_path):
    """The FMU moved to a machine without the Python it was built with: fmi2Instantiate logs
    the path it looked for and the variable to set, and returns NULL; BIPCONS_FMU_PYTHON then
    points it to a Python (here this one)."""
    _, folder = paper_archive
    fmu = _component(folder, "leader")
    d, ident, _, _ = _extract(fmu, tmp_path / "fmu")
    gone = dict(loader.python_place(), library="/nonexistent/lib/libpython3.11.so.1.0")
    loader.compile_loader(ident, (d / "modelDescription.xml").read_bytes(),
                          d / "binaries" / "linux64" / f"{ident}.so", place=gone)
    script = "instantiate 0 lead\nsetup 0 0\nenter 0\nexit 0\nstep 0 0 0.001\n"

    def run(env):
        md = (d / "modelDescription.xml").read_bytes()
        guid = md.split(b'guid="', 1)[1].split(b'"', 1)[0].decode()
        return subprocess.run([str(programs["fmi2_calls"]), str(d), ident, guid], input=script,
                              env=env, capture_output=True, text=True, timeout=300, check=False)
    p = run(BARE)
    assert p.returncode == 0, p.stderr
    assert _status(p.stdout)["instantiate 0 lead"] == 99
    assert ("log lead 4 lead: fmi2Instantiate: no Python for this FMU: "
            "/nonexistent/lib/libpython3.11.so.1.0 (the interpreter recorded when the FMU was "
            "built) does not exist; set BIPCONS_FMU_PYTHON to a Python 3 executable that has "
            "numpy") in p.stdout
    p = run({**BARE, "BIPCONS_FMU_PYTHON": "/nonexistent/bin/python3"})
    assert _status(p.stdout)["instantiate 0 lead"] == 99
    assert "cannot run BIPCONS_FMU_PYTHON=/nonexistent/bin/python3" in p.stdout
    p = run({**BARE, "BIPCONS_FMU_PYTHON": sys.executable})
    st = _status(p.stdout)
    assert st["instantiate 0 lead"] == 0 and st["step 0 0 0.001"] == 0, p.stdout + p.stderr


# --------------------------------------------------------------------------- (a) ecos' program
@needs_loader
@pytest.mark.parametrize("which", ["paper", pytest.param("six", marks=pytest.mark.slow)])
def test_ecos_program_runs_the_archive_without_python_or_parameter_set(
        which, request, fmu_dir, tmp_path):
    """`ecos simulate` (C++, no Python) under `env -i PATH=... LD_LIBRARY_PATH=<tbb>`, no
    --parameterSet: exit 0, and every row of its CSV is bipcons' --no-feedthrough run as ecos
    prints it (6 decimals). Before: exit 139 without LD_PRELOAD/PYTHONHOME/PYTHONPATH, and the
    wrong system without --parameterSet."""
    scenario = request.getfixturevalue(f"{which}_scenario")
    ssp, _ = request.getfixturevalue(f"{which}_archive")
    try:
        te, E, _ = run_ecos_cli(ssp, _columns(scenario), t_end=2.0, workdir=tmp_path)
    except SimulationError as e:
        if "not installed" in str(e) or "libtbb12" in str(e):
            pytest.skip(str(e))
        raise
    t, Y = _bipcons_run(scenario, fmu_dir, 2.0, feedthrough=False)
    assert E.shape == Y.shape and len(t) == 2001
    np.testing.assert_allclose(te, t, rtol=0, atol=1e-9)
    printed = np.vectorize(lambda v: float(f"{v:.6f}"))(Y)    # ecos writes %f
    bad = np.argwhere(E != printed)
    assert not len(bad), [(int(k), _columns(scenario)[j], E[k, j], Y[k, j]) for k, j in bad[:5]]


# --------------------------------------------------------------------------- (b) FMPy's runner
def _fmpy_against_ours(scenario, ssp, fmu_dir, t_end, root, **kw):
    """|FMPy - ours| after each step 1..t_end/h (the runner realigns FMPy's rows)."""
    path = root / "scenarios" / "paper.toml" if scenario.name == "paper" else HOSTS / "six.toml"
    tf, F, _, _ = run_in_subprocess("fmpy", ssp, path, t_end=t_end, **kw)
    t, Y = _bipcons_run(scenario, fmu_dir, t_end, feedthrough=False)
    np.testing.assert_allclose(tf, t[1:], rtol=0, atol=1e-12)
    return np.abs(F - Y[1:])


def test_fmpy_simulate_ssp_runs_the_same_system_without_a_parameter_set(
        paper_scenario, paper_archive, fmu_dir, root):
    """No parameter set (FMPy ignores the .ssv files): each instance's own FMU makes it the same
    system. With the exchange before the first step that FMPy leaves out, its run equals ours
    at every step; as it is, its first step with every input at 0.0 costs 67 at t = 2 ms,
    decaying (6e-3 at 2 s here; 2.9e-4 at 20 s in the slow test, kept by the adaptive gains
    c_i). Before, every instance ran with the first instance's start values: 0.58 apart at
    t = 20 s."""
    ssp, _ = paper_archive
    D = _fmpy_against_ours(paper_scenario, ssp, fmu_dir, 2.0, root, initial_exchange=True)
    assert D.max() == 0.0
    D = _fmpy_against_ours(paper_scenario, ssp, fmu_dir, 2.0, root)
    assert D[:5].max() > 1.0 and D[-1].max() <= 1e-2


@pytest.mark.slow
def test_fmpy_simulate_ssp_agrees_at_20s(paper_scenario, paper_archive, fmu_dir, root):
    ssp, _ = paper_archive
    D = _fmpy_against_ours(paper_scenario, ssp, fmu_dir, 20.0, root)
    assert D[-1].max() <= 5e-4      # FMPy's inputs of 0.0 over the first step, kept in c_i
    assert D[-1, [j for j, c in enumerate(_columns(paper_scenario)) if c.endswith(".c")]].max() \
        == D[-1].max()


# --------------------------------------------------------------------------- (c) one FMU
def test_the_network_as_one_fmu_in_fmpy(paper_scenario, fmu_dir, tmp_path, root):
    """`bipcons export --fmu`: fmpy.simulate_fmu runs the container; its outputs equal bipcons'
    --no-feedthrough run at every step, delta one step late (values cross the container's FMUs
    once per step)."""
    if importlib.util.find_spec("fmu_manipulation_toolbox") is None:
        pytest.skip("fmu-manipulation-toolbox is not installed")
    import fmpy.model_description  # noqa: F401 - importing fmpy.validation first is circular
    from fmpy.validation import validate_fmu

    from bipcons.container import export_fmu
    fmu = export_fmu(paper_scenario, tmp_path, fmu_dir=fmu_dir)
    assert validate_fmu(str(fmu)) == []
    tc, Z, _, names = run_in_subprocess("container", fmu, root / "scenarios" / "paper.toml",
                                        t_end=1.0)
    t, Y = _bipcons_run(paper_scenario, fmu_dir, 1.0, feedthrough=False)
    n_delta = paper_scenario.n_followers * paper_scenario.dims.n
    assert names[:3] == ["x0[1]", "x0[2]", "x[1,1]"] and names[-1] == "delta[4,2]"
    C, D = Z[:, :-n_delta], Z[:, -n_delta:]
    assert np.abs(tc - t).max() <= 1e-12
    assert np.abs(C - Y).max() == 0.0
    from bipcons import orchestrator
    r = orchestrator.run(paper_scenario, t_end=1.0, output_interval=1e-3, feedthrough=False,
                         fmu_dir=fmu_dir)
    delta = r.delta.reshape(len(r.t), -1)
    assert np.abs(D[0] - delta[0]).max() == 0.0 and np.abs(D[1:] - delta[:-1]).max() == 0.0


def test_export_fmu_cli(root, tmp_path, fmu_dir):
    from test_cli import bipcons
    if importlib.util.find_spec("fmu_manipulation_toolbox") is None:
        pytest.skip("fmu-manipulation-toolbox is not installed")
    p = bipcons("export", "scenarios/paper.toml", "--out", str(tmp_path), "--fmu", "--fmu-dir",
                str(fmu_dir), cwd=root)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "paper.fmu").is_file() and "paper.fmu" in p.stdout
    desc = zipfile.ZipFile(tmp_path / "paper.fmu").read("documentation/paper.json")
    assert b'"step_size": 0.001' in desc
    p = bipcons("export", "scenarios/paper.toml", "--out", str(tmp_path), "--fmu", "--shared-fmus",
                cwd=root)
    assert p.returncode == 2 and "--fmu takes neither" in p.stderr


# --------------------------------------------------------------------------- (e) libcosim from C
@needs_loader
def test_libcosim_c_library_runs_the_archive_from_c(paper_scenario, paper_archive, fmu_dir,
                                                    tmp_path):
    """libcosimc.so of the libcosimpy wheel, linked into a C program, PATH its only
    environment: exit 0, every step equal to bipcons' --no-feedthrough run."""
    spec = importlib.util.find_spec("libcosimpy")
    if spec is None:
        pytest.skip("libcosimpy is not installed")
    lib = Path(spec.origin).parent / "libcosimc"
    exe = tmp_path / "cosim_host"
    p = subprocess.run([loader.compiler(), "-O2", "-Wall", "-Wextra", "-Werror",
                        str(HOSTS / "cosim_host.c"), "-o", str(exe), f"-L{lib}", "-l:libcosimc.so",
                        f"-Wl,-rpath,{lib}"], capture_output=True, text=True, check=False)
    assert p.returncode == 0, p.stderr
    _, folder = paper_archive
    tc, C, _ = run_cosim_c(folder, _columns(paper_scenario), t_end=1.0, program=exe,
                           workdir=tmp_path)
    t, Y = _bipcons_run(paper_scenario, fmu_dir, 1.0, feedthrough=False)
    np.testing.assert_allclose(tc, t[1:], rtol=0, atol=1e-12)
    assert np.abs(C - Y[1:]).max() == 0.0
