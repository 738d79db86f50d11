"""The whole network as one FMU: an FMI 2.0 co-simulation container of the scenario's FMUs.

``export_fmu(scenario, out_dir)`` writes ``out_dir/<name>.fmu`` with fmu-manipulation-toolbox's
FMU container (``pip install 'bipcons[container]'``). bipcons writes the container description
(:func:`description`, the JSON format of the toolbox's ``fmucontainer -container``; it is kept
in the FMU as ``documentation/<name>.json``):

* one FMU per instance (:func:`bipcons.export.system` with ``per_instance``), named after its
  SSP component (``leader``, ``plant_<i>``, ``follower_<i>``, ``faults``), plus ``consensus``
  (:class:`bipcons.fmus.runtime.monitors.Consensus`, the consensus errors);
* the connections of SPEC section 8 as links;
* every start value: each parameter of each instance (a string holding a space, the JSON
  profiles, cannot be written there: those come from the instance's FMU, which carries all of
  its values as start values anyway);
* the communication step (the container's internal step);
* outputs named after bipcons' series, FMI structured names over (follower, element):
  ``x0[j]``, ``x[i,j]``, ``f[i,k]``, ``xh[i,j]``, ``fh[i,k]``, ``xh0[i,j]``,
  ``theta_hat[i,r,m]``, ``c[i]``, ``u[i,k]``, and ``delta[i,j]``.

Inside, the container steps its FMUs as a plain Jacobi master, like libcosim: every output after
the step, then every input (``bipcons run --no-feedthrough``; the test checks the two equal).
Values cross between its FMUs once per step, so ``delta[i,j]`` reported at ``t_k`` is
``x_i - d_i x_0`` at ``t_{k-1}`` (at ``t_0`` it is ``delta(t_0)``).

``export_fmu(..., fmi=3)``: an FMI 3.0 container of the FMI 3.0 FMUs, linked array to array
(:func:`description3` says why and how: one fault source per plant, no consensus monitor,
outputs :func:`outputs3`).
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
from pathlib import Path

from .errors import BipconsError
from .renames import keywords

__all__ = ["CONSENSUS", "ContainerError", "description", "description3", "export_fmu", "outputs", "outputs3"]

CONSENSUS = "consensus"


class ContainerError(BipconsError):
    """The network cannot be written as one FMU."""


def _ident(name: str) -> str:
    """A C identifier for the container's model identifier."""
    return "bipcons_" + re.sub(r"\W", "_", name, flags=re.ASCII)


def outputs(scenario) -> list[tuple[str, str, str]]:
    """``(component, variable, exposed name)`` for every output of the container, in the order of
    :data:`bipcons.signals.SERIES` (then ``delta``)."""
    from . import signals
    from .export import record_columns
    refs = record_columns(scenario)
    out = []
    for s in signals.SERIES:
        per = s.instances(scenario.dims)
        elements = s.elements(scenario.dims)
        cols = iter(refs[s.name])
        for i, _ in enumerate(per):
            for el in elements:
                comp, _, var = next(cols).partition(".")
                index = el[len(s.variable):]                   # "", "[2]", "[1,1]"
                if s.owner == "leader":
                    name = s.name + index
                else:
                    name = f"{s.name}[{i + 1}{',' + index[1:-1] if index else ''}]"
                out.append((comp, var, name))
    N, n = scenario.n_followers, scenario.dims.n
    out += [(CONSENSUS, f"delta[{i + 1},{j + 1}]", f"delta[{i + 1},{j + 1}]")
            for i in range(N) for j in range(n)]
    return out


