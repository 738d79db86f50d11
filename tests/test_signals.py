"""One description of the signals: the table drives results, the reference, the master, the
column names; a series registered at run time appears everywhere; the FMU bundle is declared
once."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import bipcons
from bipcons import signals
from bipcons.fmus import build
from bipcons.fmus.runtime import _deps
from bipcons.fmus.runtime.base import element_names as fmu_element_names

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def paper():
    return bipcons.load(PAPER)


def test_element_names_agree_with_the_fmus_copy():
    for shape in ((), (3,), (2, 1), (2, 3)):
        assert signals.element_names("v", shape) == fmu_element_names("v", shape)


def test_one_name_per_quantity():
    names = [s.name for s in signals.SERIES]
    assert "theta_hat" in names and "th" not in names
    assert len(set(names)) == len(names)
    assert {s.owner for s in signals.SERIES} <= set(signals.OWNERS)


def test_columns_follow_the_table(paper):
    d = paper.dims
    assert d == signals.Dims(N=4, n=2, m=1, p=2, q=1, r=2)
    th = signals.get("theta_hat")
    assert th.array_shape(d, 7) == (7, 4, 2, 1)
    assert th.columns(d)[:2] == ["follower1.theta_hat[1,1]", "follower1.theta_hat[2,1]"]
    assert signals.get("x0").columns(d) == ["leader.x0[1]", "leader.x0[2]"]


def test_a_series_registered_at_run_time_appears_everywhere(paper, tmp_path):
    """Adding a recorded series is one entry in the table: here the plant output y_i = C x_i,
    an FMU output of every plant, derived from x in the reference."""
    y = signals.Series("y", "plant", "y", ("p",), "plant output y_i = C x_i",
                       derive=lambda s, sc: s["x"] @ sc.agents.C.T)
    signals.register(y)
    try:
        ref = bipcons.simulate(paper, t_end=0.2)
        co = bipcons.cosimulate(paper, t_end=0.2, fmu_dir=tmp_path / "fmus")
        K = len(ref.t)
        for res in (ref, co):
            assert res.y.shape == (K, 4, 2)
            np.testing.assert_allclose(res.y, res.x @ paper.agents.C.T, atol=1e-12)
            df = res.to_pandas()
            assert "plant3.y[2]" in df.columns and df.shape == (K, len(res.columns()) - 1)
        back = bipcons.SimResult.read(co.write(tmp_path / "out"))
        np.testing.assert_array_equal(back.y, co.y)
    finally:
        signals.unregister("y")
    assert "y" not in [s.name for s in signals.SERIES]


def test_to_pandas_has_time_index_and_meta(paper):
    res = bipcons.simulate(paper, t_end=0.5)
    df = res.to_pandas()
    assert df.index.name == "time" and len(df) == len(res.t) == 51
    assert df.attrs["engine"] == "reference" and df.attrs["d"] == [1, 1, -1, -1]
    np.testing.assert_array_equal(df["follower2.theta_hat[1,1]"], res.theta_hat[:, 1, 0, 0])


def test_the_fmu_bundle_is_declared_once(tmp_path):
    """BUNDLED_MODULES, what the runtime imports (``_deps``) and the files inside a built FMU
    agree."""
    short = sorted(m.rsplit(".", 1)[1] for m in build.BUNDLED_MODULES)
    assert sorted(_deps.__all__) == short
    fmu = build.build_fmu(build.FMUSpec("plant", (2, 1, 2, 1)), tmp_path)
    with zipfile.ZipFile(fmu) as z:
        names = z.namelist()
    pkg = f"resources/bipcons_fmu_{build.source_hash()}/"
    for m in short:
        assert f"{pkg}{m}.py" in names
    bundled = {Path(n).name for n in names if n.startswith(pkg) and n.endswith(".py")}
    runtime = {p.name for p in build.RUNTIME_DIR.glob("*.py")}
    assert bundled == runtime | {f"{m}.py" for m in short}


def test_import_is_fast_and_loads_nothing_heavy():
    code = ("import sys, bipcons; s = bipcons.load(sys.argv[1]); "
            "heavy = [m for m in ('numba', 'cvxpy', 'fmpy', 'pythonfmu', 'matplotlib') "
            "if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code, str(PAPER)], capture_output=True,
                         text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_one_package_namespace():
    import importlib.util
    assert importlib.util.find_spec("bipcons.orchestrator").origin.endswith(
        str(Path("orchestrator") / "__init__.py"))
    assert importlib.util.find_spec("bipcons.fmus").origin.endswith(
        str(Path("fmus") / "__init__.py"))
    code = "import importlib.util as u; print(u.find_spec('orchestrator'), u.find_spec('fmus'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd="/")
    assert out.stdout.strip() == "None None"
