"""The README opens with the two set-up commands, and CI runs exactly the test command."""

import re


def _commands(root):
    text = (root / "README.md").read_text()
    return re.findall(r"```sh\n(.+?)\n```", text)


def test_readme_opens_with_two_commands(root):
    cmds = _commands(root)
    assert len(cmds) >= 2
    main, tests = cmds[0], cmds[1]
    # both install from the repository's own files, the lock (tools/install.py), then act
    assert main.startswith("python3 tools/install.py && ") and "bipcons run scenarios/paper.toml --out" in main
    assert tests.startswith("python3 tools/install.py && ") and tests.endswith("python -m pytest")


def test_ci_runs_exactly_the_readme_test_command(root):
    tests = _commands(root)[1]
    ci = [ln for ln in (root / ".ci" / "run").read_text().splitlines()
          if ln.strip() and not ln.lstrip().startswith("#")]
    assert ci[-1] == tests


def test_the_python_example_runs(root, tmp_path):
    """The README's notebook-style example, as written, in a fresh interpreter."""
    import shutil
    import subprocess
    import sys
    block = re.search(r"## From Python.*?```python\n(.+?)\n```", (root / "README.md").read_text(),
                      re.S).group(1)
    shutil.copytree(root / "scenarios", tmp_path / "scenarios")
    # leave with os._exit, as the CLI does: pythonfmu 0.7 can corrupt the heap at interpreter
    # teardown after FMUs were loaded (PythonFMU#228), which would make this test flaky
    code = block + ("\nimport os, sys\nprint('ok', df.shape, len(co.t))\nsys.stdout.flush()\n"
                    "os._exit(0)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, env={**__import__("os").environ, "MPLBACKEND": "Agg"})
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok (2001, 50) 2001")
    assert (tmp_path / "results" / "co" / "timeseries.parquet").is_file()
