"""The tools that keep the style run with the tests (and so in CI): ruff on the whole tree,
mypy over the whole package."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _tool(name):
    exe = Path(sys.executable).parent / name
    if exe.is_file():
        return str(exe)
    found = shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed (it is in the test extra)")
    return found


def _locked(name: str) -> str:
    """The version of ``name`` in requirements.lock (the tested set, see the README)."""
    import re
    m = re.search(rf"^{re.escape(name)}==(\S+)", (ROOT / "requirements.lock").read_text(), re.M)
    assert m, f"{name} is not pinned in requirements.lock"
    return m.group(1)


def _expect_locked(name: str) -> str:
    """The verdicts of ruff and mypy change with their versions: the installed one must be the
    locked one. Returns what to say beside a finding."""
    import importlib.metadata as md
    import json
    want, have = _locked(name), md.version(name)
    marker = Path(sys.prefix) / "bipcons-install.json"       # written by tools/install.py
    mode = json.loads(marker.read_text()).get("mode") if marker.is_file() else None
    if mode == "latest":                                     # today's releases, on purpose
        return f"\n({name} {have}, installed with tools/install.py --latest; requirements.lock pins {want})"
    if have != want:
        pytest.fail(f"{name} {have} is installed, requirements.lock pins {want}: its verdict depends on "
                    "its version; install the lock (python3 tools/install.py) or upgrade it on purpose "
                    "(python3 tools/upgrade_lock.py)")
    return f"\n({name} {want}, as pinned in requirements.lock)"


def test_ruff():
    said = _expect_locked("ruff")
    out = subprocess.run([_tool("ruff"), "check", "bipcons", "fmus", "orchestrator", "tests",
                          "bench", "tools"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr + said


def _package_tree() -> Path:
    """The installed layout (``bipcons/``, with ``orchestrator/`` and ``fmus/`` inside it) as a
    tree of symbolic links, so that mypy sees the package as Python imports it. A fixed folder
    per checkout: mypy's cache in it stays valid between runs."""
    import hashlib
    import tempfile
    tree = Path(tempfile.gettempdir()) / f"bipcons_mypy_{hashlib.sha256(str(ROOT).encode()).hexdigest()[:10]}"
    pkg = tree / "bipcons"
    shutil.rmtree(pkg, ignore_errors=True)
    pkg.mkdir(parents=True)
    for entry in (ROOT / "bipcons").iterdir():
        (pkg / entry.name).symlink_to(entry)
    for sub in ("orchestrator", "fmus"):
        (pkg / sub).symlink_to(ROOT / sub)
    return tree


def test_mypy_on_the_whole_package():
    """bipcons, bipcons.orchestrator and bipcons.fmus, the bodies of unannotated functions
    included (``check_untyped_defs`` in pyproject.toml)."""
    said = _expect_locked("mypy")
    tree = _package_tree()
    out = subprocess.run([_tool("mypy"), "--config-file", str(ROOT / "pyproject.toml"),
                          "--cache-dir", str(tree / ".mypy_cache"), "-p", "bipcons"],
                         cwd=tree, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr + said
    # every module was read (not only those some import reaches)
    modules = sum(1 for d in ("bipcons", "orchestrator", "fmus") for _ in (ROOT / d).rglob("*.py"))
    assert f"no issues found in {modules} source files" in out.stdout, out.stdout
