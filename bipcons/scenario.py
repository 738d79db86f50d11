"""Scenario files: parse -> validate everything -> frozen dataclasses.

A scenario is a TOML file (see ``scenarios/paper.toml``). :func:`load` returns a :class:`Scenario`
or raises :class:`~bipcons.errors.ScenarioError` whose one-line message names the file, the field
path and what was expected, e.g. ``scenarios/x.toml: faults[2].t0: must be >= 0``. Field paths
follow the TOML structure; array indices are 0-based as in TOML (``initial.x[3]`` is follower 4).
Pydantic checks structure and types (all its findings, joined by ``'; '``), then dimensions and
semantics are checked part by part, and every problem found is reported (a part that needs a
failed one is skipped). A :class:`Scenario` built in Python (``Scenario(...)``,
``scenario.replace(...)``) goes through the same checks (:meth:`Scenario.to_data` then
:func:`from_data`), so it cannot hold what a file would be refused for.

Schema, as an example file (n states, m inputs, p outputs, q faults, r regressors, N followers;
every number finite). The values shown for optional keys are their defaults, which are written
once, in the dataclasses below (``Communication``, ``Gains``, ``Scenario``, ``Link``), and taken
from there by the file schema; ``[gains.design]`` defaults live in ``_DesignT``::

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
    step = 1e-3                       # > 0, any value: t_end ends with one shorter step if needed
    scheme = "jacobi"                 # or "gauss-seidel"
    feedthrough = true                # false: plain Jacobi/GS (get all outputs after the step)
    output_interval = 0.01            # an integer multiple of reference.dt; the master records
                                      # every round(output_interval / step) steps (and t_end)
    divergence_bound = 1e6            # > 0
    delay = 0                         # whole steps, every agent link (follower->follower, leader->follower)
    loss = 0.0                        # packet-loss probability in [0, 1), every agent link
    seed = 0                          # seed of the loss draws (integer >= 0)
    periods = {plant1 = 2}            # optional: per-instance period, an integer multiple of step
    [communication.links."follower2->follower1"]   # optional, one table per link (overrides)
    delay = 3                         # any link "SRC->DST" between instances, e.g. "follower1->plant1"
    loss = 0.1
    [[communication.events]]          # optional: a neighbour link changes weight at time t
    t = 20.0                          # from the first communication point >= t
    link = "follower2->follower1"     # a graph edge (follower j -> follower i)
    weight = -2.0                     # the new a_ij (0: the link drops out; sign flips allowed)

``gains.Lbar`` / ``P1`` / ``P2`` = ``"design"`` runs the LMIs of :mod:`bipcons.lmi` (imported
only then) and stores their provenance in ``Gains.source``; the assumptions of SPEC section 2 are
checked for every scenario.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import difflib
import json
import math
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainValidator, ValidationError
from pydantic_core import PydanticCustomError

from .checks import spd_problem
from .dynamics import Params, make_params
from .signals import Dims
from .errors import AssumptionError, DesignError, GraphError, InputError, ScenarioError
from .graph import SignedDigraph
from .profiles import Constant, Profile, ProfileSpecError, from_spec
from .timing import MAX_REFERENCE_DT, integer_ratio, too_many_steps

__all__ = ["Scenario", "Agents", "Gains", "Leader", "Communication", "Link", "LinkEvent", "Initial",
           "load", "loads", "from_data", "link_names", "check_names", "unchecked"]


@dataclass(frozen=True, eq=False)
class Agents:
    """Identical follower and leader matrices: ``x' = A x + B u + E f``, ``y = C x``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    E: np.ndarray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @property
    def q(self) -> int:
        return self.E.shape[1]


@dataclass(frozen=True, eq=False)
class Gains:
    """Observer/controller gains and scalars (given in the file, or computed by the LMIs)."""

    Lbar: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    iota: float
    rho: float
    tau1: float
    alpha1: float
    tau2: float
    varrho: float
    observer_sign: str = "stable"          # "stable" (+) or "paper" (-), SPEC section 4
    leader_observer: str = "central"       # "central" or "distributed", SPEC section 4
    c_max: float | None = None             # cap of the adaptive gains c_i (None: the paper's law)
    source: dict = field(default_factory=dict)  # provenance: "given" / design certificates
    design: dict = field(default_factory=dict)  # LMI scalars ([gains.design], defaults resolved)


@dataclass(frozen=True, eq=False)
class Leader:
    """Leader: ``x_0(0)``, and ``u_0 = theta_0^T phi_0(t)`` with ``theta_0`` of shape (r, m)."""

    x0: np.ndarray
    theta0: np.ndarray
    phi: tuple[Profile, ...]

    def phi0(self, t) -> np.ndarray:
        """``phi_0(t)``: shape ``t.shape + (r,)``."""
        from .profiles import evaluate_vector
        return evaluate_vector(self.phi, t)

    def u0(self, t) -> np.ndarray:
        """``u_0(t) = theta_0^T phi_0(t)``: shape ``t.shape + (m,)``."""
        return self.phi0(t) @ self.theta0


@dataclass(frozen=True, eq=False)
class Initial:
    """Initial states; estimates default to zero, ``c`` to ``c_i(0)``."""

    x: np.ndarray       # (N, n)
    xh: np.ndarray      # (N, n)
    zh: np.ndarray      # (N, q)
    xh0: np.ndarray     # (N, n)
    theta_hat: np.ndarray  # (N, r, m)
    c: np.ndarray       # (N,)


@dataclass(frozen=True)
class Link:
    """Effects on one link (all connections from one instance to another)."""

    delay: int = 0                     # whole communication steps (a FIFO per connection)
    loss: float = 0.0                  # Bernoulli probability that a sample is lost


@dataclass(frozen=True)
class LinkEvent:
    """From the first communication point ``>= t`` the edge ``link`` has weight ``weight``."""

    t: float
    link: str                          # "follower<j>->follower<i>" (a graph edge j -> i)
    weight: float                      # the new a_ij; 0 = the link drops out


