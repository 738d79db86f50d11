"""The four kinds of bipcons slave: leader, plant, follower and the do-nothing benchmark floor.

Each class only declares its FMI variables and delegates: the equations are the functions of
:mod:`dynamics` (via the step maps of :mod:`.maps`), the signals the profiles of
:mod:`profiles`. ``CONFIG`` (set by the generated module of each FMU, see :mod:`bipcons.fmus.build`)
fixes the dimensions and the number of neighbour slots.

Time: the communication points are expected on the grid ``t = t0 + k h`` (``t0`` from
``fmi2SetupExperiment``), which is how the bipcons master computes them from its integer step
counter. The time-dependent parts of a step (``phi0``, ``u0``) are evaluated for a block of
``BLOCK`` grid points at once; a step off the grid (or a new ``h``) is handled exactly too, by
evaluating that one step on its own. Other masters pass times from int64 nanoseconds (libcosim)
or from a running float sum (ecos), so a communication point within :func:`grid_tol` of the grid
(``GRID_RTOL h`` plus the drift a running sum can accumulate) counts as on the grid (the step
then uses the grid time), and a step size within ``GRID_RTOL h`` of the last one is the same
``h``: rounding alone never leaves the tabulated path.
"""

from __future__ import annotations

import numpy as np

from ._deps import dynamics as dy
from ._deps import profiles as pf
from ._deps import timing
from .base import ArraySlave, interned, shared, shared_array
from .maps import FollowerLayout, FollowerMap, LeaderMap, PlantMap, params_only

__all__ = ["Leader", "Plant", "Follower", "Source", "Null", "BLOCK", "GRID_RTOL", "grid_tol"]

BLOCK = 256     # bigger blocks make the table products slower (cache)
GRID_RTOL = timing.GRID_RTOL   # |t - grid|, |h - h_last| below GRID_RTOL h: rounding, not a new time
_EPS = 2.0 ** -52


def grid_tol(t: float, h: float) -> float:
    """How far from the grid a communication point may be and still be rounding:
    ``GRID_RTOL h``, plus what a running float sum ``t += h`` (ecos) can accumulate over the
    ``|t| / h`` steps to ``t`` (each addition rounds by up to ``eps |t| / 2``)."""
    return GRID_RTOL * h + _EPS * t * t / h


def _default_phi(r: int) -> str:
    return pf.dumps([pf.Constant(0.0)] * r)


def _phi_profiles(text: str, r: int, who: str, what: str = "phi0"):
    try:
        phi = pf.loads(text)
    except Exception as e:  # noqa: BLE001 - re-raised with the parameter's name
        raise ValueError(f"{who}: parameter {what} is not a valid profile list: {e}") from None
    if len(phi) != r:
        raise ValueError(f"{who}: parameter {what} has {len(phi)} profiles, expected "
                         f"{'r = ' if what == 'phi0' else ''}{r}")
    return phi


def same_step(h: float, h_last) -> bool:
    """``h`` is ``h_last`` up to rounding (``GRID_RTOL``)."""
    return h_last is not None and abs(h - h_last) <= GRID_RTOL * h_last


class _Grid:
    """Block bookkeeping for steps on ``t = t0 + k h``: which row of the tables a step uses.

    The per-step test in the slaves is exact equality (the bipcons master's times); only when
    it fails does :meth:`follows` apply the tolerance, then :meth:`locate` starts a new block.
    """
    __slots__ = ("h", "times", "tl", "nt", "j")

    def __init__(self):
        self.h: float | None = None               # the step of the current block (None: none yet)
        self.times: np.ndarray = np.empty(0)
        self.tl: list[float] = []
        self.nt = 0
        self.j = 0

    def follows(self, t: float, h: float) -> bool:
        """``t, h`` are the next row of the current block up to rounding."""
        j, h_last = self.j, self.h
        return (j + 1 < self.nt and h_last is not None and same_step(h, h_last)
                and abs(t - self.tl[j]) <= grid_tol(t, h_last))

    def locate(self, t0: float, t: float, h: float) -> tuple[np.ndarray, float]:
        """The times of a new block starting at ``t`` and the step it uses (``h``, or the last
        step when ``h`` differs from it by rounding only)."""
        h_last = self.h
        if h_last is not None and same_step(h, h_last):
            h = h_last
        k = round((t - t0) / h)
        if abs(t0 + k * h - t) <= grid_tol(t - t0, h):
            times, self.tl = _block_times(t0, k, h)
        else:  # off the grid: this step alone
            times = np.array([t, t + h])
            self.tl = times.tolist()
        self.h, self.times, self.j = interned(h), times, 0   # h: read every step, one float for all
        self.nt = times.shape[0]                  # for the per-step check
        return times, h


