"""Drop-in FMUs (issue 8): master-independent u, time on a tolerance, the self-contained SSP
export, and the cross-check of the exported archive in libcosim and ecos against bipcons' master.

Two levels as elsewhere: the slave classes driven through ``set_real/get_real/do_step`` in the
orders different masters use, then the exported archive in real hosts. libcosim and ecos run in
a subprocess (:func:`bipcons.toolchains.run_in_subprocess`), so a crash there cannot take the
test session down.
"""

from __future__ import annotations

import importlib.util
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from test_fmus import _follower, _leader

from bipcons import metrics, orchestrator
from bipcons import profiles as pf
from bipcons.export import SSD_NS, SSV_NS, export_ssp, read_ssd, record_columns, system, unzip, validate_ssd
from bipcons.fmus.runtime import slaves
from bipcons.fmus.runtime.slaves import BLOCK
from bipcons.results import SimResult
from bipcons.toolchains import run_in_subprocess


def _vrs(s, name):
    return list(range(*s.span(name)))


def _inputs(rng):
    return dict(y=rng.standard_normal(2), x0=rng.standard_normal(2), xh_nb1=rng.standard_normal(2))


def _set_inputs(s, values):
    for name, v in values.items():
        s.set_real(_vrs(s, name), list(v))


# --------------------------------------------------------------------------- u, master-independent
def test_plain_jacobi_order_drives_the_observer_with_the_u_the_master_read():
    """libcosim's order (step, read u, set new inputs, step) against a follower given the same
    u with the old neighbour input kept: the observers (xh, zh, xh0, th) must agree exactly."""
    rng = np.random.default_rng(3)
    a, b = _follower(), _follower()
    old, new = _inputs(rng), _inputs(rng)
    for s in (a, b):
        _set_inputs(s, old)
        s.do_step(0.0, 1e-3)
    ua = a.get_real(_vrs(a, "u"))                       # right after the step: from old xh_nb
    _set_inputs(a, new)
    assert a.get_real(_vrs(a, "u")) == ua               # latched: a later read cannot change it
    a.do_step(1e-3, 1e-3)
    _set_inputs(b, dict(new, xh_nb1=old["xh_nb1"]))     # u from the old neighbour value ...
    ub = b.get_real(_vrs(b, "u"))
    b.do_step(1e-3, 1e-3)                               # ... and nothing set after the read
    assert ub == ua
    for name in ("xh", "fh", "xh0", "theta_hat"):
        assert a.get_real(_vrs(a, name)) == b.get_real(_vrs(b, name)), name


def test_recomputed_u_sampling_reproduces_the_old_mismatch():
    """u_sampling = "recomputed" (the earlier rule): under libcosim's order the observer uses a
    u recomputed from the new inputs, not the u the master read (and gave the plant)."""
    rng = np.random.default_rng(3)
    a, b = _follower(strings={"u_sampling": "recomputed"}), _follower()
    old, new = _inputs(rng), _inputs(rng)
    for s in (a, b):
        _set_inputs(s, old)
        s.do_step(0.0, 1e-3)
    ua, ub = a.get_real(_vrs(a, "u")), b.get_real(_vrs(b, "u"))
    assert ua == ub
    for s in (a, b):
        _set_inputs(s, new)
    assert a.get_real(_vrs(a, "u")) != ua                # recomputed from the new xh_nb ...
    for s in (a, b):
        s.do_step(1e-3, 1e-3)
    assert a.get_real(_vrs(a, "xh")) != b.get_real(_vrs(b, "xh"))   # ... and integrated


def test_bipcons_order_reads_u_from_the_inputs_just_set():
    """Set the neighbour inputs, then read u (bipcons' master): u uses the new xh_nb."""
    rng = np.random.default_rng(4)
    a, b = _follower(), _follower()
    old, new = _inputs(rng), _inputs(rng)
    for s in (a, b):
        _set_inputs(s, old)
        s.do_step(0.0, 1e-3)
    _set_inputs(a, new)
    ua = a.get_real(_vrs(a, "u"))
    b.get_real(_vrs(b, "u"))                            # read before the set: the stale value
    _set_inputs(b, new)
    assert ua != b.get_real(_vrs(b, "u"))


