"""FMI 3.0 beside FMI 2.0 (issue 24): the same slaves built with pythonfmu3, vectors as arrays.

Checked against the FMI 2.0 FMUs of the same scenario (a second, independent route: pythonfmu's
wrapper and scalar names), never against the FMI 3.0 FMUs themselves."""

from __future__ import annotations

import ctypes
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest

from bipcons.fmus.build import FMUSpec, build_fmu
from bipcons.fmus.runtime.base import element_names

pytest.importorskip("pythonfmu3")


@pytest.fixture(scope="module")
def paper_fmus(paper_scenario, tmp_path_factory):
    """{instance: (FMI 2.0 path, FMI 3.0 path)} of the paper's build-fmus."""
    from bipcons import orchestrator
    out = tmp_path_factory.mktemp("fmi3")
    two = orchestrator.build_fmus(paper_scenario, out / "2")
    three = orchestrator.build_fmus(paper_scenario, out / "3", fmi=3)
    return {name: (two[name], three[name]) for name in two}


def _md(path) -> ET.Element:
    with zipfile.ZipFile(path) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


def test_every_fmi3_fmu_validates_with_zero_problems(paper_fmus):
    from fmpy.validation import validate_fmu
    files = sorted({p3 for _, p3 in paper_fmus.values()})
    assert len(files) == 4          # leader, plant, follower with 1 and with 2 neighbour slots
    for f in files:
        assert validate_fmu(str(f)) == [], f.name
        assert _md(f).get("fmiVersion") == "3.0"


def test_arrays_with_dimensions_and_every_start_value_of_the_fmi2_fmu(paper_fmus, paper_scenario):
    """Each FMI 2.0 scalar element is one element of an FMI 3.0 array of the declared shape, and
    every parameter and input carries the FMI 2.0 start value: exactly the scenario's (17
    digits; pythonfmu writes FMI 2.0 start values with 16, so those agree to 1e-15)."""
    from bipcons.export import system
    from bipcons.orchestrator.network import network
    given = {inst.name: dict(c.spec.start) for inst, c in zip(network(paper_scenario).instances,
                                                                system(paper_scenario).components)}
    firsts = {}
    for name, (_, p3) in paper_fmus.items():      # a shared FMU holds its first instance's values
        firsts.setdefault(p3, given[name])
    for name, (p2, p3) in paper_fmus.items():
        starts2 = {}
        for v in _md(p2).find("ModelVariables"):
            real = v.find("Real")
            if real is not None and v.get("causality") != "output":
                starts2[v.get("name")] = float(real.get("start"))
        names2 = {v.get("name") for v in _md(p2).find("ModelVariables")}
        seen = set()
        root = _md(p3)
        independent = [v for v in root.find("ModelVariables") if v.get("causality") == "independent"]
        assert [v.get("name") for v in independent] == ["time"]
        for v in root.find("ModelVariables"):
            if v.tag != "Float64" or v.get("causality") == "independent":
                continue
            shape = tuple(int(d.get("start")) for d in v.findall("Dimension"))
            elements = element_names(v.get("name"), shape)
            seen.update(elements)
            if v.get("causality") in ("parameter", "input"):
                start = [float(x) for x in v.get("start").split()]
                np.testing.assert_allclose(start, [starts2[e] for e in elements], rtol=1e-15, atol=0)
                exact = [firsts[p3][e] for e in elements if e in firsts[p3]]
                assert [x for x, e in zip(start, elements) if e in firsts[p3]] == exact
        strings2 = {v.get("name") for v in _md(p2).find("ModelVariables") if v.find("String") is not None}
        assert seen | strings2 == names2, name
        assert {v.get("name") for v in root.find("ModelVariables") if v.tag == "String"} == strings2