def _block_times(t0: float, k: int, h: float) -> tuple[np.ndarray, list]:
    """The times of the block of grid points ``k .. k + BLOCK`` (read-only) and their list: the
    same for every slave of the process on that grid, so made once per block and shared (the
    slot keeps only the latest block of each grid)."""
    slot = shared(("block times", t0, h), lambda: [None])
    last = slot[0]
    if last is None or last[0] != k:
        times = t0 + (k + np.arange(BLOCK + 1)) * h
        times.flags.writeable = False
        last = slot[0] = (k, times, times.tolist())
    return last[1], last[2]


# --------------------------------------------------------------------------- leader
class Leader(ArraySlave):
    """Leader ``x0' = A x0 + B u0``, ``u0 = theta0^T phi0(t)`` (unknown to the followers)."""
    __slots__ = ("_o", "_p", "_theta0", "_phi", "_X", "_states", "_grid", "_h", "_map", "_outputs")

    description = "bipcons leader: x0' = A x0 + B theta0^T phi0(t)"

    def declare(self):
        n, m, r = (self.CONFIG[k] for k in ("n", "m", "r"))
        self.parameter("A", (n, n), -np.eye(n), "state matrix")
        self.parameter("B", (n, m), 0.0, "input matrix")
        self.parameter("theta0", (r, m), 0.0, "u0 = theta0^T phi0(t)")
        self.parameter("x0_init", (n,), 0.0, "x0(t0)")
        self.string_parameter("phi0", _default_phi(r),
                              "the regressor phi0(t): JSON list of r bipcons profiles")
        self._o = self.output("x0", (n,), "leader state")

    def compile(self):
        n, m, r = (self.CONFIG[k] for k in ("n", "m", "r"))
        self._p = params_only(A=self.value("A"), B=self.value("B"))
        self._theta0 = self.value("theta0").reshape(r, m)
        self._phi = _phi_profiles(self.string("phi0"), r, self.instance_name)
        self._X = np.ones(n + 1)                 # [x0; 1]: a step is one affine map
        self._X[:n] = self.value("x0_init").reshape(n)
        self._states = None                      # [x0; 1] after each step of the block
        self._grid = _Grid()
        self._h = None

    def initial_outputs(self, t0):
        n = self.CONFIG["n"]
        self._v[self._o:self._o + n] = self._X[:n].tolist()

    def step(self, t, h):
        g = self._grid
        j = g.j
        if (h != g.h or j + 1 >= g.nt or t != g.tl[j]) and not g.follows(t, h):
            if self._states is not None:         # the state reached: the last step taken
                self._X = self._states[g.j - 1].copy()
            times, h = g.locate(self._t0, t, h)
            n = self.CONFIG["n"]
            if h != self._h:
                self._map = LeaderMap.build(self._p, n, self.CONFIG["m"], h)
                self._h = h
            u0 = dy.regress(self._theta0, pf.evaluate_vector(self._phi, times))
            T = np.zeros((times.shape[0] - 1, n + 1, n + 1))
            T[:, :n, :n] = self._map.Ad
            T[:, :n, n] = self._map.drive(u0)
            T[:, n, n] = 1.0
            # the whole block at once (the leader has no inputs): the same products, in the
            # same order, as one step at a time
            S = np.empty((T.shape[0], n + 1))
            x = self._X
            for i in range(T.shape[0]):
                T[i].dot(x, S[i])
                x = S[i]
            self._states = S
            self._outputs = S[:, :n].tolist()
            j = 0
        g.j = j + 1
        n = len(self._outputs[j])
        self._v[self._o:self._o + n] = self._outputs[j]


