"""Time profiles: fault signals f_i(t), the leader's regressor phi_0(t), any scalar signal of time.

A profile is a small frozen dataclass, callable on a float or a numpy array of times, built from a
plain dict (the form scenario files and FMU string parameters use) by :func:`from_spec`. No string
is ever evaluated: the building blocks are

    constant   value
    step       value for t >= t0, before otherwise
    ramp       slope * (t - t0) for t >= t0 (held after t1 if given), 0 before
    sinusoid   amplitude * sin(omega * t + phase) + offset
    cosine     amplitude * cos(omega * t + phase) + offset
    exp_approach  start + (target - start) * (1 - exp(-rate * (t - t0))) for t >= t0, start before
    piecewise  pieces[k] on [breaks[k-1], breaks[k]) (pieces[0] before breaks[0]); each piece a profile
    sum        the sum of terms
    named      one of the paper's signals: paper_f1 .. paper_f4 (SPEC section 7)

This module needs numpy only: it is bundled into the leader and follower FMUs.
"""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, dataclass, fields
from typing import Any, ClassVar

import numpy as np

from .errors import ProfileSpecError

__all__ = [
    "Profile", "Constant", "Step", "Ramp", "Sinusoid", "Cosine", "ExpApproach", "Piecewise", "Sum",
    "from_spec", "to_spec", "named", "NAMED", "ProfileSpecError", "evaluate_vector",
]


class Profile:
    """Base class: ``p(t)`` works on floats and arrays and returns the same shape."""

    kind: str = ""
    # Every concrete profile is a dataclass; declared here so that to_spec's fields(self) types.
    __dataclass_fields__: ClassVar[dict[str, Any]]

    def __call__(self, t):
        raise NotImplementedError

    def to_spec(self) -> dict:
        out: dict[str, Any] = {"type": self.kind}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Profile):
                v = v.to_spec()
            elif isinstance(v, tuple) and v and isinstance(v[0], Profile):
                v = [p.to_spec() for p in v]
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out


def _t(t):
    return np.asarray(t, dtype=float)


@dataclass(frozen=True)
class Constant(Profile):
    value: float
    kind = "constant"

    def __call__(self, t):
        return np.full_like(_t(t), self.value) if np.ndim(t) else float(self.value)


@dataclass(frozen=True)
class Step(Profile):
    t0: float
    value: float
    before: float = 0.0
    kind = "step"

    def __call__(self, t):
        return _out(np.where(_t(t) >= self.t0, self.value, self.before), t)


@dataclass(frozen=True)
class Ramp(Profile):
    t0: float
    slope: float
    t1: float | None = None
    kind = "ramp"

    def __call__(self, t):
        tt = _t(t)
        end = np.inf if self.t1 is None else self.t1
        return _out(self.slope * (np.clip(tt, self.t0, end) - self.t0), t)


@dataclass(frozen=True)
class Sinusoid(Profile):
    amplitude: float = 1.0
    omega: float = 1.0
    phase: float = 0.0
    offset: float = 0.0
    kind = "sinusoid"

    def __call__(self, t):
        return _out(self.amplitude * np.sin(self.omega * _t(t) + self.phase) + self.offset, t)


@dataclass(frozen=True)
class Cosine(Profile):
    amplitude: float = 1.0
    omega: float = 1.0
    phase: float = 0.0
    offset: float = 0.0
    kind = "cosine"

    def __call__(self, t):
        return _out(self.amplitude * np.cos(self.omega * _t(t) + self.phase) + self.offset, t)


@dataclass(frozen=True)
class ExpApproach(Profile):
    t0: float
    target: float
    rate: float
    start: float = 0.0
    kind = "exp_approach"

    def __call__(self, t):
        tt = _t(t)
        s = np.maximum(tt - self.t0, 0.0)
        v = self.start + (self.target - self.start) * (1.0 - np.exp(-self.rate * s))
        return _out(np.where(tt >= self.t0, v, self.start), t)


