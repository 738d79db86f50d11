"""The FMI 3.0 FMUs' loader (fmus/loader/loader3.c) driven from C with no Python in the process
(tests/hosts/fmi3_calls.c, environment PATH only): the numbers against the FMI 2.0 FMU driven by
tests/hosts/fmi2_calls.c, the contract messages, and random call sequences checked against a
model of the FMI 3.0 co-simulation state machine written here (never crashed, never answered
fmi3OK for a forbidden call)."""

from __future__ import annotations

import random
import subprocess
import zipfile
from pathlib import Path

import pytest

from bipcons.fmus import loader
from bipcons.fmus.build import FMUSpec, build_fmu
from bipcons.toolchains import BARE_ENV

pytest.importorskip("pythonfmu3")
pytestmark = pytest.mark.skipif(bool(loader.unavailable()), reason=loader.unavailable() or "-")
HOSTS = Path(__file__).resolve().parent / "hosts"


@pytest.fixture(scope="module")
def programs(compile_host):
    return {name: compile_host(name) for name in ("fmi3_calls", "fmi2_calls")}


def _unpack(fmu: Path, dest: Path):
    """(folder, model identifier, token, {name: (value reference, elements)})."""
    import fmpy
    with zipfile.ZipFile(fmu) as z:
        z.extractall(dest)
    md = fmpy.read_model_description(str(dest))
    sizes = {}
    for v in md.modelVariables:
        n = 1
        for d in getattr(v, "dimensions", None) or ():
            n *= int(d.start)
        sizes[v.name] = (v.valueReference, n, v.causality, v.type)
    return dest, md.coSimulation.modelIdentifier, md.guid, sizes


@pytest.fixture(scope="module")
def fmus(tmp_path_factory, paper_scenario, fmi3_fmu_cache):
    """The plant with neutral start values (FMI 2.0 and 3.0) and the paper's follower1 with its
    start values (FMI 3.0: it steps from its defaults)."""
    from bipcons.export import system
    cache, unpacked = fmi3_fmu_cache, tmp_path_factory.mktemp("fmus3h")
    out = {}
    for fmi in (2, 3):
        out["plant", fmi] = _unpack(build_fmu(FMUSpec("plant", (2, 1, 2, 1), fmi=fmi), cache), unpacked / f"plant{fmi}")
    follower = next(c.spec for c in system(paper_scenario).components if c.spec.kind == "follower")
    out["follower", 3] = _unpack(build_fmu(follower.as_fmi(3), cache), unpacked / "follower3")
    return out


def _run(program, fmu, script: str):
    d, ident, token, _ = fmu
    p = subprocess.run([str(program), str(d), ident, token], input=script, env=BARE_ENV,
                       capture_output=True, text=True, timeout=300, check=False)
    return p


def _results(stdout: str) -> list[tuple[str, int, list[str]]]:
    out = []
    for line in stdout.splitlines():
        if " -> " in line and not line.startswith("log "):
            cmd, _, res = line.rpartition(" -> ")
            out.append((cmd, int(res.split()[0]), res.split()[1:]))
    return out