def description(scenario, *, h: float | None = None) -> tuple[dict, dict]:
    """The container description (the toolbox's JSON) and the FMU spec of each embedded FMU
    (``{file name: FMUSpec}``)."""
    from .export import system
    from .fmus.build import FMUSpec
    sysm = system(scenario, h=h, per_instance=True)
    N, n = scenario.n_followers, scenario.dims.n
    specs = {f"{c.name}.fmu": c.spec for c in sysm.components}
    d = {f"d[{i + 1}]": float(scenario.d[i]) for i in range(N)}
    specs[f"{CONSENSUS}.fmu"] = FMUSpec("consensus", (N, n)).with_start(d)
    links = [[f"{a.partition('.')[0]}.fmu", a.partition(".")[2],
              f"{b.partition('.')[0]}.fmu", b.partition(".")[2]] for a, b, _ in sysm.connections]
    links += [[f"plant_{i + 1}.fmu", f"x[{j + 1}]", f"{CONSENSUS}.fmu", f"x[{i + 1},{j + 1}]"]
              for i in range(N) for j in range(n)]
    links += [["leader.fmu", f"x0[{j + 1}]", f"{CONSENSUS}.fmu", f"x0[{j + 1}]"] for j in range(n)]
    start = []
    for c in sysm.components:
        for k, v in c.parameters.items():
            if isinstance(v, str):
                if " " not in v:
                    start.append([f"{c.name}.fmu", k, v])
            else:
                start.append([f"{c.name}.fmu", k, repr(float(v))])
    start += [[f"{CONSENSUS}.fmu", k, repr(v)] for k, v in d.items()]
    desc = {
        "name": f"{_ident(scenario.name)}.fmu",
        "step_size": sysm.h,
        "mt": False, "profiling": False, "sequential": False,
        "auto_link": False, "auto_input": False, "auto_output": False,
        "auto_parameter": False, "auto_local": False,
        "fmu": list(specs),
        "link": links,
        "start": start,
        "output": [[f"{comp}.fmu", var, name] for comp, var, name in outputs(scenario)],
    }
    return desc, specs


def _shapes(spec) -> dict[str, tuple]:
    """{array name: shape} of the FMU variables of ``spec`` (its slave's own declaration)."""
    from .fmus.build import _slave_class
    from .fmus.build3 import _core_instance
    core = _core_instance(spec, _slave_class(spec))
    return {name: shape for name, (_, shape) in core._arrays.items()}


def _element(ref: str, shapes: dict) -> tuple[str, int]:
    """``comp.var[i,j]`` -> (array ``var``, the element's row-major position in it)."""
    from .fmus.modeldesc import base_name
    from .fmus.runtime.base import element_names
    base = base_name(ref)
    return base, element_names(base, shapes[base]).index(ref)


def _whole(groups: dict, shapes: dict, what: str) -> None:
    """Every group ``(comp, array) -> [positions]`` must be the whole array, element by element
    in row-major order (FMI 3.0 links and outputs move whole arrays)."""
    for (comp, base), pos in groups.items():
        size = len(_elements_of(shapes[comp][base]))
        if sorted(pos) != list(range(size)):
            raise ContainerError(f"the network as one FMI 3.0 FMU: the {what} {comp}.{base} carry elements "
                                 f"{[p + 1 for p in pos]} of its {size}: fmu-manipulation-toolbox links and "
                                 "exposes whole FMI 3.0 arrays only")


def _elements_of(shape: tuple) -> list[str]:
    """The element names of an array of ``shape`` (only their number and order matter)."""
    from .fmus.runtime.base import element_names
    return element_names("v", shape)