def test_fmi3_fmus_in_fmpy_equal_the_fmi2_fmus(paper_fmus):
    """fmpy.simulate_fmu on each FMU alone (its neighbourhood frozen at the start values):
    every output of the FMI 3.0 FMU equals the FMI 2.0 FMU's to the bit."""
    import fmpy
    for name in ("leader", "plant1", "follower1", "follower4"):
        p2, p3 = paper_fmus[name]
        outs3 = [v.get("name") for v in _md(p3).find("ModelVariables") if v.get("causality") == "output"]
        outs2 = [v.get("name") for v in _md(p2).find("ModelVariables") if v.get("causality") == "output"]
        r2 = fmpy.simulate_fmu(str(p2), stop_time=0.2, output=outs2)
        r3 = fmpy.simulate_fmu(str(p3), stop_time=0.2, output=outs3)
        a2 = np.column_stack([r2[n] for n in outs2])
        a3 = np.column_stack([r3[n].reshape(len(r3), -1) for n in outs3])
        assert a2.shape == a3.shape and a2.shape[0] == 201
        assert np.array_equal(a2, a3), name


def test_the_follower_u_depends_on_the_neighbour_arrays_only(paper_fmus):
    root = _md(paper_fmus["follower4"][1])
    by_vr = {v.get("valueReference"): v.get("name") for v in root.find("ModelVariables")}
    deps = {by_vr[o.get("valueReference")]: sorted(by_vr[d] for d in o.get("dependencies").split())
            for o in root.find("ModelStructure").findall("Output")}
    assert deps["u"] == ["xh_nb1", "xh_nb2"]
    assert all(d == [] for k, d in deps.items() if k != "u")
    assert root.find("CoSimulation").get("canHandleVariableCommunicationStepSize") == "true"


def _instance(path, tmp_path, name="p"):
    import fmpy
    from fmpy.fmi3 import FMU3Slave
    md = fmpy.read_model_description(str(path))
    unzip = fmpy.extract(str(path), unzipdir=str(tmp_path / name))
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=name)
    fmu.instantiate()
    return md, fmu