# --------------------------------------------------------------------------- plant
class Plant(ArraySlave):
    """Follower plant ``x' = A x + B u + E f``, ``y = C x`` (``x`` is published for logging)."""
    __slots__ = ("_i", "_o", "_ni", "_no", "_p", "_V", "_V2", "_h", "_T")

    description = "bipcons plant: x' = A x + B u + E f, y = C x"

    def declare(self):
        n, m, p, q = (self.CONFIG[k] for k in ("n", "m", "p", "q"))
        self.parameter("A", (n, n), -np.eye(n), "state matrix")
        self.parameter("B", (n, m), 0.0, "input matrix")
        self.parameter("C", (p, n), 0.0, "output matrix")
        self.parameter("E", (n, q), 0.0, "fault matrix")
        self.parameter("x_init", (n,), 0.0, "x(t0)")
        self._i = self.input("u", (m,), "control input (held over a step)")
        self.input("f", (q,), "actuator fault (held over a step)")
        self._o = self.output("y", (p,), "measured output")
        self.output("x", (n,), "state (for logging)")
        self._ni, self._no = m + q, p + n

    def compile(self):
        n, p = self.CONFIG["n"], self.CONFIG["p"]
        self._p = params_only(A=self.value("A"), B=self.value("B"), C=self.value("C"),
                              E=self.value("E"))
        self._V = np.zeros(p + n + self._ni)     # [y; x; u; f]: outputs first, as declared
        self._V[p:p + n] = self.value("x_init").reshape(n)
        self._V2 = self._V.copy()
        self._h = None

    def initial_outputs(self, t0):
        n, p = self.CONFIG["n"], self.CONFIG["p"]
        x = self._V[p:p + n]
        self._V[:p] = dy.output(self._p, x[None])[0]
        self._v[self._o:self._o + self._no] = self._V[:p + n].tolist()

    def step(self, t, h):
        V, Vn = self._V, self._V2
        no = self._no
        if h != self._h and not same_step(h, self._h):
            c = self.CONFIG
            M = PlantMap.build(self._p, c["n"], c["m"], c["q"], h).M   # [y+; x+] from [x; u; f]
            T = np.zeros((V.shape[0], V.shape[0]))
            T[:no, c["p"]:] = M
            T[no:, no:] = np.eye(self._ni)                           # u, f held
            self._T = shared_array(T)     # identical plants: one matrix (read-only) for all
            self._h = interned(h)         # read every step: one float for all
        V[no:] = self._v[self._i:self._i + self._ni]
        self._T.dot(V, Vn)   # ndarray.dot: np.dot without its dispatch (0.2 us less a call)
        self._V, self._V2 = Vn, V
        self._v[self._o:self._o + no] = Vn.tolist()[:no]


