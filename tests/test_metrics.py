"""metrics.json from synthetic results with known answers."""

import json

import numpy as np
import pytest

from bipcons import metrics
from bipcons.results import SimResult


def synthetic(t_end=100.0, dt=0.01, tau=2.0, status="complete", message=""):
    """One follower, n = 1: x = d x0 + e^{-t/tau}, so ||delta|| = e^{-t/tau} exactly."""
    t = np.arange(round(t_end / dt) + 1) * dt
    K = len(t)
    x0 = np.sin(t)[:, None]
    d = np.array([-1])
    x = (d[0] * x0 + np.exp(-t / tau)[:, None])[:, None, :]
    f = np.where(t >= 10, 1.0, 0.0)[:, None, None]
    fh = f + 0.1
    return SimResult(t=t, x0=x0, x=x, xh=x, fh=fh, f=f, xh0=x0[:, None, :] * 0.5,
                     theta_hat=np.ones((K, 1, 2, 1)), c=np.full((K, 1), 1.5), u=np.zeros((K, 1, 1)), d=d,
                     status=status, message=message)


def test_settling_times_closed_form():
    m = metrics.compute(synthetic())
    # e^{-t/2} < 0.05  <=>  t > 2 ln 20 = 5.991; the first sample after is 6.00
    assert m["t_settle_0.05"] == pytest.approx(6.00)
    assert m["t_settle_0.01"] == pytest.approx(9.22)  # 2 ln 100 = 9.2103 -> 9.22
    assert m["delta_max_last20s"] == pytest.approx(np.exp(-80 / 2), rel=1e-9)
    assert m["mae_f"] == [pytest.approx(0.1)]
    assert m["fault_onset"] == [pytest.approx(9.99)]
    assert m["ex0_max_last20s"] == pytest.approx(0.5 * np.abs(np.sin(np.arange(8000, 10001) * 0.01)).max())
    assert m["theta_hat_final"] == [[1.0, 1.0]] and m["c_final"] == [1.5]
    assert m["diverged"] is False and m["t_end"] == pytest.approx(100.0)


def test_never_settles_is_null_and_json_is_strict(tmp_path):
    r = synthetic(tau=1e9, t_end=30.0)  # ||delta|| ~ 1 throughout
    m = metrics.write(r, tmp_path)
    assert m["t_settle_0.05"] is None and m["t_settle_0.01"] is None
    assert json.loads((tmp_path / "metrics.json").read_text()) == m


def test_nan_becomes_null_never_nan(tmp_path):
    r = synthetic(t_end=30.0)
    r.fh[:] = np.nan
    m = metrics.write(r, tmp_path)
    assert m["mae_f"] == [None]
    assert "NaN" not in (tmp_path / "metrics.json").read_text()


def test_stopped_run_flags_divergence():
    r = synthetic(t_end=30.0, status="diverged", message="t = 3.000 s: the reference diverged")
    assert metrics.compute(r)["diverged"] is True
    # an FMU error or Ctrl-C stops a run without it having diverged
    r = synthetic(t_end=30.0, status="stopped", message="t = 3.000 s: follower1 (fmi2DoStep) returned fmi2Error")
    assert metrics.compute(r)["diverged"] is False