def test_a_wrong_array_size_or_an_unknown_value_reference_is_refused(tmp_path, fmi3_fmu_cache):
    """nValues must be the number of elements; a value reference must name a Float64 array:
    refused (never fmi3OK), nothing set."""
    from fmpy.fmi3 import fmi3Float64, fmi3ValueReference
    path = build_fmu(FMUSpec("plant", (2, 1, 2, 1), fmi=3), fmi3_fmu_cache)
    md, fmu = _instance(path, tmp_path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu.enterInitializationMode()
    vrs = (fmi3ValueReference * 1)(vr["x_init"])
    three = (fmi3Float64 * 3)(1.0, 2.0, 3.0)
    with pytest.raises(Exception, match="status [34]"):
        fmu.fmi3SetFloat64(fmu.component, vrs, 1, three, 3)
    with pytest.raises(Exception, match="status [34]"):
        fmu.setFloat64([99], [1.0])
    with pytest.raises(Exception, match="status [34]"):
        fmu.setFloat64([vr["time"]], [1.0])
    fmu.freeInstance()               # after the refusals: freed without a crash
    md, fmu = _instance(path, tmp_path, "q")
    fmu.enterInitializationMode()
    fmu.setFloat64([vr["x_init"]], [1.0, -2.0])
    fmu.exitInitializationMode()
    assert fmu.getFloat64([vr["x"]], nValues=2) == [1.0, -2.0]
    fmu.terminate()
    fmu.freeInstance()


def test_build_fmus_cli_fmi3(tmp_path, paper_scenario, cli_inprocess, paper_fmus):
    import shutil
    (tmp_path / "f").mkdir()
    for _, p3 in paper_fmus.values():          # the cache the CLI reuses (the same FMUs)
        for f in (p3, p3.with_name(p3.name + ".sha256")):
            shutil.copy2(f, tmp_path / "f" / f.name)
    code, err = cli_inprocess("build-fmus", paper_scenario.path, "--out", str(tmp_path / "f"), "--fmi", "3")
    assert code == 0, err
    assert all("_fmi3" in p.name for p in (tmp_path / "f").glob("*.fmu"))
    assert sorted(p.name.split("_")[1] for p in (tmp_path / "f").glob("*.fmu")) == ["follower", "follower",
                                                                                  "leader", "plant"]


def test_unknown_fmi_version_is_refused():
    with pytest.raises(ValueError, match="FMI version"):
        FMUSpec("plant", (2, 1, 2, 1), fmi=4)


def test_the_start_time_reaches_the_slave_through_the_loader_and_without_it_a_step_is_refused(
        tmp_path, monkeypatch, fmi3_fmu_cache):
    """pythonfmu3 drops fmi3EnterInitializationMode's startTime: the loader passes it (the FMU
    starts at t0 = 1 and steps from there); an FMU built without the loader starts at its
    DefaultExperiment start and refuses a first step from another time (fmi3Discard)."""
    from fmpy.fmi3 import fmi3Boolean, fmi3Float64

    from bipcons.fmus import loader

    def first_step(path, name, t0):
        md, fmu = _instance(path, tmp_path, name)
        vr = {v.name: v.valueReference for v in md.modelVariables}
        fmu.enterInitializationMode(startTime=t0)
        fmu.exitInitializationMode()
        flags = [fmi3Boolean(True) for _ in range(3)]
        last = fmi3Float64(-1.0)
        st = fmu._functions["fmi3DoStep"](fmu.component, t0, 0.1, fmi3Boolean(True),
                                          *[ctypes.byref(f) for f in flags], ctypes.byref(last))
        time = fmu.getFloat64([vr["time"]])[0]
        fmu.freeInstance()
        return st, [f.value for f in flags], last.value, time

    guarded = build_fmu(FMUSpec("plant", (2, 1, 2, 1), fmi=3), fmi3_fmu_cache)
    assert first_step(guarded, "a", 1.0) == (0, [False, False, False], 1.1, 1.1)
    monkeypatch.setattr(loader, "unavailable", lambda: "no C compiler (test)")
    bare = build_fmu(FMUSpec("plant", (2, 1, 2, 1), fmi=3), tmp_path / "b")
    with zipfile.ZipFile(bare) as z:
        assert not any(n.endswith(".pythonfmu.so") for n in z.namelist())
    assert first_step(bare, "b", 0.0)[0] == 0
    assert first_step(bare, "c", 1.0)[0] == 2          # fmi3Discard: never stepped from t0 = 0


def test_past_the_first_step_the_loader_steps_the_slave_and_any_other_outcome_is_pythonfmu3s(
        tmp_path, fmi3_fmu_cache):
    """The loader answers a plain step through the slave's Front._step_fast (counted here: the
    first step not taken there, -1, then every one answered 0 and fmi3OK, the state the same as
    stepping through pythonfmu3's wrapper); a step that raises (h = NaN) is stored and raised
    from pythonfmu3's fmi3DoStep: fmi3Fatal with the slave's message in FMI 3.0 names."""
    import sys

    import fmpy
    from fmpy.fmi3 import FMU3Slave, fmi3Boolean, fmi3Float64
    path = build_fmu(FMUSpec("plant", (2, 1, 2, 1), fmi=3).with_start({"x_init[1]": 2.0, "x_init[2]": -1.0}),
                     fmi3_fmu_cache)
    md = fmpy.read_model_description(str(path))
    ident = md.coSimulation.modelIdentifier
    vr = {v.name: v.valueReference for v in md.modelVariables}
    messages = []

    def run(name, steps, patch=None):
        unzip = fmpy.extract(str(path), unzipdir=str(tmp_path / name))
        fmu = FMU3Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=ident, instanceName=name)
        fmu.instantiate(logMessage=lambda env, status, cat, msg: messages.append((status, msg.decode())))
        fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
        flags, last, out = [fmi3Boolean(True) for _ in range(3)], fmi3Float64(-1.0), []
        for k, h in enumerate(steps):
            st = fmu._functions["fmi3DoStep"](fmu.component, k * 0.01, h, fmi3Boolean(True),
                                              *[ctypes.byref(f) for f in flags], ctypes.byref(last))
            out.append((st, [f.value for f in flags], last.value))
        x = fmu.getFloat64([vr["x"]], nValues=2) if out[-1][0] < 3 else None
        fmu.freeInstance()
        return out, x

    run("a", [0.01])                          # the FMU's module imported
    front = sys.modules[ident]._Front
    codes = []
    real = front._step_fast

    def counted(self, t, h):
        codes.append(real(self, t, h))
        return codes[-1]
    try:
        front._step_fast = lambda self, t, h: -1      # every step through pythonfmu3's wrapper
        plain, x_plain = run("p", [0.01] * 5)
        front._step_fast = counted
        fast, x_fast = run("b", [0.01] * 5)
        assert codes == [-1, 0, 0, 0, 0] and fast == plain and x_fast == x_plain
        assert all(o == (0, [False, False, False], pytest.approx((k + 1) * 0.01, abs=1e-15))
                   for k, o in enumerate(fast))
        codes.clear()
        bad, _ = run("c", [0.01, 0.01, float("nan")])
        assert codes == [-1, 0, -2] and [o[0] for o in bad] == [0, 0, 4]      # fmi3Fatal
        assert any("fmi3DoStep: communicationStepSize = nan" in m for _, m in messages)
        assert not any("fmi2" in m for _, m in messages)
    finally:
        front._step_fast = real