def test_the_c_host_steps_the_fmi3_plant_as_the_fmi2_one(programs, fmus):
    """50 steps of the plant from C, no Python in the process: FMI 3.0 arrays through the loader
    equal FMI 2.0 scalars through its loader to all 17 digits."""
    _, _, _, v3 = fmus["plant", 3]
    _, _, _, v2 = fmus["plant", 2]
    A, B, C, x0 = [-1.0, 0.5, 0.0, -2.0], [1.0, 0.3], [1.0, 0.0, 0.0, 1.0], [1.0, -0.5]
    pars = {"A": A, "B": B, "C": C, "x_init": x0}
    s3 = ["instantiate 0 p"] + [f"setf 0 {len(v)} {v3[k][0]} = {' '.join(map(repr, v))}" for k, v in pars.items()]
    s3 += ["enter 0 0", "exit 0"]
    s2 = ["instantiate 0 p", "setup 0 0"]
    for k, vals in pars.items():
        els = [n for n in v2 if n.startswith(k + "[")]
        s2 += ["setreal 0 " + " ".join(f"{v2[e][0]} {x!r}" for e, x in zip(els, vals))]
    s2 += ["enter 0", "exit 0"]
    for j in range(50):
        u = 0.1 * (j % 7) - 0.2
        s3 += [f"setf 0 1 {v3['u'][0]} = {u!r}", f"step 0 {j * 0.01!r} 0.01", f"getf 0 4 {v3['x'][0]} {v3['y'][0]}"]
        s2 += [f"setreal 0 {v2['u[1]'][0]} {u!r}", f"step 0 {j * 0.01!r} 0.01",
               f"getreal 0 {v2['x[1]'][0]} {v2['x[2]'][0]} {v2['y[1]'][0]} {v2['y[2]'][0]}"]
    p3 = _run(programs["fmi3_calls"], fmus["plant", 3], "\n".join(s3 + ["terminate 0", "free 0"]) + "\n")
    p2 = _run(programs["fmi2_calls"], fmus["plant", 2], "\n".join(s2 + ["terminate 0", "free 0"]) + "\n")
    assert p3.returncode == 0 and p3.stdout.endswith("done\n"), (p3.returncode, p3.stderr[-2000:])
    assert p2.returncode == 0, p2.stderr[-2000:]
    r3, r2 = _results(p3.stdout), _results(p2.stdout)
    assert all(st == 0 for _, st, _ in r3) and all(st == 0 for _, st, _ in r2)
    got3 = [vals for cmd, _, vals in r3 if cmd.startswith("getf")]
    got2 = [vals for cmd, _, vals in r2 if cmd.startswith("getreal")]
    assert len(got3) == len(got2) == 50 and got3 == got2
    steps = [vals for cmd, _, vals in r3 if cmd.startswith("step")]
    assert steps[-1][:3] == ["0", "0", "0"] and float(steps[-1][3]) == 49 * 0.01 + 0.01


def test_the_contract_messages(programs, fmus):
    _, _, token, v = fmus["plant", 3]
    script = f"""instantiate 0 p
step 0 0 0.01
setf 0 3 {v['x_init'][0]} = 1 2 3
setf 0 2 {v['x'][0]} = 1 2
getf 0 1 999
get 0 Float32 {v['A'][0]}
set 0 Clock 0
get 0 Binary 0
call 0 EnterEventMode
call 0 GetFMUState
enter 0 0
setf 0 1 {v['u'][0]} = nan
exit 0
getf 0 1 999
get 0 Float32 {v['A'][0]}
step 0 0 0.01
setf 0 4 {v['A'][0]} = -1 0 0 -1
free 0
step 0 0.01 0.01
me 1 m
instantiate 2 q not-the-token
instantiate 3 e {token} 1
"""
    p = _run(programs["fmi3_calls"], fmus["plant", 3], script)
    assert p.returncode == 0 and p.stdout.endswith("done\n"), p.stderr
    res = _results(p.stdout)
    assert [cmd for cmd, _, _ in res] == script.splitlines()
    codes = [s for _, s, _ in res]
    assert codes[0] == 0 and codes[1:10] == [3] * 9        # refused before initialisation
    st = {cmd: s for cmd, s, _ in res}                     # (the last status of a repeated line)
    assert st["enter 0 0"] == 0 and st["exit 0"] == 0
    assert st["step 0 0 0.01"] == 0                        # the second one, in step mode
    assert st[f"setf 0 1 {v['u'][0]} = nan"] == 3            # fmi3Error from the loader, not fatal
    assert st[f"setf 0 4 {v['A'][0]} = -1 0 0 -1"] >= 3        # a fixed parameter after init
    assert st["step 0 0.01 0.01"] == 3
    assert st["me 1 m"] == st["instantiate 2 q not-the-token"] == st[f"instantiate 3 e {token} 1"] == 99
    out = p.stdout
    assert ("log p 3 p: fmi3DoStep is not allowed in state 'instantiated' (FMI 3.0 co-simulation state "
            "machine): call refused") in out
    assert "p: fmi3SetFloat64: nValues = 3, but the 1 value references have 2 element(s)" in out
    assert "p: fmi3SetFloat64: x is an output or the independent variable" in out
    assert "p: fmi3GetFloat64 is not allowed in state 'instantiated'" in out
    assert "p: fmi3GetFloat64: value reference 999 is not a variable of this FMU" in out
    assert "p: fmi3GetFloat32: value reference 0 is A, a Float64 variable, not Float32" in out
    assert "fmi3EnterEventMode: not supported by this FMU" in out
    assert "p: fmi3SetFloat64: element 1 of u = nan is not finite (nothing was set)" in out
    assert "fmi3SetFloat64: parameter A[1,1] is fixed" in out
    assert "fmi3DoStep: instance p was freed by fmi3FreeInstance: call refused (fmi3Error)" in p.stderr
    assert "eventModeUsed = true, but this FMU has no event mode" in out