@dataclass(frozen=True)
class Piecewise(Profile):
    breaks: tuple
    pieces: tuple
    kind = "piecewise"

    def __call__(self, t):
        tt = _t(t)
        k = np.searchsorted(np.asarray(self.breaks, dtype=float), tt, side="right")
        out = np.zeros_like(tt)
        for i, p in enumerate(self.pieces):
            sel = k == i
            if np.any(sel):
                out[sel] = p(tt[sel]) if out.ndim else p(float(tt))
        return _out(out, t)


@dataclass(frozen=True)
class Sum(Profile):
    terms: tuple
    kind = "sum"

    def __call__(self, t):
        out = np.zeros_like(_t(t))
        for p in self.terms:
            out = out + p(t)
        return _out(out, t)


def _out(v, t):
    return v if np.ndim(t) else float(v)


# --------------------------------------------------------------------------- the paper's signals
def _paper() -> dict[str, Profile]:
    hp = math.pi / 2
    return {
        # f1 = sin(0.2 t)
        "paper_f1": Sinusoid(1.0, 0.2),
        # f2 = 0 (t < 10); cos(0.1 t - 1) + sin(0.3 t - 3) - 1 (t >= 10)
        "paper_f2": Piecewise((10.0,), (Constant(0.0), Sum((
            Cosine(1.0, 0.1, -1.0), Sinusoid(1.0, 0.3, -3.0), Constant(-1.0))))),
        # f3 = 0 (t < 15); 2 (1 - exp(-0.5 t + 7.5)) (15 <= t < 70); 2 - (1 - exp(-0.5 t + 35)) (t >= 70)
        "paper_f3": Piecewise((15.0, 70.0), (
            Constant(0.0), ExpApproach(15.0, 2.0, 0.5), ExpApproach(70.0, 1.0, 0.5, start=2.0))),
        # f4 = 0 (t < 15); cos(0.2 t - 3 + pi/2) (t >= 15)
        "paper_f4": Piecewise((15.0,), (Constant(0.0), Cosine(1.0, 0.2, -3.0 + hp))),
    }


NAMED: dict[str, Profile] = _paper()


def named(name: str) -> Profile:
    """One of the paper's signals by name (``paper_f1`` .. ``paper_f4``)."""
    try:
        return NAMED[name]
    except KeyError:
        raise ProfileSpecError("name", f"unknown named profile {name!r}; expected one of "
                               f"{', '.join(sorted(NAMED))}") from None


# --------------------------------------------------------------------------- spec <-> profile
_MAX_FLOAT_INT = int(np.finfo(float).max)
_TYPES = "constant, step, ramp, sinusoid, cosine, exp_approach, piecewise, sum, named"
_SIMPLE = {c.kind: c for c in (Constant, Step, Ramp, Sinusoid, Cosine, ExpApproach)}


def _num(v, path):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ProfileSpecError(path, f"expected a number, got {type(v).__name__} {v!r}")
    if isinstance(v, int) and abs(v) > _MAX_FLOAT_INT:
        raise ProfileSpecError(path, f"expected a finite number, got an integer of "
                               f"{len(str(abs(v)))} digits")
    if not math.isfinite(v):
        raise ProfileSpecError(path, f"expected a finite number, got {v!r}")
    return float(v)


