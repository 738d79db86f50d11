"""``bipcons export ... --verify``: the archive just written, run in every host installed here.

What a user about to hand the FMUs to another team wants to see: for each host the runners of
:mod:`bipcons.toolchains` know, whether it ran the archive over a short horizon, how far its
results are from bipcons' own master *in the host's ordering* (all of these hosts step plain
Jacobi: every output read after the step, then every input set, which is ``bipcons run
--no-feedthrough``), and its speed. A host that is not installed is listed as missing, never an
error; a host that fails is listed with its message, and for an FMI 3.0 archive a host known not
to take FMI 3.0 FMUs (:data:`UNSUPPORTED_FMI3`, measured) as unsupported, with what it lacks and
what it said.

The reference is ``bipcons run --no-feedthrough`` of the scenario (with the archive's FMI
version); the first row is bipcons' master on the written archive read back
(:func:`bipcons.toolchains.run_bipcons`), so the table also says that the archive is the
scenario. Hosts that load FMUs into a Python process run in a fresh interpreter
(:func:`bipcons.toolchains.run_in_subprocess`): a crash there is a failed row.

Rows are matched by communication point ``k = round(t / h)``: FMPy's ``simulate_ssp`` and
libcosim's C library have no sample at ``t0``; the container's ``delta`` outputs (not in the
archive) are left out; ecos' program writes 6 decimals (its difference is that rounding).
"""

from __future__ import annotations

import importlib.util
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import interrupt
from .errors import SimulationError

__all__ = ["Row", "verify", "table", "T_VERIFY", "UNSUPPORTED_FMI3"]

T_VERIFY = 0.5          # the horizon [s] (or the scenario's, if shorter)
REPO_HOSTS = Path(__file__).resolve().parent.parent / "tests" / "hosts"   # a source checkout


@dataclass
class Row:
    host: str
    fmi: int
    status: str            # "ran", "failed", "missing" or "unsupported" (FMI 3.0: UNSUPPORTED_FMI3)
    message: str = ""
    max_diff: float | None = None
    us_per_fmu_step: float | None = None


