"""The FMUs at two levels: the slave classes directly (step maps vs. the dynamics functions),
then the built FMUs (model description, validation, several instances driven by fmpy)."""

from __future__ import annotations

import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest

from bipcons import dynamics as dy
from bipcons import profiles as pf
from bipcons.fmus.build import FMUSpec, build_fmu, source_hash
from bipcons.fmus.runtime import numerics
from bipcons.fmus.runtime.base import element_names
from bipcons.fmus.runtime.slaves import Follower, Leader, Null, Plant

A = np.array([[-1.0, 2.0], [-2.0, -1.0]])
B = np.array([[1.0], [1.0]])
C = np.array([[1.0, 1.0], [0.0, 1.0]])
E = B.copy()
LBAR = np.array([[60.2346, 3.6715], [21.2365, 30.5379]])
P1 = np.array([[5.3733, 0.3662], [0.3662, 0.9438]])
P2 = np.array([[4.5655, 0.7925], [0.7925, 1.9544]])
PHI = (pf.Sinusoid(1.0, 1.0), pf.Cosine(1.0, 1.0))
GAINS = dict(iota=6.0, varrho=11.8075, rho=0.1, tau1=10.0, alpha1=0.01, tau2=0.1)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


def _set(slave, name, value):
    vr0, shape = slave._arrays[name]
    a = np.broadcast_to(np.asarray(value, dtype=float), shape).ravel()
    slave._v[vr0:vr0 + a.size] = a.tolist()


def _init(slave, t0=0.0):
    slave.setup_experiment(t0)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()