def test_the_loader_gets_and_sets_through_the_core_and_any_other_outcome_is_pythonfmu3s(
        tmp_path, fmi3_fmu_cache):
    """From initialization mode on, fmi3GetFloat64/fmi3SetFloat64 are the loader's own calls of
    the core's get_real/set_real with the element list Front._io_elements gave (asked once per
    list; the parameter set in the instantiated state goes through pythonfmu3's wrapper): the
    numbers and statuses of the same calls all through pythonfmu3's wrapper (every list refused to
    the loader), bit for bit. A set that queues a message is answered by pythonfmu3's call (the
    message relayed once, nothing set twice); a get that raises too: fmi3Fatal with the slave's
    message in FMI 3.0 names, nothing read twice, and the instance freed without a crash. After
    fmi3Reset (a new slave) the loader asks for the lists again, and the numbers are the same."""
    import sys

    import fmpy
    from fmpy.fmi3 import FMU3Slave, fmi3Float64, fmi3ValueReference
    path = build_fmu(FMUSpec("plant", (2, 1, 2, 1), fmi=3), fmi3_fmu_cache)
    md = fmpy.read_model_description(str(path))
    ident = md.coSimulation.modelIdentifier
    vr = {v.name: v.valueReference for v in md.modelVariables}
    messages: list = []
    asked: list = []          # (instance, value references) Front._io_elements was asked for
    lists: set = set()        # ids of the lists it gave (the loader keeps them alive)
    calls: list = []          # (instance, "get"/"set", with a list the loader was given)
    trigger = {"warn": False, "fail": False}

    def run(name, reset=False):
        unzip = fmpy.extract(str(path), unzipdir=str(tmp_path / name))
        fmu = FMU3Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=ident, instanceName=name)
        fmu.instantiate(logMessage=lambda env, status, cat, msg: messages.append((name, status, msg.decode())))
        get, put = fmu._functions["fmi3GetFloat64"], fmu._functions["fmi3SetFloat64"]
        ins, outs = (fmi3ValueReference * 2)(vr["u"], vr["f"]), (fmi3ValueReference * 2)(vr["y"], vr["x"])
        if reset:                             # other values first, then a new slave
            fmu.setFloat64([vr["x_init"]], [5.0, 5.0])
            fmu.enterInitializationMode(startTime=0.0)
            fmu.exitInitializationMode()
            put(fmu.component, ins, 2, (fmi3Float64 * 2)(1.0, 1.0), 2)
            fmu.doStep(0.0, 0.01)
            get(fmu.component, outs, 2, (fmi3Float64 * 4)(), 4)
            fmu.reset()
        fmu.setFloat64([vr["x_init"]], [2.0, -1.0])
        fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
        out = []
        for k in range(6):
            trigger["warn"], trigger["fail"] = k == 2, k == 4
            st_set = put(fmu.component, ins, 2, (fmi3Float64 * 2)(0.1 * k, -0.2 + 0.05 * k), 2)
            fmu.doStep(k * 0.01, 0.01)
            values = (fmi3Float64 * 4)()
            st_get = get(fmu.component, outs, 2, values, 4)
            out.append((st_set, st_get, list(values) if st_get == 0 else None))
            if st_get > 1:
                break
        trigger["fail"] = False
        fmu.freeInstance()
        return out

    run("a")                                  # the FMU's module imported
    front, core = sys.modules[ident]._Front, sys.modules[ident]._Core
    real = front._io_elements, core.get_real, core.set_real

    def io_elements(self, vrs):
        els = real[0](self, vrs)
        asked.append((self.instance_name, list(vrs)))
        lists.add(id(els))
        return els

    def get_real(self, vrs):
        calls.append((self.instance_name, "get", id(vrs) in lists))
        if trigger["fail"]:
            raise ValueError(f"{self.instance_name}: fmi2GetReal: made to fail (test)")
        return real[1](self, vrs)

    def set_real(self, vrs, values):
        calls.append((self.instance_name, "set", id(vrs) in lists))
        if trigger["warn"]:
            self.log(f"{self.instance_name}: fmi2SetReal: a warning (test)", 1)
        return real[2](self, vrs, values)
    try:
        core.get_real, core.set_real = get_real, set_real
        front._io_elements = lambda self, vrs: None        # every call through pythonfmu3's wrapper
        plain = run("p")
        front._io_elements = io_elements
        fast = run("b")
        again = run("r", reset=True)
    finally:
        front._io_elements, core.get_real, core.set_real = real
    assert fast == plain == again and len(fast) == 5
    assert [o[:2] for o in fast] == [(0, 0)] * 4 + [(0, 4)]            # the raising get: fmi3Fatal
    lists_of = [[vr["u"], vr["f"]], [vr["y"], vr["x"]]]
    assert asked == [("b", v) for v in lists_of] + [("r", v) for v in lists_of] * 2
    # each host call reached the core once: through pythonfmu3's wrapper in the plain run, the
    # loader's own call in the other (but x_init, set in the instantiated state)
    assert [c for c in calls if c[0] == "p"] == [("p", "set", False)] + [("p", "set", False), ("p", "get", False)] * 5
    assert [c for c in calls if c[0] == "b"] == [("b", "set", False)] + [("b", "set", True), ("b", "get", True)] * 5
    for name in "pbr":
        mine = [(st, m) for n, st, m in messages if n == name]
        assert [st for st, m in mine if "a warning (test)" in m] == [1]
        assert any(st == 4 and "fmi3GetFloat64: made to fail (test)" in m for st, m in mine)
        assert not any("fmi2" in m for _, m in mine)


