"""Linear slaves: the homogeneous part of bipcons' FMUs (SPEC 9), for the stability analysis.

With the adaptive gains frozen (``c_i`` constant) and the leader, the leader observer,
``theta_hat`` and the faults taken as exogenous (here: zero), follower i and plant i are linear:

* follower: observer ``w = [xh; zh]``, ``w+ = Phi w + Gu u + Gy y`` over a step with ``u, y``
  held (:func:`observer_matrices`), and ``u = Cu w + Du [xh_nb1; xh_nb2; ...]``
  (:func:`follower_output`);
* plant: ``x+ = Ad x + Bd u`` (:func:`plant_matrices`), ``y = C x``;
* leader: every output zero.

The slaves here have the master's slave interface (:mod:`.slave`) and the FMI semantics of
bipcons' FMUs (:class:`bipcons.fmus.runtime.base.ArraySlave` and
:class:`~bipcons.fmus.runtime.slaves.Follower`): inputs are stored when set; a step publishes
the outputs at its end; the follower's ``u`` (declared direct feedthrough) is computed at the
first read after a step from the inputs held then, latched until the next step, and its own
observer integrates over the step with exactly that ``u`` (``latch=False`` is the FMU's
``u_sampling = "recomputed"``); in initialisation mode outputs are recomputed before a read
that follows a set. So the real master (:class:`~.execution.Execution`, its algorithms and link
effects) steps them exactly as it steps the FMUs. ``tests/test_stability.py`` drives the real
slave classes and these through the same calls and compares.

**Values are rows.** With ``width=W`` every variable is a row of W numbers (the execution's
buses get the same trailing dimension): seeded with unit rows, every memory cell holds the row
of the step map that gives its value from the seeded state (:func:`bipcons.stability.step_map`).
With ``width=None`` they are plain numbers: a linear co-simulation.

**Memory** (:attr:`LinearSlave.memory`: name -> array of shape ``(rows,) + width``): what the
FMU keeps from one call to the next. Follower: ``w``; ``vin`` the input values as last set;
``win`` the inputs its step takes; ``u`` the ``u`` its step uses; ``pub`` the published outputs.
Plant: ``x``; ``vin``; ``pub``. Leader: ``pub``.
"""

from __future__ import annotations

import numpy as np

from ..fmus.runtime.base import element_names
from ..fmus.runtime.numerics import zoh
from ..timing import integer_ratio

__all__ = ["observer_matrices", "plant_matrices", "follower_output", "LinearModel",
           "LinearSlave", "LinearLeader", "LinearPlant", "LinearFollower", "ZeroSignals",
           "linear_slaves"]


