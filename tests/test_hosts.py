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
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bipcons.export import export_ssp, read_ssd, record_columns, unzip
from bipcons.fmus import loader
from bipcons.scenario import load

from test_toolchains import _bipcons_run

HOSTS = Path(__file__).resolve().parent / "hosts"
BARE = {"PATH": "/usr/bin:/bin"}          # what `env -i PATH=/usr/bin:/bin` leaves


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
def programs(tmp_path_factory):
    """The C programs of tests/hosts, compiled with the machine's C compiler (warnings are
    errors)."""
    import fmpy
    cc = loader.compiler()
    if cc is None:
        pytest.skip("no C compiler")
    out = tmp_path_factory.mktemp("programs")
    headers = Path(fmpy.__file__).parent / "c-code"
    built = {}
    for name in ("fmi2_host", "fmi2_calls"):
        cmd = [cc, "-O2", "-Wall", "-Wextra", "-Werror", "-I", str(headers), str(HOSTS / f"{name}.c"),
               "-o", str(out / name), "-ldl"]
        p = subprocess.run(cmd, capture_output=True, text=True, check=False)
        assert p.returncode == 0, p.stderr
        built[name] = out / name
    return built


def _extract(fmu: Path, dest: Path):
    """Unzip an FMU; (folder, model identifier, GUID, {name: value reference})."""
    import fmpy
    with zipfile.ZipFile(fmu) as z:
        z.extractall(dest)
    md = fmpy.read_model_description(str(dest))
    return dest, md.coSimulation.modelIdentifier, md.guid, {v.name: v.valueReference
                                                            for v in md.modelVariables}


# --------------------------------------------------------------------------- the FMU itself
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


