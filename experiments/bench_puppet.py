"""Benchmark: frames per second of a 10-part puppet against the one-part figure.

    python experiments/bench_puppet.py [--parts 10] [--points 2000] [--levels 3] [--size 512]
        [--frames 16] [--repeat 3] [--batch-size 8]

A puppet of ``--parts`` parts on a ``--size``² canvas, about ``--points`` control points in
all (a jittered grid over each part's square, Delaunay-triangulated, split evenly), level
``--levels``: part 0 is a backdrop over the whole canvas, the others are squares of the
astronaut portrait (RGBA) spread over it, each bound to the one before (a chain), every part
keyed with a wave. Measured in one process, on the same frame times:

- **puppet**: :func:`diffffd.render_puppet` (bindings, every part's surface and render,
  premultiplied compositing in the frame's draw order), frames delivered as NumPy arrays;
- **one part, same points**: a one-part puppet of about ``--points`` control points over the
  whole canvas (the same call);
- **one-picture scene**: :func:`diffffd.render_frames` of that one part's mesh and RGB image
  (the path of 1.x scenes).

With ``--stages``, also the film's own compiled steps (``diffffd._rig``: the surfaces, the
bindings' placements, each part's window render, the composite), each timed on its own
arguments as :func:`diffffd.render_puppet` passes them (median of 5 calls after one), in
milliseconds per frame.

With ``--edits``, instead: what the editor pays (it renders each change with
:func:`diffffd.render_puppet`, one frame, a fresh program): the first frame of the puppet in
a fresh process (compile and render), the same frame again, then one structure change at a
time on the now warm process: two parts swapped in the draw order, a part bound to another
parent, a part hidden, and a pose moved (every part's box changes). Run it once per source
tree (``PYTHONPATH``) for a before/after pair.

With ``--breakdown``, also where a puppet frame's time goes, in the same batches: the
bindings and surfaces alone (every part's control points and finest positions), then those
plus every part's push render placed on a canvas-sized layer (``PuppetProgram.layers``), and
the frame composited from those canvas-sized layers (the peer of the frame's compositing in
each part's own window).

Median of ``--repeat`` runs after a warm-up run (compilation reported separately). Writes
``config.json`` and ``metrics.json`` to ``experiments/results/bench_puppet/`` and prints a
table with the load average before and after (other processes make the numbers noisy).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import jittered_grid_mesh, machine, results_dir, write_json  # noqa: E402

from diffffd import ControlMesh, Pose, Surface  # noqa: E402
from diffffd._animate import RenderSettings, render_frames  # noqa: E402
from diffffd._keyframes import Keyframes  # noqa: E402
from diffffd._puppet import Part, Puppet, part_poses  # noqa: E402
from diffffd._rig import composite, puppet_program_for, render_puppet  # noqa: E402


def _square_mesh(n: int, x0: float, y0: float, side: float, seed: int) -> ControlMesh:
    pts, tri = jittered_grid_mesh(n, size=side, seed=seed)
    return ControlMesh(pts + [x0, y0], tri)


def _wave(mesh: ControlMesh, phase: float, amplitude: float) -> list[Pose]:
    keys = []
    for t in np.linspace(0.0, 1.0, 5):
        a = amplitude * np.sin(2 * np.pi * t + phase + mesh.points[:, :1] / 90.0)
        keys.append(Pose(mesh.points + np.hstack([a, 0.6 * a]), time=float(t)))
    return keys


def build(parts: int, points: int, size: int, levels: int) -> tuple[Puppet, Puppet]:
    from skimage import data

    photo = data.astronaut().astype(np.float32) / 255.0
    photo = np.dstack([photo, np.ones(photo.shape[:2], np.float32)])[:size, :size]
    per = max(16, points // parts)
    rng = np.random.default_rng(0)
    out = [
        Part(
            "part0",
            _square_mesh(per, 0, 0, size - 1, 0),
            photo,
            poses=_wave(_square_mesh(per, 0, 0, size - 1, 0), 0.0, 3.0),
        )
    ]
    side = size / 3.0
    for i in range(1, parts):
        x0, y0 = rng.uniform(0, size - side - 1, 2)
        mesh = _square_mesh(per, x0, y0, side, i)
        crop = photo[int(y0) : int(y0 + side) + 2, int(x0) : int(x0 + side) + 2]
        out.append(
            Part(
                f"part{i}",
                mesh,
                crop,
                offset=(int(x0), int(y0)),
                parent=f"part{i - 1}",
                poses=_wave(mesh, i, 4.0),
            )
        )
    puppet = Puppet(out, (size, size), levels=levels)
    whole = _square_mesh(points, 0, 0, size - 1, 99)
    one = Puppet(
        [Part("one", whole, photo, poses=_wave(whole, 0.0, 3.0))], (size, size), levels=levels
    )
    return puppet, one


def _time(fn, repeat: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return first, float(np.median(runs))


def _breakdown(puppet: Puppet, times: np.ndarray, args) -> list[tuple[str, float, float]]:
    """Stages of a puppet frame, jitted over the frames as render_puppet batches them."""
    import jax
    import jax.numpy as jnp

    poses = [part_poses(p, times) for p in puppet.parts]
    program = puppet_program_for(puppet, poses)
    dtype = jnp.result_type(float)
    pose = [
        tuple(jnp.asarray(getattr(pb, f), dtype) for pb in poses)
        for f in ("points", "tension", "normal")
    ]

    def surfaces(program, p, t, a):
        return jax.lax.map(lambda x: program.control_points(*x)[1], (p, t, a))

    def renders(program, p, t, a):
        def one(x):
            fine = program.control_points(*x)[1]
            return program.layers(fine)  # (every part's render, opacity and clip applied)

        return jax.lax.map(one, (p, t, a))

    def canvas_frames(program, p, t, a):  # the peer of the windowed compositing
        bg = jnp.zeros(4, dtype)

        def one(x):
            fine = program.control_points(*x)[1]
            return composite(program.layers(fine), jnp.arange(len(fine)), bg)

        return jax.lax.map(one, (p, t, a))

    rows = []
    steps = (
        ("  bindings+surfaces", surfaces),
        ("  + part layers", renders),
        ("  canvas-layer frame", canvas_frames),
    )
    for name, fn in steps:
        jitted = jax.jit(fn)

        def run(jitted=jitted):
            jax.block_until_ready(jitted(program, *pose))

        first, med = _time(run, args.repeat)
        rows.append((name, first, med))
    return rows


def _stages(puppet: Puppet, times: np.ndarray, args) -> dict[str, float]:
    """Milliseconds per frame of each compiled step of one :func:`render_puppet` film (the
    steps wrapped for one film, then restored)."""
    import jax

    from diffffd import _rig

    steps = {
        "surfaces": "_fine_batch",
        "placements": "_place_batch",
        "composite": "_composite_batch",
    }
    spent: dict[str, float] = {}
    calls = {"render": 0}
    originals = {n: getattr(_rig, n) for n in (*steps.values(), "_render_batch")}

    def timed(name, fn):
        def call(*a, **k):
            out = jax.block_until_ready(fn(*a, **k))
            runs = []
            for _ in range(5):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*a, **k))
                runs.append(time.perf_counter() - t0)
            spent[name] = spent.get(name, 0.0) + float(np.median(runs))
            return out

        return call

    def render(*a, **k):
        part = calls["render"] % len(puppet.parts)
        calls["render"] += 1
        return timed(f"render part {part}", originals["_render_batch"])(*a, **k)

    program = puppet_program_for(puppet, [part_poses(p, times) for p in puppet.parts])
    render_settings = RenderSettings(batch_size=args.batch_size)
    for _ in render_puppet(puppet, times, render=render_settings, program=program):
        pass  # (compiled once, untimed)
    try:
        for label, name in steps.items():
            setattr(_rig, name, timed(label, originals[name]))
        _rig._render_batch = render
        for _ in render_puppet(puppet, times, render=render_settings, program=program):
            pass
    finally:
        for name, fn in originals.items():
            setattr(_rig, name, fn)
    return {name: 1e3 * sec / len(times) for name, sec in spent.items()}


def _edits(puppet: Puppet) -> list[tuple[str, float]]:
    """Seconds of one render_puppet frame (as the editor draws a change) per edit, in order."""
    import dataclasses

    def frame(pup):
        t0 = time.perf_counter()
        dict(render_puppet(pup, [0.25]))
        return time.perf_counter() - t0

    parts = list(puppet.parts)
    swapped = parts[:]
    swapped[3], swapped[4] = swapped[4], swapped[3]
    reordered = dataclasses.replace(puppet, parts=swapped)
    rebound = reordered.replace_part("part6", parent="part0")
    hidden = rebound.replace_part("part2", visible=False)
    moved = hidden.replace_part(
        "part1",
        poses=[dataclasses.replace(p, points=p.points + [9.0, 5.0]) for p in parts[1].poses],
    )
    rows = [("first frame (fresh)", frame(puppet)), ("same frame again", frame(puppet))]
    for name, pup in (
        ("two parts swapped", reordered),
        ("a part re-bound", rebound),
        ("a part hidden", hidden),
        ("a pose moved", moved),
    ):
        rows.append((name, frame(pup)))
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=10)
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--levels", type=int, default=3)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--breakdown", action="store_true", help="time the stages of a frame too")
    ap.add_argument("--stages", action="store_true", help="time the film's compiled steps too")
    ap.add_argument("--edits", action="store_true", help="time the editor's edits instead")
    args = ap.parse_args(argv)
    out = results_dir("bench_puppet_edits" if args.edits else "bench_puppet")
    config = vars(args) | {"machine": machine(), "load_before": os.getloadavg()}
    write_json(out / "config.json", config)
    puppet, one = build(args.parts, args.points, args.size, args.levels)
    if args.edits:
        rows = _edits(puppet)
        metrics = dict(rows) | {"load_after": os.getloadavg()}
        write_json(out / "metrics.json", metrics)
        for name, sec in rows:
            print(f"{name:<22} {sec:>8.2f} s")
        print(f"load average before {config['load_before']}, after {metrics['load_after']}")
        return metrics
    times = np.linspace(0.0, 1.0, args.frames)
    render = RenderSettings(batch_size=args.batch_size)
    metrics: dict = {
        "control_points": int(sum(p.mesh.n_points for p in puppet.parts)),
        "one_part_points": int(one.parts[0].mesh.n_points),
    }
    rows = []
    for name, pup in (("puppet", puppet), ("one part", one)):
        program = puppet_program_for(pup, [part_poses(p, times) for p in pup.parts])
        metrics[f"{name} shaded pixels"] = int(
            sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in program.windows)
        )

        def run(pup=pup, program=program):
            for _ in render_puppet(pup, times, render=render, program=program):
                pass

        first, med = _time(run, args.repeat)
        rows.append((name, first, med))
    part = one.parts[0]
    surface = Surface(part.mesh, levels=args.levels)
    poses = Keyframes(part.mesh, part.poses).sample(times)
    rgb = np.asarray(part.image[..., :3])

    def run_scene():
        for _ in render_frames(surface, rgb, poses, render=render, progress=False):
            pass

    first, med = _time(run_scene, args.repeat)
    rows.append(("one-picture scene", first, med))
    if args.breakdown:
        rows += _breakdown(puppet, times, args)
    for name, first, med in rows:
        metrics[name] = {"first_s": first, "median_s": med, "fps": args.frames / med}
    metrics["puppet_vs_one_part"] = metrics["puppet"]["fps"] / metrics["one part"]["fps"]
    if args.stages:
        metrics["stages_ms_per_frame"] = _stages(puppet, times, args)
    metrics["load_after"] = os.getloadavg()
    write_json(out / "metrics.json", metrics)
    print(
        f"{metrics['control_points']} control points in {args.parts} parts, level {args.levels}, {args.size}²"
    )
    print(f"{'what':<20} {'first run s':>12} {'median s':>10} {'frames/s':>9}")
    for name, first, med in rows:
        print(f"{name:<20} {first:>12.2f} {med:>10.3f} {args.frames / med:>9.1f}")
    for name, ms in metrics.get("stages_ms_per_frame", {}).items():
        print(f"  {name:<18} {ms:>8.2f} ms a frame")
    print(f"load average before {config['load_before']}, after {metrics['load_after']}")
    return metrics


if __name__ == "__main__":
    main()