def _rk4(f, y, t, h, n):
    dt = h / n
    for k in range(n):
        tk = t + k * dt
        k1 = f(tk, y)
        k2 = f(tk + dt / 2, y + dt / 2 * k1)
        k3 = f(tk + dt / 2, y + dt / 2 * k2)
        k4 = f(tk + dt, y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


# --------------------------------------------------------------------------- numerics
def test_expm_matches_scipy():
    from scipy.linalg import expm
    rng = np.random.default_rng(1)
    for scale in (1e-3, 0.1, 1.0, 30.0):
        M = rng.standard_normal((5, 5)) * scale
        np.testing.assert_allclose(numerics.expm(M), expm(M), rtol=1e-12, atol=1e-13)


def test_affine_probe_detects_wrong_structure():
    J = numerics.affine(lambda v: np.array([2 * v[0] - v[1]]), 2, name="lin")
    np.testing.assert_allclose(J, [[2.0, -1.0]])
    with pytest.raises(numerics.StructureError, match="sq: the compiled map disagrees"):
        numerics.affine(lambda v: v ** 2, 2, name="sq")


def test_foh_is_exact_for_a_ramp_input():
    Ac, Bc, h = A, B, 0.05
    Ad, G0, G1 = numerics.foh(Ac, Bc, h)
    x0 = np.array([0.3, -0.2])
    want = _rk4(lambda t, x: Ac @ x + Bc[:, 0] * (1.0 + 4.0 * t), x0, 0.0, h, 200)
    got = Ad @ x0 + G0 @ [1.0] + G1 @ [4.0 * h]
    np.testing.assert_allclose(got, want, atol=1e-13)


# --------------------------------------------------------------------------- slave classes
def _plant():
    class P(Plant):
        CONFIG = dict(n=2, m=1, p=2, q=1)
    s = P(instance_name="plant1")
    for k, v in dict(A=A, B=B, C=C, E=E, x_init=[2.0, -1.0]).items():
        _set(s, k, v)
    _init(s)
    return s


def test_plant_step_is_the_exact_zoh_solution():
    s = _plant()
    u, f, h = 0.7, -0.3, 2e-3
    i0 = s._i
    s.set_real([i0, i0 + 1], [u, f])
    s.do_step(0.0, h)
    out = s.get_real(list(range(s._o, s._o + 4)))
    want = _rk4(lambda t, x: dy.plant_rhs(dy.Params(A, B, C, E, *[None] * 11), x[None], np.array([[u]]),
                                         np.array([[f]]))[0], np.array([2.0, -1.0]), 0.0, h, 50)
    np.testing.assert_allclose(out[2:], want, atol=1e-14)
    np.testing.assert_allclose(out[:2], C @ want, atol=1e-14)


def _leader():
    class L(Leader):
        CONFIG = dict(n=2, m=1, r=2)
    s = L(instance_name="leader")
    for k, v in dict(A=A, B=B, theta0=[[0.7], [0.0]], x0_init=[1.0, -1.0]).items():
        _set(s, k, v)
    s._strings["phi0"] = pf.dumps(PHI)
    _init(s)
    return s


def test_leader_matches_a_fine_rk4_over_one_second():
    s = _leader()
    h = 1e-3
    for k in range(1000):
        s.do_step(k * h, h)
    got = np.array(s.get_real(list(range(s._o, s._o + 2))))
    want = _rk4(lambda t, x: A @ x + B[:, 0] * 0.7 * np.sin(t), np.array([1.0, -1.0]), 0.0, 1.0, 4000)
    np.testing.assert_allclose(got, want, atol=1e-7)   # FOH: O(h^2) globally from u0 curvature


def _follower(k=1, distributed=False, g=1.0, d=1.0, a_nb=(2.0,), strings=None):
    class F(Follower):
        CONFIG = dict(n=2, m=1, p=2, q=1, r=2, k=k, distributed=distributed)
    s = F(instance_name="follower1")
    for key, v in dict(A=A, B=B, C=C, E=E, Lbar=LBAR, P1=P1, P2=P2, d=d, g=g, a_nb=list(a_nb),
                       xh_init=[0.1, -0.2], zh_init=[0.05], xh0_init=[0.3, 0.1],
                       theta_hat_init=[[0.2], [-0.1]], c_init=1.0, **GAINS).items():
        _set(s, key, v)
    s._strings["phi0"] = pf.dumps(PHI)
    s._strings.update(strings or {})
    _init(s)
    return s


def _follower_rhs(p, ptr, idx, w, g, d, u, y, x0, xh_nb, xh0_nb, distributed):
    """The follower's ODE with held inputs, straight from the dynamics functions."""
    n = 2

    def f(t, s):
        xh, zh, xh0 = s[None, :n], s[None, n:n + 1], s[None, n + 1:2 * n + 1]
        th = s[2 * n + 1:2 * n + 3].reshape(1, 2, 1)
        phi0 = np.array([np.sin(t), np.cos(t)])
        dxh, dzh = dy.observer_rhs(p, xh, zh, u, y)
        eps = (dy.leader_error_distributed(ptr, idx, w, g, x0, xh0, xh0_nb) if distributed
               else dy.leader_error_central(x0, xh0))
        dxh0, dth = dy.leader_observer_rhs(p, xh0, th, phi0, eps)
        phi = dy.local_error(ptr, idx, w, g, d, xh, xh_nb, xh0)
        dc = dy.adaptive_gain_rhs(p, phi)
        return np.concatenate([dxh[0], dzh[0], dxh0[0], dth.ravel(), dc])
    return f


@pytest.mark.parametrize("distributed", [False, True])
def test_follower_step_matches_the_dynamics_functions(distributed):
    """One step of the compiled map against a fine RK4 of the ODE built from dynamics.py:
    local error O(h^3) (Heun/trapezoid parts), so it drops ~8x when h halves."""
    errs = []
    for h in (4e-3, 2e-3):
        s = _follower(distributed=distributed)
        L = s._lay
        inputs = [0.4, -0.3, 1.0, -1.0, 0.2, 0.1] + ([0.5, -0.4] if distributed else [])
        s.set_real(list(range(s._input_range[0], s._input_range[1])), inputs)
        u = s.get_real([s._o])[0]
        # u is the control law at the state and the inputs just set
        p = dy.make_params(A, B, C, E, LBAR, P1, P2, **GAINS)
        ptr, idx, w = np.array([0, 1]), np.array([0]), np.array([2.0])
        g, d = np.array([1.0]), np.array([1.0])
        xh, zh, xh0 = np.array([[0.1, -0.2]]), np.array([[0.05]]), np.array([[0.3, 0.1]])
        th = np.array([[[0.2], [-0.1]]])
        xh_nb = np.array([[0.2, 0.1]])
        phi = dy.local_error(ptr, idx, w, g, d, xh, xh_nb, xh0)
        want_u = dy.control_law(p, np.array([1.0]), phi, dy.fault_estimate(p, xh, zh), d, th,
                                np.array([0.0, 1.0]))
        assert u == pytest.approx(float(want_u[0, 0]), abs=1e-12)
        s.do_step(0.0, h)
        out = s.get_real(list(range(s._o + 1, s._o + L.n_out)))   # xh, fh, xh0, th, c
        f = _follower_rhs(p, ptr, idx, w, g, d, np.array([[u]]), np.array([[0.4, -0.3]]),
                          np.array([1.0, -1.0]), xh_nb,
                          np.array([[0.5, -0.4]]) if distributed else None, distributed)
        y = _rk4(f, np.array([0.1, -0.2, 0.05, 0.3, 0.1, 0.2, -0.1, 1.0]), 0.0, h, 400)
        fh = y[2] + 6.0 * (y[0] + y[1])
        want = np.array([y[0], y[1], fh, y[3], y[4], y[5], y[6], y[7]])
        errs.append(np.abs(np.array(out) - want).max())
    assert errs[0] < 1e-4
    assert errs[0] / errs[1] > 6.0


def test_follower_structure_is_checked_at_compile(monkeypatch):
    """A dynamics function that is not affine in the state is refused, by name."""
    from bipcons.fmus.runtime import maps
    monkeypatch.setattr(maps.dy, "observer_rhs", lambda p, xh, zh, u, y: (xh ** 2, zh))
    with pytest.raises(numerics.StructureError, match="observer_rhs"):
        _follower()


def test_null_slave_has_the_requested_io():
    class N(Null):
        CONFIG = dict(n_in=3, n_out=5, n_ft=1)
    s = N(instance_name="x")
    names = [v.name for v in s.vars.values()]
    assert names == ["in[1]", "in[2]", "in[3]", "ft[1]", "out[1]", "out[2]", "out[3]", "out[4]"]
    assert N.feedthrough(N.CONFIG) == {"ft": ("in",)}


def test_element_names_are_fmi_structured():
    assert element_names("c", ()) == ["c"]
    assert element_names("x", (2,)) == ["x[1]", "x[2]"]
    assert element_names("A", (2, 2)) == ["A[1,1]", "A[1,2]", "A[2,1]", "A[2,2]"]


# --------------------------------------------------------------------------- built FMUs
SPECS = [FMUSpec("leader", (2, 1, 2)), FMUSpec("plant", (2, 1, 2, 1)),
         FMUSpec("follower", (2, 1, 2, 1, 2), k=1), FMUSpec("follower", (2, 1, 2, 1, 2), k=2),
         FMUSpec("follower", (2, 1, 2, 1, 2), k=2, distributed=True),
         FMUSpec("null", (6, 9, 1))]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.model_identifier().rsplit("_", 1)[0])