# --------------------------------------------------------------------------- (d) our C host
def _plan(folder: Path, scenario, steps: int, out: Path) -> Path:
    """The C host's plan (tests/hosts/fmi2_host.c) for an unzipped archive."""
    sysm = read_ssd(folder)
    names = [c.name for c in sysm.components]
    vrs, lines = {}, [f"step {sysm.step!r}", f"steps {steps}"]
    for c in sysm.components:
        d, ident, guid, vr = _extract(c.spec, out / "fmus" / c.name)
        vrs[c.name] = vr
        lines.append(f"fmu {c.name} {d} {ident} {guid}")
    for a, b, _ in sysm.connections:
        (ca, va), (cb, vb) = a.split(".", 1), b.split(".", 1)
        lines.append(f"connect {names.index(ca)} {vrs[ca][va]} {names.index(cb)} {vrs[cb][vb]}")
    for col in _columns(scenario):
        comp, var = col.split(".", 1)
        lines.append(f"record {names.index(comp)} {vrs[comp][var]}")
    path = out / "plan.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_c_host_runs_the_archive_as_bipcons(paper_scenario, paper_archive, fmu_dir, programs,
                                            tmp_path):
    """A follower, a plant, the leader (all ten FMUs of the paper) dlopen'ed by a C program with
    PATH as its only environment: 1000 steps, bit-identical to bipcons' master."""
    _, folder = paper_archive
    plan = _plan(folder, paper_scenario, 1000, tmp_path)
    p = subprocess.run([str(programs["fmi2_host"]), str(plan), str(tmp_path / "out.csv")],
                       env=BARE, capture_output=True, text=True, timeout=600, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    C = np.loadtxt(tmp_path / "out.csv", delimiter=",", skiprows=1)
    t, Y = _bipcons_run(paper_scenario, fmu_dir, 1.0, feedthrough=False)
    assert C.shape == (1001, 1 + Y.shape[1])
    np.testing.assert_allclose(C[:, 0], t, rtol=0, atol=1e-15)
    assert np.abs(C[:, 1:] - Y).max() == 0.0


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


def test_freed_and_unknown_handles_are_refused_never_a_crash(paper_archive, programs, tmp_path):
    """doStep after fmi2FreeInstance and fmi2FreeInstance twice (a crash and an abort before)."""
    _, folder = paper_archive
    fmu = _component(folder, "leader")
    script = """instantiate 0 lead
setup 0 0
enter 0
exit 0
step 0 0 0.001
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
    assert st["step 0 0.001 0.001"] == 3 and st["getreal 0 0"] == 3
    assert st["instantiate 1 second"] == 0 and st["setup 1 0"] == 0
    assert ("fmi2DoStep: instance lead was freed by fmi2FreeInstance: call refused (fmi2Error)"
            in p.stderr)
    assert "fmi2FreeInstance: instance lead was freed by fmi2FreeInstance" in p.stderr


def test_wrong_guid_is_refused(paper_archive, programs, tmp_path):
    _, folder = paper_archive
    p, _ = _calls(programs, _component(folder, "leader"), tmp_path,
                  "instantiate 0 lead 00000000-0000-0000-0000-000000000000\n")
    assert _status(p.stdout)["instantiate 0 lead 00000000-0000-0000-0000-000000000000"] == 99
    assert "GUID 00000000-0000-0000-0000-000000000000 does not match" in p.stdout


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
@pytest.fixture(scope="module")
def ecos_program(tmp_path_factory):
    """ecospy's `ecos` command-line program, copied out of the wheel with its run bit set, and
    the folder of the TBB library it needs."""
    spec = importlib.util.find_spec("ecospy")
    if spec is None:
        pytest.skip("ecospy is not installed")
    p = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, check=False)
    tbb = [line.split("=>")[-1].strip() for line in p.stdout.splitlines() if "libtbb.so.12 " in line]
    if not tbb:
        pytest.skip("libtbb12 is not installed (apt-get install libtbb12)")
    src = Path(spec.origin).parent / "binaries"
    out = tmp_path_factory.mktemp("ecos")
    for name in ("ecos", "proxyfmu", "libecosc.so"):
        shutil.copy(src / name, out / name)
        (out / name).chmod(0o755)
    return out / "ecos", str(Path(tbb[0]).parent)


def _ecos_csv_config(columns, path: Path) -> None:
    by = {}
    for col in columns:
        comp, var = col.split(".", 1)
        by.setdefault(comp, []).append(var)
    rows = "\n".join(f'    <ecos:component name="{comp}">'
                     + "".join(f'<ecos:variable name="{v}"/>' for v in vs) + "</ecos:component>"
                     for comp, vs in by.items())
    path.write_text('<?xml version="1.0" encoding="UTF-8"?>\n'
                    '<ecos:CsvConfig xmlns:ecos="http://github.com/Ecos-platform/libecos/resources/schema/CsvConfig">\n'
                    f"  <ecos:components>\n{rows}\n  </ecos:components>\n</ecos:CsvConfig>\n")


@pytest.mark.parametrize("which", ["paper", "six"])
def test_ecos_program_runs_the_archive_without_python_or_parameter_set(
        which, request, ecos_program, fmu_dir, tmp_path):
    """`ecos simulate` (C++, no Python) under `env -i PATH=... LD_LIBRARY_PATH=<tbb>`, no
    --parameterSet: exit 0, and every row of its CSV is bipcons' --no-feedthrough run as ecos
    prints it (6 decimals). Before: exit 139 without LD_PRELOAD/PYTHONHOME/PYTHONPATH, and the
    wrong system without --parameterSet."""
    scenario = request.getfixturevalue(f"{which}_scenario")
    ssp, _ = request.getfixturevalue(f"{which}_archive")
    ecos, tbb = ecos_program
    columns = _columns(scenario)
    _ecos_csv_config(columns, tmp_path / "csv.xml")
    p = subprocess.run([str(ecos), "simulate", "--path", str(ssp), "--stopTime", "2", "--stepSize",
                        "0.001", "--csvConfig", str(tmp_path / "csv.xml")], cwd=tmp_path,
                       env={**BARE, "LD_LIBRARY_PATH": tbb}, capture_output=True, text=True,
                       timeout=900, check=False)
    assert p.returncode == 0, (p.returncode, p.stdout[-1500:], p.stderr[-1500:])
    lines = (tmp_path / f"{scenario.name}.csv").read_text().splitlines()
    header = lines[0].split(", ")
    index = {h.removesuffix("[REAL]").replace("::", ".", 1): i for i, h in enumerate(header)}
    rows = [line.split(", ") for line in lines[1:]]
    t, Y = _bipcons_run(scenario, fmu_dir, 2.0, feedthrough=False)
    assert len(rows) == len(t) == 2001
    np.testing.assert_allclose([float(r[1]) for r in rows], t, rtol=0, atol=1e-9)
    mismatched = [(k, col) for j, col in enumerate(columns) for k, r in enumerate(rows)
                  if r[index[col]] != f"{Y[k, j]:.6f}"]
    assert not mismatched, mismatched[:5]


# --------------------------------------------------------------------------- (b) FMPy's runner
_FMPY = """
import json, os, sys
import numpy as np
import fmpy.ssp.simulation as S
a = json.loads(sys.argv[1])
if a["initial_exchange"]:
    # what FMPy leaves out: before the first step every input takes the value its source
    # outputs after initialisation (FMPy gives every input 0.0 for the first step)
    conns, first = [], [True]
    get_connections, do_step = S.get_connections, S.do_step
    def recording(system):
        conns[:] = get_connections(system)
        return conns
    def stepping(component, time, step_size):
        if first[0]:
            first[0] = False
            for start, end in conns:
                end.value = S.get_value(start.parent, start.name)
        do_step(component, time, step_size)
    S.get_connections, S.do_step = recording, stepping
r = S.simulate_ssp(a["ssp"], stop_time=a["t_end"], step_size=a["h"])
np.savez(a["out"], time=r["time"], Y=np.stack([r[c] for c in a["columns"]], axis=1))
sys.stdout.flush()
os._exit(0)
"""


def _fmpy_ssp(ssp, columns, t_end, tmp_path, *, initial_exchange=False):
    import json
    args = dict(ssp=str(ssp), t_end=t_end, h=1e-3, out=str(tmp_path / "fmpy.npz"), columns=columns,
                initial_exchange=initial_exchange)
    p = subprocess.run([sys.executable, "-c", _FMPY, json.dumps(args)], capture_output=True,
                       text=True, timeout=3600, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    z = np.load(tmp_path / "fmpy.npz")
    return z["time"], z["Y"]


def _fmpy_against_ours(scenario, ssp, fmu_dir, tmp_path, t_end, **kw):
    """|FMPy - ours| per row and column. FMPy's row k holds the values after step k + 1 (its
    rows are one step late), and it steps while its running sum of h is below t_end (one step
    more than t_end / h): each row is compared with ours one step later."""
    time, F = _fmpy_ssp(ssp, _columns(scenario), t_end, tmp_path, **kw)
    t, Y = _bipcons_run(scenario, fmu_dir, t_end + 2e-3, feedthrough=False)
    k = round(t_end / 1e-3)
    np.testing.assert_allclose(time[:k], t[:k], rtol=0, atol=1e-9)
    return np.abs(F - Y[1:len(F) + 1]), k


def test_fmpy_simulate_ssp_runs_the_same_system_without_a_parameter_set(
        paper_scenario, paper_archive, fmu_dir, tmp_path):
    """No parameter set (FMPy ignores the .ssv files): the instances' own FMUs make it the same
    system. With the initial exchange FMPy leaves out, its run equals ours at every step; as it
    is, its first step with every input 0.0 costs 67 at t = 2 ms, decaying (6e-3 at 2 s here;
    2.9e-4 at 20 s in the slow test, which the adaptive gains keep). Before, every instance
    ran with the first instance's start values: 0.58 apart at t = 20 s."""
    ssp, _ = paper_archive
    D, k = _fmpy_against_ours(paper_scenario, ssp, fmu_dir, tmp_path, 2.0, initial_exchange=True)
    assert D.max() == 0.0
    D, k = _fmpy_against_ours(paper_scenario, ssp, fmu_dir, tmp_path, 2.0)
    assert D[:5].max() > 1.0 and D[k - 1].max() <= 1e-2


