"""Scenarios: parse -> validate everything -> frozen dataclasses.

A scenario is a TOML file (see ``scenarios/paper.toml``; the schema with every key and default is
in :mod:`bipcons.schema`). :func:`load` returns a :class:`Scenario` or raises
:class:`~bipcons.errors.ScenarioError` whose one-line message names the file, the field path and
what was expected, e.g. ``scenarios/x.toml: faults[2].t0: must be >= 0``. Field paths follow the
TOML structure; array indices are 0-based as in TOML (``initial.x[3]`` is follower 4). Pydantic
checks structure and types (:mod:`bipcons.schema`; all its findings, joined by ``'; '``), then
dimensions and semantics are checked part by part (:mod:`bipcons.validate`), and every problem
found is reported (a part that needs a failed one is skipped). A :class:`Scenario` built in Python
(``Scenario(...)``, ``scenario.replace(...)``) goes through the same checks
(:meth:`Scenario.to_data` then :func:`from_data`), so it cannot hold what a file would be refused
for; so does a :class:`Communication`, through the validator of the ``[communication]`` table.

``gains.Lbar`` / ``P1`` / ``P2`` = ``"design"`` runs the LMIs (:mod:`bipcons.gains`) and stores
their provenance in ``Gains.source``; the assumptions of SPEC section 2 are checked for every
scenario.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import difflib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from . import validate as V
from .dynamics import Params, make_params
from .errors import InputError, ScenarioError
from .fieldpath import FieldError, joined, pydantic_problems
from .gains import design_given, design_settings
from .graph import SignedDigraph
from .linkmodels import DelayPMF, GilbertElliott, Quantizer, Schedule
from .profiles import Profile
from .renames import file_keys, keywords
from .schema import CommunicationT, FileT, GainsT, LinkT, ReferenceT, default, scan
from .signals import Dims
from .tomlfile import parse, read_text_file

__all__ = ["Scenario", "Agents", "Gains", "Leader", "Communication", "Link", "LinkEvent", "Initial",
           "load", "loads", "from_data", "unchecked", "RUN_KEYWORDS"]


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
    observer_sign: str = default(GainsT, "observer_sign")      # "stable" (+) or "paper" (-), SPEC 4
    leader_observer: str = default(GainsT, "leader_observer")  # "central" or "distributed", SPEC 4
    c_max: float | None = default(GainsT, "c_max")   # cap of the adaptive gains (None: the paper's law)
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
    """Effects on one link (all connections from one instance to another).

    The file's ``delay`` is a whole number (``delay``) or a pmf (``delay_pmf``), its ``loss`` a
    probability (``loss``) or a Gilbert-Elliott table (``burst``); the models are those of
    :mod:`bipcons.linkmodels`, applied by the master as ``docs/links.md`` states."""

    delay: int = default(LinkT, "delay")     # whole communication steps (a FIFO per connection)
    loss: float = default(LinkT, "loss")     # Bernoulli probability that a sample is lost
    delay_pmf: DelayPMF | None = None        # a random delay per sample (instead of delay)
    burst: GilbertElliott | None = None      # bursty loss (instead of loss)
    schedule: Schedule | None = None         # delivered at the steps of a period only
    quantizer: Quantizer | None = None       # of the value sent

    @property
    def active(self) -> bool:
        """Whether the link has any effect."""
        return bool(self.delay or self.loss) or any(
            v is not None for v in (self.delay_pmf, self.burst, self.schedule, self.quantizer))

    def to_dict(self) -> dict:
        """The link's table as a file writes it (``delay``/``loss`` a number or a table)."""
        out: dict = {"delay": self.delay if self.delay_pmf is None else self.delay_pmf.to_dict(),
                     "loss": self.loss if self.burst is None else self.burst.to_dict()}
        if self.schedule is not None:
            out["schedule"] = self.schedule.to_dict()
        if self.quantizer is not None:
            out["quantizer"] = self.quantizer.to_dict()
        return out

    def text(self) -> str:
        """One phrase: ``delay 2 steps, loss 0.1`` or the models' own words."""
        parts = [self.delay_pmf.text() if self.delay_pmf is not None else f"delay {self.delay} steps"]
        if self.burst is not None:
            parts.append(self.burst.text())
        elif self.loss:
            parts.append(f"loss {self.loss:g}")
        parts += [m.text() for m in (self.schedule, self.quantizer) if m is not None]
        return ", ".join(parts)

    def rules(self) -> dict:
        """For meta.json: ``delay`` and ``loss`` always numbers (the fixed delay, the i.i.d.
        probability; 0 when a model replaces them), each model under its own key."""
        out: dict = {"delay": self.delay, "loss": self.loss}
        for key, m in (("delay_pmf", self.delay_pmf), ("burst", self.burst),
                       ("schedule", self.schedule), ("quantizer", self.quantizer)):
            if m is not None:
                out[key] = m.to_dict()
        return out

    @classmethod
    def of(cls, t) -> "Link":
        """The Link of a validated table (:class:`~bipcons.schema.LinkT` or the link keys of
        :class:`~bipcons.schema.CommunicationT`)."""
        pmf = t.delay if isinstance(t.delay, DelayPMF) else None
        burst = t.loss if isinstance(t.loss, GilbertElliott) else None
        return cls(delay=0 if pmf else t.delay, loss=0.0 if burst else t.loss, delay_pmf=pmf,
                   burst=burst, schedule=t.schedule, quantizer=t.quantizer)