def test_built_fmu_passes_validate_fmu_with_zero_problems(spec, cache):
    from fmpy.validation import validate_fmu
    path = build_fmu(spec, cache)
    assert validate_fmu(str(path)) == []


def _md(path):
    return ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))


def test_model_description_structure(cache):
    path = build_fmu(FMUSpec("follower", (2, 1, 2, 1, 2), k=2), cache)
    root = _md(path)
    ident = path.stem
    assert root.find("CoSimulation").get("modelIdentifier") == ident
    assert root.find("CoSimulation").get("needsExecutionTool") == "false"
    assert ident == f"bipcons_follower_n2m1p2q1r2_k2_central_{source_hash()}"
    svs = root.find("ModelVariables").findall("ScalarVariable")
    index = {v.get("name"): i + 1 for i, v in enumerate(svs)}
    by_index = {i + 1: v for i, v in enumerate(svs)}
    # every parameter has a start value and is fixed; inputs have starts
    for v in svs:
        if v.get("causality") in ("parameter", "input"):
            assert v[0].get("start") is not None, v.get("name")
        if v.get("causality") == "parameter":
            assert v.get("variability") == "fixed"
    outs = root.find("ModelStructure/Outputs").findall("Unknown")
    deps = {by_index[int(u.get("index"))].get("name"): u.get("dependencies") for u in outs}
    nb = sorted(index[f"xh_nb{j}[{e}]"] for j in (1, 2) for e in (1, 2))
    assert deps["u[1]"] == " ".join(map(str, nb))       # u: direct feedthrough from xh_nb
    assert all(d == "" for name, d in deps.items() if name != "u[1]")
    init = [int(u.get("index")) for u in root.find("ModelStructure/InitialUnknowns")]
    assert init == [int(u.get("index")) for u in outs]
    # the bundled package: dynamics and profiles under a versioned name, no bipcons import
    names = zipfile.ZipFile(path).namelist()
    pkg = f"resources/bipcons_fmu_{source_hash()}/"
    assert pkg + "dynamics.py" in names and pkg + "profiles.py" in names
    assert f"resources/{ident}.py" in names


