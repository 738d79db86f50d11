"""The random and deterministic link models of issue 23: their rules, written once.

A *link* (``"SRC->DST"``) delivers to its receiver, at every base step ``k``, a *mode*
(:meth:`bipcons.orchestrator.manipulators.LinkEffects.modes`): ``a >= 0``, the sample gathered
at step ``k - a``, or ``-1`` (hold: the receiver keeps the value last delivered to it). The
models below say how the modes are drawn; the master
(:class:`~bipcons.orchestrator.manipulators.LinkEffects`) draws them from the run's ``seed``
and applies them, and the analysis forces them. Each model is a frozen dataclass holding its
parameters (validated by the scenario schema, :mod:`bipcons.schema`) with the one function
that applies its rule:

* :class:`DelayPMF`: each sample ``j`` gets a delay ``d_j`` (whole base steps) drawn i.i.d. from
  the pmf when it is sent (inverse CDF of one uniform per sample); it arrives at ``j + d_j``;
* :class:`GilbertElliott`: the channel is a two-state Markov chain per link (good/bad); per base
  step the state first moves (good -> bad with ``p_gb``, bad -> good with ``p_bg``), then the
  delivery of that step is lost with ``loss_good`` or ``loss_bad``; the chain starts in its
  stationary law (bad with ``p_gb / (p_gb + p_bg)``);
* :class:`Schedule`: the link delivers at base steps ``k`` with ``(k - offset) mod period`` in
  ``deliver`` and holds otherwise (TDMA-like, deterministic);
* :class:`Quantizer`: the value sent is quantized, uniformly (``step * round(v / step)``,
  halves to even) or logarithmically (Fu & Xie 2005: levels ``+-u0 * density**i``, ``i`` any
  integer, and 0; ``v > 0`` goes to ``u_i`` with ``u_i / (1 + delta) < v <= u_i / (1 - delta)``,
  ``delta = (1 - density) / (1 + density)``, so ``|q(v) - v| <= delta |v|``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DelayPMF", "GilbertElliott", "Schedule", "Quantizer"]


@dataclass(frozen=True)
class DelayPMF:
    """A probability mass function over whole-step delays: ``((d, p_d), ...)``, increasing d."""

    pmf: tuple

    @property
    def support(self) -> np.ndarray:
        return np.array([d for d, _ in self.pmf], dtype=np.intp)

    @property
    def probabilities(self) -> np.ndarray:
        return np.array([p for _, p in self.pmf], dtype=float)

    @property
    def max(self) -> int:
        """``D``, the largest delay (the FIFO depth a link needs)."""
        return int(self.pmf[-1][0])

    @property
    def mean(self) -> float:
        return float(self.support @ self.probabilities)

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` delays, i.i.d., one uniform each (inverse CDF)."""
        cdf = np.cumsum(self.probabilities)
        idx = np.searchsorted(cdf, rng.random(n), side="right")
        return self.support[np.minimum(idx, len(self.pmf) - 1)]

    def text(self) -> str:
        pmf = ", ".join(f"{d}: {p:g}" for d, p in self.pmf)
        return f"delay pmf {{{pmf}}} steps (mean {self.mean:.4g}, at most {self.max})"

    def to_dict(self) -> dict:
        """As the TOML table ``{d = p_d, ...}`` (keys are strings in TOML)."""
        return {str(d): p for d, p in self.pmf}


@dataclass(frozen=True)
class GilbertElliott:
    """Bursty loss: the two-state (good/bad) Markov chain of Gilbert and Elliott."""

    p_gb: float                 # P(good -> bad) per base step
    p_bg: float                 # P(bad -> good) per base step
    loss_good: float = 0.0      # loss probability in the good state
    loss_bad: float = 1.0       # loss probability in the bad state

    @property
    def stationary_bad(self) -> float:
        """The stationary probability of the bad state, ``p_gb / (p_gb + p_bg)``."""
        return self.p_gb / (self.p_gb + self.p_bg)

    @property
    def loss_rate(self) -> float:
        """The long-run fraction of deliveries lost."""
        b = self.stationary_bad
        return (1 - b) * self.loss_good + b * self.loss_bad

    @property
    def mean_burst(self) -> float:
        """The mean length of a stay in the bad state, ``1 / p_bg`` (the mean burst of losses
        when ``loss_good = 0`` and ``loss_bad = 1``)."""
        return math.inf if self.p_bg == 0 else 1.0 / self.p_bg

    def start(self, rng: np.random.Generator) -> bool:
        """The state before step 0 (True: bad), drawn from the stationary law."""
        return bool(rng.random() < self.stationary_bad)

    def states(self, u: np.ndarray, bad: bool) -> np.ndarray:
        """The states after each transition driven by the uniforms ``u`` (one per base step),
        from ``bad`` before the first: good -> bad iff ``u < p_gb``, bad -> good iff
        ``u < p_bg``. Vectorised: each step's map is constant (both states go to one), the
        identity or the swap; the state is the last constant's value flipped once per swap
        since."""
        to_bad = u < self.p_gb          # the next state from good
        stay_bad = ~(u < self.p_bg)     # the next state from bad
        const = to_bad == stay_bad
        swap = ~const & to_bad
        at = np.arange(len(u))
        last = np.maximum.accumulate(np.where(const, at, -1))
        some = last >= 0
        lc = np.maximum(last, 0)
        base = np.where(some, to_bad[lc], bad)
        flips = np.cumsum(swap)
        flips = flips - np.where(some, flips[lc], 0)
        return base ^ (flips % 2 == 1)

    def lost(self, u: np.ndarray, bad: np.ndarray) -> np.ndarray:
        """Loss of each step's delivery: ``u < loss_bad`` in the bad state, ``u < loss_good``
        in the good one (``u``: one uniform per step, the link's loss stream)."""
        return u < np.where(bad, self.loss_bad, self.loss_good)

    def text(self) -> str:
        return (f"Gilbert-Elliott loss (p_gb {self.p_gb:g}, p_bg {self.p_bg:g}, loss_good "
                f"{self.loss_good:g}, loss_bad {self.loss_bad:g}: loss rate {self.loss_rate:.4g}, "
                f"mean bad stay {self.mean_burst:.4g} steps)")

    def to_dict(self) -> dict:
        return {"model": "gilbert-elliott", "p_gb": self.p_gb, "p_bg": self.p_bg,
                "loss_good": self.loss_good, "loss_bad": self.loss_bad}