def _fmi3_parts(scenario, h):
    """The FMI 3.0 container's components and links (see :func:`description3`): the system's,
    with the fault source split into one source per plant (``faults_<i>``, its ``s`` the plant's
    ``f``) and no consensus monitor; ``(specs, shapes, links, where)``, ``where`` mapping the
    archive's ``faults.s[j]`` to ``(faults_<i>, position)``, and the step."""
    from . import profiles as pf
    from .export import FAULTS, system
    from .fmus.build import FMUSpec
    sysm = system(scenario, h=h, per_instance=True)
    comps = {c.name: c for c in sysm.components}
    specs = {name: c.spec for name, c in comps.items() if name != FAULTS}
    shapes = {name: _shapes(spec) for name, spec in specs.items()}
    where: dict[str, tuple[str, int]] = {}
    if FAULTS in comps:
        fault = comps[FAULTS]
        profiles = pf.loads(str(fault.parameters["profiles"]))
        by_plant: dict[str, list[tuple[int, int]]] = {}
        for a, b, _ in sysm.connections:
            if a.partition(".")[0] == FAULTS:
                comp, _, var = b.partition(".")
                base, k = _element(var, shapes[comp])
                by_plant.setdefault(comp, []).append((k, int(a.partition("[")[2][:-1]) - 1))
        for comp, pairs in by_plant.items():
            pairs.sort()
            name = f"{FAULTS}_{comp.partition('_')[2] or comp}"
            spec = FMUSpec("source", (len(pairs),)).with_start(
                {"profiles": pf.dumps([profiles[j] for _, j in pairs])}, fault.spec.experiment)
            specs[name], shapes[name] = spec, _shapes(spec)
            for k, (_, j) in enumerate(pairs):
                where[f"{FAULTS}.s[{j + 1}]"] = (name, k)
    links: dict[tuple[str, str, str, str], list[tuple[int, int]]] = {}
    for a, b, factor in sysm.connections:
        if factor not in (None, 1.0):
            raise ContainerError(f"the network as one FMI 3.0 FMU: the link {a} -> {b} has a gain")
        if a in where:
            src, (sbase, sk) = where[a][0], ("s", where[a][1])
        else:
            src, _, svar = a.partition(".")
            sbase, sk = _element(svar, shapes[src])
        dst, _, dvar = b.partition(".")
        dbase, dk = _element(dvar, shapes[dst])
        links.setdefault((src, sbase, dst, dbase), []).append((sk, dk))
    for (src, sbase, dst, dbase), pairs in links.items():
        if (shapes[src][sbase] != shapes[dst][dbase] or any(i != j for i, j in pairs)
                or sorted(i for i, _ in pairs) != list(range(len(_elements_of(shapes[src][sbase]))))):
            raise ContainerError(
                f"the network as one FMI 3.0 FMU: the link {src}.{sbase} -> {dst}.{dbase} connects elements "
                f"{[(i + 1, j + 1) for i, j in pairs]} of arrays of shapes {shapes[src][sbase]} and "
                f"{shapes[dst][dbase]}: fmu-manipulation-toolbox links whole FMI 3.0 arrays of one shape only")
    return specs, shapes, [list(k) for k in links], where, sysm.h


def outputs3(scenario, *, h: float | None = None) -> list[tuple[str, str, str, list[str]]]:
    """``(component, array, exposed name, the archive's columns of its elements in row-major
    order)`` for every
    output array of the FMI 3.0 container, in the order of :func:`outputs` (without ``delta``)."""
    _, shapes, _, where, _ = _fmi3_parts(scenario, h)
    return _outputs3(scenario, shapes, where)


def _outputs3(scenario, shapes, where) -> list[tuple[str, str, str, list[str]]]:
    groups: dict[tuple[str, str], dict[int, str]] = {}
    exposed: dict[tuple[str, str], str] = {}
    for comp, var, name in outputs(scenario):
        if comp == CONSENSUS:
            continue
        ref = f"{comp}.{var}"
        if ref in where:
            comp, (base, k) = where[ref][0], ("s", where[ref][1])
        else:
            base, k = _element(var, shapes[comp])
        groups.setdefault((comp, base), {})[k] = ref
        # the series' name, and the follower's number after it (the leader's x0: the name alone);
        # not <component>.<array>: the container names its link buffers so
        series, _, index = name.partition("[")
        exposed.setdefault((comp, base), series if comp == "leader" else f"{series}_{index.split(',')[0].rstrip(']')}")
    _whole({key: list(v) for key, v in groups.items()}, shapes, "outputs")
    return [(comp, base, exposed[comp, base], [cols[k] for k in sorted(cols)]) for (comp, base), cols in groups.items()]