# --------------------------------------------------------------------------- the master (item 2)
_SERIES = None


def _same(a, b) -> float:
    assert np.array_equal(a.t, b.t) and len(a.t) > 1
    assert set(a.series) == set(b.series)
    return max(float(np.max(np.abs(a.series[k] - b.series[k]))) for k in a.series)


@pytest.fixture(scope="module")
def run_cache(fmi3_fmu_cache):
    return fmi3_fmu_cache


@pytest.mark.parametrize("settings", [dict(), dict(scheme="gauss-seidel"), dict(feedthrough=False),
                                      dict(scheme="gauss-seidel", feedthrough=False)])
def test_fmi3_run_equals_the_fmi2_run_python_and_compiled_step(paper_scenario, run_cache, settings, forced_cosim):
    """The FMI 3.0 FMUs through fmpy.fmi3 give the FMI 2.0 run's numbers to the bit, with the
    Python step (the default settings) and with the compiled step (which steps both versions)."""
    two, used2 = forced_cosim(False, paper_scenario, t_end=0.5, fmu_dir=run_cache, **settings)
    three_c, used3c = forced_cosim(True, paper_scenario, t_end=0.5, fmu_dir=run_cache, fmi=3, **settings)
    assert (used2, used3c) == (False, True)
    assert _same(two, three_c) == 0.0
    if not settings:
        three, used3 = forced_cosim(False, paper_scenario, t_end=0.5, fmu_dir=run_cache, fmi=3)
        assert not used3 and _same(two, three) == 0.0
    assert three_c.meta["fmi"] == 3 and all(v.endswith("_fmi3") for v in three_c.meta["fmus"].values())
    assert "fmi" not in two.meta


