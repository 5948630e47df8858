"""Benchmark: evaluate + render versus OpenGL on Mesa llvmpipe (moderngl, EGL, headless).

    python experiments/bench_render_gl.py [--levels 3 4] [--size 512] [--grid 9] [--repeat 30]

The same scene on both sides, in one process: a ``--grid`` x ``--grid`` control grid over a
``--size``-squared RGB texture (``skimage.data.astronaut()``), posed by a smooth swirl,
subdivided ``--levels`` times (level 3 of the 81-point grid: 8 192 triangles; level 4: 32 768).

- diffffd: one jitted function ``renderer(surface.evaluate(points), image)`` (evaluation of
  the finest positions from the control points included), float32 RGB out, blocking until
  ready; also its parts (evaluate alone, render alone of fixed positions);
- OpenGL 3.3 on llvmpipe (Mesa's software rasterizer on the same cores): per frame the finest
  positions from the control points by the ``scipy.sparse`` CSR product of the composed
  stencil (ghosts are none: the grid has no tags), upload of the vertex buffer, one indexed
  draw of the textured triangles (bilinear texture, the texture uploaded once), read-back of
  the RGB frame and its conversion to float32 in [0, 1] (what diffffd returns).

The two take turns call by call (medians of ``--repeat``), so a loaded machine slows them
alike; also reported: the mean absolute difference of the two frames where both cover (the
rasterizers differ on edge pixels and in texture rounding, 8-bit in GL). Writes
``config.json`` and ``metrics.json`` to ``experiments/results/bench_render_gl/``. Needs
``moderngl`` (``pip install -e '.[bench]'``) and Mesa's EGL (Debian ``libegl1
libgl1-mesa-dri``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine, results_dir, write_json  # noqa: E402

NAME = "bench_render_gl"

_VERTEX = """
#version 330
uniform vec2 size;        // output (W, H) in pixels
uniform vec2 tex_size;    // texture (W, H) in pixels
in vec2 position;         // deformed, output pixels (x, y), y down, pixel centres at integers
in vec2 rest;             // texture coordinates in source pixels
out vec2 uv;
void main() {
    vec2 ndc = (position + 0.5) / size * 2.0 - 1.0;
    gl_Position = vec4(ndc.x, -ndc.y, 0.0, 1.0);
    uv = (rest + 0.5) / tex_size;
}
"""
_FRAGMENT = """
#version 330
uniform sampler2D image;
in vec2 uv;
out vec4 colour;
void main() { colour = texture(image, uv); }
"""


def swirl(points: np.ndarray, size: int, amount: float = 0.35) -> np.ndarray:
    c = np.array([size / 2, size / 2])
    d = points - c
    ang = amount * np.exp(-(d**2).sum(1) / (2 * (0.3 * size) ** 2))
    cos, sin = np.cos(ang), np.sin(ang)
    return c + np.stack([cos * d[:, 0] - sin * d[:, 1], sin * d[:, 0] + cos * d[:, 1]], 1)


def grid_mesh(side: int, size: int):
    """A ``side`` x ``side`` grid over the image (border on the pixel centres 0 and size-1)."""
    t = np.linspace(0.0, size - 1.0, side)
    xs, ys = np.meshgrid(t, t)
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    tri = []
    for i in range(side - 1):
        for j in range(side - 1):
            a, b, c, d = i * side + j, i * side + j + 1, (i + 1) * side + j, (i + 1) * side + j + 1
            tri += [[a, b, d], [a, d, c]]
    return pts, np.array(tri)


def median_times(fns: dict, repeat: int) -> dict:
    for fn in fns.values():
        fn()
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(v)) for name, v in times.items()}


def gl_peer(surface, image: np.ndarray, size: int):
    """A moderngl (EGL) renderer of the surface's finest mesh; returns ``frame(points)``."""
    import moderngl

    ctx = moderngl.create_standalone_context(backend="egl")
    prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
    prog["size"].value = (float(size), float(size))
    prog["tex_size"].value = (float(image.shape[1]), float(image.shape[0]))
    tex = ctx.texture((image.shape[1], image.shape[0]), 3, (image * 255).round().astype("u1"))
    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
    tex.repeat_x = tex.repeat_y = False
    tex.use(0)
    prog["image"].value = 0
    fbo = ctx.simple_framebuffer((size, size), components=3)
    fbo.use()
    rest = np.asarray(surface.rest, np.float32)
    tri = np.asarray(surface.triangles, np.int32)
    ibo = ctx.buffer(tri.tobytes())
    rest_buf = ctx.buffer(rest.tobytes())
    pos_buf = ctx.buffer(reserve=rest.nbytes)
    vao = ctx.vertex_array(
        prog, [(pos_buf, "2f", "position"), (rest_buf, "2f", "rest")], index_buffer=ibo
    )
    S = surface.limit_stencil.to_csr().astype(np.float32)  # no tags: no ghost columns

    def frame(points: np.ndarray) -> np.ndarray:
        pos = S @ points  # evaluate: the composed stencil as one CSR product
        pos_buf.write(np.ascontiguousarray(pos, np.float32))
        fbo.clear(0.0, 0.0, 0.0)
        vao.render(moderngl.TRIANGLES)
        raw = fbo.read(components=3, alignment=1)
        return np.frombuffer(raw, np.uint8).reshape(size, size, 3)[::-1].astype(np.float32) / 255

    return frame, ctx.info["GL_RENDERER"]


