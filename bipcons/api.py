"""The front door: the few calls a user needs, re-exported by ``bipcons``.

    import bipcons
    paper = bipcons.load("scenarios/paper.toml")       # validated Scenario
    gains = bipcons.design(paper)                      # Theorems 1 and 2 (LMIs, CLARABEL)
    ref = bipcons.simulate(paper, t_end=20)            # the monolithic reference (RK4)
    co = bipcons.cosimulate(paper, t_end=20, h=1e-3)   # FMUs stepped by the fmpy master
    co.to_pandas(); co.metrics(); co.plot("states"); co.write("results/x")

Both engines take the same keywords (``t_end``, ``output_interval``, ``progress``; the step is
``dt`` for the reference, ``h`` for the co-simulation; ``cosimulate`` also a
:class:`~bipcons.scenario.Communication` or any of its settings by name) and return a
:class:`~bipcons.results.SimResult`; a run that stops part-way raises a
:class:`~bipcons.errors.SimulationError` whose ``result`` holds the samples up to there. They
return data only: files are written by ``result.write(dir)``, and ``progress`` is a callback
``progress(steps_done, steps_total)`` (the CLI draws a bar with it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from .errors import DesignError
from .renames import keywords
from .results import SimResult
from .scenario import Communication, Scenario

if TYPE_CHECKING:
    from .certificate import CapDesign
    from .lmi import ControllerDesign, ObserverDesign
    from .lmi.step_observer import StepObserverDesign

__all__ = ["design", "design_cap", "simulate", "cosimulate", "Design"]

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Design:
    """Theorem 1 (``observer``: ``Lbar`` with its certificate) and Theorem 2 (``controller``:
    ``P1``, ``P2`` with theirs) for a scenario's matrices and ``[gains.design]`` scalars; with a
    step ``h`` also the cap of the adaptive gains certified for the sampled loop (``cap``),
    the observer gain chosen for the step (``step_observer``; None with ``observer="scenario"``)
    and ``scenario``: the scenario with ``communication.h = h``, that ``gains.Lbar`` and
    that ``gains.c_max``."""

    observer: ObserverDesign
    controller: ControllerDesign
    cap: CapDesign | None = None
    scenario: Scenario | None = None
    step_observer: StepObserverDesign | None = None   # the Lbar chosen for the step (if any)

    def to_dict(self) -> dict:
        d = {"observer": self.observer.to_dict(), "controller": self.controller.to_dict()}
        if self.cap is not None:
            d["cap"] = self.cap.to_dict()
        if self.step_observer is not None:
            d["step_observer"] = self.step_observer.to_dict()
        return d

    def apply(self, scenario: Scenario) -> Scenario:
        """``scenario`` with the designed ``Lbar``, ``P1``, ``P2`` (validated)."""
        import dataclasses
        g = dataclasses.replace(scenario.gains, Lbar=self.observer.Lbar, P1=self.controller.P1,
                                P2=self.controller.P2)
        return scenario.replace(gains=g)

    def write(self, path) -> Path:
        """Write :attr:`scenario` (a design for a step) as a complete scenario file, by the rule
        of :class:`bipcons.outdir.OutputFile`: an existing file must be one ``design`` wrote
        (:func:`written_by_design`), never the source scenario, never through a symbolic
        link; replaced atomically."""
        from .outdir import OutputFile
        with OutputFile(path, check=written_by_design, option="",
                        protect=[self.scenario.path] if self.scenario and self.scenario.path else []) as f:
            return f.write(self.text())

    def text(self) -> str:
        """:attr:`scenario` (a design for a step) as the text of a complete scenario file."""
        if self.scenario is None or self.cap is None:
            raise DesignError("this design has no scenario to write: design(scenario, h=...) makes one")
        from .certificate import multiplier_words
        from .tomlfile import dumps
        c = self.cap
        ct = self.cap.certificate
        assert ct is not None
        s = self.scenario
        header = (f"Scenario {s.name!r} written by bipcons design from {s.path or 'a scenario'}:\n"
                  f"the step h = {c.h:g} s ({s.communication.scheme}, feedthrough "
                  f"{'honoured' if s.communication.feedthrough else 'not honoured'}) and the cap "
                  f"gains.c_max = {s.gains.c_max!r} of the adaptive gains, designed for it:\n"
                  f"c_i in [c_i(0), c_max] is certified for the sampled loop ("
                  + ("the small-gain certificate, " + multiplier_words(ct)
                     if ct.settings.get("method") == "small-gain" else
                     f"a common quadratic Lyapunov function of the {ct.n_vertices} vertex step maps")
                  + f"; every mode decays "
                  f"at >= {c.sigma:.4g} /s, alternating modes at >= {c.sigma_alt:.4g} /s);\n"
                  f"the uniform critical gain is c*(h) = {c.c_star:.6g}. See docs/stability.md.\n"
                  + (f"gains.Lbar is the observer gain chosen for the step (predicted fault MAE "
                     f"{self.step_observer.ratio:.3g} x that of the source's Lbar at worst).\n"
                     if self.step_observer is not None and self.step_observer.changed else "")
                  + "Everything else is the source scenario's (matrices written out).")
        return dumps(s.to_data(), header=header)


DESIGN_HEADER = b"# Scenario "
DESIGN_MARK = b" written by bipcons design from "


def written_by_design(path) -> str:
    """``''`` if ``path`` is a scenario file :meth:`Design.write` wrote (its header), else why
    not (for :class:`bipcons.outdir.OutputFile`)."""
    from .errors import OutputError
    from .tomlfile import read_bytes_file
    try:
        head = read_bytes_file(path, what="scenario file", error=OutputError, limit=10 << 20)[:4096]
    except OutputError as e:
        return str(e).removeprefix(f"{path}: ")
    first = head.split(b"\n", 1)[0]
    return "" if first.startswith(DESIGN_HEADER) and DESIGN_MARK in first else \
        "its first line is not the header bipcons design writes"


@keywords(step="h")
def design(scenario: Scenario, *, h: float | None = None, scheme: str | None = None,
           feedthrough: bool | None = None, objective: str | None = None,
           sigma: float | None = None, sigma_alt: float | None = None,
           observer: str = "step") -> Design:
    """Solve the LMIs of SPEC section 6 for ``scenario`` (cvxpy + CLARABEL, re-checked in numpy).

    Theorem 2's ``objective``: ``"decay"`` takes, per inequality, the largest decay rate alpha
    for which it holds; ``"feasibility"`` the plain problem at ``[gains.design]``'s ``alpha_c``.
    Default: ``"decay"``, unless the scenario fixes ``alpha_c``. With ``h`` (the
    communication step [s]), also the largest cap ``c_max`` of the adaptive gains certified for
    the sampled loop at h (master ``scheme``/``feedthrough``, default the scenario's; decay
    rates ``sigma``, ``sigma_alt`` [1/s], see :func:`bipcons.certificate.design_cap`) and the
    scenario that runs with them. ``observer = "step"`` (default) first chooses the observer
    gain ``Lbar`` for the step (:func:`bipcons.lmi.step_observer.design_step_observer`: the
    smallest predicted fault MAE with the step map at ``c_i(0)`` inside the cap's region) and
    certifies the cap for that gain; ``"scenario"`` keeps the scenario's ``Lbar``.

    Raises :class:`~bipcons.errors.InfeasibleError` naming the inequality and the scalars, or a
    :class:`~bipcons.errors.DesignError` saying why no cap is certified at that step."""
    from .gains import design_controller, design_observer
    a, g = scenario.agents, scenario.gains
    s = g.design
    obs = design_observer(a.A, a.C, a.E, g.iota, s)
    if objective is None:
        objective = "decay" if s["alpha_c"] is None else "feasibility"
    ctl = design_controller(a.A, a.B, g.rho, s, objective=objective)
    if h is None:
        return Design(obs, ctl)
    if observer not in ("step", "scenario"):
        raise DesignError(f"observer must be 'step' or 'scenario', got {observer!r}")
    base, chosen = scenario, None
    if observer == "step":
        chosen = _step_observer(scenario, h, scheme=scheme, feedthrough=feedthrough,
                                sigma=sigma, sigma_alt=sigma_alt)
        if chosen is not None and chosen.changed:
            import dataclasses
            base = scenario.replace(gains=dataclasses.replace(g, Lbar=chosen.Lbar))
    cap = design_cap(base, h, scheme=scheme, feedthrough=feedthrough, sigma=sigma,
                     sigma_alt=sigma_alt)
    if cap.c_max is None:
        star = "none up to 20" if cap.c_star is None else f"{cap.c_star:.6g}"
        why = cap.certificate.reason if cap.certificate is not None else "no certificate"
        raise DesignError(f"no cap of the adaptive gains is certified at h = {h:g} s: {why} "
                          f"(uniform critical gain c*(h) = {star})")
    return Design(obs, ctl, cap, _designed(base, cap, scheme=scheme, feedthrough=feedthrough,
                                           observer=chosen), step_observer=chosen)


def _step_observer(scenario: Scenario, h: float, *, scheme, feedthrough, sigma, sigma_alt):
    """The observer gain for the step (:mod:`bipcons.lmi.step_observer`) with the constraint of
    :func:`bipcons.certificate.design_cap`'s region (the same ``sigma``, ``sigma_alt``), or None
    when no follower has a fault (nothing to estimate)."""
    import dataclasses
    import math

    import numpy as np

    from . import certificate, stability
    from .lmi import step_observer as so
    a, g = scenario.agents, scenario.gains
    st = stability.LoopSettings.of(scenario, scheme=scheme, feedthrough=feedthrough)
    c0 = scenario.initial.c
    f = so.sample_faults(scenario.faults, scenario.t_end, q=a.E.shape[1])
    if not np.any(f):
        return None
    rho0 = stability.spectral_radius(scenario, h, c0, st)
    if sigma is None:
        sigma = max(0.5 * -math.log(rho0) / h, 0.0) if 0 < rho0 < 1 else 0.0
    s_alt = certificate.SIGMA_ALT if sigma_alt is None else sigma_alt
    gamma, beta = math.exp(-sigma * h), math.exp(-s_alt * h)

    from . import agentmap
    fast = scenario.n_followers > agentmap.DECOMPOSE_ABOVE and agentmap.exact_for(scenario, st) is None

    def outside(L, scale):
        if fast:     # N small eigenproblems, the same spectrum (bipcons.agentmap)
            return agentmap.outside(scenario, h, c0 * scale, st, gamma, beta, Lbar=L)
        sc = scenario.replace(gains=dataclasses.replace(g, Lbar=L))
        return certificate._outside(stability.gain_stepper(sc, h, st), c0 * scale, gamma, beta)

    import contextlib

    from . import budget
    with budget.blas_threads(1) if fast else contextlib.nullcontext():   # as certificate.design_cap
        return so.design_step_observer(a.A, a.C, a.E, g.Lbar, g.iota, f,
                                       scenario.initial.x - scenario.initial.xh, h=h,
                                       outside=outside, modal=fast)


#: the relative resolution of the cap's bisection above 8 followers (small-gain certificate)
SMALL_GAIN_RTOL = 1e-2


@keywords(step="h")
def design_cap(scenario: Scenario, h: float, *, scheme: str | None = None,
               feedthrough: bool | None = None, sigma: float | None = None,
               sigma_alt: float | None = None) -> CapDesign:
    """The cap ``c_max`` certified at the communication step ``h`` for ``scenario``'s gains
    (:func:`bipcons.certificate.design_cap` on :func:`bipcons.stability.step_map`), with the
    uniform critical gain ``c*(h)`` for the record."""
    from . import certificate, stability
    st = stability.LoopSettings.of(scenario, scheme=scheme, feedthrough=feedthrough)
    c_star = stability.critical_gain(scenario, h, settings=st)
    info = {"scheme": st.scheme, "feedthrough": st.feedthrough, "delays": dict(st.delays),
            "periods": dict(st.periods), "weights": dict(st.weights)}
    kw: dict = {} if sigma_alt is None else {"sigma_alt": sigma_alt}
    from . import agentmap
    if scenario.n_followers > agentmap.DECOMPOSE_ABOVE and agentmap.exact_for(scenario, st) is None:
        kw["spectrum"] = lambda c: agentmap.spectrum(scenario, h, c, st)   # N small eigenproblems
    if scenario.n_followers > certificate.MAX_VERTEX_GAINS:
        # the small-gain certificate: each box costs seconds of CPU at N = 50 (docs/performance.md),
        # so the bisection stops at 1 % (3-4 boxes fewer than at the vertex certificate's 0.1 %)
        kw["rtol"] = SMALL_GAIN_RTOL
    return certificate.design_cap(stability.gain_stepper(scenario, h, st), scenario.initial.c,
                                  h=h, sigma=sigma, c_star=c_star, settings=info, **kw)


def _designed(scenario: Scenario, cap: CapDesign, *, scheme, feedthrough,
              observer=None) -> Scenario:
    """``scenario`` (with the observer gain chosen for the step, when ``observer`` changed it) at
    the step of ``cap`` with its ``c_max`` (rounded down to 6 digits: a smaller cap is a smaller
    box, still certified)."""
    import dataclasses
    import math
    assert cap.c_max is not None
    digits = 10 ** (5 - math.floor(math.log10(cap.c_max)))
    c_max = max(math.floor(cap.c_max * digits) / digits, float(scenario.initial.c.max()))
    comm = dataclasses.replace(scenario.communication, h=cap.h,
                               scheme=scheme or scenario.communication.scheme,
                               feedthrough=(scenario.communication.feedthrough if feedthrough is None
                                            else feedthrough))
    keys = ("gains.c_max", "gains.Lbar") if observer is not None and observer.changed else (
        "gains.c_max",)
    unspecified = tuple(scenario.unspecified) + tuple(
        k for k in keys if k not in scenario.unspecified)
    lbar = (" and the observer gain Lbar chosen" if observer is not None and observer.changed
            else "")
    return scenario.replace(
        name=f"{scenario.name}_h{cap.h * 1e3:g}ms", communication=comm,
        gains=dataclasses.replace(scenario.gains, c_max=c_max), unspecified=unspecified,
        description=(scenario.description + f" -- with the adaptive gains capped at c_max = "
                     f"{c_max:g}{lbar}, certified for the communication step h = {cap.h:g} s").strip(" -"))


@keywords(step="dt")
def simulate(scenario: Scenario, *, t_end: float | None = None, dt: float | None = None,
             output_interval: float | None = None,
             progress: Progress | None = None) -> SimResult:
    """The reference: the whole closed loop as one ODE, fixed-step RK4 with step ``dt`` (default
    ``reference.dt``, at most 2e-3 s). See :func:`bipcons.reference.simulate`."""
    from . import reference
    return reference.simulate(scenario, t_end=t_end, dt=dt, output_interval=output_interval,
                              progress=progress)


@keywords(step="h")
def cosimulate(scenario: Scenario, communication: Communication | None = None, *,
               t_end: float | None = None, h: float | None = None,
               output_interval: float | None = None, progress: Progress | None = None,
               order: list[str] | None = None, fmu_dir=None, fmi: int = 2, **settings: Any) -> SimResult:
    """The co-simulation: leader, plant and follower FMUs stepped by the fmpy master.

    ``communication`` (a :class:`~bipcons.scenario.Communication`, default the scenario's
    ``[communication]``) says how: the communication step ``h`` (any h > 0), ``"jacobi"`` or
    ``"gauss-seidel"``, feedthrough, recording interval, link delays and loss, periods, weight
    events. ``h``, ``output_interval`` and ``settings`` change any of those by name
    (``scheme="gauss-seidel", feedthrough=False``; validated like a scenario file's table; an
    unknown name is refused with the closest one). ``fmi=3``: the FMI 3.0 FMUs (pythonfmu3, the
    same slaves) through ``fmpy.fmi3``. See :func:`bipcons.orchestrator.run` and
    ``docs/stability.md``."""
    from .orchestrator.run import run
    return run(scenario, communication=communication, t_end=t_end, h=h,
               output_interval=output_interval, progress=progress, order=order, fmu_dir=fmu_dir,
               fmi=fmi, **settings)
