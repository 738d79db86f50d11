"""The front door: the few calls a user needs, re-exported by ``bipcons``.

    import bipcons
    paper = bipcons.load("scenarios/paper.toml")       # validated Scenario
    gains = bipcons.design(paper)                      # Theorems 1 and 2 (LMIs, CLARABEL)
    ref = bipcons.simulate(paper, t_end=20)            # the monolithic reference (RK4)
    co = bipcons.cosimulate(paper, t_end=20, step=1e-3)   # FMUs stepped by the fmpy master
    co.to_pandas(); co.metrics(); co.plot("states"); co.write("results/x")

Both engines take the same keywords (``t_end``, ``step``, ``output_interval``, ``progress``) and
return a :class:`~bipcons.results.SimResult`; a run that stops part-way raises a
:class:`~bipcons.errors.SimulationError` whose ``result`` holds the samples up to there. They
return data only: files are written by ``result.write(dir)``, and ``progress`` is a callback
``progress(steps_done, steps_total)`` (the CLI draws a bar with it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from .results import SimResult
from .scenario import Scenario

if TYPE_CHECKING:
    from .lmi import ControllerDesign, ObserverDesign

__all__ = ["design", "simulate", "cosimulate", "Design"]

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Design:
    """Theorem 1 (``observer``: ``Lbar`` with its certificate) and Theorem 2 (``controller``:
    ``P1``, ``P2`` with theirs) for a scenario's matrices and ``[gains.design]`` scalars."""

    observer: ObserverDesign
    controller: ControllerDesign

    def to_dict(self) -> dict:
        return {"observer": self.observer.to_dict(), "controller": self.controller.to_dict()}

    def apply(self, scenario: Scenario) -> Scenario:
        """``scenario`` with the designed ``Lbar``, ``P1``, ``P2`` (validated)."""
        import dataclasses
        g = dataclasses.replace(scenario.gains, Lbar=self.observer.Lbar, P1=self.controller.P1,
                                P2=self.controller.P2)
        return scenario.replace(gains=g)


def design(scenario: Scenario) -> Design:
    """Solve the LMIs of SPEC section 6 for ``scenario`` (cvxpy + CLARABEL, re-checked in numpy).

    Raises :class:`~bipcons.errors.InfeasibleError` naming the inequality and the scalars."""
    from . import lmi
    a, g = scenario.agents, scenario.gains
    s = g.design
    obs = lmi.design_observer(a.A, a.C, a.E, g.iota, gamma=s["gamma"], beta=s["beta"],
                            alpha=s["alpha"], eps=s["eps"])
    ctl = lmi.design_controller(a.A, a.B, c_n=s["c_n"], beta1=s["beta1"], W1=s["W1"], rho=g.rho,
                              alpha=s["alpha_c"], eps=s["eps"])
    return Design(obs, ctl)


def simulate(scenario: Scenario, *, t_end: float | None = None, step: float | None = None,
             output_interval: float | None = None,
             progress: Progress | None = None) -> SimResult:
    """The reference: the whole closed loop as one ODE, fixed-step RK4 with ``step`` (default
    ``reference.dt``, at most 2e-3 s). See :func:`bipcons.reference.simulate`."""
    from . import reference
    return reference.simulate(scenario, t_end=t_end, step=step, output_interval=output_interval,
                              progress=progress)


def cosimulate(scenario: Scenario, *, t_end: float | None = None, step: float | None = None,
               output_interval: float | None = None, progress: Progress | None = None,
               scheme: str | None = None, order: list[str] | None = None,
               feedthrough: bool | None = None, delay: int | None = None,
               loss: float | None = None, seed: int | None = None, links: dict | None = None,
               periods: dict | None = None, events: list | None = None,
               fmu_dir=None) -> SimResult:
    """The co-simulation: leader, plant and follower FMUs stepped by the fmpy master with the
    communication step ``step`` (any h > 0; default ``communication.step``) and ``scheme``
    (``"jacobi"`` or ``"gauss-seidel"``). ``feedthrough``, ``delay``, ``loss``, ``seed``,
    ``links``, ``periods`` and ``events`` override the scenario's ``[communication]`` settings
    of the same names (see :func:`bipcons.orchestrator.run` and ``docs/stability.md``)."""
    from . import orchestrator
    return orchestrator.run(scenario, t_end=t_end, step=step, output_interval=output_interval,
                            progress=progress, scheme=scheme, order=order,
                            feedthrough=feedthrough, delay=delay, loss=loss, seed=seed,
                            links=links, periods=periods, events=events, fmu_dir=fmu_dir)
