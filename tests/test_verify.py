"""``bipcons export --verify`` (issue 24): the written archive in the hosts installed here, a
table against bipcons' own run in the hosts' ordering. Each host's number is its own run (a
subprocess or a C program), compared with bipcons run --no-feedthrough of the scenario."""

from __future__ import annotations

import importlib

import pytest

from bipcons.export import export_ssp
from bipcons.fmus import loader

verify_mod = importlib.import_module("bipcons.verify")
pytest.importorskip("pythonfmu3")


@pytest.fixture(scope="module")
def fmu_dir(fmi3_fmu_cache):
    return fmi3_fmu_cache


def _rows(rows):
    return {r.host.split(" (")[0] + (" C" if "C library" in r.host else ""): r for r in rows}


def test_verify_lists_what_is_missing_and_reads_the_archive_back(paper_scenario, fmu_dir, tmp_path, monkeypatch):
    """The fast case: an FMI 3.0 archive with one FMU per kind (its .ssv sets applied by
    bipcons' reader) read back by bipcons' master: 0.0 against bipcons run --no-feedthrough;
    hosts that are not installed are rows saying so; FMPy's simulate_ssp, which runs FMI 2.0
    only, is run and listed as unsupported with the reason and its own message, not failed."""
    ssp = export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir, fmi=3, shared_fmus=True)
    monkeypatch.setattr(verify_mod, "_installed", lambda m: False)
    rows = verify_mod.verify(paper_scenario, ssp, fmi=3, fmu_dir=fmu_dir, t_end=0.05,
                             hosts=("bipcons", "libcosim", "ecos", "fmpy", "libcosim-c"))
    by = {r.host: r for r in rows}
    assert by["bipcons (the archive read back)"].status == "ran"
    assert by["bipcons (the archive read back)"].max_diff == 0.0
    assert by["libcosim (libcosimpy)"].status == by["ecos (ecospy)"].status == "missing"
    assert by["libcosim (its C library, no Python)"].status == "missing"
    assert "not installed (pip install libcosimpy)" in verify_mod.table(rows)
    fmpy_row = by["FMPy simulate_ssp"]
    assert fmpy_row.status == "unsupported" and fmpy_row.max_diff is None
    assert fmpy_row.message.startswith(verify_mod.UNSUPPORTED_FMI3["fmpy"] + "; it said: ")
    assert "binaries/linux64" in fmpy_row.message.partition("it said: ")[2]


@pytest.mark.slow
@pytest.mark.skipif(bool(loader.unavailable()), reason=loader.unavailable() or "-")
def test_verify_fmi2_archive(paper_scenario, fmu_dir, tmp_path, monkeypatch):
    """The archive read back and the C host (no Python) against bipcons' run; a host that is not
    installed is a row saying so, not an error."""
    ssp = export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir)
    real = verify_mod._installed
    monkeypatch.setattr(verify_mod, "_installed", lambda m: False if m == "ecospy" else real(m))
    rows = verify_mod.verify(paper_scenario, ssp, fmi=2, fmu_dir=fmu_dir, t_end=0.05,
                             hosts=("bipcons", "c-host", "ecos", "ecos-cli"))
    by = {r.host: r for r in rows}
    assert by["bipcons (the archive read back)"].status == "ran"
    assert by["bipcons (the archive read back)"].max_diff == 0.0
    c = by["C host (tests/hosts, no Python)"]
    assert c.status == "ran" and c.max_diff is not None and c.max_diff <= 1e-12 and c.us_per_fmu_step > 0
    assert by["ecos (ecospy)"].status == by["ecos (its program, no Python)"].status == "missing"
    text = verify_mod.table(rows)
    assert text.splitlines()[0].split() == ["host", "FMI", "result", "max", "|diff|", "us/FMU-step", "message"]
    assert "missing" in text and "not installed (pip install ecospy)" in text


@pytest.mark.slow
def test_verify_fmi3_archive(paper_scenario, fmu_dir, tmp_path):
    """An SSP 1.0 archive of FMI 3.0 FMUs: bipcons reads it back (0.0 against its FMI 3.0 run);
    libcosim, which runs FMI 1.0/2.0 only, is an unsupported row with the reason and its message,
    never a crash of the caller; the FMI 3.0 C host of tests/hosts (fmi3_host.c, no Python) runs it."""
    ssp = export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir, fmi=3)
    rows = verify_mod.verify(paper_scenario, ssp, fmi=3, fmu_dir=fmu_dir, t_end=0.05,
                             hosts=("bipcons", "libcosim", "c-host"))
    by = {r.host: r for r in rows}
    assert all(r.fmi == 3 for r in rows)
    assert by["bipcons (the archive read back)"].max_diff == 0.0
    if verify_mod._installed("libcosimpy"):
        lc = by["libcosim (libcosimpy)"]
        assert lc.status == "unsupported" and "FMI 1.0 and 2.0 FMUs only" in lc.message and lc.max_diff is None
    c = by["C host (tests/hosts, no Python)"]
    if not loader.unavailable():
        assert c.status == "ran" and c.max_diff is not None and c.max_diff <= 1e-12


