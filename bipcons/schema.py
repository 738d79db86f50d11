"""The schema of a scenario file: structure, types and defaults (pydantic, strict).

Parse (``tomllib``) -> :func:`scan` (integers beyond 64 bits, nesting) -> these table models
(structure and types; unknown keys refused with the closest allowed one) -> dimensions and
meaning (:mod:`bipcons.validate`) -> the frozen dataclasses of :mod:`bipcons.scenario`. The
value parsers below name the sub-path of a bad entry (``agents.A[1][0]``); every message is
written by :mod:`bipcons.fieldpath`.

A scenario file, as an example (n states, m inputs, p outputs, q faults, r regressors, N
followers; every number finite). The values shown for optional keys are their defaults, which
are written once, in the table models below, and taken from there by the dataclasses of
:mod:`bipcons.scenario`::

    name = "paper"                    # optional, default: the file's stem
    description = "..."               # optional
    unspecified = ["gains.rho", ...]  # optional: field paths whose values the source did not give

    [agents]                          # x' = A x + B u + E f, y = C x (followers and leader)
    A = [[...]]  B = [[...]]  C = [[...]]  E = [[...]]      # (n, n) (n, m) (p, n) (n, q)

    [graph]                           # a_ij: weight of the edge j -> i
    adjacency = [[...]]               # (N, N), zero diagonal; or instead:
    # n_followers = 4, edges = [{from = 2, to = 1, weight = 2.0}, ...]   (1-based)
    pinning = [g_1, ..., g_N]         # g_i >= 0
    partition = [1, 1, -1, -1]        # optional; computed from the signs, error if it disagrees

    [gains]
    iota = 6.0                        # K = iota E^T, > 0
    Lbar = [[...]] | "design"         # (n, p)
    P1 = [[...]] | "design"           # (n, n) symmetric positive definite
    P2 = [[...]] | "design"           # (n, n) symmetric positive definite
    rho = 0.1                         # > 0
    tau1 = 10.0                       # > 0
    alpha1 = 0.01                     # >= 0
    tau2 = 0.1                        # >= 0
    c0 = 1.0                          # c_i(0) > 0: one number, or N numbers
    # c_max = 1.2                     # optional cap of the adaptive gains (projection; default
                                      # none: the paper's law); >= every c_i(0) and >= c_n
    varrho = "auto"                   # or a number > 0; auto = 1 / min Re lambda(L_G)
    observer_sign = "stable"          # or "paper" (SPEC 4)
    leader_observer = "central"       # or "distributed"
    [gains.design]                    # optional, used by "design" (defaults in brackets):
    # gamma [1], beta [1], alpha [none] (observer decay rate), eps [1e-3, < 1],
    # c_n [min c_i(0)], beta1 [1], W1 [1: a number w means w I_m, or an (m, m) matrix],
    # alpha_c [none] (controller decay rate), objective ["feasibility"; "decay": the largest
    # decay rate of each of (39), (40), see bipcons.lmi.design_controller]

    [leader]                          # u_0 = theta_0^T phi_0(t)
    x0 = [...]                        # (n,)
    phi = [{type = "sinusoid", omega = 1.0}, ...]   # r profiles (bipcons.profiles.from_spec)
    theta0 = [[...]]                  # (r, m); a flat list of r numbers when m = 1

    [[faults]]                        # optional, one table per faulty follower; others: f_i = 0
    follower = 1                      # 1..N
    profile = {type = "named", name = "paper_f1"}   # q = 1; for any q: profiles = [q profiles]

    [initial]
    x = [[...], ...]                  # (N, n)
    # optional, zero by default: xh (N, n), zh (N, q), xh0 (N, n),
    # theta_hat (N, r, m), or (N, r) if m = 1

    [reference]                       # optional
    t_end = 100.0                     # > 0, an integer multiple of dt
    dt = 1e-3                         # fixed-step RK4 step, 0 < dt <= 2e-3

    [communication]                   # optional (see bipcons.orchestrator.run for the rules)
    h = 1e-3                          # the communication step [s], > 0, any value: t_end ends
                                      # with one shorter step if needed (formerly "step")
    scheme = "jacobi"                 # or "gauss-seidel"
    feedthrough = true                # false: plain Jacobi/GS (get all outputs after the step)
    output_interval = 0.01            # an integer multiple of reference.dt; the master records
                                      # every round(output_interval / h) steps (and t_end)
    divergence_bound = 1e6            # > 0
    delay = 0                         # whole steps, every agent link (follower->follower, leader->follower)
                                      # or a pmf over whole steps: {0 = 0.7, 1 = 0.2, 3 = 0.1}
    loss = 0.0                        # packet-loss probability in [0, 1), every agent link, or
                                      # {model = "gilbert-elliott", p_gb = .., p_bg = .., loss_good = 0, loss_bad = 1}
    # schedule = {period = 4, deliver = [0, 1], offset = 0}     # optional: delivered at those steps only
    # quantizer = {kind = "uniform", step = 0.01}  # or {kind = "log", density = 0.9, u0 = 1e-3}
    seed = 0                          # seed of the loss and delay draws (integer >= 0)
    periods = {plant1 = 2}            # optional: per-instance period, an integer multiple of h
    offsets = {plant1 = 1}            # optional: per-instance clock offset, 0 <= o < its period
    [communication.links."follower2->follower1"]   # optional, one table per link (overrides)
    delay = 3                         # any link "SRC->DST" between instances, e.g. "follower1->plant1"
    loss = 0.1                        # (and schedule, quantizer; the rules: docs/links.md)
    [[communication.events]]          # optional: a neighbour link changes weight at time t
    t = 20.0                          # from the first communication point >= t
    link = "follower2->follower1"     # a graph edge (follower j -> follower i)
    weight = -2.0                     # the new a_ij (0: the link drops out; sign flips allowed)

``gains.Lbar`` / ``P1`` / ``P2`` = ``"design"`` runs the LMIs of :mod:`bipcons.lmi` (through
:mod:`bipcons.gains`, imported only then).
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainValidator, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from .fieldpath import FieldError, describe, pydantic_problems
from .linkmodels import DelayPMF, GilbertElliott, Quantizer, Schedule
from .tomlfile import MAX_DEPTH

__all__ = ["FileT", "AgentsT", "GraphT", "GainsT", "DesignT", "LeaderT", "FaultT", "InitialT",
           "ReferenceT", "LinkT", "GilbertElliottT", "ScheduleT", "QuantizerT", "EventT",
           "CommunicationT", "default", "scan", "MAX_INT", "MAX_DEPTH", "MAX_FOLLOWERS", "LINK_VALUES"]

MAX_INT = 2**63 - 1                          # any integer in a file: |v| <= MAX_INT
MAX_FOLLOWERS = 10_000                       # the graph is held as a dense N x N matrix
_MAX_FLOAT_INT = int(np.finfo(float).max)   # larger integers have no float (float() overflows)


# --------------------------------------------------------------------------- value parsers
def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _custom(sub: str, detail: str) -> PydanticCustomError:
    # "sub" is a path below the field (e.g. "[1][0]"), appended by bipcons.fieldpath
    return PydanticCustomError("bipcons", "{detail}", {"sub": sub, "detail": detail})


def _number(v, sub: str = "") -> float:
    if not _is_number(v):
        raise _custom(sub, f"expected a number, got {describe(v)}")
    if isinstance(v, int) and abs(v) > _MAX_FLOAT_INT:
        raise _custom(sub, f"expected a finite number, got {describe(v)}")
    if not math.isfinite(v):
        raise _custom(sub, f"expected a finite number, got {describe(v)}")
    return float(v)


_NOUN = {1: "an array of numbers", 2: "a matrix (an array of rows)", 3: "an array of matrices"}


def _count(k: int, one: str, many: str) -> str:
    return f"{k} {one if k == 1 else many}"


def _array(v, depth: int, sub: str = "") -> np.ndarray:
    """A rectangular nested array of finite numbers of exactly ``depth`` levels."""
    if depth == 0:
        return np.asarray(_number(v, sub))
    if not isinstance(v, list):
        raise _custom(sub, f"expected {_NOUN[depth]}, got {describe(v)}")
    if not v:
        raise _custom(sub, f"expected {_NOUN[depth]}, got an empty array")
    if depth >= 2 and all(_is_number(x) for x in v):
        raise _custom(sub, f"expected {_NOUN[depth]}, got a flat array of numbers"
                      + ("; write a column as [[1.0], [2.0]] and a row as [[1.0, 2.0]]"
                         if depth == 2 else ""))
    parts = [_array(x, depth - 1, f"{sub}[{i}]") for i, x in enumerate(v)]
    for i, a in enumerate(parts[1:], start=1):
        if a.shape != parts[0].shape:
            if a.ndim == 1:
                why = (f"has {_count(a.shape[0], 'entry', 'entries')} but the first row has "
                       f"{parts[0].shape[0]} (a matrix must be rectangular)")
            else:
                why = (f"has shape {a.shape} but the first entry has shape {parts[0].shape} "
                       "(arrays must be rectangular)")
            raise _custom(f"{sub}[{i}]", why)
    return np.stack(parts)


def _nested_vector(v):
    """A TOML array of numbers (sub-paths such as ``[1]`` in errors)."""
    return _array(v, 1)


def _nested_matrix(v):
    """A TOML array of rows (sub-paths such as ``[1][0]`` in errors)."""
    return _array(v, 2)


def _matrix_or_vector(v):
    if isinstance(v, list) and v and all(_is_number(x) for x in v):
        return _array(v, 1)
    return _array(v, 2)


def _theta_hat(v):
    """``initial.theta_hat``: (N, r, m), or (N, r) rows of numbers (allowed when m = 1)."""
    flat = (isinstance(v, list) and bool(v) and isinstance(v[0], list) and bool(v[0])
            and all(_is_number(x) for x in v[0]))
    return _array(v, 2 if flat else 3)


def _matrix_or_word(word: str):
    def check(v):
        if isinstance(v, list):
            return _nested_matrix(v)
        if v != word:
            raise _custom("", f"expected a matrix or {json.dumps(word)}, got {describe(v)}")
        return v
    return check


def _number_or_word(word: str):
    def check(v):
        if _is_number(v):
            return _number(v)
        if v != word:
            raise _custom("", f"expected a number or {json.dumps(word)}, got {describe(v)}")
        return v
    return check


def _number_or_vector(v):
    return _nested_vector(v) if isinstance(v, list) else _number(v)


def _number_or_matrix(v):
    return _nested_matrix(v) if isinstance(v, list) else _number(v)


_Vector = Annotated[Any, PlainValidator(_nested_vector)]
_Matrix = Annotated[Any, PlainValidator(_nested_matrix)]
_MatrixOrVector = Annotated[Any, PlainValidator(_matrix_or_vector)]
_MatrixOrDesign = Annotated[Any, PlainValidator(_matrix_or_word("design"))]
_NumberOrAuto = Annotated[Any, PlainValidator(_number_or_word("auto"))]
_NumberOrVector = Annotated[Any, PlainValidator(_number_or_vector)]
_NumberOrMatrix = Annotated[Any, PlainValidator(_number_or_matrix)]
_Positive = Annotated[float, Field(gt=0)]
_NonNegative = Annotated[float, Field(ge=0)]
_Count = Annotated[int, Field(ge=0)]
_ProfileSpec = Any            # checked by bipcons.profiles.from_spec, which names the sub-path


# --------------------------------------------------------------------------- tables
class _Table(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True)


class AgentsT(_Table):
    A: _Matrix
    B: _Matrix
    C: _Matrix
    E: _Matrix


class EdgeT(_Table):
    from_: int = Field(alias="from")
    to: int
    weight: float


class GraphT(_Table):
    adjacency: _Matrix | None = None
    n_followers: int | None = None
    edges: list[EdgeT] | None = None
    pinning: _Vector
    partition: list[int] | None = None


class DesignT(_Table):
    gamma: _Positive = 1.0
    beta: _Positive = 1.0
    alpha: _NonNegative | None = None
    eps: Annotated[float, Field(gt=0, lt=1)] = 1e-3
    c_n: _Positive | None = None
    beta1: _Positive = 1.0
    W1: _NumberOrMatrix = 1.0
    alpha_c: _NonNegative | None = None
    objective: Literal["feasibility", "decay"] = "feasibility"


class GainsT(_Table):
    iota: _Positive
    Lbar: _MatrixOrDesign
    P1: _MatrixOrDesign
    P2: _MatrixOrDesign
    rho: _Positive
    tau1: _Positive
    alpha1: _NonNegative
    tau2: _NonNegative
    c0: _NumberOrVector
    c_max: _Positive | None = None
    varrho: _NumberOrAuto = "auto"
    observer_sign: Literal["stable", "paper"] = "stable"
    leader_observer: Literal["central", "distributed"] = "central"
    design: DesignT | None = None


class LeaderT(_Table):
    x0: _Vector
    phi: list[_ProfileSpec]
    theta0: _MatrixOrVector


class FaultT(_Table):
    follower: int
    profile: _ProfileSpec | None = None
    profiles: list[_ProfileSpec] | None = None


class InitialT(_Table):
    x: _Matrix
    xh: _Matrix | None = None
    zh: _Matrix | None = None
    xh0: _Matrix | None = None
    theta_hat: Annotated[Any, PlainValidator(_theta_hat)] | None = None


class ReferenceT(_Table):
    t_end: _Positive = 100.0
    dt: _Positive = 1e-3


# ----------------------------------------------------------- link models (bipcons.linkmodels)
_PMF_TOL = 1e-9      # a delay pmf's probabilities sum to 1 within this


def _probability(v, sub: str, *, below_one: bool = False) -> float:
    p = _number(v, sub)
    if p < 0 or p > 1 or (below_one and p == 1):
        raise _custom(sub, f"must be in [0, {'1)' if below_one else '1]'}, got {describe(v)}")
    return p


def _delay(v):
    """``delay``: whole base steps ``>= 0``, or a pmf ``{d = p_d, ...}`` over whole steps
    (:class:`~bipcons.linkmodels.DelayPMF`)."""
    if isinstance(v, DelayPMF):
        v = v.to_dict()
    if isinstance(v, dict):
        if not v:
            raise _custom("", "expected at least one delay = probability entry, got an empty table")
        pmf = {}
        for key, p in v.items():
            text = str(key)
            if text.startswith("-") and text[1:].isdigit():
                raise _custom(f".{text}", f"a delay must be >= 0 (whole base steps), got {text}")
            if not (isinstance(key, int) and not isinstance(key, bool)
                    or text.isascii() and text.isdigit()):
                raise _custom(f".{json.dumps(text)}", "expected a delay in whole base steps "
                              f"(0, 1, 2, ...) as the key, got {json.dumps(text)}")
            d = int(text)
            if d > MAX_INT:
                raise _custom(f".{text}", f"a delay must be at most 2^63 - 1 steps, got {text}")
            pmf[d] = _probability(p, f".{text}")
        total = math.fsum(pmf.values())
        if abs(total - 1) > _PMF_TOL:
            raise _custom("", f"the probabilities sum to {total:.12g}, expected 1 (within 1e-9)")
        return DelayPMF(tuple(sorted(pmf.items())))
    if not isinstance(v, int) or isinstance(v, bool):
        raise _custom("", "expected an integer" + ("" if _is_number(v) or isinstance(v, bool) else
                                                   " or a pmf table {d = p_d, ...}") + f", got {describe(v)}")
    if v < 0:
        raise _custom("", f"must be >= 0, got {v}")
    return v


def _sub_table(model: type[BaseModel], v, what: str):
    """``v`` validated by the table ``model``; its first finding as this field's sub-path."""
    if not isinstance(v, dict):
        raise _custom("", f"expected {what}, got {describe(v)}")
    try:
        return model.model_validate(v)
    except ValidationError as e:
        sub, _, detail = pydantic_problems(e, model)[0].partition(": ")
        raise _custom(f".{sub}" if sub else "", detail) from None