# --------------------------------------------------------------------------- random sequences
# The FMI 3.0 co-simulation state machine (without event mode), as the standard has it, for the
# calls the generator makes: {call: states it is allowed in}.
_ALLOWED = {"enter": {"instantiated"}, "exit": {"init"}, "step": {"step"},
            "terminate": {"step"}, "getf": {"init", "step", "terminated"},
            "setf_input": {"instantiated", "init", "step"}, "setf_param": {"instantiated", "init"},
            "gets": {"init", "step", "terminated"}, "reset": {"instantiated", "init", "step", "terminated"}}
_NEXT = {"enter": "init", "exit": "step", "terminate": "terminated", "reset": "instantiated"}
_TYPES = ("Float32", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64", "Boolean",
          "Binary", "Clock")
_UNSUPPORTED = ("EnterEventMode", "EnterStepMode", "EnterConfigurationMode", "ExitConfigurationMode",
                "GetFMUState", "SetFMUState", "SerializedFMUStateSize", "GetDirectionalDerivative",
                "UpdateDiscreteStates", "SetTime", "GetNumberOfContinuousStates",
                "GetNumberOfVariableDependencies", "GetOutputDerivatives", "ActivateModelPartition")


def _sequence(rng: random.Random, slot: int, v: dict) -> tuple[list[str], list[str]]:
    """(valid prefix, forbidden calls): a random valid prefix from instantiation, then one
    forbidden call (and, for a use after free, the free before it)."""
    real = {n: x for n, x in v.items() if x[3] == "Float64" and x[2] != "independent"}
    inputs = [n for n, x in real.items() if x[2] == "input"]
    params = [n for n, x in real.items() if x[2] == "parameter"]
    strings = [n for n, x in v.items() if x[3] == "String"]
    state, t = "instantiated", 0.0
    calls = [f"instantiate {slot} s{slot}"]

    def values(n, k):
        return " ".join(repr(round(rng.uniform(-1, 1), 3)) for _ in range(k))
    for _ in range(rng.randrange(0, 12)):
        kinds = [k for k, states in _ALLOWED.items() if state in states]
        kind = rng.choice(kinds)
        if kind == "getf":
            names = rng.sample(list(real), rng.randrange(1, 4))
            calls.append(f"getf {slot} {sum(real[n][1] for n in names)} " + " ".join(str(real[n][0]) for n in names))
        elif kind == "setf_input":
            n = rng.choice(inputs)
            calls.append(f"setf {slot} {real[n][1]} {real[n][0]} = {values(n, real[n][1])}")
        elif kind == "setf_param":
            n = rng.choice([p for p in params if p in ("x_init", "xh_init", "zh_init", "g", "rho")] or params)
            calls.append(f"setf {slot} {real[n][1]} {real[n][0]} = {values(n, real[n][1])}")
        elif kind == "gets":
            if not strings:
                continue
            calls.append(f"gets {slot} {v[rng.choice(strings)][0]}")
        elif kind == "step":
            calls.append(f"step {slot} {t!r} 0.01")
            t = round(t + 0.01, 10)
        elif kind == "enter":
            calls.append(f"enter {slot} 0")
        else:
            calls.append(f"{kind} {slot}")
        if kind in _NEXT:
            state = _NEXT[kind]
            if kind == "reset":
                t = 0.0
    # one forbidden call
    out_of_state = [k for k, states in _ALLOWED.items() if state not in states and k in _NEXT or
                    (k == "step" and state != "step")]
    choice = rng.choice(["state", "free", "vr", "size", "nan", "type", "unsupported", "output", "param",
                         "early_get"])
    outputs = [n for n, x in real.items() if x[2] == "output"]
    if choice == "state" and out_of_state:
        k = rng.choice(out_of_state)
        bad = [f"step {slot} {t!r} 0.01" if k == "step" else f"enter {slot} 0" if k == "enter" else f"{k} {slot}"]
    elif choice == "free":
        bad = [rng.choice([f"getf {slot} 1 {real[outputs[0]][0]}", f"step {slot} {t!r} 0.01", f"exit {slot}",
                           f"setf {slot} 1 {real[inputs[0]][0]} = 1.0", f"terminate {slot}", f"reset {slot}"])]
        return calls + [f"free {slot}"], bad
    elif choice == "vr":
        bad = [f"getf {slot} 1 {rng.choice([len(v) + 7, 4000, 2 ** 31 - 1])}"]
    elif choice == "size" and state != "terminated":
        n = rng.choice(inputs)
        bad = [f"setf {slot} {real[n][1] + rng.choice([-1, 1])} {real[n][0]} = {values(n, real[n][1] + 1)}"]
    elif choice == "nan" and state != "terminated":
        n = rng.choice(inputs)
        vals = values(n, real[n][1]).split()
        vals[rng.randrange(len(vals))] = rng.choice(["nan", "inf", "-inf"])
        bad = [f"setf {slot} {real[n][1]} {real[n][0]} = {' '.join(vals)}"]
    elif choice == "type":
        bad = [f"{rng.choice(['get', 'set'])} {slot} {rng.choice(_TYPES)} {rng.randrange(len(v))}"]
    elif choice == "output":
        n = rng.choice(outputs)
        bad = [f"setf {slot} {real[n][1]} {real[n][0]} = {values(n, real[n][1])}"]
    elif choice == "early_get" and state == "instantiated":
        bad = [f"getf {slot} 1 {real[outputs[-1]][0]}"]
    elif choice == "param" and state in ("step", "terminated"):
        n = rng.choice(params)
        bad = [f"setf {slot} {real[n][1]} {real[n][0]} = {values(n, real[n][1])}"]
    else:
        bad = [f"call {slot} {rng.choice(_UNSUPPORTED)}"]
    return calls, bad