@pytest.mark.slow    # 27 s in a session (FMU cache shared), 93 s alone with a cold cache (load 11-20)
@pytest.mark.skipif(importlib.util.find_spec("fmu_manipulation_toolbox") is None,
                    reason="fmu-manipulation-toolbox is not installed")
def test_the_network_as_one_fmi3_fmu_in_fmpy_equals_bipcons(paper_scenario, fmu_dir, tmp_path, root):
    """`bipcons export --fmu --fmi 3`: an FMI 3.0 container of FMI 3.0 FMUs linked array to
    array (one fault source per plant); fmpy.simulate_fmu runs it in a fresh interpreter and
    every element of every output array equals bipcons' own FMI 3.0 run in the container's
    ordering (--no-feedthrough) at every step, 0.0; --verify's row says the same."""
    import fmpy
    import fmpy.model_description  # noqa: F401 - importing fmpy.validation first is circular
    import numpy as np
    from fmpy.validation import validate_fmu

    from bipcons import orchestrator
    from bipcons.container import ContainerError, _whole, export_fmu, outputs3
    from bipcons.export import record_columns
    from bipcons.toolchains import run_in_subprocess
    fmu = export_fmu(paper_scenario, tmp_path, fmu_dir=fmu_dir, fmi=3)
    assert validate_fmu(str(fmu)) == []
    md = fmpy.read_model_description(str(fmu))
    assert md.fmiVersion == "3.0"
    arrays = {v.name: v for v in md.modelVariables if v.causality == "output"}
    assert int(arrays["x_1"].dimensions[0].start) == 2 and len(arrays["theta_hat_1"].dimensions) == 2
    tc, Z, _, cols = run_in_subprocess("container", fmu, root / "scenarios" / "paper.toml", t_end=0.5)
    r = orchestrator.run(paper_scenario, t_end=0.5, output_interval=1e-3, feedthrough=False, fmu_dir=fmu_dir, fmi=3)
    keys = record_columns(paper_scenario)
    ref_cols = [c for v in keys.values() for c in v]
    Y = np.concatenate([getattr(r, k).reshape(len(r.t), -1) for k in keys], axis=1)
    assert sorted(cols) == sorted(ref_cols) == sorted(c for *_, els in outputs3(paper_scenario) for c in els)
    assert np.abs(tc - r.t).max() == 0.0 and len(tc) == 501
    assert np.abs(Z - Y[:, [ref_cols.index(c) for c in cols]]).max() == 0.0
    rows = verify_mod.verify(paper_scenario, None, fmi=3, fmu_dir=fmu_dir, t_end=0.05, container=fmu,
                             hosts=("container",))
    assert [(x.status, x.max_diff, x.fmi) for x in rows] == [("ran", 0.0, 3)]
    with pytest.raises(ContainerError, match="carry elements .1. of its 2: fmu-manipulation-toolbox links and "
                                              "exposes whole FMI 3.0 arrays only"):
        _whole({("plant_1", "x"): [0]}, {"plant_1": {"x": (2,)}}, "outputs")


@pytest.mark.slow
def test_export_verify_cli_every_host(root, tmp_path):
    """The whole table on the paper archive, in under 60 s: every installed host that runs FMI
    2.0 at max difference 0.0, but FMPy as it is (its inputs of 0.0 over the first step), ecos'
    program (6 decimals) and the two hosts without Python (9e-14, as on main: see
    docs/toolchains.md)."""
    import subprocess
    import sys
    import time
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "bipcons.cli", "export", "scenarios/paper.toml", "--out",
                        str(tmp_path / "e"), "--verify"], cwd=root, capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - t
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[1].startswith("host") and wall < 60
    for line in lines[2:]:
        if " ran " not in line or "FMPy simulate_ssp  " in line or "ecos (its program" in line:
            continue
        diff = float(line.split()[line.split().index("ran") + 1])
        assert diff <= (1e-12 if "no Python" in line else 0.0), line
