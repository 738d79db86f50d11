"""Signal building blocks and the paper's faults (SPEC section 7), against closed forms."""

import math

import numpy as np
import pytest

from bipcons import profiles as P

T = np.linspace(0.0, 100.0, 20001)


def spec_f(t):
    """SPEC 7, typed in again independently of bipcons.profiles."""
    f1 = np.sin(0.2 * t)
    f2 = np.where(t < 10, 0.0, np.cos(0.1 * t - 1) + np.sin(0.3 * t - 3) - 1)
    f3 = np.where(t < 15, 0.0, np.where(t < 70, 2 * (1 - np.exp(-0.5 * t + 7.5)),
                                        2 - (1 - np.exp(-0.5 * t + 35))))
    f4 = np.where(t < 15, 0.0, np.cos(0.2 * t - 3 + math.pi / 2))
    return f1, f2, f3, f4


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_paper_faults_match_spec(k):
    np.testing.assert_allclose(P.named(f"paper_f{k}")(T), spec_f(T)[k - 1], atol=1e-12)
    assert P.named(f"paper_f{k}")(12.5) == pytest.approx(float(spec_f(np.array([12.5]))[k - 1][0]))


def test_blocks_closed_forms():
    t = np.array([-1.0, 0.0, 0.5, 2.0, 5.0])
    np.testing.assert_allclose(P.Step(1.0, 3.0, before=-1.0)(t), [-1, -1, -1, 3, 3])
    np.testing.assert_allclose(P.Ramp(1.0, 2.0, t1=3.0)(t), [0, 0, 0, 2, 4])
    np.testing.assert_allclose(P.Sinusoid(2.0, 3.0, 0.5, 1.0)(t), 2 * np.sin(3 * t + 0.5) + 1)
    np.testing.assert_allclose(P.Cosine(1.0, 0.2, -3.0)(t), np.cos(0.2 * t - 3))
    np.testing.assert_allclose(P.ExpApproach(1.0, 4.0, 2.0, start=1.0)(t),
                               np.where(t >= 1, 1 + 3 * (1 - np.exp(-2 * (t - 1))), 1.0))
    pw = P.Piecewise((0.0, 2.0), (P.Constant(5.0), P.Constant(6.0), P.Ramp(2.0, 1.0)))
    np.testing.assert_allclose(pw(t), [5, 6, 6, 0, 3])
    np.testing.assert_allclose(P.Sum((P.Constant(1.0), P.Ramp(0.0, 1.0)))(t), [1, 1, 1.5, 3, 6])


def test_spec_round_trip_and_json():
    profs = list(P.NAMED.values()) + [P.Step(1.0, 2.0), P.Ramp(0.0, 1.0, t1=None)]
    assert P.loads(P.dumps(profs)) == profs
    for p in profs:
        assert P.from_spec(p.to_spec()) == p
    assert P.from_spec(3) == P.Constant(3.0)


@pytest.mark.parametrize("spec, message", [
    ({"type": "sinusoid", "amp": 1}, "f.amp: unknown key for a 'sinusoid' profile (allowed: amplitude, offset, omega, phase, type)"),
    ({"type": "step", "value": 1}, "f.t0: missing (a 'step' profile needs t0, value)"),
    ({"type": "eval", "expr": "__import__('os')"}, "f.type: unknown profile type 'eval'; expected one of constant, step, ramp, sinusoid, cosine, exp_approach, piecewise, sum, named"),
    ({"type": "constant", "value": "1"}, "f.value: expected a number, got str '1'"),
    ({"type": "constant", "value": True}, "f.value: expected a number, got bool True"),
    ({"type": "constant", "value": float("nan")}, "f.value: expected a finite number, got nan"),
    ({"type": "piecewise", "breaks": [2, 1], "pieces": [0, 1, 2]}, "f.breaks: must be strictly increasing, got [2.0, 1.0]"),
    ({"type": "piecewise", "breaks": [1], "pieces": [0]}, "f.pieces: expected len(breaks) + 1 = 2 profiles, got 1"),
    ({"type": "sum", "terms": [{"type": "named", "name": "paper_f9"}]}, "f.terms[0].name: unknown named profile 'paper_f9'; expected one of paper_f1, paper_f2, paper_f3, paper_f4"),
    ({"type": "exp_approach", "t0": 0, "target": 1, "rate": 0}, "f.rate: must be > 0, got 0"),
])
def test_bad_specs_name_the_path(spec, message):
    with pytest.raises(P.ProfileSpecError) as e:
        P.from_spec(spec, "f")
    assert str(e.value) == message