def test_random_call_sequences_never_crash_and_no_forbidden_call_is_answered_ok(programs, fmus):
    """120 random sequences on the follower (valid prefix, then one forbidden call: out of order,
    after free, unknown value reference, wrong nValues, a NaN or inf input, a type the FMU lacks,
    an unsupported function, an output or a fixed parameter set): in one C process with no
    Python in it, which never dies; every valid call is fmi3OK, every forbidden one fmi3Error or
    fmi3Fatal."""
    rng = random.Random(20261225)
    _, _, _, v = fmus["follower", 3]
    script: list[tuple[str, str]] = []          # (line, "ok" | "bad" | "free")
    for j in range(120):
        slot = j % 8
        ok, bad = _sequence(rng, slot, v)
        script += [(c, "free" if c.startswith("free") else "ok") for c in ok] + [(c, "bad") for c in bad]
        script.append((f"free {slot}", "free"))
    p = _run(programs["fmi3_calls"], fmus["follower", 3], "\n".join(c for c, _ in script) + "\n")
    assert p.returncode == 0 and p.stdout.endswith("done\n"), (p.returncode, p.stderr[-3000:])
    results = _results(p.stdout)
    assert [cmd for cmd, _, _ in results] == [c for c, _ in script]
    n_bad = n_ok = 0
    for (line, want), (_, st, _) in zip(script, results):
        if want == "bad":
            assert st in (3, 4), (line, st)
            n_bad += 1
        elif want == "ok":
            assert st == 0, (line, st)
            n_ok += 1
    assert n_bad == 120 and n_ok > 300