@pytest.mark.parametrize("scheme", ["jacobi", "gauss-seidel"])
def test_fmi3_run_with_delay_and_loss_equals_fmi2(paper_scenario, run_cache, scheme, forced_cosim):
    kw = dict(t_end=0.5, fmu_dir=run_cache, scheme=scheme, delay=2, loss=0.3, seed=7)
    two, _ = forced_cosim(None, paper_scenario, **kw)
    three, _ = forced_cosim(None, paper_scenario, fmi=3, **kw)
    assert two.meta["samples_lost"] == three.meta["samples_lost"] > 0
    assert _same(two, three) == 0.0


def test_a_refused_fmi3_step_fails_as_the_fmi2_one_in_fmi3_names(paper_scenario, run_cache, monkeypatch, forced_cosim):
    """theta0 = 1.7e308: a follower refuses its step (fmi3Discard) in both steps, with the FMI
    2.0 run's message in FMI 3.0 names and the same partial results."""
    import importlib
    run_module = importlib.import_module("bipcons.orchestrator.run")
    real = run_module.network

    def huge(sc):
        net = real(sc)
        net.instances[0].parameters.update({"theta0[1,1]": 1.7e308, "theta0[2,1]": 1.7e308})
        return net
    monkeypatch.setattr(run_module, "network", huge)
    kw = dict(t_end=0.2, fmu_dir=run_cache, output_interval=1e-3, divergence_bound=1e308)
    two, _ = forced_cosim(False, paper_scenario, **kw)
    py, _ = forced_cosim(False, paper_scenario, fmi=3, **kw)
    co, used = forced_cosim(True, paper_scenario, fmi=3, **kw)
    assert used and str(py) == str(co)
    assert "(fmi3DoStep) returned fmi3Discard: " in str(co) and "step refused" in str(co)
    assert str(co).replace("fmi3", "fmi2") == str(two).replace("fmi3", "fmi2")
    assert (co.instance, co.time) == (two.instance, two.time)
    assert _same(two.result, co.result) == 0.0


def test_run_cli_fmi3(tmp_path, paper_scenario, cli_inprocess, run_cache):
    code, err = cli_inprocess("run", paper_scenario.path, "--out", str(tmp_path / "r"), "--t-end", "0.05",
                              "--fmi", "3", "--no-plots", "--no-progress", "--fmu-dir", str(run_cache))
    assert code == 0, err
    import json
    meta = json.loads((tmp_path / "r" / "meta.json").read_text())
    assert meta["fmi"] == 3


@pytest.mark.slow
@pytest.mark.parametrize("scheme", ["jacobi", "gauss-seidel"])
def test_six_followers_fmi3_equals_fmi2(root, run_cache, scheme, forced_cosim):
    """The six-follower scenario of tests/hosts (other shapes, more neighbour slots)."""
    from bipcons.scenario import load
    six = load(root / "tests" / "hosts" / "six.toml")
    two, _ = forced_cosim(None, six, t_end=0.5, fmu_dir=run_cache, scheme=scheme)
    three, _ = forced_cosim(None, six, t_end=0.5, fmu_dir=run_cache, scheme=scheme, fmi=3)
    assert _same(two, three) == 0.0
