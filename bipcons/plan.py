"""The plan of a run: its communication grid, derived once from the settings and the horizon.

A :class:`Plan` holds every fact of a co-simulation's time grid, and nothing else derives them:
the communication step ``h``, the number of steps ``k_end`` and the length of the last one, the
recording stride, the step from which each weight event applies, and the time of every
communication point (``t0 + k h`` from the integer counter, ``t_end`` exactly at ``k_end``).
The master (:class:`~bipcons.orchestrator.execution.Execution`, its algorithms, link effects
and fault signals), ``meta.json``, ``bipcons validate``, the stability analysis and the export
read it. The rules (also written into ``meta.json``):

* :data:`HORIZON_RULE`: ``ceil(t_end / h)`` steps, a ratio within the grid tolerance of an
  integer counting as that integer; when ``t_end`` is not a multiple of ``h`` the last step is
  shorter and ends exactly at ``t_end``;
* :data:`RECORDING_RULE`: a sample every ``round(output_interval / h)`` steps (at least 1, at
  most the whole horizon), and at ``t_end``;
* :data:`EVENT_RULE`: an event at ``t`` applies from the first communication point ``>= t``
  (up to the grid tolerance).

The one tolerance is :data:`bipcons.timing.GRID_RTOL` (shared with the FMUs, which bundle
:mod:`bipcons.timing`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import SimulationError
from .timing import GRID_RTOL, integer_ratio, too_many_steps

__all__ = ["Plan", "HORIZON_RULE", "RECORDING_RULE", "EVENT_RULE"]

HORIZON_RULE = ("ceil(t_end / h) steps; when t_end is not a multiple of h the last step is "
                "shorter (last_step) and ends exactly at t_end")
RECORDING_RULE = ("samples every round(output_interval / h) communication steps (at least 1; "
                  "effective interval in output_interval), plus the end of the horizon")
EVENT_RULE = (f"an event at t applies from step ceil((t - t0) / h - {GRID_RTOL:g}), the first "
              "communication point >= t")


def _tidy(v: float) -> float:
    """A derived time without the last-bit noise of its float arithmetic (for meta.json)."""
    return float(f"{v:.12g}")


@dataclass(frozen=True)
class Plan:
    """The grid of one run (see the module docstring); build it with :meth:`of` or :meth:`grid`.

    ``k_end`` and ``t_end`` are ``None`` for an open-ended grid (steps are then all ``h``).
    ``t_end`` is the time the last step ends at (``t0`` + the horizon); ``every`` the recording
    stride in steps; ``event_steps`` the step each of ``events`` applies from.
    """

    h: float
    t0: float = 0.0
    k_end: int | None = None
    t_end: float | None = None
    every: int = 1
    output_interval_requested: float | None = None
    events: tuple = ()
    event_steps: tuple = ()

    @classmethod
    def of(cls, communication, t_end: float | None = None, *, t0: float = 0.0) -> "Plan":
        """The plan of a :class:`~bipcons.scenario.Communication` over ``t_end`` s from ``t0``
        (open-ended without ``t_end``)."""
        return cls.grid(communication.h, t_end, t0=t0,
                        output_interval=communication.output_interval,
                        events=communication.events)

    @classmethod
    def grid(cls, h: float, t_end: float | None = None, *, t0: float = 0.0,
             output_interval: float | None = None, events=()) -> "Plan":
        """The plan of a bare step ``h`` (the master's only check of it), horizon ``t_end``
        (a duration), recording interval and events (objects with ``.t``).
        :class:`~bipcons.errors.SimulationError` for a step or a horizon no run can have."""
        if not (isinstance(h, (int, float, np.floating)) and math.isfinite(h) and h > 0):
            raise SimulationError(f"communication step h = {h!r} must be a finite number > 0 (s)")
        h, t0 = float(h), float(t0)
        k_end = None
        if t_end is not None:
            t_end = float(t_end)
            if not (t_end > 0 and math.isfinite(t_end)):
                raise SimulationError(f"t_end = {t_end:g} must be > 0")
            why = too_many_steps(t_end, h, what="t_end", step="the communication step h")
            if why:
                raise SimulationError(why)
            if t_end < GRID_RTOL * h:
                raise SimulationError(f"t_end = {t_end:g} s is shorter than the time tolerance of "
                                      f"the communication grid ({GRID_RTOL:g} h = "
                                      f"{GRID_RTOL * h:g} s)")
            k_end = integer_ratio(t_end, h) or max(int(np.ceil(t_end / h)), 1)
        every = 1
        if output_interval is not None:
            r = output_interval / h if k_end is None else min(output_interval / h, float(k_end))
            every = integer_ratio(output_interval, h) or max(int(round(r)), 1)
        events = tuple(events)
        steps = tuple(max(int(np.ceil((e.t - t0) / h - GRID_RTOL)), 0) for e in events)
        return cls(h=h, t0=t0, k_end=k_end, t_end=None if t_end is None else t0 + t_end,
                   every=every, output_interval_requested=output_interval, events=events,
                   event_steps=steps)

    # ------------------------------------------------------------------ time
    def time(self, k: int) -> float:
        """``t0 + k h``; ``t_end`` exactly for ``k = k_end``."""
        if k == self.k_end and self.t_end is not None:
            return self.t_end
        return self.t0 + k * self.h

    def times(self, ks: np.ndarray) -> np.ndarray:
        """:meth:`time` of an array of steps."""
        t = self.t0 + ks * self.h
        if self.k_end is not None and self.t_end is not None:
            t = np.where(ks == self.k_end, self.t_end, t)
        return t

    def step_at(self, t: float) -> int:
        """The step from which something scheduled at ``t`` applies (:data:`EVENT_RULE`)."""
        return max(int(np.ceil((t - self.t0) / self.h - GRID_RTOL)), 0)

    def steps_for(self, duration: float, what: str = "t_end") -> int:
        """``duration / h`` as an integer; refuses a duration that is not a multiple of ``h``."""
        k = integer_ratio(duration, self.h)
        if k is None:
            raise SimulationError(f"{what} = {duration:g} s is not an integer multiple of the "
                                  f"communication step h = {self.h:g} s")
        return k

    # ------------------------------------------------------------------ derived facts
    def horizon(self) -> tuple[int, float]:
        """``(k_end, t_end)``; an open-ended plan has none (:class:`ValueError`)."""
        if self.k_end is None or self.t_end is None:
            raise ValueError("an open-ended plan has no horizon")
        return self.k_end, self.t_end

    @property
    def last_step(self) -> float | None:
        """The length of the last step (``h`` unless ``t_end`` is not a multiple of it)."""
        if self.k_end is None:
            return None
        k_end, t_end = self.horizon()
        return _tidy(t_end - self.t0 - (k_end - 1) * self.h)

    @property
    def shorter_last_step(self) -> bool:
        """``t_end`` is not on the grid: the last step is shorter than ``h``."""
        return self.t_end is not None and integer_ratio(self.t_end - self.t0, self.h) is None

    @property
    def output_interval(self) -> float:
        """The effective recording interval ``every h``."""
        return _tidy(self.every * self.h)

    @property
    def n_samples(self) -> int:
        """Samples recorded: every ``every`` steps from 0, plus the end of the horizon."""
        k, e = self.horizon()[0], self.every
        return k // e + 1 + (1 if k % e else 0)

    @property
    def event_times(self) -> tuple:
        """The communication point each event applies from (``t0 + k h``)."""
        return tuple(self.t0 + k * self.h for k in self.event_steps)

    def meta(self) -> dict:
        """The plan's part of ``meta.json`` (effective values and the rules)."""
        return {"h": self.h, "t_end": self.horizon()[1] - self.t0, "output_interval": self.output_interval,
                "output_interval_requested": self.output_interval_requested,
                "record_every": self.every, "recording_rule": RECORDING_RULE,
                "n_steps": self.k_end, "last_step": self.last_step, "horizon_rule": HORIZON_RULE,
                "events": [{"t": e.t, "link": e.link, "weight": e.weight, "from_t": _tidy(t)}
                           for e, t in zip(self.events, self.event_times)],
                "event_rule": EVENT_RULE}