def test_u_never_read_is_computed_from_the_held_inputs_at_the_step():
    rng = np.random.default_rng(5)
    a, b = _follower(), _follower()
    old, new = _inputs(rng), _inputs(rng)
    for s in (a, b):
        _set_inputs(s, old)
        s.do_step(0.0, 1e-3)
        _set_inputs(s, new)
    b.get_real(_vrs(b, "u"))                            # read after the set: same u as a's
    a.do_step(1e-3, 1e-3)
    b.do_step(1e-3, 1e-3)
    assert a.get_real(list(range(a._o, a._o + a._n_out))) == \
        b.get_real(list(range(b._o, b._o + b._n_out)))


# --------------------------------------------------------------------------- time on a tolerance
def _count_blocks(monkeypatch):
    calls = []
    real = slaves._Grid.locate

    def locate(self, t0, t, h):
        calls.append(t)
        return real(self, t0, t, h)
    monkeypatch.setattr(slaves._Grid, "locate", locate)
    return calls


@pytest.mark.parametrize("make", [_leader, _follower], ids=["leader", "follower"])
def test_nanosecond_times_stay_on_the_grid(make, monkeypatch):
    """libcosim's times (int64 ns -> s) and steps (differences of those) are the grid up to
    rounding: the same results as exact grid times, and one table block per BLOCK steps."""
    K, h_ns = 2 * BLOCK + 10, 1_000_000
    exact, ns = make(), make()
    calls = _count_blocks(monkeypatch)
    for k in range(K):
        exact.do_step(k * 1e-3, 1e-3)
    n_exact = len(calls)
    calls.clear()
    for k in range(K):
        ns.do_step(k * h_ns * 1e-9, ((k + 1) * h_ns - k * h_ns) * 1e-9)
    assert len(calls) == n_exact == 3
    out = list(range(exact._o, exact._o + 2))
    np.testing.assert_allclose(ns.get_real(out), exact.get_real(out), rtol=0, atol=1e-12)


