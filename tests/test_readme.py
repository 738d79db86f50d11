"""The README opens with the two set-up commands, and CI runs exactly the test command."""

import re


def _commands(root):
    text = (root / "README.md").read_text()
    return re.findall(r"```sh\n(.+?)\n```", text)


def test_readme_opens_with_two_commands(root):
    cmds = _commands(root)
    assert len(cmds) >= 2
    main, tests = cmds[0], cmds[1]
    assert "bipcons run scenarios/paper.toml --out" in main and "pip install" in main
    assert tests.endswith("python -m pytest") and "pip install" in tests


def test_ci_runs_exactly_the_readme_test_command(root):
    tests = _commands(root)[1]
    ci = [ln for ln in (root / ".ci" / "run").read_text().splitlines()
          if ln.strip() and not ln.lstrip().startswith("#")]
    assert ci[-1] == tests
