"""Will it fit? An estimate of the memory a recording needs, checked before a run starts.

A run keeps every recorded sample in memory (``samples x columns`` float64) and writing the
results makes about :data:`COPIES` more copies of that array (the Arrow table, the Parquet
encoder, the metrics). :func:`check_recording` refuses a run whose estimate exceeds the memory
available (``MemAvailable`` of ``/proc/meminfo``, a cgroup ``memory.max`` and ``RLIMIT_AS``,
whichever is smallest), naming the options that change it.
"""

from __future__ import annotations

import os
import resource
from pathlib import Path

from .errors import SimulationError

__all__ = ["available_memory", "check_recording", "recorded_columns", "COPIES"]

COPIES = 4   # the recording, the result arrays cut from it, the Arrow table, encoder + metrics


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
                    interval_option: str = "--output-interval",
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
            f"--t-end (now {t_end:g} s)")
    return need
