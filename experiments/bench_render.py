"""Benchmark: push render, pull warp and point location versus scikit-image / SciPy peers.

    python experiments/bench_render.py [--sizes 512 1024] [--control-points 200] [--levels 3]
    python experiments/bench_render.py --peak-memory [--peak-size 4096]

On one RGB image (``skimage.data.astronaut()`` resized) and one deformed finest mesh (a
Delaunay control mesh of about ``--control-points`` points, subdivided ``--levels`` times by
``diffffd.Surface``, control points moved by a smooth swirl), in the same process:

- push render: ``diffffd.Renderer`` (jitted, float32) versus scikit-image
  ``PiecewiseAffineTransform`` (estimated on the same deformed -> rest vertex pairs) + ``warp``
  (order 1); also the render including ``Surface.evaluate`` and a ``jax.vmap`` batch of poses;
- pull warp: ``PullWarp.sample`` (deformed pixel positions + bilinear sampling) versus
  ``scipy.ndimage.map_coordinates(order=1)`` on the same coordinates;
- point location of all pixel centres of a 1024 x 1024 image (``locate_pixels``, and
  ``locate_points`` on the same centres).

``--peak-memory`` only renders one ``--peak-size``-squared RGB frame (for ``/usr/bin/time -v``).
Writes ``config.json`` and ``metrics.json`` to ``experiments/results/bench_render/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import jittered_grid_mesh, machine, results_dir, timeit, write_json  # noqa: E402

from diffffd._locate import locate_pixels, locate_points  # noqa: E402
from diffffd._render import Renderer  # noqa: E402
from diffffd._warp import PullWarp, sample_bilinear  # noqa: E402

NAME = "bench_render"


def astronaut(size: int) -> np.ndarray:
    """``skimage.data.astronaut()`` (512 x 512 RGB) resized (bicubic) to size^2, float32."""
    from PIL import Image
    from skimage import data

    img = Image.fromarray(data.astronaut())
    if size != img.width:
        img = img.resize((size, size), Image.Resampling.BICUBIC)
    return np.asarray(img, np.float32) / np.float32(255)


def swirl(points: np.ndarray, size: int, amount: float = 0.35) -> np.ndarray:
    """A smooth fold-free deformation: rotation about the centre falling off with radius."""
    c = np.array([size / 2, size / 2])
    d = points - c
    ang = amount * np.exp(-(d**2).sum(1) / (2 * (0.3 * size) ** 2))
    cos, sin = np.cos(ang), np.sin(ang)
    return c + np.stack([cos * d[:, 0] - sin * d[:, 1], sin * d[:, 0] + cos * d[:, 1]], 1)


def build_scene(size: int, n_points: int, levels: int, seed: int = 0):
    """Control mesh, its surface, rest/deformed finest positions (pixels of a size^2 image)."""
    from diffffd import ControlMesh, Surface

    pts, tri = jittered_grid_mesh(n_points, size=size - 1.0, seed=seed)
    mesh = ControlMesh(pts, tri)
    surface = Surface(mesh, levels=levels)
    moved = jnp.asarray(swirl(pts, size), jnp.float32)
    return surface, moved


def bench_size(size: int, args) -> dict:
    from skimage.transform import PiecewiseAffineTransform, warp

    img = astronaut(size)
    img_j = jnp.asarray(img)
    surface, moved = build_scene(size, args.control_points, args.levels)
    rest = np.asarray(surface.rest)
    tri = np.asarray(surface.triangles)
    positions = surface.evaluate(moved)
    pos_np = np.asarray(positions, np.float64)

    out: dict = {"size": size, "triangles": int(len(tri)), "vertices": int(len(rest))}
    t0 = time.perf_counter()
    renderer = Renderer.from_surface(surface, shape=(size, size))
    out["renderer_build_s"] = time.perf_counter() - t0
    out["tile"] = renderer.tiles[0]

    t0 = time.perf_counter()
    frame = renderer(positions, img_j).block_until_ready()
    out["render_first_call_s"] = time.perf_counter() - t0
    out["render_s"] = timeit(lambda: renderer(positions, img_j).block_until_ready(), repeat=15)

    @jax.jit
    def frame_from_controls(x, image):
        return renderer(surface.evaluate(x), image)

    frame_from_controls(moved, img_j).block_until_ready()
    out["render_with_surface_s"] = timeit(
        lambda: frame_from_controls(moved, img_j).block_until_ready(), repeat=15
    )

    batch = args.batch
    rng = np.random.default_rng(1)
    poses = jnp.asarray(
        np.stack([swirl(np.asarray(moved), size, a) for a in rng.uniform(0.1, 0.4, batch)]),
        jnp.float32,
    )
    batched = jax.jit(jax.vmap(frame_from_controls, in_axes=(0, None)))
    batched(poses, img_j).block_until_ready()
    out["render_batch"] = batch
    out["render_batch_s"] = timeit(lambda: batched(poses, img_j).block_until_ready(), repeat=5)

    if args.no_skimage:
        return _pull_and_rates(out, surface, positions, img, img_j, size, batch)
    # scikit-image: the inverse map output (deformed) -> input (rest) estimated from the same
    # vertex pairs (it triangulates the deformed vertices itself, by Delaunay).
    t0 = time.perf_counter()
    # The deprecated ``estimate`` tolerates the sliver triangles Delaunay adds along the
    # (straight) border; ``from_estimate`` fails as a whole on them.
    tform = PiecewiseAffineTransform()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        tform.estimate(pos_np, rest)
    out["skimage_estimate_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = warp(img, tform, order=1, output_shape=(size, size))
    out["skimage_warp_s"] = time.perf_counter() - t0
    out["skimage_total_s"] = out["skimage_estimate_s"] + out["skimage_warp_s"]
    out["speedup_vs_skimage_warp"] = out["skimage_warp_s"] / out["render_s"]
    out["speedup_vs_skimage_total"] = out["skimage_total_s"] / out["render_s"]
    frame = np.asarray(frame)
    both = (frame.sum(-1) > 0) & (ref.sum(-1) > 0)
    diff = np.abs(frame - ref)[both]
    out["max_abs_diff_vs_skimage"] = float(np.percentile(diff, 99.9)) if diff.size else None
    out["median_abs_diff_vs_skimage"] = float(np.median(diff)) if diff.size else None
    return _pull_and_rates(out, surface, positions, img, img_j, size, batch)


def _pull_and_rates(out, surface, positions, img, img_j, size, batch) -> dict:
    # Pull warp versus map_coordinates on the same coordinates.
    t0 = time.perf_counter()
    pull = PullWarp.from_surface(surface, (size, size))
    out["pull_build_s"] = time.perf_counter() - t0
    out["pull_pixels"] = pull.n_pixels

    @jax.jit
    def pull_sample(p, target):
        return pull.sample(target, p)[0]

    pull_sample(positions, img_j).block_until_ready()
    out["pull_warp_s"] = timeit(lambda: pull_sample(positions, img_j).block_until_ready())
    coords = np.asarray(pull.positions(positions), np.float64)
    sampler = jax.jit(lambda t, xy: sample_bilinear(t, xy)[0])
    coords_j = jnp.asarray(coords, jnp.float32)
    sampler(img_j, coords_j).block_until_ready()
    out["bilinear_only_s"] = timeit(lambda: sampler(img_j, coords_j).block_until_ready())

    from scipy.ndimage import map_coordinates

    def scipy_pull():
        return np.stack(
            [map_coordinates(img[..., c], [coords[:, 1], coords[:, 0]], order=1) for c in range(3)],
            -1,
        )

    out["map_coordinates_s"] = timeit(scipy_pull, repeat=5)
    out["pull_speedup_vs_map_coordinates"] = out["map_coordinates_s"] / out["pull_warp_s"]
    ours = np.asarray(sampler(img_j, coords_j))
    inside = (coords >= 0).all(1) & (coords[:, 0] <= size - 1) & (coords[:, 1] <= size - 1)
    out["pull_max_abs_diff"] = float(np.abs(ours - scipy_pull())[inside].max())
    out["fps"] = 1.0 / out["render_s"]
    out["fps_with_surface"] = 1.0 / out["render_with_surface_s"]
    out["fps_batched"] = batch / out["render_batch_s"]
    return out


def bench_locate(size: int, args) -> dict:
    surface, _ = build_scene(size, args.control_points, args.levels)
    rest, tri = np.asarray(surface.rest), np.asarray(surface.triangles)
    yy, xx = np.mgrid[0:size, 0:size]
    centres = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64)
    out = {"size": size, "triangles": int(len(tri))}
    out["locate_pixels_s"] = timeit(lambda: locate_pixels((size, size), rest, tri), repeat=5)
    out["locate_points_s"] = timeit(lambda: locate_points(centres, rest, tri), repeat=3)
    loc = locate_pixels((size, size), rest, tri)
    out["inside_fraction"] = float(loc.inside.mean())
    return out


def peak_memory(args) -> dict:
    size = args.peak_size
    img = jnp.asarray(astronaut(size))
    surface, moved = build_scene(size, args.control_points, args.levels)
    renderer = Renderer.from_surface(surface, shape=(size, size))
    positions = surface.evaluate(moved)
    t0 = time.perf_counter()
    frame = renderer(positions, img).block_until_ready()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    frame = renderer(positions, img).block_until_ready()
    return {
        "size": size,
        "triangles": int(surface.triangles.shape[0]),
        "first_call_s": first,
        "render_s": time.perf_counter() - t0,
        "mean": float(jnp.mean(frame)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    parser.add_argument("--control-points", type=int, default=200)
    parser.add_argument("--levels", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--locate-size", type=int, default=1024)
    parser.add_argument("--no-skimage", action="store_true", help="skip the slow peer")
    parser.add_argument("--peak-memory", action="store_true")
    parser.add_argument("--peak-size", type=int, default=4096)
    args = parser.parse_args(argv)

    out_dir = results_dir(NAME)
    config = {**vars(args), "machine": machine(), "dtype": "float32"}
    if args.peak_memory:
        res = peak_memory(args)
        write_json(out_dir / "config.json", config)
        write_json(out_dir / "metrics_peak_memory.json", res)
        print(
            f"rendered {res['size']}^2 RGB, {res['triangles']} triangles: "
            f"{res['render_s']:.3f} s (first call {res['first_call_s']:.2f} s)"
        )
        return 0

    metrics = {"render": [bench_size(s, args) for s in args.sizes]}
    metrics["locate"] = bench_locate(args.locate_size, args)
    write_json(out_dir / "config.json", config)
    write_json(out_dir / "metrics.json", metrics)

    print(
        f"{'size':>6} {'tris':>7} {'render ms':>10} {'fps':>6} {'+surface ms':>12} "
        f"{'batch fps':>10} {'skimage s':>10} {'ratio':>7} {'pull ms':>8} {'map_coord ms':>13} "
        f"{'ratio':>6}"
    )
    for r in metrics["render"]:
        print(
            f"{r['size']:>6} {r['triangles']:>7} {1e3 * r['render_s']:>10.1f} {r['fps']:>6.1f} "
            f"{1e3 * r['render_with_surface_s']:>12.1f} {r['fps_batched']:>10.1f} "
            f"{r.get('skimage_total_s', float('nan')):>10.2f} "
            f"{r.get('speedup_vs_skimage_total', float('nan')):>7.0f} "
            f"{1e3 * r['pull_warp_s']:>8.1f} {1e3 * r['map_coordinates_s']:>13.1f} "
            f"{r['pull_speedup_vs_map_coordinates']:>6.1f}"
        )
    loc = metrics["locate"]
    print(
        f"locate all pixels of {loc['size']}^2 ({loc['triangles']} triangles): "
        f"locate_pixels {loc['locate_pixels_s']:.3f} s, locate_points {loc['locate_points_s']:.3f} s"
    )
    print(f"results in {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