# --------------------------------------------------------------------------- signal source
class Source(ArraySlave):
    """Exogenous signals ``s(t)`` (the plants' faults in an exported system), sampled at the
    communication points: after a step to ``t_b`` the outputs are ``s(t_b)``, so whatever they
    drive holds ``s(t_k)`` over ``[t_k, t_k + h]``, as bipcons' fault manipulator does."""
    __slots__ = ("_o", "_prof", "_grid", "_S")

    description = "bipcons signal source: s(t) from bipcons profiles, sampled at the communication points"

    def declare(self):
        n = self.CONFIG["n"]
        self.string_parameter("profiles", _default_phi(n),
                              "the signals s(t): JSON list of n bipcons profiles")
        self._o = self.output("s", (n,), "signal values at the communication point")

    def compile(self):
        self._prof = _phi_profiles(self.string("profiles"), self.CONFIG["n"], self.instance_name,
                                   what="profiles")
        self._grid = _Grid()

    def initial_outputs(self, t0):
        n = self.CONFIG["n"]
        self._v[self._o:self._o + n] = pf.evaluate_vector(self._prof, np.array([t0]))[0].tolist()

    def step(self, t, h):
        g = self._grid
        j = g.j
        if (h != g.h or j + 1 >= g.nt or t != g.tl[j]) and not g.follows(t, h):
            times, _ = g.locate(self._t0, t, h)
            self._S = pf.evaluate_vector(self._prof, times).tolist()
            j = 0
        g.j = j + 1
        n = self.CONFIG["n"]
        self._v[self._o:self._o + n] = self._S[j + 1]