def description3(scenario, *, h: float | None = None) -> tuple[dict, dict]:
    """The FMI 3.0 container's description (the toolbox's JSON) and the FMU spec of each
    embedded FMU. fmu-manipulation-toolbox 2.0 links FMI 3.0 ports whole (``Link.add_target``
    compares the two ports' dimensions and refuses any difference; a link names a port, never an
    element), so the network is written with whole-array links: ``plant_i.y -> follower_i.y``,
    ``follower_i.u -> plant_i.u``, ``leader.x0 -> follower_i.x0``, ``follower_j.xh ->
    follower_i.xh_nb<k>``, and, the archive's one fault source feeding every plant element-wise,
    one source per plant (``faults_<i>.s -> plant_i.f``: the same profiles, each evaluated alone,
    so the same values). The consensus monitor of the FMI 2.0 container (its input ``x`` an N x n
    matrix fed by N plant vectors) cannot be linked, so this container has no ``delta`` outputs.
    The outputs are whole arrays named after the series and the follower (``x0``, ``x_1``,
    ``f_1``, ``theta_hat_1``... :func:`outputs3`); every start
    value is in its FMU (built with the instance's values)."""
    specs, shapes, links, where, step = _fmi3_parts(scenario, h)
    desc = {
        "name": f"{_ident(scenario.name)}.fmu",
        "step_size": step,
        "mt": False, "profiling": False, "sequential": False,
        "auto_link": False, "auto_input": False, "auto_output": False,
        "auto_parameter": False, "auto_local": False,
        "fmu": [f"{name}.fmu" for name in specs],
        "link": [[f"{a}.fmu", b, f"{c}.fmu", d] for a, b, c, d in links],
        "start": [],
        "output": [[f"{comp}.fmu", base, name] for comp, base, name, _ in _outputs3(scenario, shapes, where)],
    }
    return desc, {f"{name}.fmu": spec for name, spec in specs.items()}


@keywords(step="h")
def export_fmu(scenario, out_dir, *, h: float | None = None, fmu_dir=None, fmi: int = 2) -> Path:
    """Write ``out_dir/<scenario name>.fmu`` (see the module docstring); return its path.

    ``h`` overrides the scenario's communication step; ``fmu_dir`` is the FMU build cache;
    ``fmi=3``: the embedded FMUs are the FMI 3.0 ones."""
    try:
        from fmu_manipulation_toolbox.assembly import Assembly
    except ImportError:
        raise ContainerError("writing the network as one FMU needs fmu-manipulation-toolbox 2: "
                             "pip install 'bipcons[container]'") from None
    from . import interrupt
    from .fmus.build import build_fmu
    from .outdir import part_file, safe_name
    name = safe_name(scenario.name, where=f"{scenario.path or 'scenario'}: name")
    desc, specs = description3(scenario, h=h) if fmi == 3 else description(scenario, h=h)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{name}.fmu"
    with interrupt.temporary_directory(prefix="bipcons_container_") as tmp_name:
        tmp = Path(tmp_name)
        for name, spec in specs.items():
            shutil.copyfile(build_fmu(spec.as_fmi(fmi), fmu_dir), tmp / name)
        json_name = f"{scenario.name}.json"
        (tmp / json_name).write_text(json.dumps(desc, indent=1))
        log = logging.getLogger("fmu_manipulation_toolbox")
        level = log.level
        # its notes on loops of links: the FMUs start from their own start values, which hold
        # each input's value at t0 (bipcons.export.system), so nothing is missing there
        log.setLevel(logging.ERROR)
        try:
            Assembly(json_name, fmu_directory=tmp).make_fmu(fmi_version=fmi)
        except Exception as e:  # noqa: BLE001 - the toolbox raises several types
            raise ContainerError(f"fmu-manipulation-toolbox could not build {target.name}: {e}") from e
        finally:
            log.setLevel(level)
        with interrupt.shielded(), part_file(target) as part:
            shutil.move(tmp / desc["name"], part)
            os.replace(part, target)
    return target
