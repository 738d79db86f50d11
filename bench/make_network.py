"""Write scenario files of the paper's agents on large random balanced digraphs (issue 25).

    python bench/make_network.py                 # scenarios/n6.toml, n12, n50, n200 (seed 0, 2 pinned)
    python bench/make_network.py --sizes 50 --seed 3 --pinned 1 --out /tmp/nets
    python bench/make_network.py --smoke --out /tmp/nets    # n6 only, then validated

Each file is checked by loading it back (``bipcons.scenario.load``); prints one line per file
with its followers, edges and ``min Re lambda(L_G)``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> None:
    from bipcons.networks import network_text
    from bipcons.scenario import load
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[6, 12, 50, 200])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pinned", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "scenarios"))
    ap.add_argument("--smoke", action="store_true", help="n6 only")
    args = ap.parse_args(argv)
    sizes = [6] if args.smoke else args.sizes
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for n in sizes:
        path = out / f"n{n}.toml"
        path.write_text(network_text(n, seed=args.seed, pinned=args.pinned))
        s = load(path)
        lam = s.graph.spectrum().real.min()
        print(f"{path}: {s.n_followers} followers, {int((s.graph.adj != 0).sum())} edges, "
              f"min Re lambda(L_G) = {lam:.4g}")


if __name__ == "__main__":
    main()