@dataclass(frozen=True)
class Schedule:
    """Delivered at base steps ``k`` with ``(k - offset) mod period`` in ``deliver``."""

    period: int
    deliver: tuple
    offset: int = 0

    def open(self, k) -> np.ndarray:
        """Whether the link delivers at base step(s) ``k``."""
        return np.isin((np.asarray(k) - self.offset) % self.period, self.deliver)

    def text(self) -> str:
        return (f"schedule: delivers at k mod {self.period} in {list(self.deliver)}"
                + (f" (k - {self.offset})" if self.offset else ""))

    def to_dict(self) -> dict:
        return {"period": self.period, "deliver": list(self.deliver), "offset": self.offset}


@dataclass(frozen=True)
class Quantizer:
    """``kind = "uniform"`` (``step``) or ``"log"`` (``density`` in (0, 1), ``u0`` > 0)."""

    kind: str
    step: float | None = None
    density: float | None = None
    u0: float | None = None

    @property
    def delta(self) -> float:
        """The sector bound of the logarithmic quantizer: ``|q(v) - v| <= delta |v|``."""
        if self.kind != "log" or self.density is None:
            raise ValueError("the sector bound delta is the logarithmic quantizer's")
        return (1 - self.density) / (1 + self.density)

    def __call__(self, v) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        if self.kind == "uniform":
            assert self.step is not None
            return self.step * np.round(v / self.step)
        assert self.density is not None and self.u0 is not None
        rho, u0, d = self.density, self.u0, self.delta
        a = np.abs(v)
        pos = a > 0
        with np.errstate(divide="ignore"):
            i = np.floor(np.log(np.where(pos, a, 1.0) * (1 - d) / u0) / math.log(rho))
        # the float logarithm may miss an interval boundary by a rounding: one correction step
        lev = u0 * rho ** i
        i = np.where(a > lev / (1 - d), i - 1, np.where(a <= lev / (1 + d), i + 1, i))
        return np.where(pos, np.sign(v) * u0 * rho ** i, 0.0)

    def text(self) -> str:
        if self.kind == "uniform":
            return f"uniform quantizer step {self.step:g}"
        return f"log quantizer density {self.density:g}, u0 {self.u0:g} (sector bound {self.delta:.4g})"

    def to_dict(self) -> dict:
        if self.kind == "uniform":
            return {"kind": "uniform", "step": self.step}
        return {"kind": "log", "density": self.density, "u0": self.u0}


#: The rule of each model as the master applies it (written into meta.json, for the models a run
#: uses; ``docs/links.md`` states the same)
RULES = {
    "mode": "per link and base step k the receiver gets the sample gathered at step k - a "
            "(mode a >= 0; before step 0 the value of the initial exchange) or keeps the value "
            "last delivered to it (mode -1, hold)",
    "streams": "link number i = the index of the link in sorted name order (link_numbers); "
               "numpy.random.default_rng(SeedSequence(loss_seed, spawn_key=(i,))): one uniform "
               "per base step for the loss draw; spawn_key=(i, 1): one uniform per sample for its "
               "delay; spawn_key=(i, 2): the Gilbert-Elliott start state, then one uniform per "
               "base step for its transition; drawn in blocks of 4096 steps",
    "delay": "fixed delay d: mode d (the sample gathered d steps before), -1 at a closed step",
    "loss": "i.i.d. loss p: the delivery of base step k is dropped (the step is closed) iff "
            "its loss uniform < p",
    "delay_pmf": "sample j gets delay d_j drawn from the pmf (inverse CDF of its uniform) and "
                 "arrives at step j + d_j unless the loss model drops it (the loss draw of step j, "
                 "when it is sent: a lost sample never arrives) or the schedule closes step j + d_j; "
                 "the receiver uses the "
                 "freshest sample arrived (an older one arriving later is discarded): a newer "
                 "sample j than the one held arriving at k gives mode k - j; otherwise -1 on a "
                 "link with loss or a schedule, k - j* (j* the one held) on a link without; -1 "
                 "before the first arrival",
    "burst": "Gilbert-Elliott: the chain starts bad with probability p_gb / (p_gb + p_bg); at "
             "each base step it first moves (good -> bad iff its transition uniform < p_gb, "
             "bad -> good iff < p_bg), then the step is closed iff the loss uniform < loss_bad "
             "(bad) or loss_good (good)",
    "schedule": "the link delivers only at base steps k with (k - offset) mod period in "
                "deliver; other steps are closed",
    "quantizer": "applied to the value sent, before the FIFO and the hold: uniform q(v) = "
                 "step * round(v / step) (halves to even); log: levels +-u0 density^i (i any "
                 "integer) and 0, v > 0 to u_i with u_i/(1 + delta) < v <= u_i/(1 - delta), "
                 "delta = (1 - density)/(1 + density), odd",
    "offsets": "an instance with period p and offset o steps at k = 0 over o base steps, then "
               "at k with (k - o) mod p == 0 over p; its outputs are read at the end of each step",
}