class GilbertElliottT(_Table):
    model: Literal["gilbert-elliott"]
    p_gb: Annotated[float, Field(ge=0, le=1)]
    p_bg: Annotated[float, Field(ge=0, le=1)]
    loss_good: Annotated[float, Field(ge=0, le=1)] = 0.0
    loss_bad: Annotated[float, Field(ge=0, le=1)] = 1.0


def _loss(v):
    """``loss``: an i.i.d. probability in [0, 1), or a Gilbert-Elliott table
    (:class:`~bipcons.linkmodels.GilbertElliott`)."""
    if isinstance(v, GilbertElliott):
        v = v.to_dict()
    if isinstance(v, dict):
        t = _sub_table(GilbertElliottT, v, "a table")
        if t.p_gb + t.p_bg == 0:
            raise _custom("", "p_gb + p_bg must be > 0 (a chain that never moves has no "
                          "stationary law)")
        ge = GilbertElliott(t.p_gb, t.p_bg, t.loss_good, t.loss_bad)
        if ge.loss_rate >= 1:
            raise _custom("", "loses every delivery in the long run (its loss rate is 1)")
        return ge
    if not _is_number(v):
        raise _custom("", 'expected a number or a table {model = "gilbert-elliott", p_gb = .., '
                      f"p_bg = ..}}, got {describe(v)}")
    p = _number(v)
    if p < 0:
        raise _custom("", f"must be >= 0, got {describe(v)}")
    if p >= 1:
        raise _custom("", f"must be < 1, got {describe(v)}")
    return p


