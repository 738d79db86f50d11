"""FMUs defend themselves (issue 7): non-finite inputs, bad step sizes and fixed parameters set
after initialisation are refused with a message naming the variable, at two levels: the slave
class driven directly, then the built FMU driven by fmpy (pythonfmu 0.7 reports every refusal
as fmi2Fatal, the only non-OK status its wrapper lets Python return from these calls)."""

from __future__ import annotations

import math

import pytest

from bipcons.fmus.build import FMUSpec, build_fmu


def _plant(**config):
    from bipcons.fmus.runtime.slaves import Plant

    class P(Plant):
        CONFIG = dict(n=2, m=1, p=2, q=1, **config)
    return P(instance_name="plant1", resources="", visible=False, logging_on=False)


def _vr(slave, name):
    return next(vr for vr, v in slave.vars.items() if v.name == name)


def _ready(s):
    s.set_real([_vr(s, "A[1,1]")], [-2.0])
    s.setup_experiment(0.0)
    s.enter_initialization_mode()
    s.exit_initialization_mode()
    return s


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_slave_refuses_a_non_finite_input(value):
    s = _ready(_plant())
    u = _vr(s, "u[1]")
    with pytest.raises(ValueError, match=r"^plant1: fmi2SetReal: u\[1\] = (nan|inf|-inf) is not "
                                         r"finite \(nothing was set\)$"):
        s.set_real([u], [value])
    assert s.get_real([u]) == [0.0]


def test_slave_refuses_a_non_finite_parameter_before_initialisation():
    s = _plant()
    with pytest.raises(ValueError, match=r"fmi2SetReal: B\[2,1\] = nan is not finite"):
        s.set_real([_vr(s, "B[2,1]")], [math.nan])


@pytest.mark.parametrize("h", [0.0, -1e-3, math.nan, math.inf])
def test_slave_refuses_a_bad_step_size(h):
    s = _ready(_plant())
    x = _vr(s, "x[1]")
    before = s.get_real([x])
    with pytest.raises(ValueError, match=r"^plant1: fmi2DoStep: communicationStepSize = "
                                         r".* the step must be a finite number > 0"):
        s.do_step(0.0, h)
    assert s.get_real([x]) == before


def test_slave_refuses_a_fixed_parameter_after_initialisation():
    s = _ready(_plant())
    a = _vr(s, "A[1,1]")
    with pytest.raises(ValueError, match=r"^plant1: fmi2SetReal: parameter A\[1,1\] is fixed: it "
                                         r"can be set only before fmi2ExitInitializationMode"):
        s.set_real([a], [-5.0])
    assert s.get_real([a]) == [-2.0]          # reads back what the dynamics use
    s.set_real([_vr(s, "u[1]")], [1.0])       # inputs stay settable


def test_follower_refuses_a_string_parameter_after_initialisation():
    from bipcons.fmus.runtime.slaves import Follower

    class F(Follower):
        CONFIG = dict(n=2, m=1, p=2, q=1, r=2, k=1, distributed=False)
    s = F(instance_name="follower1", resources="", visible=False, logging_on=False)
    s.setup_experiment(0.0)
    s.enter_initialization_mode()
    s.exit_initialization_mode()
    with pytest.raises(ValueError, match=r"^follower1: fmi2SetString: parameter observer_sign "
                                         r"is fixed"):
        s.set_string([_vr(s, "observer_sign")], ["paper"])
    assert s.get_string([_vr(s, "observer_sign")]) == ["stable"]


@pytest.fixture(scope="module")
def plant_fmu(tmp_path_factory):
    return build_fmu(FMUSpec("plant", (2, 1, 2, 1)), tmp_path_factory.mktemp("fmus"))


def _instance(path, tmp_path, name="plant1"):
    import fmpy
    from fmpy.fmi2 import FMU2Slave
    md = fmpy.read_model_description(str(path))
    ud = fmpy.extract(str(path), unzipdir=str(tmp_path / name))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    log = []

    def logger(_c, _inst, status, _cat, message):
        log.append((status, message.decode()))
    s = FMU2Slave(guid=md.guid, unzipDirectory=ud, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName=name)
    s.instantiate(loggingOn=True, callbacks=None)
    return s, vr, log


@pytest.mark.parametrize("case", ["nan_input", "negative_step", "zero_step", "fixed_parameter"])
def test_built_fmu_refuses(case, plant_fmu, tmp_path):
    s, vr, _ = _instance(plant_fmu, tmp_path)
    try:
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        with pytest.raises(Exception, match="status 4"):
            if case == "nan_input":
                s.setReal([vr["u[1]"]], [math.nan])
            elif case == "negative_step":
                s.doStep(0.0, -1e-3)
            elif case == "zero_step":
                s.doStep(0.0, 0.0)
            else:
                s.setReal([vr["A[1,1]"]], [3.0])
    finally:
        s.freeInstance()      # after a refusal: must not corrupt anything


