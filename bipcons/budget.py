"""Will it fit, and how long will it take? Estimates checked before a run starts.

* Memory of the recording: a run keeps every recorded sample in memory (``samples x columns``
  float64) and writing the results makes about :data:`COPIES` more copies of that array (the
  Arrow table, the Parquet encoder, the metrics). :func:`check_recording` refuses a run whose
  estimate exceeds the memory available (``MemAvailable`` of ``/proc/meminfo``, a cgroup
  ``memory.max`` and ``RLIMIT_AS``, whichever is smallest), naming the options that change it.
* Memory of the link delays: the master keeps a FIFO of ``max delay`` values for every delayed
  connection (:class:`bipcons.orchestrator.manipulators.LinkEffects`); :func:`check_delays`
  refuses a delay whose FIFOs cannot fit, naming the delay (``--delay 1000000000`` is a typo
  for a delay in seconds, not ``--t-end``'s fault). The stability analysis' step map carries one
  state per delayed sample and is a dense square matrix: :func:`check_step_map`.
* Memory and time of heavy numerics (issue 25): :func:`guard_dense` before a dense matrix
  of ``n x n`` is built or decomposed (an eigen-decomposition of a large step map, a Kronecker
  or second-moment operator), :func:`guard_sdp` before an LMI is handed to CLARABEL. Each
  estimates from the sizes and measured constants, and refuses (:class:`BudgetError`, one line:
  the problem size, the estimate, what to do) past the memory available or the limit of
  :func:`set_max_memory` (``bipcons --max-memory``, or the environment variable
  ``BIPCONS_MAX_MEMORY``), before anything is allocated.
* Time: :func:`estimate_seconds` from the cost of one step measured by the benchmarks
  (:data:`COSIM_S_PER_FMU_STEP`, :data:`REFERENCE_S_PER_FOLLOWER_STEP`,
  :data:`SWEEP_S_PER_POINT`); :func:`preflight` checks a co-simulation's settings, memory and
  delays exactly as the master will, and returns an :class:`Estimate` whose
  :meth:`~Estimate.line` the commands print when it exceeds :data:`ANNOUNCE_AFTER` s, beside
  the memory and disk estimates.
"""

from __future__ import annotations

import math
import os
import resource
from dataclasses import dataclass
from pathlib import Path

from .errors import SimulationError

__all__ = ["available_memory", "check_recording", "check_delays", "check_step_map",
           "recorded_columns", "estimate_seconds", "preflight", "Estimate", "COPIES",
           "COSIM_S_PER_FMU_STEP", "REFERENCE_S_PER_FOLLOWER_STEP", "SWEEP_S_PER_POINT",
           "ANNOUNCE_AFTER", "format_duration", "check_stability", "BudgetError", "guard",
           "guard_dense", "guard_sdp", "set_max_memory", "max_memory", "parse_bytes",
           "SDP_BYTES_PER_DIM4", "SDP_S_PER_DIM4", "DENSE_S_PER_FLOP", "blas_threads"]

COPIES = 4   # the recording, the result arrays cut from it, the Arrow table, encoder + metrics
# Measured costs (2-core machine, quiet, 17 December 2026; docs/performance.md):
# `python bench/cosim.py --repeat 3`: 11.4 us per FMU and communication step on the paper network
# (9 FMUs, h = 1 ms), 14.1 us on its N = 50 case (101 FMUs, more neighbour slots per follower):
# the larger is the estimate's; `python bench/reference.py` (paper, T = 100 s, dt = 1 ms, 4
# followers): 0.856 s = 2.1 us per follower and RK4 step; `python bench/sweep.py`: a point's
# process, forked from its worker's template, costs 0.61 s.
COSIM_S_PER_FMU_STEP = 14.1e-6
REFERENCE_S_PER_FOLLOWER_STEP = 2.1e-6
SWEEP_S_PER_POINT = 0.61
ANNOUNCE_AFTER = 600.0   # [s] a longer estimate is printed before the work starts
STEP_MAP_COPIES = 3      # the step map, one base step's matrix, the eigenvalue workspace


def recorded_columns(scenario) -> int:
    """Columns of a result table: time and every column of :data:`bipcons.signals.SERIES`."""
    from . import signals
    dims = scenario.dims
    return 1 + sum(len(s.columns(dims)) for s in signals.SERIES)