class ScheduleT(_Table):
    period: Annotated[int, Field(ge=1)]
    deliver: list[Annotated[int, Field(ge=0)]]
    offset: Annotated[int, Field(ge=0)] = 0


def _schedule(v):
    """``schedule = {period = T, deliver = [s, ...], offset = o}``
    (:class:`~bipcons.linkmodels.Schedule`)."""
    if v is None:
        return None
    if isinstance(v, Schedule):
        v = v.to_dict()
    t = _sub_table(ScheduleT, v, "a table {period = T, deliver = [s, ...]}")
    if not t.deliver:
        raise _custom(".deliver", "expected at least one step of the period (the link would "
                      "never deliver)")
    for i, s in enumerate(t.deliver):
        if s >= t.period:
            raise _custom(f".deliver[{i}]", f"must be < period = {t.period}, got {s}")
    return Schedule(t.period, tuple(sorted(set(t.deliver))), t.offset)


class QuantizerT(_Table):
    kind: Literal["uniform", "log"]
    step: _Positive | None = None
    density: Annotated[float, Field(gt=0, lt=1)] | None = None
    u0: _Positive | None = None


def _quantizer(v):
    """``quantizer = {kind = "uniform", step = ..}`` or ``{kind = "log", density = .., u0 = ..}``
    (:class:`~bipcons.linkmodels.Quantizer`)."""
    if v is None:
        return None
    if isinstance(v, Quantizer):
        v = v.to_dict()
    t = _sub_table(QuantizerT, v, 'a table {kind = "uniform", step = ..}')
    need, other = (("step",), ("density", "u0")) if t.kind == "uniform" else (("density", "u0"), ("step",))
    for k in need:
        if getattr(t, k) is None:
            raise _custom(f".{k}", f"missing (required by kind = {json.dumps(t.kind)})")
    for k in other:
        if getattr(t, k) is not None:
            raise _custom(f".{k}", f"not a key of kind = {json.dumps(t.kind)} (it takes "
                          f"{' and '.join(need)})")
    return Quantizer(t.kind, step=t.step, density=t.density, u0=t.u0)