def test_a_running_float_sum_stays_on_the_grid(monkeypatch):
    """ecos' times: t += h, 1e5 times (drifts to ~1e-7 h at t = 100 s): still one block per
    BLOCK steps, and the grid times used."""
    s = _leader()
    calls = _count_blocks(monkeypatch)
    t, K = 0.0, 100_000
    for _ in range(K):
        s.do_step(t, 1e-3)
        t += 1e-3
    assert abs(t - K * 1e-3) > 1e-9 * 1e-3 * 10          # the drift is well beyond GRID_RTOL h
    assert len(calls) == -(-K // BLOCK)
    assert s._grid.nt == BLOCK + 1


def test_a_time_off_the_grid_is_simulated_as_given(monkeypatch):
    """A communication point 1e-6 h off the grid is not rounding: that step alone."""
    s = _leader()
    calls = _count_blocks(monkeypatch)
    s.do_step(0.0, 1e-3)
    s.do_step(1e-3 + 1e-9, 1e-3)
    assert calls == [0.0, 1e-3 + 1e-9] and s._grid.nt == 2


def test_a_step_changed_by_rounding_is_the_same_step():
    assert slaves.same_step(1e-3 * (1 + 1e-12), 1e-3)
    assert not slaves.same_step(1e-3 * (1 + 1e-6), 1e-3)
    assert not slaves.same_step(1e-3, None)


def test_source_outputs_the_profiles_at_each_communication_point():
    """The fault source: s(t0) after initialisation, s(t_b) after a step to t_b (what the
    plants then hold over the next step, as bipcons' fault manipulator gives them)."""
    from bipcons.fmus.runtime.slaves import Source
    profiles = [pf.from_spec({"type": "named", "name": f"paper_f{i}"}, "f") for i in (1, 2, 3)]

    class S(Source):
        CONFIG = dict(n=3)
    s = S(instance_name="faults")
    s._strings["profiles"] = pf.dumps(profiles)
    s.setup_experiment(0.0)
    s.enter_initialization_mode()
    s.exit_initialization_mode()
    out = _vrs(s, "s")
    got = [s.get_real(out)]
    for k in range(2 * BLOCK + 5):
        s.do_step(k * 0.05, 0.05)
        got.append(s.get_real(out))
    t = 0.05 * np.arange(len(got))
    np.testing.assert_array_equal(np.array(got), pf.evaluate_vector(profiles, t))


# --------------------------------------------------------------------------- export
@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus8")


@pytest.fixture(scope="module")
def archive(paper_scenario, fmu_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ssp")
    path = export_ssp(paper_scenario, out, fmu_dir=fmu_dir)
    return path, unzip(path, out / "paper")


def test_archive_holds_the_system_the_parameters_and_the_fmus(paper_scenario, archive):
    path, folder = archive
    assert path.name == "paper.ssp"
    names = zipfile.ZipFile(path).namelist()
    assert "SystemStructure.ssd" in names and "OspSystemStructure.xml" in names
    assert sum(n.endswith(".fmu") for n in names) == 10     # one per instance
    ssd = (folder / "SystemStructure.ssd").read_bytes()
    assert validate_ssd(ssd) == []
    from fmpy.ssp.ssd import read_ssd as fmpy_read_ssd  # FMPy reads the archive itself
    assert len(fmpy_read_ssd(str(path)).system.elements) == 10
    root = ET.fromstring(ssd)
    comps = [c.get("name") for c in root.iter(f"{{{SSD_NS}}}Component")]
    assert sorted(comps) == sorted(["leader", "faults"] + [f"{k}_{i}" for k in ("plant", "follower")
                                                           for i in range(1, 5)])
    fsa = root.find(".//{http://opensimulationplatform.com/SSP/OSPAnnotations}FixedStepAlgorithm")
    assert float(fsa.get("baseStepSize")) == 1e-3
    assert root.find(".//{http://ssp-standard.org/SSP1/SystemStructureCommon}"
                     "LinearTransformation") is None
    sysm = read_ssd(folder)
    params = {c.name: c.parameters for c in sysm.components}
    g = paper_scenario.graph
    assert params["follower_1"]["varrho"] == paper_scenario.gains.varrho      # computed, exact
    assert [params[f"follower_{i + 1}"]["d"] for i in range(4)] == [1.0, 1.0, -1.0, -1.0]
    assert [params[f"follower_{i + 1}"]["g"] for i in range(4)] == list(g.g)
    assert (params["follower_4"]["a_nb[1]"], params["follower_4"]["a_nb[2]"]) == (-1.0, 3.0)
    assert pf.loads(params["faults"]["profiles"])[2](np.array([20.0])) == pytest.approx(
        2 * (1 - np.exp(-0.5 * 20 + 7.5)))
    # every parameter of every instance, as the master would set it
    net = system(paper_scenario)
    for c in net.components:
        assert params[c.name] == c.parameters, c.name
    ssv = ET.parse(folder / "resources" / "follower_4.ssv").getroot()
    assert ssv.get("name") == "paper" and len(list(ssv.iter(f"{{{SSV_NS}}}Parameter"))) == \
        len(params["follower_4"])


def test_shared_fmus_are_one_per_kind_and_shape(paper_scenario, fmu_dir, tmp_path):
    """--shared-fmus: today's layout, one FMU per kind and shape, the first instance's values
    as start values (only the .ssv sets make the instances)."""
    path = export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir, shared_fmus=True)
    names = zipfile.ZipFile(path).namelist()
    assert sum(n.endswith(".fmu") for n in names) == 5      # leader, plant, follower k=1/2, source
    sysm = read_ssd(unzip(path, tmp_path / "x"))
    by = {c.name: c for c in sysm.components}
    assert by["plant_1"].spec == by["plant_4"].spec and by["follower_1"].spec == by["follower_2"].spec


def test_signed_edges_carry_only_the_edge_sign(paper_scenario, fmu_dir, tmp_path):
    path = export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir, signed_edges=True)
    sysm = read_ssd(unzip(path, tmp_path / "x"))
    signed = sorted((a, b) for a, b, f in sysm.connections if f is not None)
    # a_23 = -1 (3 -> 2) and a_41 = -1 (1 -> 4): the xh connections of those edges only
    assert signed == [("follower_1.xh[1]", "follower_4.xh_nb1[1]"),
                      ("follower_1.xh[2]", "follower_4.xh_nb1[2]"),
                      ("follower_3.xh[1]", "follower_2.xh_nb1[1]"),
                      ("follower_3.xh[2]", "follower_2.xh_nb1[2]")]
    assert all(f == -1.0 for _, _, f in sysm.connections if f is not None)
    params = {c.name: c.parameters for c in sysm.components}
    assert params["follower_4"]["a_nb[1]"] == 1.0 and params["follower_2"]["a_nb[1]"] == 1.0


