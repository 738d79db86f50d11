"""Output folders (issue 7): ``--out`` checked before any work, results written aside and
swapped in as a whole, a lock against a second writer, every I/O error naming its path, and
an existing good result surviving any failed run."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys

import pytest

from bipcons.errors import OutputError
from bipcons.outdir import OutputDir

P = "scenarios/paper.toml"
META = '{"engine": "cosim", "versions": {}}'    # the meta.json of a previous bipcons result


@pytest.fixture()
def bipcons(cli_inprocess):
    return cli_inprocess


@pytest.fixture()
def good(root, tmp_path, bipcons, monkeypatch):
    """A complete reference result (1 s) in tmp_path/out, with plots."""
    monkeypatch.chdir(root)
    out = tmp_path / "out"
    code, _ = bipcons("reference", P, "--out", out, "--t-end", "1")
    assert code == 0 and (out / "plots").is_dir()
    return out


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


# --------------------------------------------------------------------------- the folder itself
def test_replaces_the_results_as_a_whole(good, bipcons, monkeypatch):
    (good / "fmus").mkdir()
    (good / "fmus" / "kept.fmu").write_bytes(b"cache")
    code, _ = bipcons("reference", P, "--out", good, "--t-end", "2",
                      "--format", "csv", "--no-plots")
    assert code == 0
    assert sorted(p.name for p in good.iterdir()) == ["fmus", "meta.json", "metrics.json",
                                                      "timeseries.csv"]   # no stale plots/parquet
    assert (good / "fmus" / "kept.fmu").read_bytes() == b"cache"          # the FMU cache stays
    assert json.loads((good / "meta.json").read_text())["t_end"] == 2.0
    assert [p.name for p in good.parent.iterdir() if p.name.startswith(".")] == [".out.lock"]


def _no_space(result, folder, **kw):
    raise OSError(errno.ENOSPC, "No space left on device", str(folder / "metrics.json"))


def _pyarrow_full(self, folder, **kw):
    (folder / "timeseries.parquet").write_bytes(b"PAR1")
    raise OSError("Error writing bytes to file")          # what pyarrow says on ENOSPC, no path


@pytest.mark.parametrize("where, patch, file, why", [
    ("metrics", _no_space, "metrics.json", "No space left on device"),
    ("table", _pyarrow_full, "timeseries.parquet", "Error writing bytes to file")])
def test_a_failed_write_names_the_path_and_leaves_the_previous_result(where, patch, file, why,
                                                                      good, bipcons,
                                                                      monkeypatch):
    from bipcons import metrics
    from bipcons.results import SimResult
    before = _snapshot(good)
    if where == "metrics":
        monkeypatch.setattr(metrics, "write", patch)
    else:
        monkeypatch.setattr(SimResult, "write", patch)
    import bipcons.outdir as O
    monkeypatch.setattr(O, "_unique", lambda: f"{os.getpid()}-0000abcd")
    code, lines = bipcons("reference", P, "--out", good, "--t-end", "2")
    tmp = good.parent / f".out.tmp-{os.getpid()}-0000abcd"
    assert (code, lines[-1]) == (2, f"bipcons: error: cannot write the results to {good} "
                                    f"({tmp / file}): {why}; {good} was left as it was")
    assert _snapshot(good) == before and not tmp.exists()


def test_a_refused_run_leaves_the_previous_result(good, bipcons, monkeypatch):
    before = _snapshot(good)
    code, _ = bipcons("reference", P, "--out", good, "--dt", "3e-3")
    assert code == 2 and _snapshot(good) == before


def test_a_run_stopped_part_way_replaces_the_previous_result(good, root, tmp_path, bipcons):
    """Stopped results are results: they replace the old folder as a whole (no old
    "complete" meta.json beside them)."""
    text = (root / P).read_text().replace('observer_sign = "stable"', 'observer_sign = "paper"')
    bad = tmp_path / "paper_sign.toml"
    bad.write_text(text)
    code, _ = bipcons("reference", bad, "--out", good, "--no-plots")
    meta = json.loads((good / "meta.json").read_text())
    assert code == 1 and meta["status"] == "diverged" and not (good / "plots").exists()


def test_a_second_writer_fails_at_once(good, bipcons, monkeypatch):
    before = _snapshot(good)
    with OutputDir(good):
        code, lines = bipcons("reference", P, "--out", good, "--t-end", "1")
    assert (code, lines) == (2, [f"bipcons: error: --out {good}: another bipcons process is "
                                 f"writing there (it holds {good.parent / '.out.lock'}); wait "
                                 "for it or choose another folder"])
    assert _snapshot(good) == before


def test_stale_siblings_of_a_killed_run_are_removed(tmp_path):
    out = tmp_path / "r"
    stale = tmp_path / ".r.tmp-999999-0123abcd"
    stale.mkdir()
    (stale / "timeseries.parquet").write_bytes(b"half")
    (stale / ".bipcons-temporary").write_bytes(b"")
    with OutputDir(out) as od:
        assert not stale.exists() and od.tmp.is_dir()
    assert not od.real.exists() and not list(tmp_path.glob(".r.tmp-*"))


def test_reserve_names_the_sizes(tmp_path):
    with OutputDir(tmp_path / "r") as od:
        free = shutil.disk_usage(tmp_path).free
        with pytest.raises(OutputError, match=rf"^--out {tmp_path / 'r'}: the results need "
                                              r"about .* MB but only .* MB are free in "):
            od.reserve(free * 2)
        od.reserve(1000)


# --------------------------------------------------------------------------- real file systems
def _namespace_mount_works():
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                          capture_output=True).returncode == 0


MOUNTS = pytest.mark.skipif(not _namespace_mount_works(),
                            reason="needs root and unshare to mount a tmpfs privately")


def _in_mount(root, mnt, setup: str, argv, size="64k", after="true"):
    """Run bipcons with ``mnt`` a private tmpfs of ``size`` prepared by the shell ``setup``;
    then the shell ``after`` (its output on stdout); the exit status is bipcons'."""
    cmd = " ".join(f"'{a}'" for a in [sys.executable, "-m", "bipcons.cli", *map(str, argv)])
    script = (f"mount -t tmpfs -o size={size} tmpfs {mnt} && {setup} && {{ {cmd}; rc=$?; "
              f"{after}; exit $rc; }}")
    return subprocess.run(["unshare", "-m", "sh", "-c", script], cwd=root, capture_output=True,
                          text=True, timeout=300)


