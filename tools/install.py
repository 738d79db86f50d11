#!/usr/bin/env python3
"""Set up bipcons' virtual environment from the repository's own files.

    python3 tools/install.py            # the tested set: requirements.lock, exact versions, hashes
    python3 tools/install.py --latest   # the newest releases inside pyproject.toml's ranges

The locked install is what the README's commands and CI run: every package at the version of
``requirements.lock``, each file checked against its SHA-256 (pip's hash-checking mode), then
bipcons itself as an editable install with no dependencies of its own and no build isolation
(its build backend, setuptools, is in the lock too). Nothing else is taken from the registry,
so a newer release cannot change what is installed. After the install the environment is
compared with the lock (every locked package at its version) and the result is printed.

``--latest`` installs the project with its ``test`` extra and lets pip choose the newest
releases that pyproject.toml's ranges allow (what a user gets from ``pip install bipcons``); it is
the way to see whether today's releases still pass (``tools/upgrade_lock.py`` then makes that
set the new lock, deliberately). The lock was made for CPython 3.11 on linux x86_64; elsewhere
this script says so and the lock may not resolve (regenerate it with that interpreter:
``pythonX.Y tools/upgrade_lock.py --output requirements-pyXY.lock``, or use ``--latest``).

Only the standard library is used: this runs on a machine with nothing installed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import re
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
MARKER = "bipcons-install.json"
LOCKED_FOR = ((3, 11), "Linux", "x86_64")
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def normalise(name: str) -> str:
    """PEP 503 normalised distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(path: Path) -> dict[str, str]:
    """``{normalised name: version}`` of the ``name==version`` lines of a lock file."""
    out = {}
    for line in path.read_text().splitlines():
        m = _PIN.match(line)
        if m:
            out[normalise(m.group(1))] = m.group(2)
    return out


def installed(python: Path) -> dict[str, str]:
    """``{normalised name: version}`` of what ``python``'s environment holds (pip itself and
    editable installs left out)."""
    out = subprocess.run([str(python), "-m", "pip", "freeze", "--all", "--exclude-editable"],
                         capture_output=True, text=True, check=True).stdout
    got = {}
    for line in out.splitlines():
        m = _PIN.match(line)
        if m and normalise(m.group(1)) != "pip":
            got[normalise(m.group(1))] = m.group(2)
    return got


def compare(lock: dict[str, str], have: dict[str, str]) -> tuple[list[str], list[str]]:
    """(problems, extras): locked packages missing or at another version; installed packages
    the lock does not list."""
    problems = [f"{n}: locked {v}, installed {have.get(n, 'nothing')}"
                for n, v in sorted(lock.items()) if have.get(n) != v]
    extras = sorted(f"{n}=={v}" for n, v in have.items() if n not in lock)
    return problems, extras


def mark(env: Path, mode: str, lock: Path | None) -> None:
    """Record how ``env`` was installed (``MARKER`` in it): the tests read it to tell a locked
    environment (whose tool versions must be the locked ones) from a ``--latest`` one."""
    info = {"mode": mode, "lock": None if lock is None else lock.name,
            "lock_sha256": None if lock is None else hashlib.sha256(lock.read_bytes()).hexdigest()}
    (env / MARKER).write_text(json.dumps(info) + "\n")


def _pip(python: Path, *args: str, quiet: bool) -> None:
    cmd = [str(python), "-m", "pip", "install", "--disable-pip-version-check", *(["-q"] if quiet else []), *args]
    r = subprocess.run(cmd, cwd=ROOT)
    if r.returncode:
        sys.exit(f"install: `{' '.join(cmd)}` failed (exit {r.returncode})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tools/install.py", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--latest", action="store_true",
                    help="the newest releases inside pyproject.toml's ranges instead of requirements.lock")
    ap.add_argument("--venv", default=str(ROOT / ".venv"), help="the environment (default: .venv in the repository)")
    ap.add_argument("--lock", default=str(LOCK), help="the lock file (default: requirements.lock)")
    ap.add_argument("--verbose", action="store_true", help="pip's full output")
    a = ap.parse_args(argv)
    env = Path(a.venv)
    python = env / "bin" / "python"
    here = (sys.version_info[:2], platform.system(), platform.machine())
    if not a.latest and here != LOCKED_FOR:
        print(f"install: requirements.lock was made for CPython 3.11 on Linux x86_64, this is "
              f"{platform.python_version()} on {here[1]} {here[2]}: it may not resolve here; use --latest "
              "or regenerate it with this interpreter (tools/upgrade_lock.py --output ...)", file=sys.stderr)
    if not python.exists():
        venv.create(env, with_pip=True)
    quiet = not a.verbose
    if a.latest:
        _pip(python, "--upgrade", "--upgrade-strategy", "eager", "-e", ".[test]", quiet=quiet)
        mark(env, "latest", None)
        print(f"install: {env} holds the newest releases inside pyproject.toml's ranges (not the lock)")
        return 0
    lock = Path(a.lock)
    _pip(python, "--require-hashes", "--no-deps", "-r", str(lock), quiet=quiet)
    _pip(python, "--no-deps", "--no-build-isolation", "-e", ".", quiet=quiet)
    problems, extras = compare(pins(lock), installed(python))
    if problems:
        print("install: the environment does not match " + lock.name + ":\n  " + "\n  ".join(problems),
              file=sys.stderr)
        return 1
    mark(env, "locked", lock)
    note = f"; also installed, not in the lock: {', '.join(extras)}" if extras else ""
    print(f"install: {env} holds exactly the {len(pins(lock))} packages of {lock.name}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