def test_model_identifiers_are_unique_per_kind_and_shape():
    ids = {s.model_identifier() for s in SPECS}
    assert len(ids) == len(SPECS)


def test_cached_fmu_is_reused(cache):
    spec = FMUSpec("plant", (2, 1, 2, 1))
    p1 = build_fmu(spec, cache)
    mtime = p1.stat().st_mtime_ns
    assert build_fmu(spec, cache) == p1 and p1.stat().st_mtime_ns == mtime


def test_many_instances_of_one_fmu_in_one_process(cache, tmp_path):
    """pythonfmu 0.7 re-executes the slave module per instance and drops a borrowed reference
    to its namespace; the generated module balances it (without, instance 2 crashes), in a way
    the garbage collector agrees with (a full collection afterwards must not free it)."""
    import fmpy
    from fmpy.fmi2 import FMU2Slave
    path = build_fmu(FMUSpec("plant", (2, 1, 2, 1)), cache)
    md = fmpy.read_model_description(str(path))
    ud = fmpy.extract(str(path), unzipdir=str(tmp_path / "x"))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slaves = []
    try:
        for k in range(12):
            s = FMU2Slave(guid=md.guid, unzipDirectory=ud,
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName=f"p{k}")
            s.instantiate()
            slaves.append(s)
            s.setReal([vr["A[1,1]"], vr["x_init[1]"]], [-2.0, float(k)])
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
            s.exitInitializationMode()
        for s in slaves:
            s.doStep(0.0, 0.5)
        x1 = [s.getReal([vr["x[1]"]])[0] for s in slaves]
        np.testing.assert_allclose(x1, np.arange(12) * np.exp(-1.0), rtol=1e-12)
        import gc
        gc.collect()
        assert slaves[0].getReal([vr["x[1]"]])[0] == 0.0
    finally:
        for s in slaves:
            s.terminate()
            s.freeInstance()


def test_fmu_reports_a_bad_parameter(cache, tmp_path):
    import fmpy
    from fmpy.fmi2 import FMU2Slave
    path = build_fmu(FMUSpec("follower", (2, 1, 2, 1, 2), k=1), cache)
    md = fmpy.read_model_description(str(path))
    ud = fmpy.extract(str(path), unzipdir=str(tmp_path / "f"))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    s = FMU2Slave(guid=md.guid, unzipDirectory=ud, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="f1")
    s.instantiate(loggingOn=True)
    try:
        s.setString([vr["observer_sign"]], ["bogus"])
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        with pytest.raises(Exception, match="status 4"):
            s.exitInitializationMode()
    finally:
        s.freeInstance()      # after a Python exception in the FMU: must not corrupt anything


