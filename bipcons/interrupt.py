"""Interrupts that never land inside an FMU: signals set a flag, long loops poll it.

:func:`deferred` installs handlers for SIGINT, SIGTERM and SIGHUP that only record the signal.
The co-simulation master (between communication points) and the reference simulator (between
chunks) call :func:`requested` and stop cleanly, raising :class:`~bipcons.errors.Interrupted`
with the partial result; the CLI writes it and exits ``128 + signal`` (130, 143, 129).

* A signal that arrives while results are written (inside :func:`shielded`) is only recorded:
  it never interrupts the write.
* The third signal raises :class:`KeyboardInterrupt` at once when no poll has seen the first
  one yet, nothing has polled for :data:`STALE_POLL` s and no write is under way: an escape
  hatch for work that does not poll (a first numba compilation, an FMU build). A polling loop,
  a run that is stopping and a write are never interrupted so.
* Work that cannot poll (an FMU build, a stability chart, writing a report) runs inside
  :func:`immediate`: there the first signal raises :class:`Stop` at once (a signal already
  recorded, on entry), so such work stops within milliseconds; a write inside
  :func:`shielded` is still never interrupted. :class:`Stop` is a ``BaseException`` (like
  ``KeyboardInterrupt``, but no library turns it into something else, and no
  ``except Exception`` swallows it); ``with`` blocks and ``finally`` clauses run as usual. :func:`checkpoint` raises
  :class:`~bipcons.errors.Interrupted` between phases of a polling command.
* A signal the process was started ignoring (SIGHUP under ``nohup``) stays ignored.
* Only the main thread can install handlers; elsewhere :func:`deferred` does nothing (a sweep
  worker thread polls the flag set by its main thread).

Usage (any long command)::

    with interrupt.deferred():
        ...                      # loops call interrupt.requested()
"""

from __future__ import annotations

import contextlib
import signal
import tempfile
import threading
import time
from typing import TypedDict

__all__ = ["SIGNALS", "deferred", "shielded", "immediate", "temporary_directory", "checkpoint", "requested",
           "last_signal", "exit_status", "signal_name", "FORCE_AFTER", "Stop"]

SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP"))
                if s is not None)
FORCE_AFTER = 3          # the n-th signal may raise KeyboardInterrupt (see the module docstring)
STALE_POLL = 1.0         # [s] without a poll: the work in progress does not poll


class _State(TypedDict):
    signal: int | None     # the first signal recorded in the current deferred() block
    count: int             # signals recorded in it
    shield: int            # depth of shielded() blocks
    depth: int             # depth of deferred() blocks
    polled: float          # the clock at the last requested()
    last: int | None       # the first signal of the last deferred() block that has ended
    seen: bool             # a poll has seen the signal: the program is stopping
    immediate: int         # depth of immediate() blocks


_state: _State = {"signal": None, "count": 0, "shield": 0, "depth": 0, "polled": 0.0,
                  "last": None, "seen": False, "immediate": 0}
_clock = time.monotonic


class Stop(BaseException):
    """A signal stopped work inside :func:`immediate`; ``signal`` is its number."""

    def __init__(self, signum: int):
        super().__init__(signal_name(signum))
        self.signal = signum


def requested() -> int | None:
    """The number of the first signal received inside :func:`deferred`, or ``None``."""
    _state["polled"] = _clock()
    sig = _state["signal"]
    if sig is not None:
        _state["seen"] = True      # the program is stopping: no escape hatch any more
    return None if sig is None else int(sig)


def last_signal() -> int | None:
    """The first signal recorded by the last :func:`deferred` block that has ended."""
    last = _state["last"]
    return None if last is None else int(last)


def exit_status(signum: int) -> int:
    """The shell's status for a run stopped by ``signum``: ``128 + signum``."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _handler(signum: int, _frame: object) -> None:
    first = _state["signal"]
    if first is None:
        first = _state["signal"] = signum
    _state["count"] += 1
    if _state["immediate"] and not _state["shield"]:
        raise Stop(first)
    if (_state["count"] >= FORCE_AFTER and not _state["shield"] and not _state["seen"]
            and _clock() - _state["polled"] > STALE_POLL):
        raise KeyboardInterrupt(f"{signal_name(signum)} received {_state['count']} times")


@contextlib.contextmanager
def deferred(signals=SIGNALS):
    """Record ``signals`` instead of acting on them, inside this block; restore on exit.

    Nested use is allowed (the outermost block installs and restores). The flag is cleared when
    the outermost block is entered and when it ends (then :func:`last_signal` keeps it).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    outer = _state["depth"] == 0
    saved = {}
    if outer:
        _state.update({"signal": None, "count": 0, "shield": 0, "polled": 0.0, "seen": False,
                       "immediate": 0})
        for s in signals:
            # e.g. SIGHUP under nohup stays ignored (inherited, it reads as the int 1, which is
            # equal to signal.SIG_IGN but not the same object)
            if signal.getsignal(s) == signal.SIG_IGN:
                continue
            saved[s] = signal.signal(s, _handler)
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if outer:
            for s, h in saved.items():
                signal.signal(s, h)
            _state["last"], _state["signal"] = _state["signal"], None


@contextlib.contextmanager
def shielded():
    """A section (writing results) that no signal interrupts: signals are only recorded."""
    _state["shield"] += 1
    try:
        yield
    finally:
        _state["shield"] -= 1


def _stop_if_recorded() -> None:
    """Raise :class:`Stop` for a signal recorded before, where one may come now (inside
    :func:`deferred`, not :func:`shielded`)."""
    if _state["signal"] is not None and not _state["shield"] and _state["depth"]:
        raise Stop(_state["signal"])


@contextlib.contextmanager
def immediate():
    """Work that does not poll: inside :func:`deferred`, a signal raises :class:`Stop` at
    once (one recorded before, on entry), except inside :func:`shielded`. Outside
    :func:`deferred` it changes nothing."""
    _stop_if_recorded()
    _state["immediate"] += 1
    try:
        yield
    finally:
        _state["immediate"] -= 1


@contextlib.contextmanager
def temporary_directory(**kwargs):
    """:class:`tempfile.TemporaryDirectory` (``kwargs``; yields its path) for work inside
    :func:`immediate`, where :class:`Stop` may come at any bytecode: the folder is made inside
    :func:`shielded`, so no signal falls between its creation and the block that removes it
    (between ``mkdtemp`` and the ``with``, SIGTERM left ``bipcons_build_*`` in TMPDIR: the CLI
    ends without the finalizers); a signal recorded meanwhile raises :class:`Stop` right after,
    as :func:`immediate` would have, the folder then removed."""
    made = None
    try:
        with shielded():
            made = tempfile.TemporaryDirectory(**kwargs)
        if _state["immediate"]:
            _stop_if_recorded()
        yield made.name
    finally:
        if made is not None:
            made.cleanup()


def checkpoint(what: str, *, who: str = "") -> None:
    """Between phases of a command: raise :class:`~bipcons.errors.Interrupted` (exit status
    128 + the signal) if a signal was recorded; the message is ``"{who} interrupted by
    SIGINT {what}"``."""
    sig = requested()
    if sig is not None:
        from .errors import Interrupted
        raise Interrupted(f"{who + ' ' if who else ''}interrupted by {signal_name(sig)} {what}",
                          signal=sig)
