#!/usr/bin/env python3
"""Upgrade requirements.lock on purpose: regenerate it, install it, run the suite, say what moved.

    python3 tools/upgrade_lock.py                    # every package to its newest allowed release
    python3 tools/upgrade_lock.py -P numpy -P scipy  # only these (and what they need)
    python3 tools/upgrade_lock.py --dry-run          # print what would move; change nothing
    python3 tools/upgrade_lock.py --no-test          # regenerate and install, skip the suite

The lock is made by pip-tools' ``pip-compile`` (version :data:`PIP_TOOLS`, installed into a
throw-away environment) from pyproject.toml's dependencies and its ``test`` extra, with a SHA-256
for every file (``--generate-hashes``) and setuptools, the build backend, included
(``--allow-unsafe``). It resolves for the interpreter that runs this script: run it with another
Python (``python3.12 tools/upgrade_lock.py --output requirements-py312.lock``) for a lock of that
Python. Then ``tools/install.py`` installs the new lock into ``.venv`` and the README's test
command runs; the table of what moved (``name old -> new``, added, removed) is printed first and
the lock is kept only if the suite passes (``--keep`` keeps it anyway). Commit the lock on its
own, with that table in the message, so an upgrade is a change a reviewer sees.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import venv
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from install import LOCK, ROOT, pins  # noqa: E402

PIP_TOOLS = "pip-tools==7.7.0"
COMPILE = ["--extra", "test", "--generate-hashes", "--allow-unsafe", "--strip-extras",
           "--no-emit-index-url", "--no-emit-find-links", "--quiet"]


def moved(old: dict[str, str], new: dict[str, str]) -> list[str]:
    """One line per package that changed: ``name old -> new``, ``name added new``, ``name removed old``."""
    out = []
    for n in sorted(set(old) | set(new)):
        a, b = old.get(n), new.get(n)
        if a == b:
            continue
        out.append(f"{n} {a} -> {b}" if a and b else (f"{n} added {b}" if b else f"{n} removed {a}"))
    return out


def compile_lock(target: Path, packages: list[str], upgrade_all: bool) -> None:
    """Run pip-compile into ``target`` (which may already hold the current lock: kept pins stay)."""
    with tempfile.TemporaryDirectory(prefix="bipcons-lock-") as tmp:
        tools = Path(tmp) / "env"
        venv.create(tools, with_pip=True)
        subprocess.run([str(tools / "bin" / "python"), "-m", "pip", "install", "-q", PIP_TOOLS], check=True)
        args = [str(tools / "bin" / "pip-compile"), *COMPILE, "--output-file", str(target)]
        args += ["--upgrade"] if upgrade_all else [x for p in packages for x in ("--upgrade-package", p)]
        env = {**os.environ, "CUSTOM_COMPILE_COMMAND": "python3 tools/upgrade_lock.py"}
        subprocess.run(args + [str(ROOT / "pyproject.toml")], check=True, cwd=ROOT, env=env)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tools/upgrade_lock.py", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-P", "--package", action="append", default=[], help="upgrade only this package (repeatable)")
    ap.add_argument("--output", default=str(LOCK), help="the lock to write (default: requirements.lock)")
    ap.add_argument("--dry-run", action="store_true", help="print what would move and change nothing")
    ap.add_argument("--no-test", action="store_true", help="do not run the test suite")
    ap.add_argument("--keep", action="store_true", help="keep the new lock even if the suite fails")
    a = ap.parse_args(argv)
    out = Path(a.output)
    old = pins(out) if out.exists() else {}
    with tempfile.TemporaryDirectory(prefix="bipcons-lock-") as tmp:
        new_lock = Path(tmp) / out.name
        if out.exists():
            shutil.copyfile(out, new_lock)
        compile_lock(new_lock, a.package, upgrade_all=not a.package)
        changes = moved(old, pins(new_lock))
        print(f"upgrade_lock: {len(changes)} package(s) moved" + (":" if changes else ""))
        for line in changes:
            print("  " + line)
        if a.dry_run:
            return 0
        backup = out.read_bytes() if out.exists() else None
        shutil.copyfile(new_lock, out)
    if out != LOCK:
        print(f"upgrade_lock: wrote {out} (not the default lock: nothing installed or tested)")
        return 0
    steps = [[sys.executable, str(ROOT / "tools" / "install.py")]]
    if not a.no_test:
        steps.append([str(ROOT / ".venv" / "bin" / "python"), "-m", "pytest"])
    for cmd in steps:
        r = subprocess.run(cmd, cwd=ROOT)
        if r.returncode:
            if backup is not None and not a.keep:
                out.write_bytes(backup)
                print(f"upgrade_lock: `{' '.join(cmd)}` failed (exit {r.returncode}); {out.name} restored "
                      "(--keep keeps the new one); .venv still holds the new set: run tools/install.py",
                      file=sys.stderr)
            return r.returncode
    done = "installed" if a.no_test else "installed and tested"
    print(f"upgrade_lock: {out.name} updated, {done}; commit it on its own with the list above")
    return 0


if __name__ == "__main__":
    sys.exit(main())