# --------------------------------------------------------------------------- shared read-only data
def test_instances_of_one_model_share_their_constants_and_nothing_else():
    """Two plants and two followers of one model each (base.shared, docs/performance.md): the
    constants every call reads are one object for both, the plants' step matrix is read-only,
    and stepping the two interleaved, with different inputs, gives each exactly (bit for bit)
    what it gives stepped alone: nothing an instance writes reaches the other."""
    from bipcons.fmus.runtime.base import interned

    class P(Plant):
        CONFIG = dict(n=2, m=1, p=2, q=1)

    class F(Follower):
        CONFIG = dict(n=2, m=1, p=2, q=1, r=2, k=1, distributed=False)

    def plant(x_init):
        s = P(instance_name="plant")
        for k, v in dict(A=A, B=B, C=C, E=E, x_init=x_init).items():
            _set(s, k, v)
        _init(s)
        return s

    def follower(a_nb):
        s = F(instance_name="follower")
        for key, v in dict(A=A, B=B, C=C, E=E, Lbar=LBAR, P1=P1, P2=P2, d=1.0, g=1.0, a_nb=[a_nb],
                           xh_init=[0.1, -0.2], c_init=1.0, **GAINS).items():
            _set(s, key, v)
        s._strings["phi0"] = pf.dumps(PHI)
        _init(s)
        return s

    def run(pairs, steps=300, h=1e-3):
        """Step each (plant, follower) pair, all of them interleaved step by step."""
        outs = [[] for _ in pairs]
        for k in range(steps):
            for (pl, fo), out in zip(pairs, outs):
                fo.set_real(list(range(*fo._input_range)), pl.get_real([pl._o, pl._o + 1])
                            + [np.sin(k * h), np.cos(k * h)] + [0.3 * np.sin(2 * k * h), 0.1])
                u = fo.get_real([fo._o])
                pl.set_real([pl._i, pl._i + 1], u + [0.05])
                pl.do_step(k * h, h)
                fo.do_step(k * h, h)
                out.append(pl.get_real(list(range(pl._o, pl._o + 4)))
                           + fo.get_real(list(range(fo._o, fo._o + fo._lay.n_out))))
        return [np.array(o) for o in outs]

    (p1, f1), (p2, f2) = (plant([2.0, -1.0]), follower(2.0)), (plant([-0.5, 1.5]), follower(0.7))
    together = run([(p1, f1), (p2, f2)])
    alone = [run([(plant([2.0, -1.0]), follower(2.0))])[0], run([(plant([-0.5, 1.5]), follower(0.7))])[0]]
    for a, b in zip(together, alone):
        assert a.tobytes() == b.tobytes()
    assert not np.array_equal(together[0], together[1])
    # shared: the constants read on every call; the plants' matrix, read-only
    assert p1._T is p2._T and not p1._T.flags.writeable
    assert p1._spans is p2._spans and p1._outs is p2._outs and f1._spans is f2._spans
    assert f1._simpson is f2._simpson and f1._input_range is f2._input_range
    assert f1._grid.tl is f2._grid.tl
    # own: the state, and the followers' step tables (their weights a_nb differ)
    assert p1._V is not p2._V and f1._V is not f2._V
    assert not np.array_equal(f1._maps[0][0], f2._maps[0][0])
    # interned keeps the type of what it is given
    assert interned((1, 2)) is interned((1, 2))
    assert type(interned((1.0, 2.0))[0]) is float and type(interned((1, 2))[0]) is int
    assert interned(slice(0, 3)) is interned(slice(0, 3))
