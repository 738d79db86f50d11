"""Benchmark: the exported archive in every host we can reach, side by side in one run.

    python bench/toolchains.py [--t-end 20] [--scenario PATH] [--exits 20] [--repeat 1] [--smoke]

Exports the scenario (``bipcons export``: one FMU per instance) and, as one FMU, the whole
network (``bipcons export --fmu``), compiles the C programs of ``tests/hosts``, then runs the
same system (T = 20 s, h = 1 ms by default, no script, no parameter set) in:

* bipcons' master on the archive read back (``--no-feedthrough``: libcosim's order, which every
  host below uses; it is the reference of the "max difference" column);
* libcosim from Python (libcosimpy) and from C (libcosimc.so of the wheel, ``cosim_host.c``);
* ecos from Python (ecospy, ``init()`` with no parameter set) and its command-line program
  (C++, no Python in the process, ``PATH`` and the TBB folder its only environment);
* FMPy's ``simulate_ssp`` (no parameter set: it ignores them) and the container FMU in
  ``fmpy.simulate_fmu``;
* our C host (``fmi2_host.c``: dlopen and the FMI 2.0 calls, no Python, no parameter set);
* bipcons' master again with libcosim's nanosecond times handed to the FMUs, against exact grid
  times, alternating: ``fmu_cost_ns_over_exact`` (target <= 1.2);
* libcosim from Python on the archive with the FMUs' loader against the same archive built
  without it (pythonfmu's own binaries), alternating, T = 5 s: ``ratio_loader_to_pythonfmu``
  (the loader keeps one Python thread state per host thread; ``--no-ab`` skips it).

Each host records every 10 ms where it can (FMPy's runner and the C programs record every
step); the values are compared with the reference at those times. Printed per host: whether it
loads the archive as exported (the zipped ``.ssp``, no option, no environment variable), the
largest difference from bipcons over all recorded signals, the stepping wall time and the
microseconds per FMU-step (one instance advanced by one step; the container holds one FMU
more, the consensus errors). Then ``--exits`` runs of the hosts without Python (the C host,
ecos' program and libcosim from C, short runs) count their exit status 0. Last line:
``ratio_ours_to_libcosim <x>`` (bipcons' master over libcosim from Python, wall per step).
Other processes share the CPU: compare the ratios, not the absolute times.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from bipcons.container import export_fmu
from bipcons.errors import SimulationError
from bipcons.export import ExportError, export_ssp, read_ssd, record_columns, unzip
from bipcons.fmus import loader
from bipcons.scenario import load
from bipcons.toolchains import run_c_host, run_cosim_c, run_ecos_cli, run_in_subprocess, steps

ROOT = Path(__file__).resolve().parent.parent
HOSTS = ROOT / "tests" / "hosts"
SMOKE_HOSTS = ("bipcons", "libcosim (C)", "C host (tests/hosts)")   # --smoke: no Python host


def _compile(tmp: Path) -> dict:
    """The C programs of tests/hosts (``{}`` without a C compiler)."""
    import fmpy
    import libcosimpy
    cc = loader.compiler()
    if cc is None:
        return {}
    headers = Path(fmpy.__file__).parent / "c-code"
    lib = Path(libcosimpy.__file__).parent / "libcosimc"
    cmds = {
        "fmi2_host": [cc, "-O2", "-I", str(headers), str(HOSTS / "fmi2_host.c"), "-o",
                      str(tmp / "fmi2_host"), "-ldl"],
        "cosim_host": [cc, "-O2", str(HOSTS / "cosim_host.c"), "-o", str(tmp / "cosim_host"),
                       f"-L{lib}", "-l:libcosimc.so", f"-Wl,-rpath,{lib}"],
    }
    out = {}
    for name, cmd in cmds.items():
        if subprocess.run(cmd, capture_output=True, check=False).returncode == 0:
            out[name] = tmp / name
    return out


_ZIP_CHECK = {
    "libcosim (Python)": ("from libcosimpy import CosimLogging\n"
                          "from libcosimpy.CosimLogging import CosimLogLevel\n"
                          "from libcosimpy.CosimExecution import CosimExecution\n"
                          "CosimLogging.log_output_level(CosimLogLevel.ERROR)\n"
                          "ex = CosimExecution.from_ssp_file(ssp_path=SSP, step_size=round(H * 1e9))\n"
                          "ok = ex.simulate_until(round(10 * H * 1e9))\n"),
    "ecos (Python)": ("from ecospy import EcosSimulation\n"
                      "sim = EcosSimulation(step_size=H, ssp_path=SSP)\n"
                      "sim.init()\nsim.step(10)\nsim.terminate()\nok = True\n"),
}


def _loads_zip(host: str, ssp: Path, h: float, cols, programs: dict, tmp: Path) -> str:
    """Whether ``host`` loads the zipped archive as exported (10 steps on it)."""
    import os
    import sys
    if host == "libcosim (C)":
        try:
            run_cosim_c(ssp, cols[:1], t_end=10 * h, h=h, program=programs["cosim_host"],
                        workdir=tmp)
        except (SimulationError, ExportError, KeyError):
            return "no: unzip it first"
        return "yes"
    script = (f"import os, sys\nSSP, H = {str(ssp)!r}, {h!r}\n{_ZIP_CHECK[host]}"
              "sys.stdout.flush()\nos._exit(0 if ok else 1)\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, env=dict(os.environ),
                       check=False, timeout=600)
    return "yes" if p.returncode == 0 else "no: unzip it first"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--t-end", type=float, default=20.0)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--exits", type=int, default=20, help="runs of each host without Python")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each host (best kept)")
    ap.add_argument("--no-ab", action="store_true", help="skip the loader/pythonfmu comparison")
    ap.add_argument("--smoke", action="store_true",
                    help="the smallest setting, to check that the script runs: T = 20 ms, FMUs "
                         "from the bipcons cache, bipcons' master and the two C hosts only")
    args = ap.parse_args(argv)
    if args.smoke:
        args.t_end, args.exits, args.no_ab, args.repeat = 0.02, 0, True, 1
    s = load(args.scenario)
    cols = [c for v in record_columns(s).values() for c in v]
    with tempfile.TemporaryDirectory(prefix="bench_toolchains_") as tmp:
        tmp = Path(tmp)
        fmus = None if args.smoke else tmp / "fmus"     # None: the bipcons FMU cache
        ssp = export_ssp(s, tmp, fmu_dir=fmus)
        container = export_fmu(s, tmp / "container", fmu_dir=fmus)
        folder = unzip(ssp, tmp / s.name)
        h, n_fmu = read_ssd(folder).h, len(read_ssd(folder).components)
        K = steps(args.t_end, h)
        every = max(1, round(s.communication.output_interval / h))
        programs = _compile(tmp)
        print(f"scenario {s.name}: {n_fmu} FMU instances, T = {args.t_end:g} s, h = {h:g} s, "
              f"{K} steps; archive {ssp.stat().st_size / 1e6:.2f} MB, one-FMU network "
              f"{container.stat().st_size / 1e6:.2f} MB")
        t_ref, Y_ref, _, _ = run_in_subprocess("bipcons", folder, args.scenario, t_end=args.t_end,
                                               feedthrough=False)
        ref = {round(t / h): y for t, y in zip(t_ref, Y_ref)}

        hosts = {
            "bipcons": lambda: run_in_subprocess("bipcons", folder, args.scenario, t_end=args.t_end,
                                                 every=every, feedthrough=False)[:3],
            "libcosim (Python)": lambda: run_in_subprocess("libcosim", folder, args.scenario,
                                                           t_end=args.t_end, every=every)[:3],
            "libcosim (C)": lambda: run_cosim_c(folder, cols, t_end=args.t_end,
                                                program=programs["cosim_host"], workdir=tmp),
            "ecos (Python)": lambda: run_in_subprocess("ecos", folder, args.scenario,
                                                       t_end=args.t_end, every=every,
                                                       parameter_set=False)[:3],
            "ecos CLI": lambda: run_ecos_cli(ssp, cols, t_end=args.t_end, every=every,
                                             workdir=tmp / "ecos"),
            "FMPy simulate_ssp": lambda: run_in_subprocess("fmpy", ssp, args.scenario,
                                                           t_end=args.t_end, every=every)[:3],
            "container in FMPy": lambda: run_in_subprocess("container", container, args.scenario,
                                                           t_end=args.t_end, every=every)[:3],
            "C host (tests/hosts)": lambda: run_c_host(folder, cols, t_end=args.t_end,
                                                       program=programs["fmi2_host"],
                                                       workdir=tmp / "chost"),
        }
        loads = {"bipcons": "the unzipped folder", "libcosim (Python)": None,
                 "libcosim (C)": None, "ecos (Python)": None, "ecos CLI": "yes",
                 "FMPy simulate_ssp": "yes", "container in FMPy": "yes (one FMU)",
                 "C host (tests/hosts)": "the unzipped FMUs (its plan)"}
        if args.smoke:
            hosts = {k: v for k, v in hosts.items() if k in SMOKE_HOSTS}
        rows = []
        for name, run in hosts.items():
            walls, result = [], None
            for _ in range(args.repeat):
                try:
                    result = run()
                except (SimulationError, KeyError) as e:
                    print(f"{name:<22} not run: {e}")
                    result = None
                    break
                walls.append(result[2])
            if result is None:
                continue
            t, Y, _ = result
            Y = Y[:, :len(cols)]                  # the container: the series, not delta
            diff = max(float(np.abs(y - ref[round(tk / h)]).max()) for tk, y in zip(t, Y))
            n = n_fmu + (name == "container in FMPy")
            if loads[name] is None:
                loads[name] = _loads_zip(name, ssp, h, cols, programs, tmp)
            rows.append((name, loads[name], diff, min(walls), 1e6 * min(walls) / (K * n)))
            print(f"{name:<22} max difference {diff:.2g}, {rows[-1][4]:.1f} us per FMU-step", flush=True)
        print("\n| host | loads the archive unchanged | max difference from bipcons | stepping wall "
              "| us per FMU-step |\n|---|---|---|---|---|")
        for name, ld, diff, wall, us in rows:
            print(f"| {name} | {ld} | {diff:.2g} | {wall:.2f} s | {us:.1f} |")
        if not args.smoke:
            _ns_times(args, folder, K, n_fmu)
        if not args.no_ab:
            _loader_ab(args, s, folder, tmp)
        if args.exits:
            _exits(args, s, ssp, folder, cols, programs, tmp)
        walls = {name: wall for name, _, _, wall, _ in rows}
        if "libcosim (Python)" in walls:
            print(f"ratio_ours_to_libcosim {walls['bipcons'] / walls['libcosim (Python)']:.3f}")


def _ns_times(args, folder, K, n_fmu) -> None:
    """bipcons' master handing the FMUs libcosim's nanosecond times against exact grid times,
    alternating: what those times cost the FMUs with everything else equal."""
    exact, ns = [], []
    for _ in range(max(2, args.repeat)):
        for store, flag in ((exact, False), (ns, True)):
            store.append(run_in_subprocess("bipcons", folder, args.scenario, t_end=args.t_end,
                                           every=10, nanosecond_times=flag)[2])
    e, n = min(exact), min(ns)
    print(f"bipcons master, exact grid times: {1e6 * e / (K * n_fmu):.2f} us/FMU-step; "
          f"libcosim's ns times: {1e6 * n / (K * n_fmu):.2f} us/FMU-step")
    print(f"fmu_cost_ns_over_exact {n / e:.3f}")


def _loader_ab(args, s, folder, tmp) -> None:
    """libcosim (Python), T = 5 s: the archive's FMUs with their loader against the same archive
    built without it (as without a C compiler: pythonfmu's own binaries), alternating."""
    from bipcons.fmus import build
    real = loader.compiler
    try:
        loader.compiler = lambda: None          # the builder's fallback, as without a compiler
        build._NOTICE.append("bench")           # (its one-line notice is not news here)
        bare = unzip(export_ssp(s, tmp / "bare", fmu_dir=tmp / "fmus_bare"), tmp / "bare" / s.name)
    finally:
        loader.compiler = real
    walls: dict = {"loader": [], "pythonfmu": []}
    for _ in range(max(3, args.repeat)):
        for name, where in (("loader", folder), ("pythonfmu", bare)):
            walls[name].append(run_in_subprocess("libcosim", where, args.scenario, t_end=5.0,
                                                 record=False)[2])
    K = steps(5.0, read_ssd(folder).h) * len(read_ssd(folder).components)
    print(f"libcosim (Python), T = 5 s: with the loader {1e6 * min(walls['loader']) / K:.1f} "
          f"us/FMU-step, pythonfmu's own binaries {1e6 * min(walls['pythonfmu']) / K:.1f}")
    print(f"ratio_loader_to_pythonfmu {min(walls['loader']) / min(walls['pythonfmu']):.3f}")


def _exits(args, s, ssp, folder, cols, programs, tmp) -> None:
    """Exit status of the hosts without Python over ``--exits`` short runs each."""
    runs = {
        "C host, 1 s": lambda: run_c_host(folder, cols, t_end=1.0, program=programs["fmi2_host"],
                                          workdir=tmp / "exits_c"),
        "ecos CLI, 0.1 s": lambda: run_ecos_cli(ssp, cols, t_end=0.1, workdir=tmp / "exits_ecos"),
        "libcosim (C), 1 s": lambda: run_cosim_c(folder, cols, t_end=1.0,
                                                 program=programs["cosim_host"],
                                                 workdir=tmp / "exits_cosim"),
    }
    for name, run in runs.items():
        ok, why = 0, ""
        for _ in range(args.exits):
            try:
                (tmp / "exits_c").mkdir(exist_ok=True)
                (tmp / "exits_cosim").mkdir(exist_ok=True)
                run()
                ok += 1
            except (SimulationError, KeyError) as e:
                why = str(e)
        print(f"exit status 0 in {ok} of {args.exits} runs: {name}" + (f" ({why})" if why else ""))


if __name__ == "__main__":
    main()