@pytest.mark.slow
def test_fmpy_simulate_ssp_agrees_at_20s(paper_scenario, paper_archive, fmu_dir, tmp_path):
    ssp, _ = paper_archive
    D, k = _fmpy_against_ours(paper_scenario, ssp, fmu_dir, tmp_path, 20.0)
    assert D[k - 1].max() <= 5e-4      # FMPy's zero inputs of the first step, kept in c_i


# --------------------------------------------------------------------------- (c) one FMU
def test_the_network_as_one_fmu_in_fmpy(paper_scenario, fmu_dir, tmp_path):
    """`bipcons export --fmu`: fmpy.simulate_fmu runs the container; its outputs equal bipcons'
    --no-feedthrough run at every step, delta one step late (values cross the container's FMUs
    once per step)."""
    if importlib.util.find_spec("fmu_manipulation_toolbox") is None:
        pytest.skip("fmu-manipulation-toolbox is not installed")
    import fmpy.model_description  # noqa: F401 - importing fmpy.validation first is circular
    from fmpy.validation import validate_fmu

    from bipcons.container import export_fmu, outputs
    fmu = export_fmu(paper_scenario, tmp_path, fmu_dir=fmu_dir)
    assert validate_fmu(str(fmu)) == []
    names = [name for _, _, name in outputs(paper_scenario)]
    script = ("import json, os, sys\nimport numpy as np\nimport fmpy\n"
              "a = json.loads(sys.argv[1])\n"
              "r = fmpy.simulate_fmu(a['fmu'], stop_time=1.0, step_size=1e-3, output_interval=1e-3,"
              " output=a['names'])\n"
              "np.savez(a['out'], time=r['time'], Y=np.stack([r[c] for c in a['names']], axis=1))\n"
              "sys.stdout.flush()\nos._exit(0)\n")
    import json
    p = subprocess.run([sys.executable, "-c", script, json.dumps(
        dict(fmu=str(fmu), names=names, out=str(tmp_path / "c.npz")))], capture_output=True,
        text=True, timeout=900, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    z = np.load(tmp_path / "c.npz")
    t, Y = _bipcons_run(paper_scenario, fmu_dir, 1.0, feedthrough=False)
    n_delta = paper_scenario.n_followers * paper_scenario.dims.n
    C, D = z["Y"][:, :-n_delta], z["Y"][:, -n_delta:]
    assert np.abs(z["time"] - t).max() <= 1e-12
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
def test_libcosim_c_library_runs_the_archive_from_c(paper_scenario, paper_archive, fmu_dir,
                                                    tmp_path):
    """libcosimc.so of the libcosimpy wheel, linked into a C program, PATH its only
    environment: exit 0, every step equal to bipcons' --no-feedthrough run."""
    spec = importlib.util.find_spec("libcosimpy")
    if spec is None:
        pytest.skip("libcosimpy is not installed")
    lib = Path(spec.origin).parent / "libcosimc"
    cc = loader.compiler()
    if cc is None:
        pytest.skip("no C compiler")
    exe = tmp_path / "cosim_host"
    p = subprocess.run([cc, "-O2", "-Wall", "-Wextra", "-Werror", str(HOSTS / "cosim_host.c"), "-o",
                        str(exe), f"-L{lib}", "-l:libcosimc.so", f"-Wl,-rpath,{lib}"],
                       capture_output=True, text=True, check=False)
    assert p.returncode == 0, p.stderr
    _, folder = paper_archive
    columns = _columns(paper_scenario)
    p = subprocess.run([str(exe), str(folder), "1000", "1000000", str(tmp_path / "out.csv"),
                        *[c.replace(".", ":", 1) for c in columns]], env=BARE,
                       capture_output=True, text=True, timeout=900, check=False)
    assert p.returncode == 0, (p.stdout[-1000:], p.stderr[-1000:])
    C = np.loadtxt(tmp_path / "out.csv", delimiter=",", skiprows=1)
    _, Y = _bipcons_run(paper_scenario, fmu_dir, 1.0, feedthrough=False)
    np.testing.assert_array_equal(C[:, 0], np.arange(1, 1001))
    assert np.abs(C[:, 1:] - Y[1:]).max() == 0.0