#: the value checks of the link keys (for options that give the same values, e.g. ``bipcons
#: run --delay-pmf``): each returns the model or raises a ``PydanticCustomError`` whose context
#: holds ``sub`` (a path below the key) and ``detail``
LINK_VALUES = {"delay": _delay, "loss": _loss, "schedule": _schedule, "quantizer": _quantizer}

_Delay = Annotated[Any, PlainValidator(_delay)]
_Loss = Annotated[Any, PlainValidator(_loss)]
_ScheduleV = Annotated[Any, PlainValidator(_schedule)]
_QuantizerV = Annotated[Any, PlainValidator(_quantizer)]


class LinkT(_Table):
    delay: _Delay = 0
    loss: _Loss = 0.0
    schedule: _ScheduleV = None
    quantizer: _QuantizerV = None


class EventT(_Table):
    t: _NonNegative
    link: str
    weight: float


class CommunicationT(_Table):
    h: _Positive = 1e-3
    scheme: Literal["jacobi", "gauss-seidel"] = "jacobi"
    output_interval: _Positive = 1e-2
    divergence_bound: _Positive = 1e6
    feedthrough: bool = True
    delay: _Delay = 0
    loss: _Loss = 0.0
    schedule: _ScheduleV = None
    quantizer: _QuantizerV = None
    seed: _Count = 0
    links: dict[str, LinkT] = Field(default_factory=dict)
    periods: dict[str, Annotated[int, Field(ge=1)]] = Field(default_factory=dict)
    offsets: dict[str, Annotated[int, Field(ge=0)]] = Field(default_factory=dict)
    events: list[EventT] = Field(default_factory=list)

    @model_validator(mode="after")
    def _offsets_within_periods(self):
        for name, o in self.offsets.items():
            if o and name not in self.periods:
                raise _custom(f".offsets.{name}", f"an offset needs a period: set "
                              f"communication.periods.{name} (an offset is < the period), got {o}")
            if o >= self.periods.get(name, 1):
                raise _custom(f".offsets.{name}", f"must be < the instance's period "
                              f"communication.periods.{name} = {self.periods[name]}, got {o}")
        return self


