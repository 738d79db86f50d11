"""Step maps of the leader, plant and follower, compiled from the :mod:`dynamics` functions.

Over one communication step ``[t_a, t_b]`` (``h = t_b - t_a``) every input an FMU receives is
held (zero-order hold, SPEC section 8). What each FMU integrates, and how:

plant     ``x' = A x + B u + E f`` with ``u, f`` held: exact (ZOH) discretisation,
          ``[y+; x+] = [C Ad, C Bd, C Fd; Ad, Bd, Fd] [x; u; f]``.
leader    ``x0' = A x0 + B u0(t)``, ``u0 = theta0^T phi0(t)`` known in closed form: exact for an
          input linear over the step (first-order hold; local error O(h^3) only from the
          curvature of ``u0``).
follower  the state ``X = [xh, zh, xh0, th]`` and the gain ``c``, held inputs
          ``W = [u, y, x0, xh_nb.., xh0_nb..]`` (``u`` is the follower's own output at ``t_a``):
          * intermediate observer (``xh, zh``; linear in ``X, W``): exact ZOH discretisation;
          * leader observer and adaptive law (``xh0, th``; bilinear in ``phi0(t)`` and the
            state): Heun's method (2nd order) with ``phi0`` at both ends of the step;
          * ``c`` (quadratic in the local error ``phi_i``): Simpson's rule with ``phi_i`` at
            both ends and the middle of the step;
          * outputs at ``t_b``: ``xh, fh, xh0, th, c``; and ``u(t_b) = -c K1 phi - Ebar fh +
            d th^T phi0(t_b)`` once the inputs sampled at ``t_b`` are known (direct
            feedthrough from the neighbours' ``xh``, see :class:`~.slaves.Follower`).

All of it is *derived by probing* the dynamics functions (:func:`numerics.affine`, verified at
random points): the equations live only in :mod:`dynamics`. Because ``phi0`` enters bilinearly,
one Heun step is ``X+ = T(phi0(t_a), phi0(t_b)) [X; W]`` with ``T`` a fixed linear combination
of precomputed matrices, weighted by the monomials ``[1, phi0(t_b)] (x) [1, phi0(t_a)]``. The
FMU evaluates ``phi0`` and those combinations for a block of communication points at once
(vectorised), so a step costs a handful of small matrix-vector products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._deps import dynamics as dy
from .numerics import StructureError, affine, foh, matmul_rows, quadratic_factor, zoh

__all__ = ["params_only", "PlantMap", "LeaderMap", "FollowerLayout", "FollowerMap"]


def params_only(**mats) -> "dy.Params":
    """A :class:`dynamics.Params` carrying only the given fields (the rest ``None``)."""
    fields = {f: None for f in dy.Params._fields}
    fields.update(mats)
    return dy.Params(**fields)


# --------------------------------------------------------------------------- plant
@dataclass(frozen=True)
class PlantMap:
    """``[y+; x+] = M [x; u; f]`` for a step of length ``h`` (and ``y = C x`` at the start)."""

    M: np.ndarray
    C: np.ndarray

    @classmethod
    def build(cls, p: "dy.Params", n: int, m: int, q: int, h: float) -> "PlantMap":
        def rhs(v):
            return dy.plant_rhs(p, v[None, :n], v[None, n:n + m], v[None, n + m:])
        J = affine(rhs, n + m + q, name="plant_rhs")
        C = affine(lambda v: dy.output(p, v[None]), n, name="output")
        Ad, Bd = zoh(J[:, :n], J[:, n:], h)
        return cls(M=np.vstack([C @ np.hstack([Ad, Bd]), np.hstack([Ad, Bd])]), C=C)


# --------------------------------------------------------------------------- leader
@dataclass(frozen=True)
class LeaderMap:
    """``x0+ = Ad x0 + G0 u0(t_a) + G1 (u0(t_b) - u0(t_a))`` (first-order hold, exact for linear u0)."""

    Ad: np.ndarray
    G0: np.ndarray
    G1: np.ndarray

    @classmethod
    def build(cls, p: "dy.Params", n: int, m: int, h: float) -> "LeaderMap":
        J = affine(lambda v: dy.leader_rhs(p, v[:n], v[n:]), n + m, name="leader_rhs")
        Ad, G0, G1 = foh(J[:, :n], J[:, n:], h)
        return cls(Ad=Ad, G0=G0, G1=G1)

    def drive(self, u0: np.ndarray) -> np.ndarray:
        """The input terms ``b_k`` of ``x_{k+1} = Ad x_k + b_k`` for ``u0`` at points k = 0..B."""
        return u0[:-1] @ self.G0.T + (u0[1:] - u0[:-1]) @ self.G1.T


# --------------------------------------------------------------------------- follower
class FollowerLayout:
    """Index layout of the follower's work vector ``V = [X; W]`` and of its outputs ``Z``.

    ``X = [xh (n), zh (q), xh0 (n), th (r*m, row-major)]``;
    ``W = [u (m), y (p), x0 (n), xh_nb (k*n), xh0_nb (k*n, distributed only)]``.
    ``Z = [u (m), xh (n), fh (q), xh0 (n), th (r*m), c (1) | K1 phi (m), R phi (nr)]``; the part
    before ``|`` is the FMU's output vector, in the order of its output variables.
    """

    def __init__(self, n, m, p, q, r, k, distributed):
        self.n, self.m, self.p, self.q, self.r, self.k = n, m, p, q, r, k
        self.distributed = bool(distributed)
        o = 0

        def take(size):
            nonlocal o
            s = slice(o, o + size)
            o += size
            return s
        self.xh, self.zh, self.xh0, self.th = take(n), take(q), take(n), take(r * m)
        self.nx = o
        self.u, self.y, self.x0 = take(m), take(p), take(n)
        self.xh_nb = take(k * n)
        self.xh0_nb = take(k * n if distributed else 0)
        self.nv = o
        self.inputs = slice(self.y.start, self.nv)   # what the master sets (all but u)
        self.obs = slice(0, n + q)                   # the intermediate observer's states
        self.lead = slice(self.xh0.start, self.nx)   # leader observer + adaptive law
        self.n_out = m + n + q + n + r * m + 1

    def unpack(self, V):
        """The dynamics-function arguments (stacks of one) viewed from ``V``."""
        n, r, m, k = self.n, self.r, self.m, self.k
        return dict(
            xh=V[None, self.xh], zh=V[None, self.zh], xh0=V[None, self.xh0],
            th=V[self.th].reshape(1, r, m), u=V[None, self.u], y=V[None, self.y], x0=V[self.x0],
            xh_src=V[self.xh_nb].reshape(k, n),
            xh0_src=V[self.xh0_nb].reshape(k, n) if self.distributed else None)


class _FollowerFunctions:
    """The follower's dynamics functions (SPEC 3-5) on the flat vector ``V`` of its layout,
    with its own edges as a one-row CSR: what :class:`FollowerMap` probes."""

    def __init__(self, p, lay: FollowerLayout, *, a_nb, g, d):
        self.p, self.L = p, lay
        k = lay.k
        self.ptr = np.array([0, k], dtype=np.int64)
        self.idx = np.arange(k, dtype=np.int64)
        self.w = np.asarray(a_nb, dtype=float).reshape(k)
        self.g = np.array([float(g)])
        self.dd = np.array([float(d)])

    def obs(self, V):
        a = self.L.unpack(V)
        dxh, dzh = dy.observer_rhs(self.p, a["xh"], a["zh"], a["u"], a["y"])
        return np.concatenate([dxh.ravel(), dzh.ravel()])

    def eps(self, a):
        if self.L.distributed:
            return dy.leader_error_distributed(self.ptr, self.idx, self.w, self.g, a["x0"],
                                               a["xh0"], a["xh0_src"])
        return dy.leader_error_central(a["x0"], a["xh0"])

    def lead(self, V, phi0):
        a = self.L.unpack(V)
        dxh0, dth = dy.leader_observer_rhs(self.p, a["xh0"], a["th"], phi0, self.eps(a))
        return np.concatenate([dxh0.ravel(), dth.ravel()])

    def local(self, V):
        a = self.L.unpack(V)
        return dy.local_error(self.ptr, self.idx, self.w, self.g, self.dd, a["xh"], a["xh_src"],
                              a["xh0"])

    def control(self, V, phi0, c):
        a = self.L.unpack(V)
        fh = dy.fault_estimate(self.p, a["xh"], a["zh"])
        return dy.control_law(self.p, np.array([c]), self.local(V), fh, self.dd, a["th"],
                              phi0).ravel()


class FollowerMap:
    """The compiled follower step (see the module docstring); :meth:`set_step` fixes ``h``.

    Attributes
    ----------
    TR : (M, ne, ne)
        Monomial-weighted stack on the work vector ``V = [X; W; scratch]`` (``ne = nv + 2 nr``):
        ``sum_ij mono_ij TR[ij] @ V`` gives ``[X(t_b); W; R phi(t_a); R phi(t_mid)]``.
    O : (r + 1, nz, ne)
        ``sum_i [1, phi0(t_b)]_i O[i] @ V+`` gives ``Z`` (u still lacking ``-c K1 phi``), then
        ``R phi(t_b)`` and the scratch entries.
    """

    def __init__(self, p, lay: FollowerLayout, *, a_nb, g, d):
        self.lay = lay
        fn = _FollowerFunctions(p, lay, a_nb=a_nb, g=g, d=d)
        rng = np.random.default_rng(7)        # the probes' random check points
        self._G_obs = self._probe_observer(fn)
        self._G_lead = self._probe_leader(fn, rng)
        # -- adaptive gain: dc = ||R phi||^2, probed as a quadratic form of V
        self._R = R = quadratic_factor(lambda V: dy.adaptive_gain_rhs(p, fn.local(V))[0],
                                       lay.nv, name="adaptive_gain_rhs")
        self.nr = R.shape[0]
        self.h: float | None = None
        self.TR: np.ndarray = np.empty((0, 0, 0))   # set_step fills it
        self._assemble_outputs(fn, rng)

    def _probe_observer(self, fn) -> np.ndarray:
        """The intermediate observer: linear in V; exact ZOH in (xh, zh), everything else held."""
        L = self.lay
        G = affine(fn.obs, L.nv, name="observer_rhs")
        if np.any(G[:, L.lead] != 0):
            raise StructureError("observer_rhs depends on the leader-observer states; the "
                                 "follower step map assumes the two are decoupled")
        return G

    def _probe_leader(self, fn, rng) -> list:
        """Leader observer + adaptive law: ``lead(V, phi) = (G0 + sum_i phi_i Gi) V``."""
        L = self.lay
        nv, r = L.nv, L.r
        zero, basis_phi = np.zeros(r), np.eye(r)
        Gl = [affine(lambda V: fn.lead(V, zero), nv, name="leader_observer_rhs")]
        for i in range(r):
            Gl.append(affine(lambda V, i=i: fn.lead(V, basis_phi[i]), nv,
                             name="leader_observer_rhs") - Gl[0])
        for _ in range(3):
            V, ph = rng.standard_normal(nv), rng.standard_normal(r)
            want = fn.lead(V, ph)
            got = (Gl[0] + sum(ph[i] * Gl[i + 1] for i in range(r))) @ V
            if not np.allclose(got, want, rtol=1e-9, atol=1e-9 * (1 + np.abs(want).max())):
                raise StructureError("leader_observer_rhs is not affine in phi0 (the follower "
                                     "step map assumes it)")
        if np.any(np.array(Gl)[:, :, L.obs] != 0):
            raise StructureError("leader_observer_rhs depends on the intermediate-observer "
                                 "states; the follower step map assumes the two are decoupled")
        return Gl

    def _probe_control(self, fn, rng) -> tuple[list, np.ndarray]:
        """``u = u0(V, phi) - c K1 phi``: u0 = control(c = 0), K1 phi = control(0) - control(1)."""
        L = self.lay
        nv, r = L.nv, L.r
        zero, basis_phi = np.zeros(r), np.eye(r)
        U = [affine(lambda V: fn.control(V, zero, 0.0), nv, name="control_law")]
        for i in range(r):
            U.append(affine(lambda V, i=i: fn.control(V, basis_phi[i], 0.0), nv,
                            name="control_law") - U[0])
        K1phi = U[0] - affine(lambda V: fn.control(V, zero, 1.0), nv, name="control_law")
        for _ in range(3):
            V, ph, c = rng.standard_normal(nv), rng.standard_normal(r), float(rng.uniform(0.5, 3))
            want = fn.control(V, ph, c)
            got = (U[0] + sum(ph[i] * U[i + 1] for i in range(r)) - c * K1phi) @ V
            if not np.allclose(got, want, rtol=1e-9, atol=1e-9 * (1 + np.abs(want).max())):
                raise StructureError("control_law is not of the form u = u_0(phi0) - c K1 phi "
                                     "(affine in phi0 and in c), which the step map assumes")
        return U, K1phi

    def _assemble_outputs(self, fn, rng) -> None:
        """:attr:`O`: the outputs at t_b (u0, xh, fh, xh0, theta_hat, c, K1 phi, R phi) and
        the scratch entries, as maps of the work vector."""
        L = self.lay
        n, m, q, r, nv, nr = L.n, L.m, L.q, L.r, L.nv, self.nr
        U, K1phi = self._probe_control(fn, rng)
        Fh = affine(lambda V: dy.fault_estimate(fn.p, L.unpack(V)["xh"], L.unpack(V)["zh"]),
                    nv, name="fault_estimate")
        nzo = L.n_out + m + nr
        O = np.zeros((r + 1, nzo, nv))
        o = 0
        O[:, o:o + m] = np.array(U)
        o += m
        O[0, o:o + n, L.xh] = np.eye(n)
        o += n
        O[0, o:o + q] = Fh
        o += q
        O[0, o:o + n, L.xh0] = np.eye(n)
        o += n
        O[0, o:o + r * m, L.th] = np.eye(r * m)
        o += r * m
        self.c_index = o          # zero row; the FMU writes c there
        o += 1
        self.k1 = slice(o, o + m)
        O[0, self.k1] = K1phi
        o += m
        self.rphi = slice(o, o + nr)
        O[0, self.rphi] = self._R
        o += nr
        # the work vector carries 2 nr scratch entries (R phi at t_a and at the midpoint, written
        # by the step map): Z copies them so one list holds all a step needs
        self.ne = ne = nv + 2 * nr
        self.scratch = slice(o, o + 2 * nr)
        Oe = np.zeros((r + 1, o + 2 * nr, ne))
        Oe[:, :o, :nv] = O
        Oe[0, self.scratch, nv:] = np.eye(2 * nr)
        self.O = Oe
        self._O_varying = _varying_rows(Oe)
        self.nz = Oe.shape[1]
        self.u_rows = np.r_[0:m, self.k1]   # the rows u needs: u0(phi0) and K1 phi

    def set_step(self, h: float) -> None:
        """Discretise for the step length ``h`` (fills :attr:`TR`).

        Rows of ``TR``: ``X(t_b)``, then ``R phi`` at ``t_a`` and at the midpoint (for Simpson's
        rule on ``c``; the midpoint state takes the observer exactly at ``h / 2`` and the slow
        leader-observer states as the mean of both ends).
        """
        L, h = self.lay, float(h)
        nv, r, nr = L.nv, L.r, self.nr
        ob, zs = L.obs, L.lead
        rest = np.ones(nv, dtype=bool)
        rest[ob] = False
        Gl = self._G_lead
        R1 = r + 1
        nz = zs.stop - zs.start
        TR = np.zeros((R1 * R1, L.nx + 2 * nr, nv))
        T0 = TR[0, ob]          # a view: rows of the observer states
        Phi, Gam = zoh(self._G_obs[:, ob], self._G_obs[:, rest], h)
        T0[:, ob] = Phi
        T0[:, rest] = Gam
        # Heun: z+ = z + h/2 (G_a V + G_b V'), V' = V with z + h G_a V in place of z, where
        # G_a = sum_i a_i Gl[i], G_b = sum_j b_j Gl[j], a = [1, phi0(t_a)], b = [1, phi0(t_b)]
        for j in range(R1):
            for i in range(R1):
                T = 0.5 * h * h * (Gl[j][:, zs] @ Gl[i])
                if j == 0:
                    T = T + 0.5 * h * Gl[i]
                if i == 0:
                    T = T + 0.5 * h * Gl[j]
                if i == 0 and j == 0:
                    T[:, zs] += np.eye(nz)
                TR[j * R1 + i, zs] = T
        R = self._R
        a, mid = L.nx, L.nx + nr
        TR[0, a:mid] = R
        # R phi at the midpoint: observer exact at h/2, z as (z_a + z_b) / 2, W held
        Ph2, Gm2 = zoh(self._G_obs[:, ob], self._G_obs[:, rest], 0.5 * h)
        T_half = np.zeros((ob.stop - ob.start, nv))
        T_half[:, ob] = Ph2
        T_half[:, rest] = Gm2
        Wsel = np.zeros((nv, nv))
        Wsel[L.nx:, L.nx:] = np.eye(nv - L.nx)
        Sz = np.zeros((nz, nv))
        Sz[:, zs] = np.eye(nz)
        for q in range(R1 * R1):
            M = 0.5 * R[:, zs] @ TR[q, zs]
            if q == 0:
                M = M + R[:, ob] @ T_half + 0.5 * R[:, zs] @ Sz + R @ Wsel
            TR[q, mid:] = M
        # extended form on the work vector [X; W; scratch]: W held (identity), scratch written
        ne = self.ne
        Te = np.zeros((R1 * R1, ne, ne))
        Te[:, :L.nx, :nv] = TR[:, :L.nx]
        Te[0, L.nx:nv, L.nx:nv] = np.eye(nv - L.nx)
        Te[:, nv:, :nv] = TR[:, L.nx:]
        self.TR = Te
        self._TR_varying = _varying_rows(Te)
        self.h = h

    def outputs_at(self, phi: np.ndarray) -> np.ndarray:
        """The output map ``O(phi0)`` for one value of ``phi0``."""
        a1 = np.concatenate([[1.0], np.asarray(phi, dtype=float)])
        return np.tensordot(a1, self.O, 1)

    def tables(self, phi: np.ndarray, out: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-step maps for ``phi0`` at B + 1 consecutive points: TR (B, ...), O (B + 1, ...)
        and its ``u`` rows Ou (B + 1, 2 m, nv).

        Only the rows that depend on ``phi0`` are computed (the others are ``TR[0]`` and
        ``O[0]``: the product would add exact zeros to them), into ``out`` if given: buffers
        from :meth:`table_buffers` for the same ``B + 1``, whose other rows stay as they are."""
        B1 = phi.shape[0]
        a1 = np.concatenate([np.ones((B1, 1)), phi], axis=1)        # (B + 1, r + 1)
        mono = (a1[1:, :, None] * a1[:-1, None, :]).reshape(B1 - 1, -1)
        TR, O, Ou = self.table_buffers(B1) if out is None else out
        rows, TRv = self._TR_varying
        TR[:, rows] = matmul_rows(mono, TRv).reshape(B1 - 1, rows.shape[0], -1)
        rows, Ov = self._O_varying
        O[:, rows] = matmul_rows(a1, Ov).reshape(B1, rows.shape[0], -1)
        np.take(O, self.u_rows, axis=1, out=Ou)
        return TR, O, Ou

    def table_buffers(self, B1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arrays for :meth:`tables` at ``B1`` points, the rows that do not depend on ``phi0``
        filled in."""
        _, rows, ne = self.TR.shape
        return (np.repeat(self.TR[:1], B1 - 1, axis=0), np.repeat(self.O[:1], B1, axis=0),
                np.empty((B1, self.u_rows.shape[0], ne)))


def _varying_rows(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of a stack ``T[0] + sum_i w_i T[i]`` that depend on the weights (nonzero in some
    ``T[i]``, ``i >= 1``), and those rows of every ``T[i]`` as one ``(M, rows * columns)`` matrix."""
    rows = np.flatnonzero(np.any(T[1:] != 0, axis=(0, 2)))
    return rows, np.ascontiguousarray(T[:, rows]).reshape(T.shape[0], -1)
