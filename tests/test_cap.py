"""gains.c_max: the adaptive law with a cap (projection), in the schema, the reference, the
follower FMU and the export; reference and co-simulation agree on the capped paper scenario."""

from __future__ import annotations

import dataclasses
import zipfile

import numpy as np
import pytest

import bipcons
from bipcons import dynamics, metrics, reference
from bipcons.errors import ScenarioError
from bipcons.scenario import loads

CAP = 1.03


@pytest.fixture(scope="module")
def capped(paper_scenario):
    return paper_scenario.replace(gains=dataclasses.replace(paper_scenario.gains, c_max=CAP))


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus_cap")


def _text(root, gains_extra: str) -> str:
    text = (root / "scenarios" / "paper.toml").read_text()
    anchor = "\nleader_observer = \"central\""
    assert text.count(anchor) == 1
    head, tail = text.split(anchor)
    line, rest = tail.split("\n", 1)
    return head + anchor + line + "\n" + gains_extra + "\n" + rest


# --------------------------------------------------------------------------- the schema
def test_the_cap_is_none_by_default_and_round_trips(paper_scenario, capped, root):
    assert paper_scenario.gains.c_max is None and "c_max" not in paper_scenario.to_data()["gains"]
    assert paper_scenario.params().c_max == np.inf
    assert capped.to_data()["gains"]["c_max"] == CAP and capped.params().c_max == CAP
    s = loads(_text(root, "c_max = 1.2"), path="x.toml")
    assert s.gains.c_max == 1.2


@pytest.mark.parametrize("extra, message", [
    ("c_max = 0.9", "x.toml: gains.c_max: 0.9 is below c_1(0) = 1 (gains.c0): the cap must keep "
                    "every c_i at or above its start value (SPEC 5: c_i(t) >= c_i(0) >= c_n)"),
    ("c_max = 1.2\n[gains.design]\nc_n = 1.5",
     "x.toml: gains.c_max: 1.2 is below gains.design.c_n = 1.5: the proof of Theorem 2 needs "
     "c_i(t) >= c_n (SPEC 5)"),
])
def test_a_cap_that_contradicts_the_theorem_is_refused_with_the_numbers(root, extra, message):
    with pytest.raises(ScenarioError) as e:
        loads(_text(root, extra), path="x.toml")
    assert str(e.value) == message


def test_a_cap_below_one_of_several_start_gains_names_it(root):
    text = _text(root, "c_max = 1.1").replace("\nc0 = 1.0 ", "\nc0 = [1.0, 1.0, 1.2, 1.0] ")
    with pytest.raises(ScenarioError, match=r"gains.c_max: 1.1 is below c_3\(0\) = 1.2"):
        loads(text, path="x.toml")


def test_cap_gain_is_the_projection():
    p = dynamics.Params(*[None] * 15, c_max=1.5)
    np.testing.assert_array_equal(dynamics.cap_gain(p, np.array([1.0, 1.5, 2.0])), [1.0, 1.5, 1.5])
    free = dynamics.Params(*[None] * 15)
    c = np.array([1.0, 1e300])
    assert dynamics.cap_gain(free, c).tobytes() == c.tobytes()


# --------------------------------------------------------------------------- the engines
def test_the_reference_stops_each_gain_at_the_cap(capped, paper_scenario):
    free = bipcons.simulate(paper_scenario, t_end=10.0)
    ref = bipcons.simulate(capped, t_end=10.0)
    assert free.c.max() > CAP + 0.01                       # the law would raise it further
    assert ref.c.max() == CAP                              # reached, never passed
    hit = ref.c >= CAP
    for i in range(ref.c.shape[1]):                        # and it stays there once reached
        if hit[:, i].any():
            assert hit[np.argmax(hit[:, i]):, i].all()
    below = ~hit.any(axis=1)                               # identical to the free law until then
    np.testing.assert_array_equal(ref.c[below], free.c[below])


def test_the_jitted_and_the_numpy_reference_cap_alike(capped):
    y = reference.rk4_numpy(capped, 300)
    r = bipcons.simulate(capped, t_end=0.3, output_interval=0.3)
    np.testing.assert_allclose(r.c[-1], y[6], rtol=1e-12)
    assert y[6].max() <= CAP


def test_reference_and_cosimulation_agree_on_the_capped_paper_scenario(capped, fmu_dir):
    ref = bipcons.simulate(capped, t_end=30.0)
    co = bipcons.cosimulate(capped, t_end=30.0, fmu_dir=fmu_dir)
    assert co.c.max() == CAP and ref.c.max() == CAP
    np.testing.assert_allclose(co.c[-1], ref.c[-1], rtol=1e-2)
    mr, mc = metrics.compute(ref), metrics.compute(co)
    for key in ("t_settle_0.05", "t_settle_0.01"):
        assert abs(mc[key] - mr[key]) <= 0.3, key
    assert mc["delta_max_last20s"] == pytest.approx(mr["delta_max_last20s"], rel=0.2)
    for i in (1, 2):
        assert mc["mae_f"][i] == pytest.approx(mr["mae_f"][i], rel=0.2)


def test_the_follower_fmu_takes_the_cap_as_a_parameter(capped, paper_scenario):
    from bipcons.orchestrator.network import network
    caps = {c.name: c.parameters.get("c_max") for c in network(capped).instances
            if c.name.startswith("follower")}
    assert set(caps.values()) == {CAP}
    free = {c.parameters.get("c_max") for c in network(paper_scenario).instances
            if c.name.startswith("follower")}
    assert free == {0.0}                                   # 0: no cap, the paper's law


def test_the_follower_fmu_refuses_a_cap_below_its_start_gain(capped, fmu_dir):
    from bipcons.errors import SimulationError
    s = capped.replace(initial=dataclasses.replace(capped.initial, c=np.full(4, 1.0)))
    from bipcons.orchestrator import network
    real = network._follower_parameters

    def low(scenario, i, nb):
        fp = real(scenario, i, nb)
        fp["c_max"] = 0.5
        return fp
    import unittest.mock
    with unittest.mock.patch.object(network, "_follower_parameters", low):
        with pytest.raises(SimulationError, match="c_max = 0.5 must be 0 .no cap. or >= c_init = 1"):
            bipcons.cosimulate(s, t_end=0.01, fmu_dir=fmu_dir)


def test_the_export_carries_the_cap(capped, fmu_dir, tmp_path):
    from bipcons.export import export_ssp, read_ssd
    path = export_ssp(capped, tmp_path, fmu_dir=fmu_dir)
    folder = tmp_path / "unzipped"
    zipfile.ZipFile(path).extractall(folder)
    params = {c.name: c.parameters for c in read_ssd(folder).components}
    assert [params[f"follower_{i}"]["c_max"] for i in range(1, 5)] == [CAP] * 4
