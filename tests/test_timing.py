"""The one "integer multiple of" test shared by scenarios, the reference and the master, and
the plan of a run (its grid, derived once)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from bipcons.errors import SimulationError
from bipcons.plan import Plan
from bipcons.scenario import load
from bipcons.timing import GRID_RTOL, integer_ratio


@pytest.mark.parametrize("a, b, k", [
    (100.0, 1e-3, 100000), (0.01, 1e-3, 10), (0.3, 0.1, 3), (0.0, 1e-3, 0),
    (1.0005, 1e-3, None), (0.0155, 1e-3, None), (-1.0, 0.5, None),
    (math.inf, 1e-3, None), (math.nan, 1e-3, None), (1.0, 0.0, None), (1.0, -0.5, None),
])
def test_integer_ratio(a, b, k):
    assert integer_ratio(a, b) == k


# --------------------------------------------------------------------------- the plan of a run
def test_the_plan_derives_every_fact_of_the_grid_once():
    ev = [SimpleNamespace(t=20.0, link="follower2->follower1", weight=-2.0),
          SimpleNamespace(t=0.0, link="follower1->follower4", weight=0.0),
          SimpleNamespace(t=0.3 - 1e-13, link="x", weight=1.0)]   # t_100 up to rounding
    p = Plan.grid(3e-3, 100.0, output_interval=0.01, events=ev)
    assert (p.k_end, p.every, p.last_step, p.shorter_last_step) == (33334, 3, 0.001, True)
    assert p.n_samples == 33334 // 3 + 2                      # every 3 steps from 0, and t_end
    assert p.event_steps == (6667, 0, 100) and p.event_times[0] == pytest.approx(20.001)
    assert p.time(p.k_end) == 100.0 and p.time(5) == 5 * 3e-3
    assert p.times(np.array([0, 7, p.k_end])).tolist() == [0.0, 7 * 3e-3, 100.0]
    assert p.meta()["events"][0]["from_t"] == 20.001 and p.meta()["n_steps"] == 33334
    whole = Plan.grid(1e-3, 2.0, output_interval=1e308)
    assert (whole.k_end, whole.every, whole.last_step, whole.shorter_last_step) == (2000, 2000, 0.001, False)
    assert whole.n_samples == 2                                # t0 and t_end
    opened = Plan.grid(0.1)
    assert opened.k_end is None and opened.time(7) == 7 * 0.1 and opened.step_at(0.45) == 5


def test_a_near_multiple_horizon_has_one_step_count(root, tmp_path):
    """t_end / h within the grid tolerance of an integer is that integer, for the run and for
    ``bipcons validate`` alike (validate once counted 1001 steps here where the run made 1000)."""
    assert Plan.grid(1e-3, 1.0000000005).k_end == 1000
    text = (root / "scenarios" / "paper.toml").read_text()
    assert "t_end = 100.0" in text
    f = tmp_path / "near.toml"
    f.write_text(text.replace("t_end = 100.0", "t_end = 1.0000000005"))
    s = load(f)
    assert Plan.of(s.communication, s.t_end).k_end == 1000
    import bipcons.console as console
    assert "; 1000 steps" in console.communication_lines(s)[0]


@pytest.mark.parametrize("h, t_end, message", [
    (0.0, 1.0, "communication step h = 0.0 must be a finite number > 0 (s)"),
    (math.nan, 1.0, "communication step h = nan must be a finite number > 0 (s)"),
    (1e-3, -1.0, "t_end = -1 must be > 0"),
    (1e-3, 1e-320, "t_end = 9.99989e-321 s is shorter than the time tolerance of the "
                   "communication grid (1e-09 h = 1e-12 s)"),
    (1e-9, 100.0, "t_end = 100 s with the communication step h = 1e-09 s is 1e+11 steps; at "
                  "most 1e+09 are allowed: use a larger h or a shorter horizon"),
])
def test_a_grid_no_run_can_have_is_refused(h, t_end, message):
    with pytest.raises(SimulationError) as e:
        Plan.grid(h, t_end)
    assert str(e.value) == message


def test_the_fmus_use_the_grid_tolerance_of_the_master():
    from bipcons.fmus.runtime import slaves
    assert slaves.GRID_RTOL is GRID_RTOL