@dataclass(frozen=True)
class LinkEvent:
    """From the first communication point ``>= t`` the edge ``link`` has weight ``weight``."""

    t: float
    link: str                          # "follower<j>->follower<i>" (a graph edge j -> i)
    weight: float                      # the new a_ij; 0 = the link drops out


@keywords(step="h")
@dataclass(frozen=True, eq=False)
class Communication:
    """Settings of the co-simulation master (SPEC section 8), validated when built.

    ``delay``/``loss`` apply to every *agent link* (follower j -> follower i, leader ->
    follower i); ``links`` overrides them for named links (any ``"SRC->DST"`` pair of
    instances, including the local ``plant<i>->follower<i>`` and ``follower<i>->plant<i>``;
    the names are :func:`bipcons.orchestrator.network.link_names`).
    ``periods`` maps instance names to integer multiples of ``h`` (libcosim's decimation).

    Built in Python (``Communication(h=2e-3)``, :meth:`replace`) it is checked by the
    validator of the scenario file's ``[communication]`` table, so it cannot hold what a file
    would be refused for: :class:`~bipcons.errors.ScenarioError` naming the field
    (``communication.loss: must be < 1, got 1.0``). ``links`` may give ``{"delay": d, "loss":
    p}`` tables and ``events`` ``{"t", "link", "weight"}`` tables: they are stored as
    :class:`Link` and :class:`LinkEvent` (events sorted by time). The names of links,
    instances and edges depend on the scenario: :func:`bipcons.orchestrator.network.checked`
    checks them.
    """

    h: float = default(CommunicationT, "h")                      # communication step [s]
    scheme: str = default(CommunicationT, "scheme")              # "jacobi" or "gauss-seidel"
    output_interval: float = default(CommunicationT, "output_interval")  # requested, [s]
    divergence_bound: float = default(CommunicationT, "divergence_bound")  # |state| beyond: stop
    feedthrough: bool = default(CommunicationT, "feedthrough")   # honour direct feedthrough
    delay: int = default(CommunicationT, "delay")
    loss: float = default(CommunicationT, "loss")
    seed: int = default(CommunicationT, "seed")
    links: dict = field(default_factory=dict)      # name -> Link
    periods: dict = field(default_factory=dict)    # instance name -> integer >= 1
    events: tuple = ()                             # LinkEvent, sorted by t
    delay_pmf: DelayPMF | None = None              # every agent link (the file's delay = {...})
    burst: GilbertElliott | None = None            # every agent link (the file's loss = {...})
    schedule: Schedule | None = None               # every agent link
    quantizer: Quantizer | None = None             # every agent link
    offsets: dict = field(default_factory=dict)    # instance name -> 0 <= offset < its period

    def __post_init__(self):
        if _LOADING.get():      # the loader has validated the table already
            return
        for k, v in _communication_fields(_validated(self._table())).items():
            object.__setattr__(self, k, v)

    def _table(self) -> dict:
        """The settings as the ``[communication]`` table of a file (for the validator)."""
        links = self.links
        if isinstance(links, dict):
            links = {k: v.to_dict() if isinstance(v, Link) else v for k, v in links.items()}
        events: object = self.events
        if isinstance(events, (list, tuple)):
            events = [{"t": e.t, "link": e.link, "weight": e.weight}
                      if isinstance(e, LinkEvent) else e for e in events]
        table = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for key, model in (("delay", table.pop("delay_pmf")), ("loss", table.pop("burst"))):
            if model is not None:
                if table[key]:
                    raise ScenarioError(f"communication.{key}: give a number or a "
                                        f"{'pmf' if key == 'delay' else 'Gilbert-Elliott'} "
                                        f"table, not both (got {table[key]!r} and {model!r})")
                table[key] = model
        for key in ("schedule", "quantizer"):
            if table[key] is None:
                del table[key]
        return _plain(table | {"links": links, "events": events})

    @property
    def step(self) -> float:
        """The communication step under its old name (use :attr:`h`)."""
        warnings.warn("Communication.step is deprecated: use Communication.h", DeprecationWarning,
                      stacklevel=2)
        return self.h

    @keywords(step="h")
    def replace(self, **changes) -> "Communication":
        """A copy with the given settings changed (``None``: unchanged), validated; a name that
        is not a setting is refused (:class:`~bipcons.errors.InputError`, with "did you mean")."""
        _known_settings(changes)
        changes = {k: v for k, v in changes.items() if v is not None}
        # delay (loss) and delay_pmf (burst) are one setting of the file: a new one replaces both
        for key, model in (("delay", "delay_pmf"), ("loss", "burst")):
            if key in changes and model not in changes:
                changes[model] = None
            elif model in changes and key not in changes:
                changes[key] = 0
        return dataclasses.replace(self, **changes)

    def link(self, name: str, *, agent: bool) -> Link:
        """The effects on link ``name`` (``agent``: a link between agents gets the defaults)."""
        if name in self.links:
            return self.links[name]
        return self.agent_link() if agent else Link()

    def agent_link(self) -> Link:
        """The effects every agent link gets unless ``links`` names it."""
        return Link(self.delay, self.loss, self.delay_pmf, self.burst, self.schedule,
                    self.quantizer)

    def to_dict(self) -> dict:
        """Plain values (for meta.json)."""
        return {"h": self.h, "scheme": self.scheme, "feedthrough": self.feedthrough,
                "output_interval": self.output_interval, "divergence_bound": self.divergence_bound,
                **self.agent_link().to_dict(), "seed": self.seed,
                "links": {k: v.to_dict() for k, v in self.links.items()},
                "periods": dict(self.periods), "offsets": dict(self.offsets),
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
    t_end: float = default(ReferenceT, "t_end")
    dt: float = default(ReferenceT, "dt")          # reference RK4 step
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
        return dataclasses.replace(self, **changes)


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


# =========================================================================== Communication
def _communication_fields(com: CommunicationT) -> dict:
    """The :class:`Communication` fields of a validated ``[communication]`` table."""
    return dict(h=com.h, scheme=com.scheme, output_interval=com.output_interval,
                divergence_bound=com.divergence_bound, feedthrough=com.feedthrough,
                seed=com.seed, **vars(Link.of(com)),
                links={k: Link.of(v) for k, v in com.links.items()},
                periods=dict(com.periods), offsets=dict(com.offsets),
                events=tuple(sorted((LinkEvent(e.t, e.link, e.weight) for e in com.events),
                                    key=lambda e: e.t)))


def _validated(table: dict) -> CommunicationT:
    """The one validator of ``[communication]`` (the file schema), for a table built in Python."""
    try:
        return CommunicationT.model_validate(table)
    except ValidationError as e:
        problems = pydantic_problems(e, CommunicationT, prefix=("communication",))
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


# =========================================================================== the loader
def _build(f: FileT, path: str, problems: list) -> Scenario | None:
    """Check dimensions and semantics (:mod:`bipcons.validate`) and build the Scenario.
    Independent parts are checked even when another fails (each problem is appended to
    ``problems``); a part that needs a failed one is skipped. Returns None when anything
    failed."""
    def attempt(fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except FieldError as e:
            problems.append(e)
            return None

    mats = attempt(V.check_agents, f.agents)
    agents = Agents(*mats) if mats is not None else None
    got = attempt(V.check_graph, f.graph)
    graph, d, n_src = got if got is not None else (None, None, None)
    t = f.gains
    if graph is not None:
        attempt(V.check_timing, f.reference, f.communication, graph, t.leader_observer)
    attempt(V.check_unspecified, f.unspecified)
    if agents is not None:
        attempt(V.check_gain_shapes, t, agents.n, agents.p)
    got = attempt(V.check_leader, f.leader, agents.n, agents.m) if agents is not None else None
    leader = Leader(*got) if got is not None else None
    c0 = varrho = faults = initial = None
    if graph is not None:
        c0 = attempt(V.check_c0, t, graph.n_followers, n_src)
        varrho = attempt(V.check_varrho, t, graph)
        if agents is not None:
            faults = attempt(V.check_faults, f.faults, graph.n_followers, agents.q)
    if leader is not None and faults is not None:
        attempt(V.check_profiles_finite, f, leader.phi, faults)
    if c0 is not None:
        attempt(V.check_cap, t, c0)
    if c0 is not None and agents is not None and leader is not None:
        got = attempt(V.check_initial, f.initial, c0, n_src, n=agents.n, m=agents.m,
                      q=agents.q, r=len(leader.phi))
        initial = Initial(**got) if got is not None else None
    if (problems or agents is None or graph is None or leader is None or c0 is None
            or varrho is None or faults is None or initial is None):
        return None
    return _assemble(f, path, agents, graph, d, leader, faults, initial, varrho)


def _assemble(f: FileT, path: str, agents: Agents, graph, d, leader, faults, initial,
              varrho) -> Scenario:
    """The Scenario of checked parts; gains given as ``"design"`` are designed here."""
    t, c0 = f.gains, initial.c
    dset = design_settings(t.design, agents.m, c0)
    mats, source = design_given(t, agents.A, agents.B, agents.C, agents.E, c0, dset)
    source["varrho"] = varrho[1]
    gains = Gains(Lbar=V.frozen(mats["Lbar"]), P1=V.frozen(mats["P1"]), P2=V.frozen(mats["P2"]),
                  iota=t.iota, rho=t.rho, tau1=t.tau1, alpha1=t.alpha1, tau2=t.tau2,
                  varrho=float(varrho[0]), observer_sign=t.observer_sign,
                  leader_observer=t.leader_observer, c_max=t.c_max, source=source, design=dset)
    name = f.name if f.name is not None else Path(path).stem
    return Scenario(name=name, path=path, graph=graph, d=d, agents=agents, gains=gains,
                    leader=leader, faults=faults, initial=initial, t_end=f.reference.t_end,
                    dt=f.reference.dt, communication=Communication(**_communication_fields(
                        f.communication)),
                    unspecified=tuple(f.unspecified), description=f.description)


def loads(text: str, *, path: str = "<string>") -> Scenario:
    """Parse and validate a scenario from TOML text; ``path`` names it in error messages."""
    path = str(path)
    return from_data(parse(text, path, error=ScenarioError), path=path)


def from_data(data: dict, *, path: str = "<data>") -> Scenario:
    """Validate the data of a scenario file (a dict as ``tomllib`` gives it) and build the
    :class:`Scenario`; every problem found is reported, each with its field path."""
    path = str(path)
    try:
        scan(data)
        data = file_keys(data, path)
    except FieldError as e:
        raise ScenarioError(joined(path, [(e.field, e.message)])) from None
    try:
        parsed = FileT.model_validate(data)
    except ValidationError as e:
        messages = pydantic_problems(e, FileT)
        raise ScenarioError(f"{path}: " + "; ".join(messages),
                            problems=[(None, p) for p in messages]) from None
    problems: list[FieldError] = []
    token = _LOADING.set(True)
    try:
        scenario = _build(parsed, path, problems)
    except FieldError as e:
        problems.append(e)
        scenario = None
    finally:
        _LOADING.reset(token)
    if problems:
        pairs = [(e.field, e.message) for e in problems]
        raise ScenarioError(joined(path, pairs), problems=pairs)
    assert scenario is not None   # _build returns None only with a problem recorded
    return scenario


def load(path) -> Scenario:
    """Read (:func:`bipcons.tomlfile.read_text_file`), parse and validate a scenario file;
    errors name ``path`` as given."""
    return loads(read_text_file(path, error=ScenarioError), path=str(path))
