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
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path

from .errors import BipconsError
from .renames import keywords

__all__ = ["CONSENSUS", "ContainerError", "description", "export_fmu", "outputs"]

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
    if fmi == 3:
        # its links address FMU variables by name, and the network's are element-wise
        # (plant_1.f[1] <- faults.s[1], xh_nb1[2] <- xh[2]): an FMI 3.0 FMU has the arrays only
        raise ContainerError("the network as one FMU is written with FMI 2.0 FMUs only: its links are "
                             "element-wise (faults.s[1] -> plant_1.f[1]) and an FMI 3.0 FMU's variables "
                             "are whole arrays; use --fmi 2 with --fmu")
    name = safe_name(scenario.name, where=f"{scenario.path or 'scenario'}: name")
    desc, specs = description(scenario, h=h)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{name}.fmu"
    with tempfile.TemporaryDirectory(prefix="bipcons_container_") as tmp_name:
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
            Assembly(json_name, fmu_directory=tmp).make_fmu()
        except Exception as e:  # noqa: BLE001 - the toolbox raises several types
            raise ContainerError(f"fmu-manipulation-toolbox could not build {target.name}: {e}") from e
        finally:
            log.setLevel(level)
        with interrupt.shielded(), part_file(target) as part:
            shutil.move(tmp / desc["name"], part)
            os.replace(part, target)
    return target
