"""requirements.lock: the exact, hashed set the README's commands and CI install (issue 22).

CI is the test that a fresh machine installs from the lock and passes (tools/install.py ends by
comparing the environment with the lock); these check the lock itself and the two tools."""

from __future__ import annotations

import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import install  # noqa: E402
import upgrade_lock  # noqa: E402


def _entries():
    """``{name: (version, number of hashes)}`` of the lock's entries."""
    text = (ROOT / "requirements.lock").read_text()
    out = {}
    for block in re.split(r"\n(?=[A-Za-z0-9])", text):
        m = install._PIN.match(block)
        if m:
            out[install.normalise(m.group(1))] = (m.group(2), block.count("--hash=sha256:"))
    return out


def _declared():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["test"]]


def test_every_declared_dependency_is_locked_inside_its_range_with_hashes():
    locked = _entries()
    assert len(locked) > 50
    for req in _declared():
        name = install.normalise(req.name)
        assert name in locked, f"{req} (pyproject.toml) is not in requirements.lock"
        version, hashes = locked[name]
        assert req.specifier.contains(version, prereleases=True), f"{name}=={version} is outside {req}"
    assert all(h >= 1 for _, h in locked.values()), [n for n, (_, h) in locked.items() if h == 0]
    assert "setuptools" in locked          # the build backend: the editable install builds offline


def test_this_environment_is_the_lock():
    """What this suite runs on is what the lock pins (every locked package, at its version),
    unless it was installed with ``tools/install.py --latest`` on purpose."""
    import json

    import pytest
    marker = Path(sys.prefix) / install.MARKER
    if marker.is_file() and json.loads(marker.read_text()).get("mode") == "latest":
        pytest.skip("installed with tools/install.py --latest: the newest releases, not the lock")
    have = {install.normalise(d.metadata["Name"]): d.version for d in md.distributions()}
    problems, _ = install.compare({n: v for n, (v, _) in _entries().items()}, have)
    assert not problems, "installed not from requirements.lock (python3 tools/install.py):\n" + "\n".join(problems)


def test_compare_names_what_differs():
    problems, extras = install.compare({"numpy": "2.4.6", "scipy": "1.17.1"},
                                       {"numpy": "2.4.7", "extra-pkg": "1.0"})
    assert problems == ["numpy: locked 2.4.6, installed 2.4.7", "scipy: locked 1.17.1, installed nothing"]
    assert extras == ["extra-pkg==1.0"]


def test_pins_reads_pip_compile_output(tmp_path):
    lock = tmp_path / "x.lock"
    lock.write_text("# header\nFoo_Bar==1.2 \\\n    --hash=sha256:ab\n    # via x\nbaz==3.0 ; python_version >= '3'\n")
    assert install.pins(lock) == {"foo-bar": "1.2", "baz": "3.0"}


def test_upgrade_prints_what_moved():
    assert upgrade_lock.moved({"a": "1", "b": "2", "c": "3"}, {"a": "1", "b": "2.1", "d": "4"}) == [
        "b 2 -> 2.1", "c removed 3", "d added 4"]