def test_built_fmus_describe_themselves(paper_scenario, archive):
    import fmpy
    _, folder = archive
    sysm = read_ssd(folder)
    by = {c.name: c for c in sysm.components}
    for name in ("leader", "plant_1", "follower_1", "follower_4", "faults"):
        c = by[name]
        md = fmpy.read_model_description(str(c.spec))
        starts = {v.name: v.start for v in md.modelVariables if v.causality == "parameter"}
        assert set(starts) == set(c.parameters), name       # the .ssv sets every parameter
        for k, v in c.parameters.items():
            got = starts[k] if isinstance(v, str) else float(starts[k])
            assert got == (v if isinstance(v, str) else pytest.approx(v, rel=1e-15)), (name, k)
        assert md.defaultExperiment.stopTime == "100.0" and md.defaultExperiment.stepSize == "0.001"
        doc = zipfile.ZipFile(c.spec).read("documentation/index.html").decode()
        assert all(f"<td>{v.name}</td>" in doc for v in md.modelVariables)
    md = fmpy.read_model_description(str(by["plant_1"].spec))
    assert {v.name: v.unit for v in md.modelVariables}["A[1,1]"] == "1/s"
    # alone, the plant FMU simulates plant 1 from its x(0) (u = f = 0): x(t) = expm(A t) x(0)
    from scipy.linalg import expm
    r = fmpy.simulate_fmu(str(by["plant_1"].spec), stop_time=1.0, output=["x[1]", "x[2]"])
    want = expm(np.asarray(paper_scenario.agents.A) * 1.0) @ np.array([2.0, -1.0])
    np.testing.assert_allclose([r["x[1]"][-1], r["x[2]"][-1]], want, rtol=1e-9)
    # the follower FMU alone: its inputs start at their t0 values (y = C x_1(0), x0(0)), so it
    # estimates from them; with every input zero it would sit at 0 forever
    md = fmpy.read_model_description(str(by["follower_1"].spec))
    start = {v.name: v.start for v in md.modelVariables if v.causality == "input"}
    assert [float(start["y[1]"]), float(start["y[2]"])] == [1.0, -1.0]
    assert [float(start["x0[1]"]), float(start["x0[2]"])] == [1.0, -1.0]
    r = fmpy.simulate_fmu(str(by["follower_1"].spec), stop_time=0.5,
                          output=["xh[1]", "xh[2]", "u[1]", "xh0[1]"])
    assert np.all(np.isfinite(r["u[1]"])) and np.abs(r["u[1]"]).max() > 0.1
    assert abs(r["xh0[1]"][-1]) > 0.01            # the leader observer moved toward x0(0)


def test_export_cli(root, tmp_path, fmu_dir):
    from test_cli import bipcons
    p = bipcons("export", "scenarios/paper.toml", "--out", str(tmp_path), "--fmu-dir",
                str(fmu_dir), cwd=root)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "paper.ssp").is_file() and "paper.ssp" in p.stdout
    p = bipcons("export", "scenarios/nope.toml", "--out", str(tmp_path), cwd=root)
    assert p.returncode == 2 and "Traceback" not in p.stderr


# --------------------------------------------------------------------------- cross-check in hosts
def _bipcons_run(scenario, fmu_dir, t_end, *, feedthrough):
    r = orchestrator.run(scenario, t_end=t_end, output_interval=scenario.communication.h,
                         feedthrough=feedthrough, fmu_dir=fmu_dir)
    cols = record_columns(scenario)
    K = len(r.t)
    return r.t, np.concatenate([getattr(r, key).reshape(K, -1) for key in cols], axis=1)


def _host(host):
    if importlib.util.find_spec({"libcosim": "libcosimpy", "ecos": "ecospy"}[host]) is None:
        pytest.skip(f"{host} is not installed")
    if host == "ecos":
        try:
            import ecospy  # noqa: F401 - needs Debian's libtbb12
        except OSError as e:
            pytest.skip(f"ecospy does not load here ({e}); apt-get install libtbb12")


