"""Profile a puppet film per compiled operation (XLA thunks on the CPU; issue 21).

    python experiments/profile_puppet_ops.py [--parts 10] [--points 2000] [--levels 3]
        [--size 512] [--frames 16] [--batch-size 8] [--top 30]

The puppet of ``bench_puppet.py``; one :func:`diffffd.render_puppet` film run twice untimed
(compiled, caches warm), once timed by the wall clock, then once under
``jax.profiler.trace(..., create_perfetto_trace=True)``. On XLA:CPU that trace holds one event
per thunk (a fusion, a scatter, a while loop, ...): the script sums their durations by name and
prints milliseconds a frame with the number of calls, the largest first. Nested events (a
``while`` loop and the fusions in its body) are each counted, so the rows do not add up to the
frame; the trace also slows the film down a little (both wall times are printed). Minor page
faults of the timed film are printed too (a buffer over glibc's mmap threshold, 32 MiB at
most, is mapped and faulted in again at every call).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import resource
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_puppet import build  # noqa: E402


def thunk_times(trace_dir: str) -> tuple[collections.Counter, collections.Counter]:
    """Total microseconds and calls per event name of the perfetto trace in ``trace_dir``
    (Python frames, named ``$...``, left out)."""
    path = glob.glob(os.path.join(trace_dir, "**", "*.json.gz"), recursive=True)[0]
    with gzip.open(path) as f:
        events = json.load(f)
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith("$"):
            total[e["name"]] += e.get("dur", 0)
            calls[e["name"]] += 1
    return total, calls


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", type=int, default=10)
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--top", type=int, default=30)
    args = p.parse_args(argv)

    import jax

    from diffffd._animate import RenderSettings
    from diffffd._puppet import part_poses
    from diffffd._rig import puppet_program_for, render_puppet

    puppet, _ = build(args.parts, args.points, args.size, args.levels)
    times = np.linspace(0.0, 1.0, args.frames)
    settings = RenderSettings(batch_size=args.batch_size)
    program = puppet_program_for(puppet, [part_poses(q, times) for q in puppet.parts])

    def film():
        for _ in render_puppet(puppet, times, render=settings, program=program):
            pass

    film()
    film()
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t0 = time.perf_counter()
    film()
    wall = (time.perf_counter() - t0) / args.frames
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / args.frames
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            t0 = time.perf_counter()
            film()
            traced = (time.perf_counter() - t0) / args.frames
        total, calls = thunk_times(folder)
    print(
        f"{args.parts} parts, {args.points} control points, level {args.levels}, "
        f"{args.size}², {args.frames} frames in batches of {args.batch_size}"
    )
    print(
        f"wall {1e3 * wall:.1f} ms a frame ({1e3 * traced:.1f} traced), {faults:.0f} minor faults a frame"
    )
    print(f"{'ms a frame':>10} {'calls':>7}  operation")
    for name, us in total.most_common(args.top):
        print(f"{us / 1e3 / args.frames:10.3f} {calls[name]:7d}  {name[:90]}")


if __name__ == "__main__":
    main()