# --------------------------------------------------------------------------- the FMUs' maps
def observer_matrices(params, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``w+ = Phi w + Gu u + Gy y`` over a step ``h`` with ``u, y`` held (SPEC 9):
    ``Aw = [[A + E K - Lbar C, E], [-K A - K E K, -K E]]``, ``Bu = [B; -K B]``,
    ``By = [Lbar; 0]``, discretised exactly (the FMUs' :func:`~bipcons.fmus.runtime.numerics.zoh`)."""
    A, B, C, E, K, Lb = params.A, params.B, params.C, params.E, params.K, params.Lbar
    q = E.shape[1]
    Aw = np.block([[A + E @ K - Lb @ C, E], [-K @ A - K @ E @ K, -K @ E]])
    Bu = np.vstack([B, -K @ B])
    By = np.vstack([Lb, np.zeros((q, C.shape[0]))])
    Phi, G = zoh(Aw, np.hstack([Bu, By]), h)
    m = B.shape[1]
    return Phi, G[:, :m], G[:, m:]


def plant_matrices(params, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``x+ = Ad x + Bd u`` (``u`` held; the fault is exogenous)."""
    return zoh(params.A, params.B, h)


def follower_output(params, c: float, a_nb, g: float) -> tuple[np.ndarray, np.ndarray]:
    """``u = Cu w + Du [xh_nb_1; ...; xh_nb_k]``, the homogeneous part of SPEC 5:
    ``u = -c K1 phi - Ebar (zh + K xh)``, ``phi = (sum_j |a_ij| + g_i) xh - sum_s a_s xh_nb_s``."""
    K1, Eb, K = params.K1, params.Ebar, params.K
    a = np.asarray(a_nb, dtype=float)
    deg = float(np.abs(a).sum() + g)
    Cu = np.hstack([-c * deg * K1 - Eb @ K, -Eb])
    Du = np.hstack([c * s * K1 for s in a]) if len(a) else np.zeros((K1.shape[0], 0))
    return Cu, Du


class LinearModel:
    """The discretised maps of one scenario for one base step ``h``, for step lengths that are
    multiples of it (multi-rate slaves), computed once each. A step length within the grid
    tolerance of ``k h`` counts as ``k h`` (the master computes it as ``t_b - t_a``)."""

    def __init__(self, params, h: float):
        self.params, self.h = params, float(h)
        self._obs: dict = {}
        self._plant: dict = {}

    def _maps(self, table: dict, make, hs: float):
        k = integer_ratio(hs, self.h)
        hs = k * self.h if k else float(hs)
        got = table.get(hs)
        if got is None:
            got = table[hs] = make(self.params, hs)
        return got

    def observer(self, hs: float):
        """:func:`observer_matrices` for a step of length ``hs``."""
        return self._maps(self._obs, observer_matrices, hs)

    def plant(self, hs: float):
        """:func:`plant_matrices` for a step of length ``hs``."""
        return self._maps(self._plant, plant_matrices, hs)


# --------------------------------------------------------------------------- slaves
class LinearSlave:
    """What the three linear slaves share: the master's slave interface over :attr:`memory`."""

    n_feedthrough = 0

    def __init__(self, name: str, inputs, outputs, *, width: int | None = None):
        self.name, self.inputs, self.outputs = name, tuple(inputs), tuple(outputs)
        self.shape = () if width is None else (int(width),)
        self.memory: dict[str, np.ndarray] = {}
        self._init_phase = self._pending = self._dirty = self._held = False

    def _allocate(self, **rows: int) -> None:
        self.memory = {k: np.zeros((r,) + self.shape) for k, r in rows.items()}

    # -- lifecycle (no FMU behind it)
    def enter_initialization(self, t0: float):
        self._init_phase = self._pending = True

    def exit_initialization(self):
        self._refresh()
        self._init_phase = self._held = False

    def bind(self, outputs: np.ndarray, inputs: np.ndarray):
        self._out, self._in = outputs, inputs

    def log_tail(self) -> str:
        return ""

    def terminate(self):
        pass

    def free(self):
        pass

    # -- FMI semantics shared by the kinds
    def _refresh(self) -> None:
        """Initialisation mode: outputs from the state and the inputs held now."""
        self._pending = False

    def set_inputs(self) -> int:
        self.memory["vin"][:] = self._in
        if self._init_phase:
            self._pending = True
        return 0

    def get_outputs(self) -> int:
        if self._pending:
            self._refresh()
        self._out[self.n_feedthrough:] = self.memory["pub"][self.n_feedthrough:]
        return 0

    def get_feedthrough(self) -> int:
        return 0


class LinearLeader(LinearSlave):
    """The leader: exogenous, so its outputs are zero."""

    def instantiate(self):
        self._allocate(pub=len(self.outputs))

    def do_step(self, t: float, h: float, _no_set_prior=1) -> int:
        self.memory["pub"][:] = 0.0      # published anew at every step, as the FMU does
        return 0


class LinearPlant(LinearSlave):
    """Plant i: ``x+ = Ad x + Bd u`` (inputs ``u``, then the exogenous ``f``), outputs ``y, x``."""

    def __init__(self, name, inputs, outputs, *, model: LinearModel, x0=None, width=None):
        super().__init__(name, inputs, outputs, width=width)
        p = model.params
        self.model, self._C = model, p.C
        self._n, self._m, self._p = p.A.shape[0], p.B.shape[1], p.C.shape[0]
        self._x0 = x0

    def instantiate(self):
        self._allocate(x=self._n, vin=len(self.inputs), pub=len(self.outputs))
        if self._x0 is not None:
            self.memory["x"][:] = np.reshape(self._x0, (self._n,) + (1,) * len(self.shape))

    def _publish(self):
        mem = self.memory
        mem["pub"][:self._p] = self._C @ mem["x"]
        mem["pub"][self._p:] = mem["x"]

    def _refresh(self):
        self._publish()
        self._pending = False

    def do_step(self, t: float, h: float, _no_set_prior=1) -> int:
        Ad, Bd = self.model.plant(h)
        mem = self.memory
        mem["x"][:] = Ad @ mem["x"] + Bd @ mem["vin"][:self._m]
        self._publish()
        return 0


class LinearFollower(LinearSlave):
    """Follower i: observer and control law with ``c`` frozen; ``u`` latched as in the FMU.

    ``u = Cu w + Du [xh_nb...]`` (:func:`follower_output` of ``c``, the slots' weights ``a_nb``
    and the pinning ``g``). The inputs are located by name (``y[k]``, ``xh_nb<s>[k]``; ``x0``
    and ``xh0_nb`` are exogenous), outputs ``u`` first (the feedthrough outputs), then ``xh,
    fh`` and the exogenous ``xh0, theta_hat, c`` (zero). The flags are those of
    :class:`~bipcons.fmus.runtime.base.ArraySlave`: ``dirty`` (inputs set since ``u`` was
    computed), ``held`` (``u`` read since the last step).
    """

    def __init__(self, name, inputs, outputs, *, model: LinearModel, c: float, a_nb, g: float,
                 latch: bool = True, w0=None, width=None):
        super().__init__(name, inputs, outputs, width=width)
        p = model.params
        n, self._m, q = p.A.shape[0], p.B.shape[1], p.E.shape[1]
        self._n, self._q, self._K = n, q, p.K
        if tuple(outputs[:self._m]) != tuple(element_names("u", (self._m,))):
            raise ValueError(f"{name}: the outputs must start with u (its feedthrough outputs)")
        self.n_feedthrough = self._m
        self.model, self.latch, self._w0 = model, bool(latch), w0
        self.a_nb, self.g = [float(a) for a in a_nb], float(g)
        self.set_c(c)
        pos = {v: k for k, v in enumerate(self.inputs)}
        self._y = np.array([pos[v] for v in element_names("y", (p.C.shape[0],))], dtype=np.intp)
        nb = []
        for s in range(len(self.a_nb)):
            nb += [pos[v] for v in element_names(f"xh_nb{s + 1}", (n,))]
        self._nb = np.array(nb, dtype=np.intp)
        self._xh = slice(self._m, self._m + n)                 # in pub: xh, then fh
        self._fh = slice(self._m + n, self._m + n + q)

    def set_c(self, c: float) -> None:
        """A new frozen gain ``c``: used from the next ``u`` the follower computes."""
        self.c = float(c)
        self.Cu, self.Du = follower_output(self.model.params, self.c, self.a_nb, self.g)

    def instantiate(self):
        self._allocate(w=self._n + self._q, vin=len(self.inputs), win=len(self.inputs),
                       u=self._m, pub=len(self.outputs))
        if self._w0 is not None:
            self.memory["w"][:] = np.reshape(self._w0, (self._n + self._q,) + (1,) * len(self.shape))
        self._dirty = self._held = False

    # -- the follower FMU's refresh_feedthrough / refresh_inputs / step
    def _refresh_feedthrough(self):
        """``u`` from the state and the inputs just set (and published)."""
        mem = self.memory
        mem["win"][:] = mem["vin"]
        mem["u"][:] = self.Cu @ mem["w"] + self.Du @ mem["win"][self._nb]
        mem["pub"][:self._m] = mem["u"]

    def _refresh_inputs(self):
        """The inputs just set; ``u`` as latched (what the master has routed)."""
        self.memory["win"][:] = self.memory["vin"]

    def _publish(self):
        mem = self.memory
        w = mem["w"]
        mem["pub"][self._xh] = w[:self._n]
        mem["pub"][self._fh] = w[self._n:] + self._K @ w[:self._n]
        mem["pub"][self._fh.stop:] = 0.0             # xh0, theta_hat, c: exogenous

    def _refresh(self):
        self._refresh_feedthrough()
        self._publish()
        self._pending = False

    # -- FMI semantics (see ArraySlave.get_real / set_real / do_step)
    def set_inputs(self) -> int:
        self.memory["vin"][:] = self._in
        if self._init_phase:
            self._pending = True
        else:
            self._dirty = True
        return 0

    def get_feedthrough(self) -> int:
        if self._pending:
            self._refresh()
        elif not self._held if self.latch else self._dirty:
            # the first read since the last step samples u from the inputs set by then
            if self._dirty:
                self._refresh_feedthrough()
                self._dirty = False
            self._held = self.latch
        self._out[:self._m] = self.memory["pub"][:self._m]
        return 0

    def do_step(self, t: float, h: float, _no_set_prior=1) -> int:
        if self._dirty:
            # u read since the last step is what the master routed: keep it; else compute it
            (self._refresh_inputs if self._held else self._refresh_feedthrough)()
            self._dirty = False
        self._held = False
        Phi, Gu, Gy = self.model.observer(h)
        mem = self.memory
        mem["w"][:] = Phi @ mem["w"] + Gu @ mem["u"] + Gy @ mem["win"][self._y]
        self._publish()
        self._dirty = True          # u(t_b) needs the inputs sampled at t_b
        return 0


class ZeroSignals:
    """A manipulator whose signals (the plants' faults) are zero: exogenous."""

    def __init__(self, names):
        self.signals = tuple(names)

    def setup(self, ex, view: np.ndarray):
        self._view = view

    def apply(self, k: int, t: float):
        self._view[:] = 0.0


def linear_slaves(net, params, *, c, h: float, latch: bool = True, width=None) -> list:
    """One linear slave per instance of ``net`` (:func:`~.network.network`), in its order, with
    the instances' own inputs, outputs and parameters (weights ``a_nb``, ``g``, initial
    states); ``c``: the frozen gain of each follower (in follower order)."""
    model = LinearModel(params, h)
    c = np.asarray(c, dtype=float)
    out: list = []
    i = 0
    for inst in net.instances:
        kind, P = inst.spec.kind, inst.parameters
        if kind == "leader":
            out.append(LinearLeader(inst.name, inst.inputs, inst.outputs, width=width))
        elif kind == "plant":
            n = inst.spec.dims[0]
            out.append(LinearPlant(inst.name, inst.inputs, inst.outputs, model=model, width=width,
                                   x0=[P[e] for e in element_names("x_init", (n,))]))
        elif kind == "follower":
            n, q, k = inst.spec.dims[0], inst.spec.dims[3], inst.spec.k
            w0 = [P[e] for e in element_names("xh_init", (n,)) + element_names("zh_init", (q,))]
            out.append(LinearFollower(inst.name, inst.inputs, inst.outputs, model=model,
                                      c=float(c[i]), a_nb=[P[e] for e in element_names("a_nb", (k,))],
                                      g=P["g"], latch=latch, w0=w0, width=width))
            i += 1
        else:
            raise ValueError(f"{inst.name}: no linear model of a {kind!r} FMU")
    return out