def from_spec(spec, path: str = "") -> Profile:
    """Build a profile from its dict form (or a number, meaning a constant); errors name ``path``."""
    if isinstance(spec, Profile):
        return spec
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        return Constant(_num(spec, path))
    if not isinstance(spec, dict):
        raise ProfileSpecError(path, f"expected a number or a table with 'type', got {spec!r}")
    sub = (path + ".") if path else ""
    kind = spec.get("type")
    if kind is None:
        raise ProfileSpecError(path, f"missing 'type' (one of {_TYPES})")
    if not isinstance(kind, str):
        raise ProfileSpecError(sub + "type", f"expected a string (one of {_TYPES}), got "
                               f"{type(kind).__name__} {kind!r}")
    if kind == "named":
        _keys(spec, {"type", "name"}, {"type", "name"}, path)
        if not isinstance(spec["name"], str):
            raise ProfileSpecError(sub + "name", f"expected a string (one of "
                                   f"{', '.join(sorted(NAMED))}), got "
                                   f"{type(spec['name']).__name__} {spec['name']!r}")
        try:
            return named(spec["name"])
        except ProfileSpecError as e:
            raise ProfileSpecError(sub + "name", e.detail) from None
    if kind in _SIMPLE:
        cls = _SIMPLE[kind]
        names = {f.name for f in fields(cls)}
        required = {f.name for f in fields(cls) if f.default is MISSING}
        _keys(spec, names | {"type"}, required | {"type"}, path)
        kw: dict[str, Any] = {}
        for k in names & spec.keys():
            v = spec[k]
            kw[k] = None if v is None else _num(v, sub + k)
        obj = cls(**kw)
        if isinstance(obj, ExpApproach) and obj.rate <= 0:
            raise ProfileSpecError(sub + "rate", f"must be > 0, got {obj.rate:g}")
        if isinstance(obj, Ramp) and obj.t1 is not None and obj.t1 < obj.t0:
            raise ProfileSpecError(sub + "t1", f"must be >= t0 = {obj.t0:g}, got {obj.t1:g}")
        return obj
    if kind == "sum":
        _keys(spec, {"type", "terms"}, {"type", "terms"}, path)
        terms = spec["terms"]
        if not isinstance(terms, list) or not terms:
            raise ProfileSpecError(sub + "terms", "expected a non-empty list of profiles")
        return Sum(tuple(from_spec(p, f"{sub}terms[{i}]") for i, p in enumerate(terms)))
    if kind == "piecewise":
        _keys(spec, {"type", "breaks", "pieces"}, {"type", "breaks", "pieces"}, path)
        br, pcs = spec["breaks"], spec["pieces"]
        if not isinstance(br, list) or not br:
            raise ProfileSpecError(sub + "breaks", "expected a non-empty list of times")
        br = tuple(_num(b, f"{sub}breaks[{i}]") for i, b in enumerate(br))
        if any(b1 <= b0 for b0, b1 in zip(br, br[1:])):
            raise ProfileSpecError(sub + "breaks", f"must be strictly increasing, got {list(br)}")
        if not isinstance(pcs, list) or len(pcs) != len(br) + 1:
            raise ProfileSpecError(sub + "pieces", f"expected len(breaks) + 1 = {len(br) + 1} "
                                   f"profiles, got {len(pcs) if isinstance(pcs, list) else pcs!r}")
        return Piecewise(br, tuple(from_spec(p, f"{sub}pieces[{i}]") for i, p in enumerate(pcs)))
    raise ProfileSpecError(sub + "type", f"unknown profile type {kind!r}; expected one of {_TYPES}")


def _keys(spec: dict, allowed: set, required: set, path: str):
    sub = (path + ".") if path else ""
    extra = sorted(set(spec) - allowed)
    if extra:
        raise ProfileSpecError(sub + extra[0], f"unknown key for a {spec.get('type')!r} profile "
                               f"(allowed: {', '.join(sorted(allowed))})")
    missing = sorted(required - set(spec))
    if missing:
        raise ProfileSpecError(sub + missing[0], f"missing (a {spec.get('type')!r} profile needs "
                               f"{', '.join(sorted(required - {'type'}))})")


def to_spec(p: Profile) -> dict:
    return p.to_spec()


def evaluate_vector(profiles, t) -> np.ndarray:
    """Stack a sequence of profiles: returns shape ``t.shape + (len(profiles),)``."""
    return np.stack([np.broadcast_to(np.asarray(p(t), dtype=float), np.shape(t)) for p in profiles],
                    axis=-1)


def dumps(profiles) -> str:
    """A JSON string of a list of profiles (the FMU string-parameter form)."""
    return json.dumps([p.to_spec() for p in profiles], separators=(",", ":"))


def loads(text: str) -> list[Profile]:
    return [from_spec(s, f"[{i}]") for i, s in enumerate(json.loads(text))]

