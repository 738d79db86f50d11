"""Benchmark: the exported paper .ssp in libcosim, ecos and bipcons' master, in one run.

    python bench/toolchains.py [--t-end 20] [--scenario PATH]

Exports the scenario (``bipcons.export.export_ssp``), unzips it, then runs the same archive
(T = 20 s, h = 1 ms by default, no script, every fault from the archive's source FMU):

* libcosim (``simulate_until``, its last-value observer only), in a subprocess;
* ecos (``step``), in a subprocess, where ``ecospy`` loads (it needs Debian's libtbb12);
* bipcons' master on the archive read back (``bipcons.toolchains.run_bipcons``, recording every
  10 ms as ``bipcons run`` does), in a subprocess too, so every host pays the same start-up;
* bipcons' master again with libcosim's nanosecond times handed to the FMUs, against exact grid
  times, alternating: the FMUs' per-step cost under those times (target <= 1.2).

The runs alternate ``--repeat`` times and the best of each is kept. Prints wall times
(stepping loop only), microseconds per step and per FMU-step (one FMU-step =
one instance advanced by one communication step; 10 instances) and, as the last line,
``ratio_ours_to_libcosim <x>`` (wall time of bipcons' master over libcosim's; target <= 0.3).
Other processes on the machine share the CPU: compare the ratios, not the absolute times.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bipcons.errors import SimulationError
from bipcons.export import export_ssp, read_ssd, unzip
from bipcons.scenario import load
from bipcons.toolchains import run_in_subprocess, steps

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--t-end", type=float, default=20.0)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--repeat", type=int, default=2,
                    help="alternations of the hosts and of the ns/exact pair (best of each)")
    args = ap.parse_args(argv)
    s = load(args.scenario)
    with tempfile.TemporaryDirectory(prefix="bench_toolchains_") as tmp:
        ssp = export_ssp(s, tmp)
        folder = unzip(ssp, Path(tmp) / s.name)
        sysm = read_ssd(folder)
        h, n_fmu = sysm.step, len(sysm.components)
        K = steps(args.t_end, h)
        every = max(1, round(s.communication.output_interval / h))
        print(f"scenario {s.name}: {n_fmu} FMU instances, T = {args.t_end:g} s, h = {h:g} s, "
              f"{K} steps")
        walls = {}
        runs = [("libcosim", {"record": False}, 1), ("ecos", {"record": False}, 1),
                ("bipcons", {}, every)]
        for _ in range(args.repeat):          # alternate the hosts; keep the best of each
            for host, opts, ev in runs:
                if walls.get(host, 0.0) is None:
                    continue
                try:
                    _, _, wall, _ = run_in_subprocess(host, folder, args.scenario,
                                                      t_end=args.t_end, every=ev, **opts)
                except SimulationError as e:
                    print(f"{host:<10} not run: {e}")
                    walls[host] = None
                    continue
                walls[host] = min(wall, walls.get(host) or wall)
        walls = {k: v for k, v in walls.items() if v is not None}
        for host, wall in walls.items():
            print(f"{host:<10} wall {wall:8.3f} s   {1e6 * wall / K:8.1f} us/step   "
                  f"{1e6 * wall / (K * n_fmu):7.2f} us/FMU-step   (best of {args.repeat})")
        exact, ns = [], []
        for _ in range(args.repeat):
            for store, flag in ((exact, False), (ns, True)):
                _, _, wall, _ = run_in_subprocess("bipcons", folder, args.scenario,
                                                  t_end=args.t_end, every=every,
                                                  nanosecond_times=flag)
                store.append(wall)
        e, n = min(exact), min(ns)
        print(f"bipcons master, exact grid times: {1e6 * e / (K * n_fmu):.2f} us/FMU-step; "
              f"libcosim's ns times: {1e6 * n / (K * n_fmu):.2f} us/FMU-step")
        print(f"fmu_cost_ns_over_exact {n / e:.3f}")
        if "ecos" in walls:
            print(f"ratio_ecos_to_libcosim {walls['ecos'] / walls['libcosim']:.3f}")
        print(f"ratio_ours_to_libcosim {walls['bipcons'] / walls['libcosim']:.3f}")


if __name__ == "__main__":
    main()