class FileT(_Table):
    name: str | None = None
    description: str = ""
    unspecified: list[str] = Field(default_factory=list)
    agents: AgentsT
    graph: GraphT
    gains: GainsT
    leader: LeaderT
    faults: list[FaultT] = Field(default_factory=list)
    initial: InitialT
    reference: ReferenceT = Field(default_factory=ReferenceT)
    communication: CommunicationT = Field(default_factory=CommunicationT)


def default(model: type[BaseModel], key: str):
    """The default of a table's key: the one place a scenario default is written (the
    dataclasses of :mod:`bipcons.scenario` take theirs from here)."""
    return model.model_fields[key].default


def scan(data) -> None:
    """Refuse, before any validation, integers beyond 64 bits and nesting deeper than
    :data:`MAX_DEPTH` (iteratively: no recursion on hostile input); raises
    :class:`~bipcons.fieldpath.FieldError`."""
    stack = [(data, "", 0)]
    while stack:
        v, where, depth = stack.pop()
        if isinstance(v, (dict, list)):
            if depth >= MAX_DEPTH:
                raise FieldError(where or None, f"arrays and tables nested more than "
                                 f"{MAX_DEPTH} levels deep")
            items = v.items() if isinstance(v, dict) else enumerate(v)
            for k, x in items:
                sub = (f"{where}[{k}]" if isinstance(k, int) else
                       (f"{where}.{k}" if where else str(k)))
                stack.append((x, sub, depth + 1))
        elif isinstance(v, int) and not isinstance(v, bool) and abs(v) > MAX_INT:
            raise FieldError(where, f"{describe(v)} is out of range (at most 2^63 - 1 in "
                             "magnitude; write a float such as 1e20 for a large number)")
