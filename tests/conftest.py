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