def bench_level(level: int, args) -> dict:
    import jax
    import jax.numpy as jnp
    from bench_render import astronaut

    from diffffd import ControlMesh, Renderer, Surface

    size = args.size
    image = astronaut(size)
    pts, tri = grid_mesh(args.grid, size)
    surface = Surface(ControlMesh(pts, tri), levels=level)
    moved = swirl(pts, size).astype(np.float32)
    renderer = Renderer.from_surface(surface, shape=(size, size))
    img_j, moved_j = jnp.asarray(image), jnp.asarray(moved)

    @jax.jit
    def frame_from_controls(x, img):
        return renderer(surface.evaluate(x), img)

    evaluate = jax.jit(surface.evaluate)
    positions = evaluate(moved_j)
    render_only = jax.jit(lambda p, img: renderer(p, img))
    gl_frame, gl_name = gl_peer(surface, image, size)
    fns = {
        "diffffd": lambda: frame_from_controls(moved_j, img_j).block_until_ready(),
        "llvmpipe": lambda: gl_frame(moved),
        "diffffd_evaluate": lambda: evaluate(moved_j).block_until_ready(),
        "diffffd_render": lambda: render_only(positions, img_j).block_until_ready(),
    }
    t = median_times(fns, args.repeat)
    ours = np.asarray(frame_from_controls(moved_j, img_j))
    theirs = gl_frame(moved)
    both = (ours.sum(-1) > 0) & (theirs.sum(-1) > 0)
    return {
        "level": level,
        "triangles": int(surface.triangles.shape[0]),
        "vertices": int(surface.n_vertices),
        "gl_renderer": gl_name,
        "diffffd_ms": 1e3 * t["diffffd"],
        "llvmpipe_ms": 1e3 * t["llvmpipe"],
        "ratio_vs_llvmpipe": t["diffffd"] / t["llvmpipe"],
        "diffffd_evaluate_ms": 1e3 * t["diffffd_evaluate"],
        "diffffd_render_ms": 1e3 * t["diffffd_render"],
        "mean_abs_difference": float(np.abs(ours - theirs)[both].mean()),
        "coverage_difference_pixels": int(np.sum((ours.sum(-1) > 0) != (theirs.sum(-1) > 0))),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--grid", type=int, default=9)
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args(argv)
    out_dir = results_dir(NAME)
    write_json(out_dir / "config.json", {**vars(args), "machine": machine(), "dtype": "float32"})
    rows = []
    print(
        f"{'L':>2} {'tris':>7} {'diffffd ms':>11} {'llvmpipe ms':>12} {'ratio':>6} "
        f"{'evaluate ms':>12} {'render ms':>10} {'mean |diff|':>12}"
    )
    for level in args.levels:
        r = bench_level(level, args)
        rows.append(r)
        write_json(out_dir / "metrics.json", rows)
        print(
            f"{level:>2} {r['triangles']:>7} {r['diffffd_ms']:>11.2f} {r['llvmpipe_ms']:>12.2f} "
            f"{r['ratio_vs_llvmpipe']:>6.2f} {r['diffffd_evaluate_ms']:>12.2f} "
            f"{r['diffffd_render_ms']:>10.2f} {r['mean_abs_difference']:>12.4f}",
            flush=True,
        )
    print(f"({rows[0]['gl_renderer']}); results in {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