def _read_int(path: str) -> int | None:
    try:
        text = Path(path).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def available_memory() -> int | None:
    """Bytes this process can still allocate, as far as the system says (``None``: unknown)."""
    limits = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                limits.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    cg_max = _read_int("/sys/fs/cgroup/memory.max")
    cg_cur = _read_int("/sys/fs/cgroup/memory.current")
    if cg_max is not None:
        limits.append(cg_max - (cg_cur or 0))
    soft, _hard = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        try:
            used = int(Path("/proc/self/statm").read_text().split()[0]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            used = 0
        limits.append(soft - used)
    return max(0, min(limits)) if limits else None


def _size(b: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if b < 1000 or unit == "TB":
            return f"{b:.3g} {unit}" if unit != "B" else f"{int(b)} B"
        b /= 1000
    return f"{b:.3g} TB"


def check_recording(n_samples: int, n_columns: int, *, t_end: float, output_interval: float,
                    interval_option: str = "--output-interval", t_end_option: str = "--t-end",
                    available: int | None = None) -> int:
    """Refuse (:class:`SimulationError`) a recording of ``n_samples x n_columns`` that cannot
    fit in memory; return the estimated bytes. ``interval_option`` names where the recording
    interval is set, for the message."""
    need = COPIES * 8 * int(n_samples) * int(n_columns)
    avail = available_memory() if available is None else available
    if avail is not None and need > avail:
        raise SimulationError(
            f"the recording would need about {_size(need)} of memory ({n_samples:,} samples x "
            f"{n_columns} columns, {COPIES} copies while writing) but about {_size(avail)} is "
            f"available: lengthen {interval_option} (now {output_interval:g} s) or shorten "
            f"{t_end_option} (now {t_end:g} s)")
    return need


def _named(option: str, value) -> str:
    """``--delay 5`` (an option) or ``communication.delay = 5`` (a setting)."""
    return f"{option} {value}" if option.startswith("--") else f"{option} = {value}"


def check_delays(entries, *, option: str = "communication.delay",
                 available: int | None = None) -> int:
    """Refuse (:class:`SimulationError`, naming ``option``) link delays whose FIFOs cannot fit
    in memory: the master keeps ``max delay`` float64 values (a delay pmf: its largest delay)
    for each connection with a link effect (``entries``: :func:`bipcons.orchestrator.network.link_entries`). Returns bytes."""
    effective = [e for e in entries if e.active]
    dmax = max((e.depth for e in effective), default=0)
    need = 8 * len(effective) * max(dmax, 1)
    avail = available_memory() if available is None else available
    if avail is not None and need > avail:
        raise SimulationError(
            f"{_named(option, dmax)} steps: the delayed links would need about {_size(need)} of "
            f"memory ({len(effective)} connections x {dmax:,} steps x 8 bytes) but about "
            f"{_size(avail)} is available; a delay counts whole communication steps")
    return need


def check_step_map(n_delayed: int, n_base: int, *, option: str = "communication.delay",
                   delay: int = 0, available: int | None = None) -> int:
    """Refuse a stability analysis whose step map cannot fit in memory: one state per delayed
    sample (``n_delayed``, the sum of the delays over the delayed connections) on top of the
    ``n_base`` states of the loop, in a dense square matrix (:data:`STEP_MAP_COPIES` of it)."""
    n = int(n_base) + int(n_delayed)
    need = STEP_MAP_COPIES * 8 * n * n
    avail = available_memory() if available is None else available
    if avail is not None and need > avail:
        raise SimulationError(
            f"{_named(option, delay)} steps: the stability analysis' step map would have {n:,} "
            f"states (one per delayed sample) and need about {_size(need)} of memory but about "
            f"{_size(avail)} is available; a delay counts whole communication steps")
    return need


def estimate_seconds(kind: str, *, steps: float, agents: int) -> float:
    """Wall time of one run from the measured cost of a step: ``kind`` ``"cosim"`` (``agents``
    = FMUs) or ``"reference"`` (``agents`` = followers)."""
    cost = COSIM_S_PER_FMU_STEP if kind == "cosim" else REFERENCE_S_PER_FOLLOWER_STEP
    return float(steps) * int(agents) * cost


def format_duration(s: float) -> str:
    """``42 s``, ``26 min``, ``3.1 h``, ``2.0 days``."""
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 172800:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


@dataclass(frozen=True)
class Estimate:
    """What a run (or a sweep) will cost: wall time, memory and disk, and how it was made."""

    seconds: float
    memory: int
    disk: int
    how: str

    def line(self, what: str) -> str:
        return (f"{what}: estimated {format_duration(self.seconds)} ({self.how}), memory about "
                f"{_size(self.memory)}, disk about {_size(self.disk)}")

    @property
    def announce(self) -> bool:
        return self.seconds > ANNOUNCE_AFTER


def preflight(scenario, *, fmt: str = "parquet", plots: bool = False, options: dict | None = None,
              **settings) -> Estimate:
    """Check a co-simulation before it runs, as the master will (settings, the memory of the
    recording and of the delays), and estimate it. ``settings``: the keywords of
    :func:`bipcons.orchestrator.run` (``step``, ``t_end``, ``delay``, ...); ``options``: how the
    settings are named in messages (``{"delay": "--delay"}``). Raises
    :class:`SimulationError`."""
    from .orchestrator import network as _net
    from .orchestrator.run import communication_for  # the master's own rules
    from .outdir import estimate_bytes
    from .plan import Plan
    names = {"delay": "communication.delay", **(options or {})}
    given = {k: v for k, v in settings.items() if k != "t_end" and v is not None}
    comm = communication_for(scenario, **given)
    t_end = float(scenario.t_end if settings.get("t_end") is None else settings["t_end"])
    plan = Plan.of(comm, t_end)
    h, every, k_end, n_samples = plan.h, plan.every, plan.k_end, plan.n_samples
    columns = recorded_columns(scenario)
    memory = check_recording(n_samples, columns, t_end=t_end, output_interval=every * h,
                             interval_option=names.get("output_interval", "--output-interval"),
                             t_end_option=names.get("t_end", "--t-end"))
    fmus = 1 + 2 * scenario.n_followers          # the leader, a plant and a follower each
    if comm.agent_link().active or comm.links or comm.events:   # the master has link effects
        net = _net.network(scenario)
        fmus = len(net.instances)
        memory += check_delays(_net.link_entries(net, comm), option=names["delay"])
    assert k_end is not None      # a plan with a horizon
    seconds = estimate_seconds("cosim", steps=k_end, agents=fmus)
    how = (f"{k_end:,} steps x {fmus} FMUs x {COSIM_S_PER_FMU_STEP * 1e6:.3g} us per FMU-step, "
           "measured by bench/cosim.py")
    return Estimate(seconds, memory, estimate_bytes(n_samples, columns, fmt=fmt, plots=plots),
                    how)


def check_stability(scenario, delays: dict, *, option: str = "communication.delay") -> int:
    """Refuse a stability analysis of ``scenario`` whose step map cannot fit in memory
    (:func:`check_step_map`): ``delays`` maps link names to whole steps (the analysis'
    :attr:`bipcons.stability.LoopSettings.delays`); each delayed link carries one state per
    step for each of its connections."""
    if not delays:
        return 0
    from .orchestrator.network import network
    links = network(scenario).links
    width = {name: len(L["targets"]) for name, L in links.items()}
    n_delayed = sum(int(d) * width.get(name, 1) for name, d in delays.items())
    return check_step_map(n_delayed, sum(width.values()), option=option,
                          delay=max(int(d) for d in delays.values()))


# =========================================================================== heavy numerics
# Measured (this 2-core machine, 25 December 2026, loaded by other work; issue 25): CLARABEL via
# cvxpy on `maximise t: I <= X <= kappa I, A^T X A - X <= -t I` (three PSD cones of size n):
# n = 20 / 40 / 60 took 0.8 / 82 / 412 s and 0.12 / 0.36 / 1.43 GB peak RSS (the interpreter
# with numpy and cvxpy: 0.12 GB). Memory above the interpreter grows like sum_b n_b^4 (the
# dense barrier blocks of the PSD cones: (n^2/2)^2 doubles each) with 34 bytes per n^4 at
# n = 40 and 60; time like 1.1e-5 s per n^4 there (smaller problems are faster per n^4).
SDP_BYTES_PER_DIM4 = 34.0
SDP_S_PER_DIM4 = 1.1e-5
#: LAPACK on this machine: a nonsymmetric eigen-decomposition of n = 442 in 0.09 s, about
#: 10 n^3 flops, i.e. about 1.1e-10 s per flop
DENSE_S_PER_FLOP = 1.1e-10
_BASE_RSS = 150e6        # what the interpreter holds before the work (numpy, scipy, cvxpy)

_LIMIT: list[int | None] = [None]


class BudgetError(SimulationError):
    """A heavy computation refused before it starts: it would not fit (:func:`guard`)."""


_UNITS = {"": 1, "B": 1, "K": 1e3, "KB": 1e3, "M": 1e6, "MB": 1e6, "G": 1e9, "GB": 1e9,
          "T": 1e12, "TB": 1e12, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40}


def parse_bytes(text: str, *, option: str = "--max-memory") -> int:
    """``"4G"``, ``"500MB"``, ``"2GiB"``, ``"1e9"`` -> bytes (> 0); :class:`~bipcons.errors.InputError`
    naming ``option`` otherwise."""
    import re

    from .errors import InputError
    m = re.fullmatch(r"\s*([0-9.eE+]+)\s*([A-Za-z]*)\s*", str(text))
    unit = m.group(2).upper() if m else ""
    try:
        value = float(m.group(1)) * _UNITS[unit] if m else math.nan
    except (KeyError, ValueError):
        value = math.nan
    if not (value > 0 and math.isfinite(value)):
        raise InputError(f"{option}: expected a memory size such as 4G, 500MB or 2GiB, got {text!r}")
    return int(value)


def set_max_memory(limit: int | str | None) -> None:
    """Limit every :func:`guard` to ``limit`` bytes (besides the memory available); ``None``:
    no limit of bipcons' own (``BIPCONS_MAX_MEMORY`` is read when none was set)."""
    _LIMIT[0] = None if limit is None else (parse_bytes(limit) if isinstance(limit, str) else int(limit))


def max_memory() -> int | None:
    """The limit in force: :func:`set_max_memory`, else ``BIPCONS_MAX_MEMORY``, else None."""
    if _LIMIT[0] is not None:
        return _LIMIT[0]
    env = os.environ.get("BIPCONS_MAX_MEMORY")
    return parse_bytes(env, option="BIPCONS_MAX_MEMORY") if env else None


def guard(need: float, *, what: str, size: str, advice: str, seconds: float | None = None,
          available: int | None = None) -> float:
    """Refuse (:class:`BudgetError`) work estimated at ``need`` bytes when that exceeds the memory
    available (:func:`available_memory`) or :func:`max_memory`; return ``need``. ``what`` names
    the work, ``size`` the problem size, ``advice`` what to do instead; ``seconds`` (an
    estimate) goes into the message."""
    avail = available_memory() if available is None else available
    limit = max_memory()
    caps = [(a, "available") for a in (avail,) if a is not None]
    caps += [(limit, "the limit (--max-memory)")] if limit is not None else []
    for cap, name in sorted(caps, key=lambda x: x[0]):
        if need > cap:
            took = f", about {format_duration(seconds)}" if seconds is not None else ""
            raise BudgetError(f"{what} ({size}) would need about {_size(need)} of memory{took}, "
                              f"more than {name} ({_size(cap)}): {advice}")
    return need


def guard_dense(n: int, *, what: str, copies: float = 3, complex_: bool = False,
                flops_per_n3: float = 10.0, advice: str = "use a smaller problem or another machine",
                available: int | None = None) -> float:
    """Before building or decomposing ``copies`` dense ``n x n`` matrices (float64, or complex128
    with ``complex_``; an eigen-decomposition needs about 3: the matrix, LAPACK's copy and its
    workspace, eigenvectors one more): refuse when they would not fit (:func:`guard`). Returns
    the estimated seconds (``flops_per_n3 n^3`` flops at :data:`DENSE_S_PER_FLOP`).

    For other modules (e.g. a second-moment operator of ``n`` states is ``n^2 x n^2``: call
    ``guard_dense(n * n, what="the second-moment operator", advice=...)`` before ``np.kron``)::

        from bipcons import budget
        budget.guard_dense(n, what="the eigen-decomposition of the step map", copies=4)
    """
    n = int(n)
    need = float(copies) * n * n * (16 if complex_ else 8)
    seconds = flops_per_n3 * float(n) ** 3 * DENSE_S_PER_FLOP
    guard(need, what=what, size=f"{n:,} x {n:,} dense", advice=advice, seconds=seconds,
          available=available)
    return seconds


def guard_sdp(cones, *, what: str, advice: str = "use a smaller problem or another machine",
              available: int | None = None) -> float:
    """Before an LMI with PSD cones of the sizes ``cones`` (a list of ints: one per matrix
    inequality) is solved by CLARABEL: refuse when the estimate (:data:`SDP_BYTES_PER_DIM4`
    ``sum n^4`` above the interpreter's) exceeds the memory (:func:`guard`). Returns the estimated
    seconds (:data:`SDP_S_PER_DIM4` ``sum n^4``)."""
    dims = [int(c) for c in cones]
    work = float(sum(float(d) ** 4 for d in dims))
    need = SDP_BYTES_PER_DIM4 * work
    seconds = SDP_S_PER_DIM4 * work
    size = (f"{len(dims)} matrix inequalities of {max(dims, default=0)} x {max(dims, default=0)}"
            if len(set(dims)) <= 1 else f"matrix inequalities of sizes {sorted(set(dims))}")
    guard(need, what=what, size=size, advice=advice, seconds=seconds, available=available)
    return seconds


# --------------------------------------------------------------------------- BLAS threads
def blas_threads(n: int = 1):
    """``with blas_threads(1): ...``: OpenBLAS (numpy's and scipy's) on ``n`` threads inside the
    block, its own count restored after it. For the dense work of the small-gain certificate at
    N > 8 (matrices of a few hundred rows): on this 2-core machine shared with other work,
    OpenBLAS's two threads made a Schur form of 250 x 250 take 0.5-2.4 s against 0.15 s on one
    (load 10, 25 December 2026), the certificate's time being mostly such decompositions. threadpoolctl's
    ``threadpool_limits`` on the BLAS libraries loaded (numpy's and scipy's loaded first); where no
    BLAS it knows is loaded, nothing changes."""
    import numpy  # noqa: F401  (its BLAS loaded before the limits are set)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits
    return threadpool_limits(limits=int(n), user_api="blas")