# --------------------------------------------------------------------------- follower
class Follower(ArraySlave):
    """Follower i: intermediate observer, leader observer, adaptive laws and control law.

    Inputs ``y`` (own plant), ``x0`` (leader; read only through ``g_i`` in the distributed
    form), ``xh_nb<j>`` (and ``xh0_nb<j>``, distributed) for the j-th in-neighbour slot with
    weight ``a_nb[j] = a_ij``. Outputs ``u``, ``xh, fh, xh0, theta_hat, c``.

    Timing: ``xh, fh, xh0, theta_hat, c`` are computed at the end of each step from the new
    state. ``u(t_k)`` has direct feedthrough from the ``xh_nb`` inputs: it is recomputed from the
    state at ``t_k`` and the inputs held when it is first read (``fmi2GetReal``) after a step,
    then latched until the next step, and the observer integrates over ``[t_k, t_k + h]`` with
    exactly that ``u``, which is the value the master gave the plant, whatever its order:

    * bipcons' master sets the neighbour inputs, then reads ``u``: ``u(t_k)`` from the
      neighbours' ``xh(t_k)`` (the declared feedthrough honoured);
    * a plain Jacobi master (libcosim, ecos) reads ``u`` right after the step, then sets the new
      inputs: ``u(t_k)`` from the neighbours' ``xh(t_{k-1})`` held, and the observer uses that
      same ``u`` (the new ``y``, ``x0`` and ``xh_nb`` inputs are still taken for the step);
    * ``u`` not read since the last step: computed from the inputs held at ``do_step``;
    * later reads of ``u`` before the next step (an observer, a second master pass) return the
      latched value, so no reader can change what the step uses.

    ``u_sampling = "recomputed"`` restores the earlier rule (``u`` recomputed from the inputs
    held at ``fmi2DoStep``), to reproduce what a plain Jacobi master made of it.
    """
    __slots__ = ("_i", "_o", "_lay", "_p", "_phi", "_map", "_V", "_V_next", "_c", "_grid", "_input_range",
                 "_work_inputs", "_work_u", "_u_out", "_k1_phi", "_c_index", "_n_out", "_n_r_phi", "_simpson",
                 "_m", "_u_map", "_blocks", "_Z", "_maps", "_c_max")

    description = "bipcons follower: observers, adaptive laws and control law (SPEC 3-5)"

    @classmethod
    def feedthrough(cls, config):
        # u_i = -c K1 phi_i + ..., phi_i uses the neighbours' xh_j sampled at the same instant:
        # the control is computed when the inputs are set (sample, compute, hold), not from the
        # previous step's inputs, which would add one step of delay per graph edge (on the
        # paper's cyclic graph that compounds to ~20 steps of lag behind the leader).
        return {"u": ("xh_nb",)}

    def declare(self):
        c = self.CONFIG
        n, m, p, q, r, k = (c[key] for key in ("n", "m", "p", "q", "r", "k"))
        self.parameter("A", (n, n), -np.eye(n), "state matrix")
        self.parameter("B", (n, m), 0.0, "input matrix")
        self.parameter("C", (p, n), 0.0, "output matrix")
        self.parameter("E", (n, q), 0.0, "fault matrix")
        self.parameter("Lbar", (n, p), 0.0, "observer gain (Theorem 1)")
        self.parameter("P1", (n, n), np.eye(n), "controller matrix (Theorem 2)")
        self.parameter("P2", (n, n), np.eye(n), "leader-observer matrix (Theorem 2)")
        for name, start, what in (("iota", 1.0, "K = iota E^T"), ("varrho", 1.0, "K1 = varrho B^T P1"),
                                  ("rho", 0.0, "leader-observer gain"), ("tau1", 0.0, "adaptive rate of th"),
                                  ("alpha1", 0.0, "leakage of th"), ("tau2", 0.0, "adaptive rate of c"),
                                  ("d", 1.0, "partition gauge d_i (+1 or -1)"),
                                  ("g", 0.0, "pinning gain g_i")):
            self.parameter(name, (), start, what)
        self.parameter("a_nb", (k,), 1.0, "a_ij of the in-neighbour slots (edge j -> i)")
        self.parameter("xh_init", (n,), 0.0, "xh(t0)")
        self.parameter("zh_init", (q,), 0.0, "zh(t0)")
        self.parameter("xh0_init", (n,), 0.0, "xh0(t0)")
        self.parameter("theta_hat_init", (r, m), 0.0, "theta_hat(t0)")
        self.parameter("c_init", (), 1.0, "c(t0) > 0")
        self.parameter("c_max", (), 0.0, "cap of c (projection: c stays at c_max while the law "
                       "would raise it); 0: no cap, the paper's law")
        self.string_parameter("phi0", _default_phi(r),
                              "the regressor phi0(t): JSON list of r bipcons profiles")
        self.string_parameter("observer_sign", "stable",
                              "'stable' (+ rho B B^T P2 eps, default) or 'paper' (printed sign)")
        self.string_parameter("u_sampling", "latched",
                              "'latched' (default: the step uses the u first read after the last "
                              "step) or 'recomputed' (u recomputed from the inputs held at "
                              "fmi2DoStep, the earlier rule: under a plain Jacobi master the "
                              "plant and the observer then hold different u)")
        self._i = self.input("y", (p,), "own plant's output")
        self.input("x0", (n,), "leader state")
        for j in range(k):
            self.input(f"xh_nb{j + 1}", (n,), f"xh of in-neighbour slot {j + 1}")
        if c["distributed"]:
            for j in range(k):
                self.input(f"xh0_nb{j + 1}", (n,), f"xh0 of in-neighbour slot {j + 1}")
        self._o = self.output("u", (m,), "control input")
        self.output("xh", (n,), "state estimate")
        self.output("fh", (q,), "fault estimate")
        self.output("xh0", (n,), "leader-state estimate")
        self.output("theta_hat", (r, m), "leader-input parameter estimate")
        self.output("c", (), "adaptive coupling gain")
        self._lay = FollowerLayout(n, m, p, q, r, k, c["distributed"])

    def compile(self):
        c, val = self.CONFIG, self.value
        r = c["r"]
        sign = self.string("observer_sign")
        sampling = self.string("u_sampling")
        if sampling not in ("latched", "recomputed"):
            raise ValueError(f"{self.instance_name}: parameter u_sampling = {sampling!r}; "
                             "expected 'latched' or 'recomputed'")
        self._latch = sampling == "latched"
        self._p = dy.make_params(
            val("A"), val("B"), val("C"), val("E"), val("Lbar"), val("P1"), val("P2"),
            iota=val("iota"), varrho=val("varrho"), rho=val("rho"), tau1=val("tau1"),
            alpha1=val("alpha1"), tau2=val("tau2"), observer_sign=sign,
            c_max=self._cap(float(val("c_max")), float(val("c_init"))))
        self._phi = _phi_profiles(self.string("phi0"), r, self.instance_name)
        L = self._lay
        M = self._map = FollowerMap(self._p, L, a_nb=val("a_nb").reshape(c["k"]), g=val("g"),
                                    d=val("d"))
        V = np.zeros(M.ne)                       # [X; W; scratch], see maps.FollowerMap
        V[L.xh] = val("xh_init").ravel()
        V[L.zh] = val("zh_init").ravel()
        V[L.xh0] = val("xh0_init").ravel()
        V[L.th] = val("theta_hat_init").ravel()
        self._V, self._V_next = V, V.copy()     # a step maps one into the other
        self._c = float(val("c_init"))
        self._grid = _Grid()
        m = L.m
        # the layout constants below are the same for every follower of this model: interned,
        # one object each for all of them (see base.shared)
        self._input_range = interned((self._i, self._i + (L.inputs.stop - L.inputs.start)))
        self._work_inputs = interned(L.inputs)    # where the inputs sit in V
        self._work_u = interned(L.u)              # where u sits in V (the u the step uses)
        self._u_out = interned(slice(0, m))       # u in Z
        self._k1_phi = interned(M.k1)             # K1 phi in Z
        self._c_index = M.c_index                 # c in Z
        self._n_out = L.n_out
        self._n_r_phi = M.nr
        sc = M.scratch
        # where R phi at t_a, at the midpoint and at t_b sit in Z (Simpson's rule on c)
        self._simpson = interned((sc.start, sc.start + M.nr, M.rphi.start))
        self._c_max = interned(self._p.c_max)     # the cap (inf: none), read every step
        self._m = m
        self._u_map: np.ndarray                   # the rows of u0 and K1 phi, on V (initial_outputs)
        self._blocks = None                       # (TR it was made for, table buffers, the steps' maps)
        self._Z = np.empty(M.nz)                  # the outputs at t_b, before they are listed

    def _cap(self, c_max: float, c_init: float) -> float | None:
        """The parameter ``c_max`` as :func:`dynamics.make_params` takes it (0: ``None``)."""
        if c_max == 0:
            return None
        if not c_max >= c_init:
            raise ValueError(f"{self.instance_name}: parameter c_max = {c_max:g} must be 0 (no cap) "
                             f"or >= c_init = {c_init:g}")
        return c_max

    def _emit(self, O):
        """Outputs at t0 from ``V`` and the output map ``O`` (u included)."""
        Z = O @ self._V
        c = self._c
        Z[self._u_out] -= c * Z[self._k1_phi]
        Z[self._c_index] = c
        self._V[self._work_u] = Z[self._u_out]
        self._v[self._o:self._o + self._n_out] = Z[:self._n_out].tolist()

    def initial_outputs(self, t0):
        V = self._V
        V[self._work_inputs] = self._v[self._input_range[0]:self._input_range[1]]
        O = self._map.outputs_at(pf.evaluate_vector(self._phi, np.array([t0]))[0])
        self._u_map = np.ascontiguousarray(O[self._map.u_rows])
        self._emit(O)

    def refresh_feedthrough(self):
        """``u(t_k) = u0(phi0(t_k)) - c K1 phi`` from the state and the inputs just set."""
        V = self._V
        V[self._work_inputs] = self._v[self._input_range[0]:self._input_range[1]]
        w = self._u_map.dot(V).tolist()
        c, m = self._c, self._m
        if m == 1:                                # one element: no list, no array conversion
            u0 = w[0] - c * w[1]
            V[self._work_u.start] = u0
            self._v[self._o] = u0
            return
        u = [w[i] - c * w[m + i] for i in range(m)]
        V[self._work_u] = u
        self._v[self._o:self._o + m] = u

    def refresh_inputs(self):
        """The inputs just set, ``u`` as latched (what the plant was given)."""
        self._V[self._work_inputs] = self._v[self._input_range[0]:self._input_range[1]]

    def _block_tables(self, M: FollowerMap, times: np.ndarray) -> list:
        """The per-step matrices of a block: entry ``j`` is ``(TR[j], O[j + 1], Ou[j + 1])``, what
        step ``j`` reads, in one list of tuples (indexing a list makes no array view; one list and
        one tuple per step rather than three lists: fewer objects, fewer cache lines at N = 200).
        A whole block is written into buffers and the list made once per step size (a new block
        overwrites them: the previous block is done with by then)."""
        phi = pf.evaluate_vector(self._phi, times)
        if times.shape[0] != BLOCK + 1:                       # a step off the grid
            return _step_list(M.tables(phi))
        if self._blocks is None or self._blocks[0] is not M.TR:
            bufs = M.table_buffers(BLOCK + 1)
            self._blocks = (M.TR, bufs, _step_list(bufs))
        M.tables(phi, out=self._blocks[1])
        return self._blocks[2]

    def step(self, t, h):
        # the inputs are in V already: copied by refresh_feedthrough/refresh_inputs when set
        g = self._grid
        j = g.j
        if (h != g.h or j + 1 >= g.nt or t != g.tl[j]) and not g.follows(t, h):
            M = self._map
            times, h = g.locate(self._t0, t, h)
            if h != M.h:
                M.set_step(h)
            self._maps = self._block_tables(M, times)
            j = 0
        g.j = j + 1
        h = g.h                                  # the tabulated step (h up to rounding)
        V, Vn = self._V, self._V_next
        T, O, Ou = self._maps[j]
        T.dot(V, Vn)                             # [X(t_b); W; R phi(t_a); R phi(t_mid)]
        self._V, self._V_next = Vn, V
        Z = O.dot(Vn, self._Z).tolist()          # outputs at t_b (u provisional)
        ia, im, ib = self._simpson
        if self._n_r_phi == 1:
            ra, rm, rb = Z[ia], Z[im], Z[ib]
            dc = ra * ra + 4.0 * rm * rm + rb * rb
        else:
            nr = self._n_r_phi
            dc = sum(Z[i] ** 2 + 4.0 * Z[k] ** 2 + Z[l] ** 2 for i, k, l in zip(
                range(ia, ia + nr), range(im, im + nr), range(ib, ib + nr)))
        c = self._c + h / 6.0 * dc                # Simpson's rule for c
        if c > self._c_max:                       # the cap, by projection (gains.c_max)
            c = float(dy.cap_gain(self._p, c))
        self._c = c
        Z[self._c_index] = c
        o, m = self._o, self._m
        self._v[o + m:o + self._n_out] = Z[m:self._n_out]
        self._u_map = Ou
        # u(t_b) needs the inputs sampled at t_b: computed when they are set (or, if the master
        # sets none, from the held ones before the next get or step)
        self._dirty = True


def _step_list(tables) -> list:
    """``[(TR[j], O[j + 1], Ou[j + 1]) for j]``: the maps of each step of a block, from the tables
    ``(TR, O, Ou)`` of :meth:`FollowerMap.tables` (B, B + 1 and B + 1 entries)."""
    TR, O, Ou = tables
    return list(zip(TR, O[1:], Ou[1:]))


# --------------------------------------------------------------------------- benchmark floor
class Null(ArraySlave):
    """Does nothing: ``n_in`` inputs, ``n_out`` outputs (the first ``n_ft`` with direct
    feedthrough from every input), an empty step: the benchmark floor.

    Same base class, hence the same value store and get/set code as the real slaves.
    """

    description = "bipcons benchmark floor: same I/O plumbing, empty do_step"

    @classmethod
    def feedthrough(cls, config):
        return {"ft": ("in",)} if config.get("n_ft") else {}

    def declare(self):
        c = self.CONFIG
        self.input("in", (c["n_in"],))
        if c.get("n_ft"):
            self.output("ft", (c["n_ft"],))
        self.output("out", (c["n_out"] - c.get("n_ft", 0),))

    def step(self, t, h):
        pass
