"""The tools that keep the style run with the tests (and so in CI): ruff on the whole tree,
mypy on the public API."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PUBLIC_API = ["bipcons/__init__.py", "bipcons/api.py", "bipcons/signals.py",
              "bipcons/results.py", "bipcons/errors.py"]


def _tool(name):
    exe = Path(sys.executable).parent / name
    if exe.is_file():
        return str(exe)
    found = shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed (it is in the test extra)")
    return found


def test_ruff():
    out = subprocess.run([_tool("ruff"), "check", "bipcons", "fmus", "orchestrator", "tests",
                          "bench"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy_on_the_public_api():
    out = subprocess.run([_tool("mypy"), *PUBLIC_API], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
