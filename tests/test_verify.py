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
    hosts that are not installed are rows saying so."""
    ssp = export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir, fmi=3, shared_fmus=True)
    monkeypatch.setattr(verify_mod, "_installed", lambda m: False)
    rows = verify_mod.verify(paper_scenario, ssp, fmi=3, fmu_dir=fmu_dir, t_end=0.05,
                             hosts=("bipcons", "libcosim", "ecos"))
    by = {r.host: r for r in rows}
    assert by["bipcons (the archive read back)"].status == "ran"
    assert by["bipcons (the archive read back)"].max_diff == 0.0
    assert by["libcosim (libcosimpy)"].status == by["ecos (ecospy)"].status == "missing"
    assert "not installed (pip install libcosimpy)" in verify_mod.table(rows)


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
    libcosim, which runs FMI 1.0/2.0 only, is a failed row with its message, never a crash of
    the caller; the FMI 3.0 C host of tests/hosts (fmi3_host.c, no Python) runs it."""
    ssp = export_ssp(paper_scenario, tmp_path, fmu_dir=fmu_dir, fmi=3)
    rows = verify_mod.verify(paper_scenario, ssp, fmi=3, fmu_dir=fmu_dir, t_end=0.05,
                             hosts=("bipcons", "libcosim", "c-host"))
    by = {r.host: r for r in rows}
    assert all(r.fmi == 3 for r in rows)
    assert by["bipcons (the archive read back)"].max_diff == 0.0
    if verify_mod._installed("libcosimpy"):
        lc = by["libcosim (libcosimpy)"]
        assert lc.status == "failed" and lc.message and lc.max_diff is None
    c = by["C host (tests/hosts, no Python)"]
    if not loader.unavailable():
        assert c.status == "ran" and c.max_diff is not None and c.max_diff <= 1e-12


def test_export_fmi3_fmu_is_refused_with_the_reason(paper_scenario, tmp_path, cli_inprocess):
    code, err = cli_inprocess("export", paper_scenario.path, "--out", str(tmp_path / "x"), "--fmu", "--fmi", "3")
    assert code == 2 and len(err) == 1 and "FMI 2.0 FMUs only" in err[0] and "--fmi 2 with --fmu" in err[0]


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
