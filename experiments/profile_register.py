"""Profile one ``diffffd.register`` call per pair (cProfile; issue 19).

    python experiments/profile_register.py [--pairs moto2 large] [--top 30]

Each pair: one untimed call (caches warm), then one profiled call; prints the functions with
the most own time and the most cumulative time.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_register import PAIRS, make_pair  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairs", nargs="*", default=["moto2", "large"], choices=PAIRS)
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--large-disp", type=float, default=15.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    import diffffd

    for name in args.pairs:
        src, tgt, *_ = make_pair(name, args)
        diffffd.register(src, tgt)
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        r = diffffd.register(src, tgt)
        prof.disable()
        print(f"== {name}: {time.perf_counter() - t0:.3f} s (profiled), success {r.success}")
        for h in r.history:
            print("  ", h.get("stage"), h.get("steps"), h.get("message", "")[:100])
        st = pstats.Stats(prof)
        st.sort_stats("tottime").print_stats(args.top)
        st.sort_stats("cumulative").print_stats(args.top)


if __name__ == "__main__":
    main()