def test_master_reports_the_refused_variable(plant_fmu, tmp_path):
    """Through the master's slave wrapper: the status is fmi2Fatal and the FMU's log (what
    a SimulationError quotes) names the instance and the variable."""
    import numpy as np

    from bipcons.orchestrator.slave import FMUSlave, LoadedFMU
    s = FMUSlave("plant1", LoadedFMU(plant_fmu, tmp_path / "x"), inputs=("u[1]", "f[1]"),
                 outputs=("x[1]",))
    outputs, inputs = np.zeros(1), np.array([math.nan, 0.0])
    s.instantiate()
    try:
        s.enter_initialization(0.0)
        s.exit_initialization()
        s.bind(outputs, inputs)
        assert s.set_inputs() == 4
        assert "plant1: fmi2SetReal: u[1] = nan is not finite (nothing was set)" in s.log_tail()
        s.failed = True
    finally:
        s.free()


def test_huge_finite_inputs_are_accepted():
    """The fast check sums the values (1e308 + 1e308 overflows): the exact check must then
    accept finite values."""
    s = _ready(_plant())
    u, f = _vr(s, "u[1]"), _vr(s, "f[1]")
    s.set_real([u, f], [1e308, 1e308])
    assert s.get_real([u, f]) == [1e308, 1e308]


@pytest.mark.parametrize("fmi", [2, 3])
def test_handle_registry_of_many_instances(fmi, plant_fmu, tmp_path, capfd):
    """The loaders' registry of live handles (a hash set since issue 25, one source for both:
    fmus/loader/registry.c; the FMI 3.0 loader scanned a list until then) with 150 instances of
    one FMU, grown past three rehashes and emptied in a random order: after every free the
    freed handle is refused with its name, every other live handle still works (checked all of
    them, each time), freeing twice is refused, and new instances after that work too. An
    independent observer: the outcome of each call, not the table."""
    import random

    import fmpy
    if fmi == 3:
        pytest.importorskip("pythonfmu3")
        from fmpy.fmi3 import FMU3Slave as Slave
        path = build_fmu(FMUSpec("plant", (2, 1, 2, 1)).as_fmi(3), tmp_path / "fmu3")
    else:
        from fmpy.fmi2 import FMU2Slave as Slave
        path = plant_fmu
    md = fmpy.read_model_description(str(path))
    ud = fmpy.extract(str(path), unzipdir=str(tmp_path / "u"))
    name_a = "A" if fmi == 3 else "A[1,1]"
    vr = next(v.valueReference for v in md.modelVariables if v.name == name_a)
    values = [-1.5] * (4 if fmi == 3 else 1)
    free_fn = f"fmi{fmi}FreeInstance"

    def new(name):
        s = Slave(guid=md.guid, unzipDirectory=ud, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName=name)
        if fmi == 3:
            s.instantiate()
        else:
            s.instantiate(loggingOn=False)
        return s

    def free(s):
        getattr(s, free_fn)(s.component)

    def works(s) -> bool:      # setting a parameter: allowed in the instantiated state
        try:
            (s.setFloat64 if fmi == 3 else s.setReal)([vr], values)
        except Exception as e:  # noqa: BLE001 - fmpy's FMICallException for a refused call
            assert "status 3" in str(e) or "error" in str(e).lower(), e
            return False
        return True

    slaves = {f"p{i}": new(f"p{i}") for i in range(150)}
    try:
        assert all(works(s) for s in slaves.values())
        live = list(slaves)
        random.Random(25).shuffle(live)
        freed = []
        while live:
            name = live.pop()
            s = slaves[name]
            free(s)
            freed.append(name)
            capfd.readouterr()
            assert not works(s)
            assert f"instance {name} was freed by {free_fn}: call refused" in capfd.readouterr().err
            assert all(works(slaves[n]) for n in live), f"a live handle refused after freeing {name}"
        s = slaves[freed[0]]
        free(s)           # twice: refused with the message, no crash
        assert f"{free_fn}: instance {freed[0]} was freed" in capfd.readouterr().err
        again = {f"q{i}": new(f"q{i}") for i in range(40)}
        slaves.update(again)
        assert all(works(s) for s in again.values())
        assert not any(works(slaves[n]) for n in freed)
        for s in again.values():
            free(s)
    finally:
        for s in slaves.values():
            s.freeLibrary()