@pytest.mark.parametrize("host", ["libcosim", "ecos"])
def test_host_runs_the_archive_as_bipcons_plain_jacobi(host, paper_scenario, archive, fmu_dir,
                                                      root):
    """No script: the archive alone in the host equals `bipcons run --no-feedthrough` (libcosim's
    ordering) to 1e-9 at every communication point (2 s here; 20 s in the slow test)."""
    _host(host)
    _, folder = archive
    t, Y, _, _ = run_in_subprocess(host, folder, root / "scenarios" / "paper.toml", t_end=2.0)
    t_ours, Y_ours = _bipcons_run(paper_scenario, fmu_dir, 2.0, feedthrough=False)
    assert len(t) == len(t_ours) == 2001
    np.testing.assert_allclose(t, t_ours, rtol=0, atol=1e-12)
    assert np.abs(Y - Y_ours).max() <= 1e-9


def test_libcosim_runs_the_distributed_form_as_bipcons(root, fmu_dir, tmp_path):
    """The distributed leader observer (xh0 exchanged along the edges) exported and run."""
    _host("libcosim")
    from bipcons.scenario import load
    path = root / "scenarios" / "paper_distributed.toml"
    s = load(path)
    folder = unzip(export_ssp(s, tmp_path, fmu_dir=fmu_dir), tmp_path / "d")
    _, Y, _, _ = run_in_subprocess("libcosim", folder, path, t_end=0.2)
    _, Y_ours = _bipcons_run(s, fmu_dir, 0.2, feedthrough=False)
    assert np.abs(Y - Y_ours).max() <= 1e-9


def test_libcosim_signed_edges_and_osp_structure_give_the_same_run(paper_scenario, archive,
                                                                   fmu_dir, root, tmp_path):
    """The sign on the connections (LinearTransformation, applied by libcosim) and libcosim's
    own OspSystemStructure.xml describe the same system: identical results."""
    _host("libcosim")
    _, folder = archive
    scen = root / "scenarios" / "paper.toml"
    _, Y, _, _ = run_in_subprocess("libcosim", folder, scen, t_end=0.2)
    _, Y_osp, _, _ = run_in_subprocess("libcosim", folder, scen, t_end=0.2, osp=True)
    signed = unzip(export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir, signed_edges=True),
                   tmp_path / "signed")
    _, Y_signed, _, _ = run_in_subprocess("libcosim", signed, scen, t_end=0.2)
    assert np.abs(Y_osp - Y).max() == 0.0
    assert np.abs(Y_signed - Y).max() <= 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("host", ["libcosim", "ecos"])
def test_host_paper_20s_agrees_and_meets_the_readme_tolerances(host, paper_scenario, archive,
                                                               fmu_dir, root):
    _host(host)
    _, folder = archive
    t, Y, _, _ = run_in_subprocess(host, folder, root / "scenarios" / "paper.toml", t_end=20.0)
    _, Y_ours = _bipcons_run(paper_scenario, fmu_dir, 20.0, feedthrough=False)
    assert np.abs(Y - Y_ours).max() <= 1e-9
    # the host's result against the reference, and bipcons' default mode against it too
    from bipcons.reference import simulate
    ref = metrics.compute(simulate(paper_scenario, t_end=20.0))
    host_m = metrics.compute(SimResult.from_flat(t, Y, dims=paper_scenario.dims, d=paper_scenario.d))
    t_d, Y_d = _bipcons_run(paper_scenario, fmu_dir, 20.0, feedthrough=True)
    ours_m = metrics.compute(SimResult.from_flat(t_d, Y_d, dims=paper_scenario.dims, d=paper_scenario.d))
    # bipcons' default mode: the README's co-simulation tolerances
    for key in ("t_settle_0.05", "t_settle_0.01"):
        assert abs(ours_m[key] - ref[key]) <= 0.3, (key, ours_m[key], ref[key])
    # libcosim's ordering delays u by one step per edge: the coarse settling and the fault
    # estimates agree; the 0.01 band is not reached (residual ~0.013 over the last 20 s of 100 s)
    assert abs(host_m["t_settle_0.05"] - ref["t_settle_0.05"]) <= 0.3
    assert host_m["t_settle_0.01"] is None or host_m["t_settle_0.01"] > ref["t_settle_0.01"] + 1
    for m in (host_m, ours_m):
        assert m["mae_f"][1] == pytest.approx(ref["mae_f"][1], abs=0.002)
