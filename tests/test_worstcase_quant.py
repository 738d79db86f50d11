"""The worst case from the command line (bipcons.worstcase) and the quantizer analysis
(bipcons.quantization), each checked by a second route: the written destabilising scenario
through the hyper-period analysis of its own link settings and through a co-simulation of the
real FMUs; the quantized linear map against the real co-simulation with quantizers; the
sector certificate against brute-force vertices and against random quantization errors; the
uniform ultimate bound against the co-simulation and the worst error sequence."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bipcons
from bipcons import mss as Q
from bipcons import quantization as QZ
from bipcons import worstcase as W
from bipcons.linkmodels import Quantizer
from bipcons.orchestrator import run
from bipcons.scenario import from_data

ROOT = Path(__file__).resolve().parent.parent
ACT = [f"follower{i}->plant{i}" for i in range(1, 5)]
H, C = 3e-3, 1.5


def _at_rest(links=None):
    """The paper with the leader at rest, no faults, the gains frozen at C (the co-simulation is
    then exactly the analysed linear map) and ``links`` as its [communication.links]."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from mss_cosim import measurement_scenario
    finally:
        sys.path.pop(0)
    _, d = measurement_scenario(ROOT / "scenarios" / "paper.toml")
    if links:
        d.setdefault("communication", {})["links"] = links
    return from_data(d, path=str(ROOT / "scenarios" / "paper.toml"))


def _z0(s, names):
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from mss_cosim import initial_state
    finally:
        sys.path.pop(0)
    return initial_state(s, names)


# --------------------------------------------------------------------------- worst case
@pytest.fixture(scope="module")
def worst(tmp_path_factory):
    s = bipcons.load(ROOT / "scenarios" / "paper.toml")
    laws = Q.LinkLaws.of(s, loss=0.3, links=ACT)
    pt = W.analyse(s, laws, [(H, C)], max_len=5, sdp_max=0)[0]
    path = W.write_scenario(s, pt, tmp_path_factory.mktemp("wc") / "worst.toml")
    return s, pt, path


def test_worst_case_bracket_and_runnable_schedule(worst):
    _, pt, _ = worst
    assert bipcons.analyse_worst_case is W.analyse            # the front door
    assert pt["support"] == ACT
    assert pt["lower"] <= pt["upper"]
    assert pt["lower_runnable"] > 1.05              # a schedule delivering every link destabilises
    assert all(v["deliver"] for v in pt["schedule"].values())
    assert abs(pt["hyper_rho"] - pt["lower_runnable"]) <= 1e-9 * pt["lower_runnable"]


def test_written_scenario_reproduces_the_lower_bound(worst):
    s, pt, path = worst
    w = bipcons.load(path)                           # a complete scenario file
    laws = Q.LinkLaws.of(w)
    assert sorted(laws.schedules) == ACT and not laws.loss
    assert w.gains.tau2 == 0.0 and np.all(np.asarray(w.initial.c) == C) and w.communication.h == H
    # route 1: the hyper-period analysis of the file's own link settings
    r = Q.MeanSquare(w, laws).hyper_rho(H, C)
    assert abs(r - pt["lower_runnable"]) <= 1e-9
    # route 2: the real FMUs run with that schedule (leader and faults as in the paper): the
    # consensus error grows period after period at the predicted rate
    T = pt["product_length"]
    res = run(w, w.communication.replace(output_interval=H, divergence_bound=1e14), t_end=40 * T * H)
    n = np.linalg.norm(res.delta.reshape(len(res.t), -1), axis=1)
    k1, k2 = 20 * T, 40 * T
    g = (n[k2] / n[k1]) ** (1.0 / (k2 - k1))
    assert abs(g - pt["lower_runnable"]) <= 2e-3 * pt["lower_runnable"], (g, pt["lower_runnable"])


