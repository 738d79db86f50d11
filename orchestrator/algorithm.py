"""Fixed-step master algorithms: Jacobi and Gauss-Seidel (libcosim's ``fixed_step_algorithm``).

Both advance every slave from ``t`` to ``t + h``; the difference is which outputs a slave's
inputs come from:

* :class:`Jacobi` (default): all inputs are set from the outputs at ``t`` (one routing for the
  whole system), then all slaves step, then all outputs are read. Along a chain a -> b -> c
  a change at a reaches c two steps later: one step of delay per connection.
* :class:`GaussSeidel`: slaves step one after the other in a fixed order; each slave's inputs
  are set just before its step from the freshest outputs (at ``t + h`` for slaves already
  stepped, at ``t`` for the others). The default order is the order the slaves were given; the
  bipcons network passes ``leader, follower1, plant1, follower2, plant2, ...``: follower i reads
  the freshest neighbour estimates and computes ``u_i`` (direct feedthrough) before plant i
  steps, so the plant receives exactly the ``u_i`` the follower's observer uses over the step.
  An order with a plant before its follower would feed the plant the previous step's ``u``
  while the observer uses the new one: allowed (it is a valid Gauss-Seidel order) but it breaks
  SPEC 3's "driven by exactly the input the plant receives".
"""

from __future__ import annotations

import numpy as np

from ..errors import SlaveFailure

__all__ = ["Jacobi", "GaussSeidel", "SlaveFailure", "make"]


class Jacobi:
    """Set all inputs from the outputs at ``t``, step all, read all.

    Outputs with direct feedthrough (declared by the slave) are re-read after their own inputs
    are set, and the inputs they drive are set after that (the execution's ``levels``), so a
    slave never receives a feedthrough value computed from inputs older than ``t``.
    """

    name = "jacobi"

    def setup(self, ex):
        self._bus, self._route, self._inbus = ex.bus, ex.route, ex.inbus
        self._levels = [([s for s in members if s.inputs],
                         [s for s in members if getattr(s, "n_feedthrough", 0)], dst, src)
                        for members, dst, src in ex.levels]
        self._all = list(ex.slaves)

    def step(self, t: float, h: float):
        bus, inbus = self._bus, self._inbus
        np.take(bus, self._route, out=inbus)
        s = None
        call = "fmi2SetReal"
        try:
            for setters, ft, dst, src in self._levels:
                if len(dst):
                    inbus[dst] = bus[src]
                call = "fmi2SetReal"
                for s in setters:
                    st = s.set_inputs()
                    if st > 1:
                        raise SlaveFailure(s, call, st)
                call = "fmi2GetReal"
                for s in ft:
                    st = s.get_feedthrough()
                    if st > 1:
                        raise SlaveFailure(s, call, st)
            call = "fmi2DoStep"
            for s in self._all:
                st = s.do_step(t, h, 1)
                if st > 1:
                    raise SlaveFailure(s, call, st)
            call = "fmi2GetReal"
            for s in self._all:
                st = s.get_outputs()
                if st > 1:
                    raise SlaveFailure(s, call, st)
        except SlaveFailure:
            raise
        except Exception as e:  # noqa: BLE001 - a mock or a Python error
            raise SlaveFailure(s, call, exception=e) from e


class GaussSeidel:
    """Step the slaves in ``order`` (names; default: as given), each with the freshest inputs.

    For each slave in turn: set its inputs from the bus, re-read its feedthrough outputs, step
    it, read its other outputs.
    """

    name = "gauss-seidel"

    def __init__(self, order=None):
        self.order = None if order is None else list(order)

    def setup(self, ex):
        names = [s.name for s in ex.slaves] if self.order is None else self.order
        if sorted(names) != sorted(s.name for s in ex.slaves):
            raise ValueError(f"Gauss-Seidel order {names} must name every slave exactly once")
        plan = []
        for name in names:
            s = ex.by_name[name]
            sl = ex.in_slices[name]
            plan.append((s, ex.route[sl], ex.inbus[sl], bool(s.inputs),
                         bool(getattr(s, "n_feedthrough", 0))))
        self._plan = plan
        self._bus = ex.bus

    def step(self, t: float, h: float):
        bus = self._bus
        call = "fmi2SetReal"
        s = None
        try:
            for s, route, inbus, has_inputs, has_ft in self._plan:
                if has_inputs:
                    call = "fmi2SetReal"
                    np.take(bus, route, out=inbus)
                    st = s.set_inputs()
                    if st > 1:
                        raise SlaveFailure(s, call, st)
                if has_ft:
                    call = "fmi2GetReal"
                    st = s.get_feedthrough()
                    if st > 1:
                        raise SlaveFailure(s, call, st)
                call = "fmi2DoStep"
                st = s.do_step(t, h, 1)
                if st > 1:
                    raise SlaveFailure(s, call, st)
                call = "fmi2GetReal"
                st = s.get_outputs()
                if st > 1:
                    raise SlaveFailure(s, call, st)
        except SlaveFailure:
            raise
        except Exception as e:  # noqa: BLE001
            raise SlaveFailure(s, call, exception=e) from e


def make(scheme: str, order=None):
    """``"jacobi"`` or ``"gauss-seidel"`` (``order`` only for Gauss-Seidel)."""
    key = scheme.lower().replace("_", "-")
    if key == "jacobi":
        if order is not None:
            raise ValueError("an explicit order applies to Gauss-Seidel only")
        return Jacobi()
    if key in ("gauss-seidel", "gaussseidel", "gs"):
        return GaussSeidel(order)
    raise ValueError(f"unknown scheme {scheme!r}; expected 'jacobi' or 'gauss-seidel'")