@MOUNTS
@pytest.mark.parametrize("command", ["run", "reference"])
def test_read_only_file_system_fails_before_the_simulation(command, root, tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    out = mnt / "results"
    setup = (f"mkdir {out} && echo '{META}' > {out}/meta.json && mount -o remount,ro {mnt}")
    p = _in_mount(root, mnt, setup, [command, P, "--out", out], after=f"cat {out}/meta.json")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and lines == [f"bipcons: error: --out {out}: cannot create the lock "
                                           f"file {mnt / '.results.lock'}: Read-only file "
                                           "system"], p.stderr
    assert "run:" not in p.stderr and "reference:" not in p.stderr
    assert p.stdout == META + "\n"                # the previous result is still there


@MOUNTS
def test_full_file_system_fails_before_the_simulation_and_keeps_the_result(root, tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    out = mnt / "results"
    setup = (f"mkdir {out} && echo '{META}' > {out}/meta.json && "
             f"(dd if=/dev/zero of={mnt}/filler bs=1k count=100 2>/dev/null; true)")
    p = _in_mount(root, mnt, setup, ["run", P, "--out", out, "--fmu-dir", tmp_path / "fmus"],
                  after=f"cat {out}/meta.json; ls -A {mnt}")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0] == (f"bipcons: error: --out {out}: cannot write in {mnt}: No space left on "
                        "device")
    assert not (tmp_path / "fmus").exists()      # nothing was built: refused first
    assert p.stdout.split("\n")[0] == META
    # the refused command leaves nothing, not even its lock file (issue 26)
    assert p.stdout.split("\n")[1:] == ["filler", "results", ""]


@MOUNTS
def test_small_file_system_is_refused_by_the_size_estimate(root, tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    p = _in_mount(root, mnt, "true", ["reference", P, "--out", mnt / "r"], size="2m")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0].startswith(f"bipcons: error: --out {mnt / 'r'}: the results need about ")
    assert lines[0].endswith(f" MB are free in {mnt}")


def test_a_run_that_fails_at_t0_replaces_an_older_complete_result(root, tmp_path, bipcons,
                                                                  monkeypatch):
    """A run that stops before its first sample is written as such (status, message, no
    samples): an older "complete" result never stays behind looking valid."""
    monkeypatch.chdir(root)
    out, fmus = tmp_path / "out", tmp_path / "fmus"
    code, _ = bipcons("run", P, "--out", out, "--t-end", "0.1", "--no-plots", "--fmu-dir", fmus)
    assert code == 0 and json.loads((out / "meta.json").read_text())["status"] == "complete"
    tiny = tmp_path / "tiny.toml"
    tiny.write_text((root / P).read_text().replace("divergence_bound = 1e6",
                                                   "divergence_bound = 1e-9"))
    code, lines = bipcons("run", tiny, "--out", out, "--t-end", "0.1", "--fmu-dir", fmus)
    meta = json.loads((out / "meta.json").read_text())
    assert code == 1 and lines[-1].startswith("bipcons: error: t = 0.000 s: ")
    assert (meta["status"], meta["n_samples"]) == ("diverged", 0)
    assert sorted(p.name for p in out.iterdir()) == ["meta.json", "timeseries.parquet"]
