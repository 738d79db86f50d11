"""The recorded signals, described once.

Dimension letters, everywhere in bipcons (SPEC section 2): ``N`` followers, ``n`` states, ``m``
inputs, ``p`` outputs, ``q`` faults, ``r`` regressors (the length of ``phi_0``).

:data:`SERIES` is the one table of what a run records. From it derive

* the arrays of a :class:`~bipcons.results.SimResult` (``result.x``, ``result.theta_hat``...)
  and their shapes,
* the column names of its tables and of :meth:`~bipcons.results.SimResult.to_pandas`
  (``leader.x0[1]``, ``plant2.x[1]``, ``follower2.theta_hat[1,1]``, ``follower2.c``: the FMU
  instance, a dot, the FMU variable in FMI's structured naming, 1-based),
* what the reference simulator's loop records (:mod:`bipcons.reference`) and what the
  co-simulation master records from the FMUs (:mod:`bipcons.orchestrator.network`).

A series is owned by the ``leader`` (one instance, arrays ``(K,) + shape``) or by each
``plant``/``follower`` (instances ``plant1..N``, arrays ``(K, N) + shape``). The reference
records the states of its flat vector and the few algebraic signals its loop computes (see
``reference.RECORDED``); any other series must say how to derive it from those
(``derive(series, scenario) -> array``). :func:`register` adds a series at run time (a plug-in,
a test); it then appears in both engines' results, in ``to_pandas()`` and in the files.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Callable, NamedTuple

__all__ = ["Dims", "Series", "SERIES", "register", "unregister", "get", "element_names"]

OWNERS = ("leader", "plant", "follower")


class Dims(NamedTuple):
    """The dimensions of a scenario: ``N`` followers, ``n`` states, ``m`` inputs, ``p`` outputs,
    ``q`` faults, ``r`` regressors."""

    N: int
    n: int
    m: int
    p: int
    q: int
    r: int


def element_names(name: str, shape: tuple) -> list[str]:
    """FMI names of an array's elements, row-major: ``x[1]``, ``A[1,1]``; a scalar is ``name``."""
    # the FMUs carry their own copy of this rule (bipcons/fmus/runtime/base.py, which cannot
    # import bipcons); tests/test_signals.py checks that both give the same names
    if not shape:
        return [name]
    return [f"{name}[{','.join(str(i + 1) for i in idx)}]"
            for idx in itertools.product(*(range(s) for s in shape))]


@dataclass(frozen=True)
class Series:
    """One recorded quantity.

    name : the attribute of a result and the key everywhere (``theta_hat``, never ``th``).
    owner : ``"leader"``, ``"plant"`` or ``"follower"``.
    variable : the FMU variable of the owner that carries it (output or, for ``f``, input).
    dims : the shape per agent in dimension letters, e.g. ``("r", "m")``; ``()`` a scalar.
    description : one line, with the symbol of SPEC.md.
    derive : for the reference simulator, if its loop does not record this series: a function
        ``(series: dict[str, ndarray], scenario) -> ndarray`` of the recorded ones.
    """

    name: str
    owner: str
    variable: str
    dims: tuple[str, ...]
    description: str = ""
    derive: Callable | None = None

    def __post_init__(self):
        if self.owner not in OWNERS:
            raise ValueError(f"series {self.name!r}: owner must be one of {', '.join(OWNERS)}, "
                             f"got {self.owner!r}")
        bad = [d for d in self.dims if d not in Dims._fields[1:]]
        if bad:
            raise ValueError(f"series {self.name!r}: unknown dimension letters {bad} (use n, m, "
                             "p, q, r)")

    def shape(self, dims: Dims) -> tuple[int, ...]:
        """The shape per agent."""
        return tuple(int(getattr(dims, d)) for d in self.dims)

    def array_shape(self, dims: Dims, K: int) -> tuple[int, ...]:
        """The shape of the whole recorded array: ``(K,) + shape`` or ``(K, N) + shape``."""
        head = (K,) if self.owner == "leader" else (K, int(dims.N))
        return head + self.shape(dims)

    def dims_of(self, array_shape: tuple, N: int) -> Dims:
        """The dimensions this series' letters take in an array of shape ``array_shape``
        (letters it does not use are 0): names columns without the scenario."""
        per = array_shape[1 if self.owner == "leader" else 2:]
        values = dict(zip(self.dims, per))
        return Dims(N=int(N), **{k: int(values.get(k, 0)) for k in Dims._fields[1:]})

    def instances(self, dims: Dims) -> list[str]:
        """The FMU instances that own it: ``["leader"]`` or ``["plant1", ..., "plantN"]``."""
        if self.owner == "leader":
            return ["leader"]
        return [f"{self.owner}{i + 1}" for i in range(int(dims.N))]

    def elements(self, dims: Dims) -> list[str]:
        """The FMU variable names of one instance (row-major)."""
        return element_names(self.variable, self.shape(dims))

    def columns(self, dims: Dims) -> list[str]:
        """Every column name, instance-major then row-major (the order of ``array.reshape(K, -1)``)."""
        return [f"{inst}.{el}" for inst in self.instances(dims) for el in self.elements(dims)]


#: the table, in column order
SERIES: list[Series] = [
    Series("x0", "leader", "x0", ("n",), "leader state x_0"),
    Series("x", "plant", "x", ("n",), "plant state x_i"),
    Series("f", "plant", "f", ("q",), "actuator fault f_i (the plant's input)"),
    Series("xh", "follower", "xh", ("n",), "intermediate-observer state estimate xh_i"),
    Series("fh", "follower", "fh", ("q",), "fault estimate fh_i = zh_i + K xh_i"),
    Series("xh0", "follower", "xh0", ("n",), "leader-state estimate xh0_i"),
    Series("theta_hat", "follower", "theta_hat", ("r", "m"),
           "leader-input parameter estimate theta_hat_i"),
    Series("c", "follower", "c", (), "adaptive coupling gain c_i"),
    Series("u", "follower", "u", ("m",), "control input u_i (held by the plant over a step)"),
]


def get(name: str) -> Series:
    for s in SERIES:
        if s.name == name:
            return s
    raise KeyError(f"no recorded series named {name!r} (known: "
                   f"{', '.join(s.name for s in SERIES)})")


def register(series: Series) -> Series:
    """Add a series to the table (appended: its columns come last)."""
    if any(s.name == series.name for s in SERIES):
        raise ValueError(f"a series named {series.name!r} is already registered")
    SERIES.append(series)
    return series


def unregister(name: str) -> None:
    """Remove a series added with :func:`register`."""
    SERIES.remove(get(name))