def _bipcons(*args, cwd):
    return subprocess.run([sys.executable, "-m", "bipcons.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


def test_worst_case_option_refuses_bad_use(tmp_path):
    paper = str(ROOT / "scenarios" / "paper.toml")
    r = _bipcons("stability", paper, "--out", str(tmp_path / "a"), "--worst-case", cwd=tmp_path)
    assert r.returncode == 2 and "--worst-case: give --h" in r.stderr and "Traceback" not in r.stderr
    r = _bipcons("stability", paper, "--out", str(tmp_path / "b"), "--h", "0.003", "--worst-case",
                 "--no-plots", cwd=tmp_path)
    assert r.returncode == 2 and "needs a support" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_worst_case_option_writes_the_bracket_and_the_scenario(tmp_path):
    from bipcons.tomlfile import dumps
    d = bipcons.load(ROOT / "scenarios" / "paper.toml").to_data()
    d.setdefault("communication", {})["links"] = {n: {"loss": 0.3} for n in ACT}
    (tmp_path / "act.toml").write_text(dumps(d))
    r = _bipcons("stability", str(tmp_path / "act.toml"), "--out", str(tmp_path / "st"), "--h", "0.003",
                 "--c", "1.5", "--worst-case", "--no-plots", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    pt = json.loads((tmp_path / "st" / "stability.json").read_text())["mss"]["worst_case"][0]
    assert pt["lower"] <= pt["upper"] and pt["scenario_file"] == "worst_case_1.toml"
    w = bipcons.load(tmp_path / "st" / "worst_case_1.toml")
    assert abs(Q.MeanSquare(w, Q.LinkLaws.of(w)).hyper_rho(H, C) - pt["lower_runnable"]) <= 1e-9


# --------------------------------------------------------------------------- quantizers
LOG = {"kind": "log", "density": 0.6, "u0": 1.0}
UNI = {"kind": "uniform", "step": 0.05}


@pytest.mark.parametrize("spec", [LOG, UNI], ids=["log", "uniform"])
def test_quantized_map_is_the_cosimulation(spec):
    s = _at_rest({n: {"quantizer": spec} for n in ACT})
    qm = QZ.quantized_map(s, H, C, ACT)
    assert [e[0] for e in qm.entries] == ACT and qm.G.shape[1] == 4
    z0, ix = _z0(s, qm.names)
    res = run(s, s.communication.replace(h=H, output_interval=H), t_end=60 * H)
    q = Quantizer(**spec)
    z, err = z0.copy(), 0.0
    for k in range(60):
        err = max(err, float(np.abs(res.delta[k].reshape(-1) - z[ix]).max()))
        z = qm.step(z, q)
    assert err <= 1e-12, err


@pytest.fixture(scope="module")
def qmap():
    s = _at_rest({n: {"quantizer": LOG} for n in ACT})
    return s, QZ.quantized_map(s, H, C, ACT)


def _brute_force_sector(qm):
    """The smallest sector d (grid 0.01) with a constant vertex Delta in {-d, d}^4 unstable."""
    verts = np.array(np.meshgrid(*[[-1.0, 1.0]] * 4)).reshape(4, -1).T
    for d in np.linspace(0.01, 1.0, 100):
        if max(np.abs(np.linalg.eigvals(qm.A + qm.G @ np.diag(d * v) @ qm.C)).max() for v in verts) >= 1:
            return float(d)
    return None


def test_sector_certificate_holds_along_random_quantization_errors(qmap):
    _, qm = qmap
    d_bf = _brute_force_sector(qm)
    assert d_bf is not None
    d = 0.5 * d_bf
    ok, P, tau, margin = QZ.sector_certificate(qm, d)
    assert ok and margin < 0
    # the certificate itself: V = z^T P z decreases along random sector-bounded errors
    r = QZ._reduced(qm)
    rng = np.random.default_rng(0)
    Z = rng.standard_normal((r.A.shape[0], 200))
    for _ in range(50):
        Zn = r.A @ Z + r.G @ (rng.choice([-d, d], (4, Z.shape[1])) * rng.random((4, Z.shape[1])) * (r.C @ Z))
        assert np.all(np.einsum("ij,ij->j", Zn, P @ Zn) < np.einsum("ij,ij->j", Z, P @ Z))
        Z = Zn


@pytest.mark.slow
def test_certified_density_is_above_the_brute_force_one(qmap):
    _, qm = qmap
    d_bf = _brute_force_sector(qm)
    assert not QZ.sector_certificate(qm, d_bf)[0]        # an unstable vertex cannot be certified
    rho_c = QZ.certified_density(qm, rtol=2e-2)
    assert rho_c is not None and QZ.density_of(d_bf) <= rho_c < 1, (rho_c, QZ.density_of(d_bf))


def test_uniform_ultimate_bound_holds_and_is_tight():
    s = _at_rest({n: {"quantizer": UNI} for n in ACT})
    qm = QZ.quantized_map(s, H, C, ACT)
    z0, ix = _z0(s, qm.names)
    b = QZ.ultimate_bound(qm, UNI["step"], ix)
    assert b is not None and np.all(b > 0)
    # the co-simulation with the real quantizers: |delta_k,i| <= |(A^k z0)_i| + b_i
    K = 150
    res = run(s, s.communication.replace(h=H, output_interval=H), t_end=K * H)
    z = z0.copy()
    for k in range(K):
        assert np.all(np.abs(res.delta[k].reshape(-1)) <= np.abs(z[ix]) + b + 1e-12)
        z = qm.A @ z
    # the worst error sequence for state i (the signs of its impulse response) nearly attains b_i
    i = int(np.argmax(b))
    steps = 6000
    imp = [qm.G.copy()]
    for _ in range(steps - 1):
        imp.append(qm.A @ imp[-1])
    x = np.zeros(qm.A.shape[0])
    for t in range(steps):
        x = qm.A @ x + qm.G @ (UNI["step"] / 2 * np.sign(imp[steps - 1 - t][ix[i]]))
    assert 0.95 * b[i] <= abs(x[ix[i]]) <= b[i] * (1 + 1e-9)
