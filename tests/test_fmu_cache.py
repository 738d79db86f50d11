"""The FMU cache (issue 7, 26): a cached file is used only if it matches its SHA-256 sidecar
(one without a sidecar is rebuilt, never trusted on a zip check); a damaged one is rebuilt with a
one-line notice; concurrent builders of one FMU into one cache are safe."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import pytest

from bipcons.fmus.build import FMUSpec, build_fmu, sidecar, verify

SPEC = FMUSpec("plant", (2, 1, 2, 1))


@pytest.fixture()
def built(tmp_path):
    return build_fmu(SPEC, tmp_path)


def test_build_writes_a_matching_sidecar(built):
    assert sidecar(built).read_text().split() == [__import__("hashlib").sha256(
        built.read_bytes()).hexdigest(), built.name]
    assert verify(built) == ""


def _damage(path, how):
    data = path.read_bytes()
    if how == "empty":
        path.write_bytes(b"")
    elif how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "flipped":
        k = len(data) // 3
        path.write_bytes(data[:k] + bytes([data[k] ^ 0xFF]) + data[k + 1:])
    elif how == "sidecar_empty":
        sidecar(path).write_text("")


@pytest.mark.parametrize("how", ["empty", "truncated", "flipped", "sidecar_empty"])
def test_damaged_fmu_is_rebuilt_with_a_notice(built, how, capsys):
    good = built.read_bytes()
    _damage(built, how)
    assert verify(built) != ""
    capsys.readouterr()
    assert build_fmu(SPEC, built.parent) == built
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"bipcons: the cached FMU {built} is damaged (")
    assert err[0].endswith("; rebuilding it")
    assert verify(built) == "" and zipfile.ZipFile(built).testzip() is None
    assert len(built.read_bytes()) == pytest.approx(len(good), rel=0.01)


def test_cache_without_sidecars_is_rebuilt(built, capsys):
    """Issue 26: an FMU without its sidecar is never trusted on a zip check (a valid FMU of
    another model under the name passed it): it is rebuilt, with the one-line notice."""
    sidecar(built).unlink()
    assert verify(built) == f"it has no {sidecar(built).name} (the SHA-256 its build wrote)"
    good = built.read_bytes()
    built.write_bytes(good)
    assert build_fmu(SPEC, built.parent) == built
    assert sidecar(built).is_file() and verify(built) == ""
    assert capsys.readouterr().err.splitlines() == [
        f"bipcons: the cached FMU {built} is damaged (it has no {sidecar(built).name} (the "
        "SHA-256 its build wrote)); rebuilding it"]


def test_another_model_under_the_name_is_rebuilt(built, tmp_path, capsys):
    other = build_fmu(FMUSpec("plant", (3, 1, 2, 1)), tmp_path / "other")
    sidecar(built).unlink()
    built.write_bytes(other.read_bytes())                 # a valid FMU, but not this one
    assert build_fmu(SPEC, built.parent) == built
    import zipfile as Z
    with Z.ZipFile(built) as z:
        assert built.stem.encode() in z.read("modelDescription.xml")
    assert "rebuilding it" in capsys.readouterr().err


def test_a_zip_bomb_without_sidecar_is_not_opened(built, capsys):
    """Overlapping entries (a zip bomb): refused at once, by its missing sidecar, without any
    decompression."""
    import time
    import zlib
    sidecar(built).unlink()
    data = zlib.compress(b"\0" * (64 << 20), 9)
    built.write_bytes(b"PK\x03\x04" + data)
    t0 = time.perf_counter()
    assert verify(built).startswith("it has no ")
    assert time.perf_counter() - t0 < 1.0


def test_concurrent_builds_into_one_cache_are_safe(tmp_path):
    """Three processes build the same FMU into one empty cache at once: all get a verified
    file, it is built once (the others wait on the lock and reuse it), no part file is left."""
    code = ("import sys; from bipcons.fmus.build import FMUSpec, build_fmu; "
            "print(build_fmu(FMUSpec('plant', (2, 1, 2, 1)), sys.argv[1]))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    paths = {o.strip() for o, _ in outs}
    assert len(paths) == 1
    path = tmp_path / paths.pop().rsplit("/", 1)[1]
    assert verify(path) == ""
    assert not list(tmp_path.glob(".*.part*")) and not any(e for _, e in outs)
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == [
        path.name, sidecar(path).name]


def test_build_fmus_command_rebuilds_a_damaged_file(root, tmp_path, cli_inprocess, monkeypatch):
    monkeypatch.chdir(root)
    code, _ = cli_inprocess("build-fmus", "scenarios/paper.toml", "--out", tmp_path)
    assert code == 0
    victim = sorted(tmp_path.glob("bipcons_plant_*.fmu"))[0]
    victim.write_bytes(victim.read_bytes()[:100])          # truncated
    code, lines = cli_inprocess("build-fmus", "scenarios/paper.toml", "--out", tmp_path)
    assert code == 0 and len(lines) == 1
    assert lines[0] == (f"bipcons: the cached FMU {victim} is damaged (its SHA-256 does not "
                        f"match {victim.name}.sha256); rebuilding it")
    assert verify(victim) == ""
