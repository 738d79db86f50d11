import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def paper_scenario():
    from bipcons.scenario import load
    return load(ROOT / "scenarios" / "paper.toml")


@pytest.fixture(scope="session")
def paper_reference(paper_scenario):
    """The full T = 100 s, dt = 1 ms reference run of the paper scenario (about 2 s)."""
    from bipcons.reference import simulate
    return simulate(paper_scenario)


_EXIT = {}


def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """After the report, leave without interpreter teardown when FMUs were loaded in-process:
    pythonfmu 0.7's C++ wrapper can corrupt the heap at finalisation after its instances were
    freed (NTNU-IHB/PythonFMU#228), which would turn a green run into a crash."""
    import sys
    if "bipcons.orchestrator" in sys.modules and "status" in _EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT["status"])