@dataclass(frozen=True, eq=False)
class Communication:
    """Settings of the co-simulation master (SPEC section 8), validated when built.

    ``delay``/``loss`` apply to every *agent link* (follower j -> follower i, leader ->
    follower i); ``links`` overrides them for named links (any ``"SRC->DST"`` pair of
    instances, including the local ``plant<i>->follower<i>`` and ``follower<i>->plant<i>``).
    ``periods`` maps instance names to integer multiples of ``step`` (libcosim's decimation).

    Built in Python (``Communication(step=2e-3)``, :meth:`replace`) it is checked by the
    validator of the scenario file's ``[communication]`` table, so it cannot hold what a file
    would be refused for: :class:`~bipcons.errors.ScenarioError` naming the field
    (``communication.loss: must be < 1, got 1.0``). ``links`` may give ``{"delay": d, "loss":
    p}`` tables and ``events`` ``{"t", "link", "weight"}`` tables: they are stored as
    :class:`Link` and :class:`LinkEvent` (events sorted by time). The names of links,
    instances and edges depend on the scenario: :func:`check_names` checks them.
    """

    step: float = 1e-3                 # communication step h [s]
    scheme: str = "jacobi"             # "jacobi" or "gauss-seidel"
    output_interval: float = 1e-2      # requested recording interval [s]
    divergence_bound: float = 1e6      # |state| beyond this stops the run
    feedthrough: bool = True           # honour declared direct feedthrough (u on the xh_nb)
    delay: int = 0
    loss: float = 0.0
    seed: int = 0
    links: dict = field(default_factory=dict)      # name -> Link
    periods: dict = field(default_factory=dict)    # instance name -> integer >= 1
    events: tuple = ()                             # LinkEvent, sorted by t

    def __post_init__(self):
        if _LOADING.get():      # the loader has validated the table already
            return
        for k, v in _communication_fields(_validated_table(self._table())).items():
            object.__setattr__(self, k, v)

    def _table(self) -> dict:
        """The settings as the ``[communication]`` table of a file (for the validator)."""
        links = self.links
        if isinstance(links, dict):
            links = {k: {"delay": v.delay, "loss": v.loss} if isinstance(v, Link) else v
                     for k, v in links.items()}
        events = self.events
        if isinstance(events, (list, tuple)):
            events = [{"t": e.t, "link": e.link, "weight": e.weight}
                      if isinstance(e, LinkEvent) else e for e in events]
        return _plain({f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
                      | {"links": links, "events": events})

    def replace(self, **changes) -> "Communication":
        """A copy with the given settings changed (``None``: unchanged), validated; a name that
        is not a setting is refused (:class:`~bipcons.errors.InputError`, with "did you mean")."""
        _known_settings(changes)
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def link(self, name: str, *, agent: bool) -> Link:
        """The effects on link ``name`` (``agent``: a link between agents gets the defaults)."""
        if name in self.links:
            return self.links[name]
        return Link(self.delay, self.loss) if agent else Link()

    def to_dict(self) -> dict:
        """Plain values (for meta.json)."""
        return {"step": self.step, "scheme": self.scheme, "feedthrough": self.feedthrough,
                "output_interval": self.output_interval, "divergence_bound": self.divergence_bound,
                "delay": self.delay, "loss": self.loss, "seed": self.seed,
                "links": {k: {"delay": v.delay, "loss": v.loss} for k, v in self.links.items()},
                "periods": dict(self.periods),
                "events": [{"t": e.t, "link": e.link, "weight": e.weight} for e in self.events]}


@dataclass(frozen=True, eq=False)
class Scenario:
    """A whole, validated scenario. Pickles (for Dask)."""

    name: str
    path: str
    graph: SignedDigraph
    d: np.ndarray                       # (N,) partition gauge, computed (and checked if stated)
    agents: Agents
    gains: Gains
    leader: Leader
    faults: tuple[tuple[Profile, ...], ...]   # faults[i][k]: component k of f_{i+1}
    initial: Initial
    t_end: float = 100.0
    dt: float = 1e-3                    # reference RK4 step
    communication: Communication = field(default_factory=Communication)
    unspecified: tuple[str, ...] = ()   # field paths whose values the paper did not give
    description: str = ""

    def __post_init__(self):
        # Built in Python (not by the loader): validate exactly as a file would be, through the
        # same parse -> check pipeline, so that `paper.replace(gains=...)` cannot hold a value
        # a scenario file would be refused for. The loader builds its own objects unchecked.
        if not _LOADING.get():
            from_data(self.to_data(), path=f"<scenario {self.name!r}>")

    @property
    def n_followers(self) -> int:
        return self.graph.n_followers

    @property
    def dims(self) -> Dims:
        """``Dims(N, n, m, p, q, r)`` (the letters of :mod:`bipcons.signals`)."""
        a = self.agents
        return Dims(N=self.n_followers, n=a.n, m=a.m, p=a.p, q=a.q, r=len(self.leader.phi))

    def to_data(self) -> dict:
        """This scenario as the data of a scenario file (what ``tomllib`` would give)."""
        a, g, ld, ini = self.agents, self.gains, self.leader, self.initial
        gains = {k: getattr(g, k) for k in ("iota", "rho", "tau1", "alpha1", "tau2")}
        gains.update(Lbar=_tolist(g.Lbar), P1=_tolist(g.P1), P2=_tolist(g.P2),
                     c0=_tolist(ini.c), varrho=g.varrho, observer_sign=g.observer_sign,
                     leader_observer=g.leader_observer)
        if g.c_max is not None:
            gains["c_max"] = g.c_max
        if g.design:
            gains["design"] = {k: _tolist(v) for k, v in g.design.items() if v is not None}
        return {
            "name": self.name, "description": self.description,
            "unspecified": list(self.unspecified),
            "agents": {k: _tolist(getattr(a, k)) for k in ("A", "B", "C", "E")},
            "graph": {"adjacency": _tolist(self.graph.adj), "pinning": _tolist(self.graph.g),
                      "partition": [int(v) for v in self.d]},
            "gains": gains,
            "leader": {"x0": _tolist(ld.x0), "phi": [p.to_spec() for p in ld.phi],
                       "theta0": _tolist(ld.theta0)},
            "faults": [{"follower": i + 1, "profiles": [p.to_spec() for p in fi]}
                       for i, fi in enumerate(self.faults)],
            "initial": {k: _tolist(getattr(ini, k)) for k in ("x", "xh", "zh", "xh0",
                                                              "theta_hat")},
            "reference": {"t_end": self.t_end, "dt": self.dt},
            "communication": self.communication.to_dict(),
        }

    def params(self) -> Params:
        """The :class:`~bipcons.dynamics.Params` of this scenario."""
        a, g = self.agents, self.gains
        return make_params(a.A, a.B, a.C, a.E, g.Lbar, g.P1, g.P2, iota=g.iota, varrho=g.varrho,
                           rho=g.rho, tau1=g.tau1, alpha1=g.alpha1, tau2=g.tau2,
                           observer_sign=g.observer_sign, c_max=g.c_max)

    def fault_values(self, t) -> np.ndarray:
        """``f_i(t)`` for every follower: shape ``t.shape + (N, q)``."""
        from .profiles import evaluate_vector
        return np.stack([evaluate_vector(fi, t) for fi in self.faults], axis=-2)

    def replace(self, **changes) -> "Scenario":
        """A copy with top-level fields replaced (e.g. ``t_end``, ``communication``)."""
        import dataclasses
        return dataclasses.replace(self, **changes)


def _default(cls, name: str):
    """The default of a dataclass field: the one place a scenario default is written (the
    file schema takes its defaults from the dataclasses above)."""
    return cls.__dataclass_fields__[name].default


def _tolist(v):
    return np.asarray(v).tolist() if isinstance(v, np.ndarray) else v


# True while the loader builds the dataclasses (it has validated their contents already)
_LOADING: contextvars.ContextVar[bool] = contextvars.ContextVar("bipcons_loading", default=False)


@contextlib.contextmanager
def unchecked():
    """Build :class:`Scenario` objects without validation inside this block: for experiments
    outside what the method covers (e.g. the graph after a scheduled sign flip, which need not
    be structurally balanced). Nothing a file can say is loaded this way."""
    token = _LOADING.set(True)
    try:
        yield
    finally:
        _LOADING.reset(token)


# =========================================================================== loader
# Parse (tomllib) -> structure and types (pydantic, strict, unknown keys rejected) -> dimensions and
# semantics (_build, first problem raised) -> the frozen dataclasses above.



class _FieldError(Exception):
    """A problem at a field path; :func:`loads` prefixes the file and raises ScenarioError."""

    def __init__(self, field: str | None, message: str):
        super().__init__(message)
        self.field = field
        self.message = message


_MAX_FLOAT_INT = int(np.finfo(float).max)   # larger integers have no float (float() overflows)
MAX_INT = 2**63 - 1                          # any integer in a file: |v| <= MAX_INT
MAX_DEPTH = 32                               # arrays and tables nested at most this deep
MAX_BYTES = 10 * 2**20                       # scenario files are at most 10 MiB
MAX_FOLLOWERS = 10_000                       # the graph is held as a dense N x N matrix


def _describe(v) -> str:
    """A value as TOML would spell it, for "got ..." in messages."""
    if isinstance(v, bool):
        return f"boolean {'true' if v else 'false'}"
    if isinstance(v, str):
        return f"string {json.dumps(v if len(v) <= 60 else v[:57] + '...')}"
    if isinstance(v, int) and abs(v) > 10**15:
        return f"an integer of {len(str(abs(v)))} digits"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return f"a {type(v).__name__}"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _custom(sub: str, detail: str) -> PydanticCustomError:
    # "sub" is a path below the field (e.g. "[1][0]"), appended by _pydantic_message
    return PydanticCustomError("bipcons", "{detail}", {"sub": sub, "detail": detail})


def _number(v, sub: str = "") -> float:
    if not _is_number(v):
        raise _custom(sub, f"expected a number, got {_describe(v)}")
    if isinstance(v, int) and abs(v) > _MAX_FLOAT_INT:
        raise _custom(sub, f"expected a finite number, got {_describe(v)}")
    if not math.isfinite(v):
        raise _custom(sub, f"expected a finite number, got {_describe(v)}")
    return float(v)


_NOUN = {1: "an array of numbers", 2: "a matrix (an array of rows)", 3: "an array of matrices"}


def _array(v, depth: int, sub: str = "") -> np.ndarray:
    """A rectangular nested array of finite numbers of exactly ``depth`` levels."""
    if depth == 0:
        return np.asarray(_number(v, sub))
    if not isinstance(v, list):
        raise _custom(sub, f"expected {_NOUN[depth]}, got {_describe(v)}")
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


def _count(k: int, one: str, many: str) -> str:
    return f"{k} {one if k == 1 else many}"


def _nested_vector(v):
    """A TOML array of numbers (pydantic validator; sub-paths such as ``[1]`` in errors)."""
    return _array(v, 1)


def _nested_matrix(v):
    """A TOML array of rows (pydantic validator; sub-paths such as ``[1][0]`` in errors)."""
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
            raise _custom("", f"expected a matrix or {json.dumps(word)}, got {_describe(v)}")
        return v
    return check


def _number_or_word(word: str):
    def check(v):
        if _is_number(v):
            return _number(v)
        if v != word:
            raise _custom("", f"expected a number or {json.dumps(word)}, got {_describe(v)}")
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
_ProfileSpec = Any            # checked by bipcons.profiles.from_spec, which names the sub-path


class _Table(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True)


class _AgentsT(_Table):
    A: _Matrix
    B: _Matrix
    C: _Matrix
    E: _Matrix


class _EdgeT(_Table):
    from_: int = Field(alias="from")
    to: int
    weight: float


class _GraphT(_Table):
    adjacency: _Matrix | None = None
    n_followers: int | None = None
    edges: list[_EdgeT] | None = None
    pinning: _Vector
    partition: list[int] | None = None


class _DesignT(_Table):
    gamma: _Positive = 1.0
    beta: _Positive = 1.0
    alpha: _NonNegative | None = None
    eps: Annotated[float, Field(gt=0, lt=1)] = 1e-3
    c_n: _Positive | None = None
    beta1: _Positive = 1.0
    W1: _NumberOrMatrix = 1.0
    alpha_c: _NonNegative | None = None
    objective: Literal["feasibility", "decay"] = "feasibility"


class _GainsT(_Table):
    iota: _Positive
    Lbar: _MatrixOrDesign
    P1: _MatrixOrDesign
    P2: _MatrixOrDesign
    rho: _Positive
    tau1: _Positive
    alpha1: _NonNegative
    tau2: _NonNegative
    c0: _NumberOrVector
    c_max: _Positive | None = _default(Gains, "c_max")
    varrho: _NumberOrAuto = "auto"
    observer_sign: Literal["stable", "paper"] = _default(Gains, "observer_sign")
    leader_observer: Literal["central", "distributed"] = _default(Gains, "leader_observer")
    design: _DesignT | None = None


class _LeaderT(_Table):
    x0: _Vector
    phi: list[_ProfileSpec]
    theta0: _MatrixOrVector


class _FaultT(_Table):
    follower: int
    profile: _ProfileSpec | None = None
    profiles: list[_ProfileSpec] | None = None


class _InitialT(_Table):
    x: _Matrix
    xh: _Matrix | None = None
    zh: _Matrix | None = None
    xh0: _Matrix | None = None
    theta_hat: Annotated[Any, PlainValidator(_theta_hat)] | None = None


class _ReferenceT(_Table):
    t_end: _Positive = _default(Scenario, "t_end")
    dt: _Positive = _default(Scenario, "dt")


class _LinkT(_Table):
    delay: Annotated[int, Field(ge=0)] = _default(Link, "delay")
    loss: Annotated[float, Field(ge=0, lt=1)] = _default(Link, "loss")


class _EventT(_Table):
    t: _NonNegative
    link: str
    weight: float


class _CommunicationT(_Table):
    step: _Positive = _default(Communication, "step")
    scheme: Literal["jacobi", "gauss-seidel"] = _default(Communication, "scheme")
    output_interval: _Positive = _default(Communication, "output_interval")
    divergence_bound: _Positive = _default(Communication, "divergence_bound")
    feedthrough: bool = _default(Communication, "feedthrough")
    delay: Annotated[int, Field(ge=0)] = _default(Communication, "delay")
    loss: Annotated[float, Field(ge=0, lt=1)] = _default(Communication, "loss")
    seed: Annotated[int, Field(ge=0)] = _default(Communication, "seed")
    links: dict[str, _LinkT] = Field(default_factory=dict)
    periods: dict[str, Annotated[int, Field(ge=1)]] = Field(default_factory=dict)
    events: list[_EventT] = Field(default_factory=list)


class _FileT(_Table):
    name: str | None = None
    description: str = ""
    unspecified: list[str] = Field(default_factory=list)
    agents: _AgentsT
    graph: _GraphT
    gains: _GainsT
    leader: _LeaderT
    faults: list[_FaultT] = Field(default_factory=list)
    initial: _InitialT
    reference: _ReferenceT = Field(default_factory=_ReferenceT)
    communication: _CommunicationT = Field(default_factory=_CommunicationT)


# --------------------------------------------------------------------------- field paths
def _table_of(annotation):
    """The table model inside an annotation (``X``, ``X | None``, ``list[X]``), or None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _table_of(arg)
        if found is not None:
            return found
    return None


def _keys(model) -> list[str]:
    return [f.alias or name for name, f in model.model_fields.items()]


def _field(model, key: str):
    for name, f in model.model_fields.items():
        if (f.alias or name) == key:
            return f
    return None


def _model_at(loc) -> type[BaseModel] | None:
    model = _FileT
    key_next = False          # the part after a dict-valued field is a key: skip it
    for part in loc:
        if isinstance(part, int) or key_next:
            key_next = False
            continue
        f = _field(model, part) if model is not None else None
        model = _table_of(f.annotation) if f is not None else None
        key_next = f is not None and typing.get_origin(f.annotation) is dict
    return model


def _path_text(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _pydantic_message(e: dict) -> str:
    loc, kind, ctx, got = e["loc"], e["type"], e.get("ctx") or {}, e.get("input")
    field = _path_text(loc)
    if kind == "bipcons":
        return f"{field}{ctx['sub']}: {ctx['detail']}"
    if kind == "extra_forbidden":
        allowed = _keys(_model_at(loc[:-1]))
        near = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
        hint = f"; did you mean {near[0]}?" if near else ""
        return f"{field}: unknown key{hint} (allowed: {', '.join(allowed)})"
    if kind == "missing":
        return f"{field}: missing (required)"
    expected = {"float_type": "a number", "int_type": "an integer", "string_type": "a string",
                "list_type": "an array", "model_type": "a table", "dict_type": "a table",
                "bool_type": "true or false"}
    if kind in expected:
        return f"{field}: expected {expected[kind]}, got {_describe(got)}"
    if kind == "finite_number":
        return f"{field}: expected a finite number, got {_describe(got)}"
    if kind == "literal_error":
        f = _field(_model_at(loc[:-1]), loc[-1])
        words = [json.dumps(a) for a in typing.get_args(f.annotation)] if f else [ctx["expected"]]
        return f"{field}: expected {' or '.join(words)}, got {_describe(got)}"
    bounds = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
              "less_than_equal": "<="}
    if kind in bounds:
        bound = next(iter(ctx.values()))
        return f"{field}: must be {bounds[kind]} {bound:g}, got {_describe(got)}"
    return f"{field}: {e['msg']}"


_PATH_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def _check_field_path(text: str) -> str | None:
    """Why ``text`` is not a field path of a scenario (None if it is)."""
    model, parts = _FileT, text.split(".")
    for k, part in enumerate(parts):
        m = _PATH_PART.match(part)
        if not m:
            return f"{json.dumps(part)} is not a key with optional [i] indices"
        if model is None:  # below a matrix or a profile: not checked further
            continue
        f = _field(model, m.group(1))
        if f is None:
            where = f"[{'.'.join(parts[:k])}]" if k else "the top level"
            return f"{where} has no key {m.group(1)}"
        model = _table_of(f.annotation)
    return None


# --------------------------------------------------------------------------- semantic checks
def _shape_error(field: str, got: tuple, expected: tuple, why: str) -> _FieldError:
    exp = "(" + ", ".join(str(e) for e in expected) + ("," if len(expected) == 1 else "") + ")"
    return _FieldError(field, f"expected shape {exp} ({why}), got {tuple(got)}")


def _need_shape(field, arr, expected, why):
    if arr.shape != tuple(expected):
        raise _shape_error(field, arr.shape, expected, why)


def _multiple_of(x: float, h: float) -> bool:
    return (integer_ratio(x, h) or 0) >= 1


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _profile(spec, path: str) -> Profile:
    try:
        return from_spec(spec, path)
    except ProfileSpecError as e:
        raise _FieldError(e.path or path, e.detail) from None


def _check_finite(profile: Profile, path: str, t_end: float) -> None:
    """A profile must stay finite over the horizon (``slope = 1e307`` overflows by t = 20)."""
    t = np.linspace(0.0, t_end, 2001)
    with np.errstate(all="ignore"):
        v = np.asarray(profile(t), dtype=float)
    bad = np.flatnonzero(~np.isfinite(v))
    if len(bad):
        raise _FieldError(path, f"the profile is not finite at t = {t[bad[0]]:g} (value "
                          f"{v[bad[0]]:g}); it must stay finite over [0, reference.t_end = "
                          f"{t_end:g}]")


def _agents(t: _AgentsT) -> Agents:
    A, B, C, E = t.A, t.B, t.C, t.E
    if A.shape[0] != A.shape[1]:
        raise _FieldError("agents.A", f"expected a square (n, n) matrix, got shape {A.shape}")
    n = A.shape[0]
    if B.shape[0] != n:
        raise _shape_error("agents.B", B.shape, (n, "m"), f"n = {n} from agents.A")
    if C.shape[1] != n:
        raise _shape_error("agents.C", C.shape, ("p", n), f"n = {n} from agents.A")
    if E.shape[0] != n:
        raise _shape_error("agents.E", E.shape, (n, "q"), f"n = {n} from agents.A")
    from .lmi import check_assumptions  # lazily: lmi is the heavy module (cvxpy inside)
    try:
        check_assumptions(A, B, C, E)
    except AssumptionError as e:
        raise _FieldError("agents", str(e)) from None
    return Agents(*map(_frozen, (A, B, C, E)))


def _graph(t: _GraphT) -> tuple[SignedDigraph, np.ndarray, str]:
    """The validated graph, its partition ``d`` and the field that gives N."""
    if (t.adjacency is None) == (t.edges is None):
        raise _FieldError("graph", "give either adjacency = [[...]] or edges = [...] with "
                          "n_followers" + (", not both" if t.edges is not None else ""))
    if t.adjacency is not None:
        where = "graph.adjacency"
        if t.n_followers is not None:
            raise _FieldError("graph.n_followers", "only used with graph.edges (the size of "
                              "graph.adjacency gives N)")
        adj = t.adjacency
        if adj.shape[0] != adj.shape[1]:
            raise _FieldError(where, f"expected a square (N, N) matrix, got shape {adj.shape}")
        for i in range(adj.shape[0]):
            if adj[i, i] != 0:
                raise _FieldError(f"{where}[{i}][{i}]", f"must be 0 (no self-loops), got "
                                  f"{adj[i, i]:g}")
        n_src = "graph.adjacency"
    else:
        where = "graph.edges"
        if t.n_followers is None:
            raise _FieldError("graph.n_followers", "missing (required with graph.edges)")
        n = t.n_followers
        if not 1 <= n <= MAX_FOLLOWERS:
            raise _FieldError("graph.n_followers", f"must be in 1..{MAX_FOLLOWERS} (the graph "
                              f"is held as a dense N x N matrix), got {n}")
        adj = np.zeros((n, n))
        for k, e in enumerate(t.edges):
            for key, v in (("from", e.from_), ("to", e.to)):
                if not 1 <= v <= n:
                    raise _FieldError(f"{where}[{k}].{key}", f"expected a follower in 1..{n}, "
                                      f"got {v}")
            if e.from_ == e.to:
                raise _FieldError(f"{where}[{k}]", f"self-loop {e.to} -> {e.to} (not allowed)")
            if adj[e.to - 1, e.from_ - 1] != 0:
                raise _FieldError(f"{where}[{k}]", f"edge {e.from_} -> {e.to} is given twice")
            if e.weight == 0:
                raise _FieldError(f"{where}[{k}].weight",
                                  "must be non-zero (omit the edge instead)")
            adj[e.to - 1, e.from_ - 1] = e.weight
        n_src = "graph.n_followers"
    n = adj.shape[0]
    g = t.pinning
    if g.shape != (n,):
        raise _FieldError("graph.pinning", f"expected N = {n} entries (one per follower, N from "
                          f"{n_src}), got {g.shape[0]}")
    for i, gi in enumerate(g):
        if gi < 0:
            raise _FieldError(f"graph.pinning[{i}]", f"must be >= 0, got {gi:g}")
    stated = None
    if t.partition is not None:
        stated = np.asarray(t.partition, dtype=int)
        if stated.shape != (n,):
            raise _FieldError("graph.partition", f"expected N = {n} entries of +1 or -1, got "
                              f"{stated.shape[0]}")
        for i, di in enumerate(t.partition):
            if di not in (1, -1):
                raise _FieldError(f"graph.partition[{i}]", f"expected +1 or -1, got {di}")
    graph = SignedDigraph(adj, g)
    try:
        graph.partition()
    except GraphError as e:
        raise _FieldError(where, str(e)) from None
    try:
        d = graph.validate(stated)
    except GraphError as e:
        raise _FieldError(where if graph.unreachable() else "graph.partition", str(e)) from None
    d = np.array(d, dtype=int)
    d.setflags(write=False)
    return graph, d, n_src


def _spd(field: str, P: np.ndarray, n: int, why: str | None = None):
    """``P`` must be a symmetric positive-definite (n, n) matrix (``why``: where n comes from)."""
    _need_shape(field, P, (n, n), why or f"n = {n} from agents.A")
    problem = spd_problem(P)  # the reason text of bipcons.checks, after the field path
    if problem:
        raise _FieldError(field, problem)


def _c0(t: _GainsT, n_followers: int, n_src: str) -> np.ndarray:
    c0 = t.c0
    if isinstance(c0, np.ndarray):
        if c0.shape != (n_followers,):
            raise _FieldError("gains.c0", f"expected one number or N = {n_followers} entries (N "
                              f"from {n_src}), got {c0.shape[0]}")
        for i, ci in enumerate(c0):
            if ci <= 0:
                raise _FieldError(f"gains.c0[{i}]", f"must be > 0, got {ci:g}")
        return _frozen(c0)
    if c0 <= 0:
        raise _FieldError("gains.c0", f"must be > 0, got {c0:g}")
    return _frozen(np.full(n_followers, c0))


def _leader(t: _LeaderT, agents: Agents) -> Leader:
    n, m = agents.n, agents.m
    _need_shape("leader.x0", t.x0, (n,), f"n = {n} from agents.A")
    if not t.phi:
        raise _FieldError("leader.phi", "expected at least one profile (the regressor phi_0)")
    phi = tuple(_profile(s, f"leader.phi[{k}]") for k, s in enumerate(t.phi))
    r = len(phi)
    theta0 = t.theta0
    if theta0.ndim == 1:
        if m != 1:
            raise _FieldError("leader.theta0", f"a flat array needs m = 1, but agents.B has "
                              f"m = {m} columns: give an (r, m) = ({r}, {m}) matrix")
        theta0 = theta0[:, None]
    _need_shape("leader.theta0", theta0, (r, m),
                f"r = {r} from leader.phi, m = {m} from agents.B")
    return Leader(x0=_frozen(t.x0), theta0=_frozen(theta0), phi=phi)


def _faults(faults: list[_FaultT], n_followers: int, q: int):
    out: list = [None] * n_followers
    seen: dict[int, int] = {}
    for k, t in enumerate(faults):
        where = f"faults[{k}]"
        if not 1 <= t.follower <= n_followers:
            raise _FieldError(f"{where}.follower", f"expected a follower in 1..{n_followers}, "
                              f"got {t.follower}")
        if t.follower in seen:
            raise _FieldError(f"{where}.follower", f"follower {t.follower} already has a fault "
                              f"(faults[{seen[t.follower]}])")
        seen[t.follower] = k
        if (t.profile is None) == (t.profiles is None):
            raise _FieldError(where, "give either profile = {...} (q = 1) or profiles = [...] "
                              f"(q profiles){', not both' if t.profile is not None else ''}")
        if t.profile is not None:
            if q != 1:
                raise _FieldError(f"{where}.profile", f"one profile needs q = 1, but agents.E has "
                                  f"q = {q} columns: give profiles = [...] with {q} entries")
            prof = (_profile(t.profile, f"{where}.profile"),)
        else:
            if len(t.profiles) != q:
                raise _FieldError(f"{where}.profiles", f"expected q = {q} profiles (the columns of "
                                  f"agents.E), got {len(t.profiles)}")
            prof = tuple(_profile(s, f"{where}.profiles[{j}]") for j, s in enumerate(t.profiles))
        out[t.follower - 1] = prof
    zero = tuple(Constant(0.0) for _ in range(q))
    return tuple(zero if f is None else f for f in out)


def _cap(t: _GainsT, c0: np.ndarray) -> None:
    """``gains.c_max`` keeps what the proof of Theorem 2 uses from ``c``: ``c_i(t) >= c_n``, with
    ``c_i`` non-decreasing from ``c_i(0) >= c_n`` (SPEC 5). A cap below some ``c_i(0)`` would lower
    that gain, one below ``c_n`` would break ``c_i >= c_n``: both are refused."""
    if t.c_max is None:
        return
    i = int(np.argmax(c0))
    if t.c_max < c0[i]:
        raise _FieldError("gains.c_max", f"{t.c_max:g} is below c_{i + 1}(0) = {c0[i]:g} (gains.c0): "
                          "the cap must keep every c_i at or above its start value (SPEC 5: c_i(t) "
                          ">= c_i(0) >= c_n)")
    c_n = t.design.c_n if t.design is not None and t.design.c_n is not None else None
    if c_n is not None and t.c_max < c_n:
        raise _FieldError("gains.c_max", f"{t.c_max:g} is below gains.design.c_n = {c_n:g}: the "
                          "proof of Theorem 2 needs c_i(t) >= c_n (SPEC 5)")


def _initial(t: _InitialT, c0: np.ndarray, n_src: str, agents: Agents, r: int) -> Initial:
    N, n, m, q = c0.shape[0], agents.n, agents.m, agents.q
    why = f"N = {N} from {n_src}, n = {n} from agents.A"
    _need_shape("initial.x", t.x, (N, n), why)
    arrays = {"x": t.x}
    for name, shape, w in (("xh", (N, n), why),
                           ("zh", (N, q), f"N = {N} from {n_src}, q = {q} from agents.E"),
                           ("xh0", (N, n), why)):
        v = getattr(t, name)
        if v is None:
            v = np.zeros(shape)
        _need_shape(f"initial.{name}", v, shape, w)
        arrays[name] = v
    th = np.zeros((N, r, m)) if t.theta_hat is None else t.theta_hat
    if th.ndim == 2 and m == 1:
        th = th[:, :, None]
    _need_shape("initial.theta_hat", th, (N, r, m), f"N = {N} from {n_src}, r = {r} from leader.phi, "
                f"m = {m} from agents.B")
    return Initial(**{k: _frozen(v) for k, v in arrays.items()}, theta_hat=_frozen(th), c=c0)


def link_names(graph, leader_observer: str = "central") -> dict[str, bool]:
    """Every link of the co-simulation: ``{"SRC->DST": is an agent link}`` (SPEC section 8)."""
    out = {}
    for i in range(graph.n_followers):
        fo = f"follower{i + 1}"
        if leader_observer == "central" or graph.g[i] > 0:
            out[f"leader->{fo}"] = True
        for j in graph.in_neighbours(i):
            out[f"follower{int(j) + 1}->{fo}"] = True
        out[f"plant{i + 1}->{fo}"] = False
        out[f"{fo}->plant{i + 1}"] = False
    return out


def _timing(ref: _ReferenceT, com: _CommunicationT, graph, leader_observer: str) -> Communication:
    """Timing and link settings. The communication step need not divide anything (the master
    ends with one shorter step and rounds the recording interval to a multiple of it)."""
    for name, h in (("reference.dt", ref.dt), ("communication.step", com.step)):
        why = too_many_steps(ref.t_end, h, what="reference.t_end", step=name)
        if why:
            raise _FieldError(None, why)
    if ref.dt > MAX_REFERENCE_DT:
        raise _FieldError(None, f"reference.dt = {ref.dt:g} is too large: fixed-step RK4 needs "
                          "dt <= 2e-3 (the consensus loop is about 475 rad/s)")
    if not _multiple_of(ref.t_end, ref.dt):
        raise _FieldError("reference.t_end", f"{ref.t_end:.12g} is not an integer multiple "
                          f"of reference.dt = {ref.dt:.12g} (ratio {ref.t_end / ref.dt:.12g})")
    if not _multiple_of(com.output_interval, ref.dt):
        raise _FieldError("communication.output_interval", f"{com.output_interval:.12g} is "
                          f"not an integer multiple of reference.dt = {ref.dt:.12g} (ratio "
                          f"{com.output_interval / ref.dt:.12g})")
    if not _multiple_of(ref.t_end, com.output_interval):
        raise _FieldError("communication.output_interval", f"{com.output_interval:.12g} does not "
                          f"divide reference.t_end = {ref.t_end:.12g} (ratio "
                          f"{ref.t_end / com.output_interval:.12g})")
    _names(com, graph, leader_observer, t_end=ref.t_end)
    return Communication(**_communication_fields(com))


def _names(com, graph, leader_observer: str, *, t_end: float | None = None) -> None:
    """The link, instance and edge names of ``com`` (the table or a Communication) exist in the
    scenario; events no later than ``t_end`` (the reference horizon) when given."""
    names = link_names(graph, leader_observer)

    def known(what: str, name: str, choices, kind="link") -> None:
        if name not in choices:
            close = difflib.get_close_matches(name, list(choices), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise _FieldError(what, f"no {kind} {name!r} in this scenario{hint}; {kind}s are "
                              "'SRC->DST' between instances, e.g. 'follower2->follower1'")
    for name in com.links:
        known(f"communication.links.{name}", name, names)
    instances = ["leader"] + [f"{k}{i + 1}" for i in range(graph.n_followers)
                              for k in ("plant", "follower")]
    for name in com.periods:
        if name not in instances:
            raise _FieldError(f"communication.periods.{name}", "not an instance; expected one "
                              f"of {', '.join(instances)}")
    edges = {k for k in names if k.startswith("follower") and "->follower" in k}
    for k, e in enumerate(com.events):
        if e.link not in edges:
            known(f"communication.events[{k}].link", e.link, edges, "graph edge")
        if t_end is not None and e.t > t_end:
            raise _FieldError(f"communication.events[{k}].t", f"{e.t:g} is after reference.t_end "
                              f"= {t_end:g}")


def check_names(communication: Communication, scenario) -> Communication:
    """``communication`` for ``scenario``: its link, instance and edge names checked as the
    file loader checks them (:class:`~bipcons.errors.ScenarioError` naming the field);
    returns it."""
    try:
        _names(communication, scenario.graph, scenario.gains.leader_observer)
    except _FieldError as e:
        raise ScenarioError(f"{e.field}: {e.message}", problems=[(e.field, e.message)]) from None
    return communication


def _communication_fields(com: "_CommunicationT") -> dict:
    """The :class:`Communication` fields of a validated ``[communication]`` table."""
    return dict(step=com.step, scheme=com.scheme, output_interval=com.output_interval,
                divergence_bound=com.divergence_bound, feedthrough=com.feedthrough,
                delay=com.delay, loss=com.loss, seed=com.seed,
                links={k: Link(v.delay, v.loss) for k, v in com.links.items()},
                periods=dict(com.periods),
                events=tuple(sorted((LinkEvent(e.t, e.link, e.weight) for e in com.events),
                                    key=lambda e: e.t)))


def _validated_table(table: dict) -> "_CommunicationT":
    """The one validator of ``[communication]`` (the file schema), for a table built in Python."""
    try:
        return _CommunicationT.model_validate(table)
    except ValidationError as e:
        problems = [_pydantic_message(dict(x, loc=("communication", *x["loc"])))
                    for x in e.errors()]
        raise ScenarioError("; ".join(problems), problems=[(None, p) for p in problems]) from None


def _plain(v):
    """Numpy scalars as Python numbers (the validator is strict about types)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v.item() if isinstance(v, np.generic) else v


RUN_KEYWORDS = ("t_end", "progress", "order", "fmu_dir")   # what a co-simulation takes besides


def _known_settings(changes: dict) -> None:
    """Refuse a keyword that is not a :class:`Communication` setting, naming the closest (a
    co-simulation's own keywords included: ``t_ned`` is most likely ``t_end``)."""
    settings = [f.name for f in dataclasses.fields(Communication)]
    for k in changes:
        if k not in settings:
            near = difflib.get_close_matches(k, settings + list(RUN_KEYWORDS), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise InputError(f"unknown communication setting {k!r}{hint}; the settings are "
                             f"{', '.join(settings)}", argument=k)


def _design_settings(t: _GainsT, agents: Agents, c0: np.ndarray) -> dict:
    """The scalars of the LMI design (``[gains.design]`` with its defaults resolved)."""
    s = t.design or _DesignT()
    c_n = float(c0.min()) if s.c_n is None else s.c_n
    m = agents.m
    W1 = s.W1 * np.eye(m) if not isinstance(s.W1, np.ndarray) else s.W1
    _spd("gains.design.W1", W1, m, f"m = {m} from agents.B")
    return {"gamma": s.gamma, "beta": s.beta, "alpha": s.alpha, "eps": s.eps, "c_n": c_n,
            "beta1": s.beta1, "W1": _frozen(np.asarray(W1, dtype=float)), "alpha_c": s.alpha_c,
            "objective": s.objective}


def _design(t: _GainsT, agents: Agents, c0: np.ndarray, s: dict):
    """Run the LMIs for the gains given as "design"; returns ({"Lbar", "P1", "P2"}, source)."""
    want = {k: isinstance(getattr(t, k), str) for k in ("Lbar", "P1", "P2")}
    out = {k: getattr(t, k) for k in want}
    source: dict = {k: "given" for k in want}
    if not any(want.values()):
        return out, source
    from . import lmi  # cvxpy: only when a gain is designed
    if want["Lbar"]:
        try:
            with np.errstate(all="ignore"):   # extreme scalars: the certificate check decides
                res = lmi.design_observer(agents.A, agents.C, agents.E, t.iota,
                                             gamma=s["gamma"], beta=s["beta"], alpha=s["alpha"],
                                             eps=s["eps"])
        except (DesignError, ValueError, ArithmeticError) as e:  # Infeasible-, AssumptionError
            raise _FieldError("gains.Lbar", str(e)) from None
        out["Lbar"], source["Lbar"] = res.Lbar, res.to_dict()
    if want["P1"] or want["P2"]:
        where = "gains.P1" if want["P1"] else "gains.P2"
        if c0.min() < s["c_n"]:
            i = int(np.argmin(c0))
            raise _FieldError("gains.c0", f"c_{i + 1}(0) = {c0[i]:g} is below gains.design.c_n = "
                              f"{s['c_n']:g} (SPEC 5 needs c_i(0) >= c_n)")
        try:
            with np.errstate(all="ignore"):
                res = lmi.design_controller(agents.A, agents.B, c_n=s["c_n"],
                                               beta1=s["beta1"], W1=s["W1"], rho=t.rho,
                                               alpha=s["alpha_c"], eps=s["eps"],
                                               objective=s["objective"])
        except (DesignError, ValueError, ArithmeticError) as e:
            raise _FieldError(where, str(e)) from None
        for k in ("P1", "P2"):
            if want[k]:
                out[k], source[k] = getattr(res, k), res.to_dict()
    return out, source


def _build(f: _FileT, path: str, problems: list) -> Scenario | None:
    """Check dimensions and semantics and build the Scenario. Independent parts are checked
    even when another fails (each problem is appended to ``problems``); a part that needs a
    failed one is skipped. Returns None when anything failed."""
    def attempt(fn, *args):
        try:
            return fn(*args)
        except _FieldError as e:
            problems.append(e)
            return None

    agents = attempt(_agents, f.agents)
    got = attempt(_graph, f.graph)
    graph, d, n_src = got if got is not None else (None, None, None)
    communication = (attempt(_timing, f.reference, f.communication, graph,
                             f.gains.leader_observer) if graph is not None else None)
    attempt(_unspecified, f.unspecified)
    t = f.gains
    if agents is not None:
        attempt(_gain_shapes, t, agents)
    leader = attempt(_leader, f.leader, agents) if agents is not None else None
    c0 = varrho = faults = initial = None
    if graph is not None:
        c0 = attempt(_c0, t, graph.n_followers, n_src)
        varrho = attempt(_varrho, t, graph)
        if agents is not None:
            faults = attempt(_faults, f.faults, graph.n_followers, agents.q)
    if leader is not None and faults is not None:
        attempt(_profiles_finite, f, leader, faults)
    if c0 is not None:
        attempt(_cap, t, c0)
    if c0 is not None and agents is not None and leader is not None:
        initial = attempt(_initial, f.initial, c0, n_src, agents, len(leader.phi))
    if problems or any(v is None for v in (agents, graph, communication, leader, c0, varrho,
                                           faults, initial)):
        return None
    dset = _design_settings(t, agents, c0)
    mats, source = _design(t, agents, c0, dset)
    source["varrho"] = varrho[1]
    gains = Gains(Lbar=_frozen(mats["Lbar"]), P1=_frozen(mats["P1"]), P2=_frozen(mats["P2"]),
                  iota=t.iota, rho=t.rho, tau1=t.tau1, alpha1=t.alpha1, tau2=t.tau2,
                  varrho=float(varrho[0]), observer_sign=t.observer_sign,
                  leader_observer=t.leader_observer, c_max=t.c_max, source=source, design=dset)
    name = f.name if f.name is not None else Path(path).stem
    return Scenario(name=name, path=path, graph=graph, d=d, agents=agents, gains=gains,
                    leader=leader, faults=faults, initial=initial, t_end=f.reference.t_end,
                    dt=f.reference.dt, communication=communication,
                    unspecified=tuple(f.unspecified), description=f.description)


def _gain_shapes(t: _GainsT, agents: Agents) -> None:
    n, p = agents.n, agents.p
    if isinstance(t.Lbar, np.ndarray):
        _need_shape("gains.Lbar", t.Lbar, (n, p), f"n = {n} from agents.A, p = {p} from agents.C")
    for k in ("P1", "P2"):
        if isinstance(getattr(t, k), np.ndarray):
            _spd(f"gains.{k}", getattr(t, k), n)


def _varrho(t: _GainsT, graph: SignedDigraph) -> tuple[float, str]:
    if t.varrho == "auto":
        try:
            with np.errstate(all="ignore"):
                return graph.varrho(), "auto: 1 / min Re lambda(L_G)"
        except GraphError as e:
            raise _FieldError("gains.varrho", f'"auto" needs min Re lambda(L_G) > 0, but {e}'
                              ) from None
    if t.varrho <= 0:
        raise _FieldError("gains.varrho", f"must be > 0, got {t.varrho:g}")
    return t.varrho, "given"


def _profiles_finite(f: _FileT, leader: Leader, faults) -> None:
    """Every profile stays finite over [0, t_end] (a huge amplitude or rate overflows)."""
    T = f.reference.t_end
    for k, prof in enumerate(leader.phi):
        _check_finite(prof, f"leader.phi[{k}]", T)
    for k, ft in enumerate(f.faults):
        for j, prof in enumerate(faults[ft.follower - 1]):
            _check_finite(prof, f"faults[{k}].profile" if ft.profile is not None
                          else f"faults[{k}].profiles[{j}]", T)


def _unspecified(texts: list[str]) -> None:
    for k, text in enumerate(texts):
        why = _check_field_path(text)
        if why:
            raise _FieldError(f"unspecified[{k}]", f"{json.dumps(text)} is not a field path of "
                              f"a scenario ({why})")


def _scan(data) -> None:
    """Refuse, before any validation, integers beyond 64 bits and nesting deeper than
    :data:`MAX_DEPTH` (iteratively: no recursion on hostile input)."""
    stack = [(data, "", 0)]
    while stack:
        v, where, depth = stack.pop()
        if isinstance(v, (dict, list)):
            if depth >= MAX_DEPTH:
                raise _FieldError(where or None, f"arrays and tables nested more than "
                                  f"{MAX_DEPTH} levels deep")
            items = v.items() if isinstance(v, dict) else enumerate(v)
            for k, x in items:
                sub = (f"{where}[{k}]" if isinstance(k, int) else
                       (f"{where}.{k}" if where else str(k)))
                stack.append((x, sub, depth + 1))
        elif isinstance(v, int) and not isinstance(v, bool) and abs(v) > MAX_INT:
            raise _FieldError(where, f"{_describe(v)} is out of range (at most 2^63 - 1 in "
                              "magnitude; write a float such as 1e20 for a large number)")


# --------------------------------------------------------------------------- entry points
_TOML_AT = re.compile(r"^(.*?)\s*\(at line (\d+), column (\d+)\)$")


def loads(text: str, *, path: str = "<string>") -> Scenario:
    """Parse and validate a scenario from TOML text; ``path`` names it in error messages."""
    path = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = _TOML_AT.match(str(e))
        where = f"line {m.group(2)}, column {m.group(3)}: " if m else ""
        raise ScenarioError(f"{path}: {where}invalid TOML: {m.group(1) if m else e}") from None
    except RecursionError:
        raise ScenarioError(f"{path}: invalid TOML: arrays or tables nested too deeply to "
                            f"parse (at most {MAX_DEPTH} levels are allowed)") from None
    return from_data(data, path=path)


def from_data(data: dict, *, path: str = "<data>") -> Scenario:
    """Validate the data of a scenario file (a dict as ``tomllib`` gives it) and build the
    :class:`Scenario`; every problem found is reported, each with its field path."""
    path = str(path)
    try:
        _scan(data)
    except _FieldError as e:
        raise ScenarioError(f"{path}: {e.field + ': ' if e.field else ''}{e.message}") from None
    try:
        parsed = _FileT.model_validate(data)
    except ValidationError as e:
        problems = [_pydantic_message(x) for x in e.errors()]
        raise ScenarioError(f"{path}: " + "; ".join(problems),
                            problems=[(None, p) for p in problems]) from None
    problems: list[_FieldError] = []
    token = _LOADING.set(True)
    try:
        scenario = _build(parsed, path, problems)
    except _FieldError as e:
        problems.append(e)
        scenario = None
    finally:
        _LOADING.reset(token)
    if problems:
        raise ScenarioError(f"{path}: " + "; ".join(
            (f"{e.field}: " if e.field else "") + e.message for e in problems),
            problems=[(e.field, e.message) for e in problems])
    return scenario


def _kind(mode: int) -> str:
    import stat
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def read_text_file(path, *, what: str = "scenario file", error=ScenarioError) -> str:
    """The UTF-8 text of a user's input file; problems raise ``error`` naming ``path``.

    Only a regular file of at most :data:`MAX_BYTES` is read (a FIFO or a device is refused
    before it is opened for reading, so neither blocks nor streams forever). ``what`` names
    the kind of file in messages (``"scenario file"``, ``"sweep file"``)."""
    import os
    import stat
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: is {_kind(st.st_mode)}, not a {what}")
        if st.st_size > MAX_BYTES:
            raise error(f"{path}: is {st.st_size / 2**20:.1f} MiB; a {what} may "
                        f"be at most {MAX_BYTES // 2**20} MiB")
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fd).st_mode):   # replaced since the stat
                raise error(f"{path}: is {_kind(os.fstat(fd).st_mode)}, not a {what}")
            raw = fh.read(MAX_BYTES + 1)
        if len(raw) > MAX_BYTES:
            raise error(f"{path}: is larger than {MAX_BYTES // 2**20} MiB, the limit for "
                        f"a {what}")
    except OSError as e:
        raise error(f"{path}: cannot read the file: {e.strerror}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def load(path) -> Scenario:
    """Read (:func:`read_text_file`), parse and validate a scenario file; errors name ``path``
    as given."""
    return loads(read_text_file(path), path=str(path))
