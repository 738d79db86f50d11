"""A scenario's settings mapped onto the LMIs of :mod:`bipcons.lmi`, written once.

:func:`design_settings` resolves ``[gains.design]`` (its defaults, ``c_n = min c_i(0)``, ``W1``
as a matrix); :func:`design_observer` and :func:`design_controller` pose Theorems 1 and 2 with a
scenario's matrices, gains and those settings. The scenario loader (for gains given as
``"design"``, :func:`design_given`) and :func:`bipcons.api.design` both call them, so the two
cannot pose different problems. cvxpy is imported only when a design runs.
"""

from __future__ import annotations

import numpy as np

from .errors import DesignError
from .fieldpath import FieldError
from .schema import DesignT, GainsT
from .validate import frozen, spd

__all__ = ["design_settings", "design_observer", "design_controller", "design_given"]


def design_settings(table: DesignT | None, m: int, c0: np.ndarray) -> dict:
    """The scalars of the LMI design: ``[gains.design]`` (``None``: all defaults) resolved for
    ``m`` inputs and the start gains ``c0``."""
    s = table or DesignT()
    c_n = float(c0.min()) if s.c_n is None else s.c_n
    W1 = s.W1 * np.eye(m) if not isinstance(s.W1, np.ndarray) else s.W1
    spd("gains.design.W1", W1, m, f"m = {m} from agents.B")
    return {"gamma": s.gamma, "beta": s.beta, "alpha": s.alpha, "eps": s.eps, "c_n": c_n,
            "beta1": s.beta1, "W1": frozen(np.asarray(W1, dtype=float)), "alpha_c": s.alpha_c,
            "objective": s.objective}


def design_observer(A, C, E, iota: float, s: dict):
    """Theorem 1 (``Lbar``) at the scalars ``s`` of :func:`design_settings`."""
    from . import lmi  # cvxpy: only when a gain is designed
    return lmi.design_observer(A, C, E, iota, gamma=s["gamma"], beta=s["beta"], alpha=s["alpha"],
                               eps=s["eps"])


def design_controller(A, B, rho: float, s: dict, *, objective: str):
    """Theorem 2 (``P1``, ``P2``) at the scalars ``s`` of :func:`design_settings`."""
    from . import lmi
    return lmi.design_controller(A, B, c_n=s["c_n"], beta1=s["beta1"], W1=s["W1"], rho=rho,
                                 alpha=s["alpha_c"], eps=s["eps"], objective=objective)


def design_given(t: GainsT, A, B, C, E, c0: np.ndarray, s: dict) -> tuple[dict, dict]:
    """The gains of a scenario file given as ``"design"``, designed: ``({"Lbar", "P1", "P2"},
    provenance)``; a failure is a :class:`~bipcons.fieldpath.FieldError` at the gain."""
    want = {k: isinstance(getattr(t, k), str) for k in ("Lbar", "P1", "P2")}
    out = {k: getattr(t, k) for k in want}
    source: dict = {k: "given" for k in want}
    if not any(want.values()):
        return out, source
    if want["Lbar"]:
        try:
            with np.errstate(all="ignore"):   # extreme scalars: the certificate check decides
                res = design_observer(A, C, E, t.iota, s)
        except (DesignError, ValueError, ArithmeticError) as e:  # Infeasible-, AssumptionError
            raise FieldError("gains.Lbar", str(e)) from None
        out["Lbar"], source["Lbar"] = res.Lbar, res.to_dict()
    if want["P1"] or want["P2"]:
        where = "gains.P1" if want["P1"] else "gains.P2"
        if c0.min() < s["c_n"]:
            i = int(np.argmin(c0))
            raise FieldError("gains.c0", f"c_{i + 1}(0) = {c0[i]:g} is below gains.design.c_n = "
                             f"{s['c_n']:g} (SPEC 5 needs c_i(0) >= c_n)")
        try:
            with np.errstate(all="ignore"):
                res = design_controller(A, B, t.rho, s, objective=s["objective"])
        except (DesignError, ValueError, ArithmeticError) as e:
            raise FieldError(where, str(e)) from None
        for k in ("P1", "P2"):
            if want[k]:
                out[k], source[k] = getattr(res, k), res.to_dict()
    return out, source