def _installed(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def _short(e: BaseException | str, n: int = 160) -> str:
    text = " ".join(str(e).split())
    return text if len(text) <= n else text[:n - 3] + "..."


def _diff(t_ref, Y_ref, t, Y, h: float) -> float:
    """Max |Y - Y_ref| over the communication points both have."""
    k_ref = np.rint(np.asarray(t_ref) / h).astype(int)
    k = np.rint(np.asarray(t) / h).astype(int)
    pos = {kk: i for i, kk in enumerate(k_ref)}
    rows = [(i, pos[kk]) for i, kk in enumerate(k) if kk in pos]
    if not rows:
        raise SimulationError("no communication point in common with bipcons' run")
    a, b = zip(*rows)
    return float(np.max(np.abs(np.asarray(Y)[list(a)] - np.asarray(Y_ref)[list(b)])))


def _compile(source: Path, dest: Path, *extra: str) -> Path | None:
    import fmpy

    from .fmus import loader
    cc = loader.compiler()
    if cc is None or not source.is_file():
        return None
    headers = Path(fmpy.__file__).parent / "c-code"
    p = subprocess.run([cc, "-O2", "-I", str(headers), str(source), "-o", str(dest), "-ldl", *extra],
                       capture_output=True, text=True, check=False)
    if p.returncode != 0:
        raise SimulationError(f"cannot compile {source.name}: {_short(p.stderr)}")
    return dest


HOSTS = ("bipcons", "libcosim", "ecos", "ecos-cli", "fmpy", "fmpy-exchange", "c-host", "libcosim-c",
         "container")

# What each host lacks for the FMI 3.0 archive, as measured with the versions of the lock
# (docs/toolchains.md): the host still runs (a later version may take it) and, when it fails,
# its row is "unsupported" with this reason and its own message; libcosim's C library is not run
UNSUPPORTED_FMI3 = {
    "libcosim": "libcosim (libcosimpy 0.0.6) loads FMI 1.0 and 2.0 FMUs only",
    "libcosim-c": "libcosim loads FMI 1.0 and 2.0 FMUs only (as libcosimpy: not run)",
    "ecos": "ecos (ecospy 0.7.2) has no FMI 3.0 arrays: each Float64 variable is one real property "
            "(fmi3GetFloat64 with one value per variable, refused for an array), and no property is "
            "named after an element (the archive's plant_1.y[1])",
    "ecos-cli": "ecos' program (ecospy 0.7.2) has no FMI 3.0 arrays (as ecospy)",
    "fmpy": "FMPy 0.3.32's simulate_ssp runs FMI 2.0 FMUs only (it looks for binaries/linux64)",
    "fmpy-exchange": "FMPy 0.3.32's simulate_ssp runs FMI 2.0 FMUs only (it looks for binaries/linux64)",
}


def verify(scenario, archive: Path | None, *, fmi: int = 2, fmu_dir=None, t_end: float | None = None,
           container: Path | None = None, hosts=HOSTS) -> list[Row]:
    """Run the written archive (``archive``: the .ssp; ``container``: the network as one FMU,
    from ``export --fmu``) in every host installed here (``hosts``: a subset of :data:`HOSTS`);
    one :class:`Row` each."""
    from . import orchestrator
    from .export import read_ssd, record_columns, unzip
    from .toolchains import run_bipcons, run_c_host, run_c_host3, run_cosim_c, run_ecos_cli, run_in_subprocess
    t_end = float(min(T_VERIFY, scenario.t_end) if t_end is None else t_end)
    columns = [c for v in record_columns(scenario).values() for c in v]
    scenario_path = scenario.path
    rows: list[Row] = []
    with interrupt.temporary_directory(prefix="bipcons_verify_") as tmp_name:
        tmp = Path(tmp_name)
        folder = unzip(archive, tmp / "archive") if archive is not None else None
        sysm = read_ssd(folder) if folder is not None else None
        h = float(sysm.h if sysm is not None else scenario.communication.h)
        n_fmus = len(sysm.components) if sysm is not None else scenario.n_followers * 2 + 1
        k_end = round(t_end / h)

        def per_step(wall):
            return wall / (k_end * n_fmus) * 1e6

        # the reference: bipcons run --no-feedthrough of the scenario (the hosts' ordering)
        ref = None
        try:
            r = orchestrator.run(scenario, t_end=t_end, output_interval=h, feedthrough=False,
                                 fmu_dir=fmu_dir, fmi=fmi)
            K = len(r.t)
            ref = (r.t, np.concatenate([getattr(r, key).reshape(K, -1) for key in record_columns(scenario)],
                                       axis=1))
        except Exception as e:  # noqa: BLE001 - every failure is a row
            rows.append(Row("bipcons run --no-feedthrough", fmi, "failed", _short(e)))
        keys = dict(zip(("bipcons (the archive read back)", "libcosim (libcosimpy)", "ecos (ecospy)",
                         "ecos (its program, no Python)", "FMPy simulate_ssp",
                         "FMPy simulate_ssp + initial exchange", "C host (tests/hosts, no Python)",
                         "libcosim (its C library, no Python)",
                         "container in FMPy (fmu-manipulation-toolbox)"), HOSTS))

        def host(name, installed, run, note=""):
            if keys[name] not in hosts:
                return
            if installed is not True:
                rows.append(Row(name, fmi, "missing", installed or "not installed"))
                return
            if ref is None:
                rows.append(Row(name, fmi, "failed", "no reference run (see bipcons' row)"))
                return
            lacks = UNSUPPORTED_FMI3.get(keys[name]) if fmi == 3 else None
            if lacks and run is None:
                rows.append(Row(name, fmi, "unsupported", lacks))
                return
            try:
                t, Y, wall = run()
                rows.append(Row(name, fmi, "ran", note, _diff(*ref, t, Y, h), per_step(wall)))
            except Exception as e:  # noqa: BLE001 - every failure is a row
                # a host known not to take FMI 3.0 FMUs: what it lacks, then what it said
                rows.append(Row(name, fmi, "unsupported", f"{lacks}; it said: {_short(e, 100)}") if lacks
                            else Row(name, fmi, "failed", _short(e)))

        def sub(kind, path, **options):
            def run():
                t, Y, wall, _ = run_in_subprocess(kind, path, scenario_path, t_end=t_end, timeout=600,
                                                  **options)
                return t, Y, wall
            return run

        def have(module, what=None):
            return True if _installed(module) else (what or f"not installed (pip install {module})")

        if folder is not None:
            def read_back():
                return run_bipcons(folder, columns, t_end=t_end, feedthrough=False)
            host("bipcons (the archive read back)", True, read_back)
            host("libcosim (libcosimpy)", have("libcosimpy"), sub("libcosim", folder))
            host("ecos (ecospy)", have("ecospy"), sub("ecos", folder))

            def ecos_cli():
                return run_ecos_cli(archive, columns, t_end=t_end, workdir=tmp / "ecos")
            host("ecos (its program, no Python)", have("ecospy"), ecos_cli, "ecos writes 6 decimals")
            host("FMPy simulate_ssp", True, sub("fmpy", archive),
                 "FMPy sets every input to 0.0 over the first step and ignores the .ssv bindings")
            host("FMPy simulate_ssp + initial exchange", True, sub("fmpy", archive, initial_exchange=True),
                 "the exchange before the first step that FMPy leaves out, added")
            c_src = REPO_HOSTS / ("fmi3_host.c" if fmi == 3 else "fmi2_host.c")
            if {"c-host", "libcosim-c"} & set(hosts):
                try:
                    prog = _compile(c_src, tmp / c_src.stem)
                    why = True if prog is not None else "needs a C compiler and a source checkout (tests/hosts)"
                except SimulationError as e:
                    prog, why = None, _short(e)

                def c_host():
                    run = run_c_host3 if fmi == 3 else run_c_host
                    return run(folder, columns, t_end=t_end, program=prog, workdir=tmp / "c")
                host("C host (tests/hosts, no Python)", why, c_host)
            if fmi == 3:
                host("libcosim (its C library, no Python)", have("libcosimpy"), None)
            if fmi == 2 and "libcosim-c" in hosts:
                spec = importlib.util.find_spec("libcosimpy") if _installed("libcosimpy") else None
                origin = spec.origin if spec is not None else None
                why = "not installed (pip install libcosimpy)" if origin is None else True
                prog2 = None
                if origin is not None:
                    lib = Path(origin).parent / "libcosimc"
                    try:
                        prog2 = _compile(REPO_HOSTS / "cosim_host.c", tmp / "cosim_host", f"-L{lib}",
                                         "-l:libcosimc.so", f"-Wl,-rpath,{lib}")
                        why = True if prog2 is not None else "needs a C compiler and a source checkout"
                    except SimulationError as e:
                        why = _short(e)

                def cosim_c():
                    return run_cosim_c(folder, columns, t_end=t_end, program=prog2, workdir=tmp)
                host("libcosim (its C library, no Python)", why, cosim_c)
        if container is not None:
            from .container import outputs

            def run_box():
                t, Y, wall, got = run_in_subprocess("container", container, scenario_path, t_end=t_end, timeout=600)
                # FMI 2.0: the container's names (x[1,1]...) of its components' variables; FMI 3.0:
                # the archive's columns of its arrays' elements already (delta: not in either)
                names = [f"{c}.{v}" for c, v, _ in outputs(scenario)] if fmi != 3 else got
                return t, Y[:, [names.index(c) for c in columns]], wall
            host("container in FMPy (fmu-manipulation-toolbox)", have("fmu_manipulation_toolbox"), run_box)
    return rows


def table(rows: list[Row]) -> str:
    """The rows as a fixed-width text table."""
    head = ("host", "FMI", "result", "max |diff|", "us/FMU-step", "message")
    body = [(r.host, f"{r.fmi}.0", r.status, "" if r.max_diff is None else f"{r.max_diff:.3g}",
             "" if r.us_per_fmu_step is None else f"{r.us_per_fmu_step:.2f}", r.message) for r in rows]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(5)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(line[:5], widths)) + "  " + line[5] for line in [head, *body]]
    return "\n".join(line.rstrip() for line in lines)

