"""Benchmarks that cannot rot: every script of ``bench/`` runs at its smallest setting and exits 0.

Nothing is timed (benchmarks print ratios; tests never time): this only checks that each script
still runs against the current API. A script offers ``--smoke`` for its smallest setting; one
that does not yet is given its smallest values by option. A new script must be listed here.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"

# script -> (its smallest setting when it has no --smoke, what it needs installed)
CASES = {
    "certificate.py": ([], ()),
    "conservatism.py": ([str(ROOT / "scenarios" / "paper.toml"), "--h", "0.008", "--classes", "grid",
                         "--rtol", "0.1"], ()),
    "cosim.py": (["--t-end", "0.05", "--repeat", "1", "--fmu-dir", "{fmus}"], ()),
    "fmi3_calls.py": (["--calls", "1000", "--repeat", "1"], ("pythonfmu3",)),
    "fmpy_calls.py": (["--calls", "1000"], ()),
    "interrupts.py": ([], ()),
    "links.py": ([], ()),
    "make_network.py": (["--smoke", "--out", "{tmp}"], ()),
    "mss.py": ([], ()),
    "mss_cosim.py": ([], ()),
    "reference.py": (["--numpy-horizon", "0.01", "--repeat", "1", "--sizes", "4",
                      "--keep-cache"], ()),
    "stability.py": ([], ()),
    "sweep.py": ([], ("distributed",)),
    "toolchains.py": ([], ("libcosimpy", "ecospy")),
}


# what a script must print at that setting
EXPECT = {
    # the scaling sizes alternate within each repeat and are paired: N = 6 against N = 4, twice;
    # then both alive in one process, stepped in turns (4 pairs at --smoke)
    "cosim.py": ("ratio_n6_to_n4", "the 2 repeats:", "ratio_n6_to_n4_interleaved", "median of the 4 pairs"),
}


def _has_smoke(script: Path) -> bool:
    return "--smoke" in script.read_text()


def test_every_bench_script_is_listed():
    assert sorted(p.name for p in BENCH.glob("*.py")) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_bench_script_runs_at_its_smallest_setting(name, tmp_path):
    fallback, needs = CASES[name]
    for module in needs:
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed (a host of {name})")
    from bipcons.fmus.build import default_cache_dir
    script = BENCH / name
    args = ["--smoke", "--out", str(tmp_path)] if name == "make_network.py" else (
        ["--smoke"] if _has_smoke(script) else [a.format(fmus=default_cache_dir()) for a in fallback])
    if name in ("stability.py", "mss_cosim.py"):
        args += ["--out", str(tmp_path / "out")]
    env = dict(os.environ, MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, str(script), *args], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, f"{name} {' '.join(args)}: exit {p.returncode}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    assert p.stdout.strip(), f"{name} printed nothing"
    for line in EXPECT.get(name, ()):
        assert line in p.stdout, f"{name} {' '.join(args)}: no {line!r} in\n{p.stdout[-2000:]}"
