"""Benchmark: Surface build and evaluation (forward, VJP) versus the same stencil in scipy CSR.

    python experiments/bench_surface.py [--sizes 100 1000 10000] [--levels 1 2 3 4]

For each control mesh size and level: host build time of ``Surface``; ``surface.evaluate`` of
a concrete pose (float32: the host path with the composed stencil where the surface has one,
after its background composition), the same inside ``jax.jit`` (the factorized JAX path) and
its VJP with respect to the control points (jitted); and, in the
same process on the same data, the stencil as a ``scipy.sparse`` CSR matrix applied to the
extended control points (forward) and its transpose to the cotangent (VJP). Writes
``config.json`` and ``metrics.json`` to ``experiments/results/bench_surface/``.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, __import__("os").path.dirname(__file__))
from _common import jittered_grid_mesh, machine, results_dir, write_json  # noqa: E402

from diffffd import ControlMesh, Surface  # noqa: E402


def run_case(n_points: int, levels: int, *, n_tags: int = 8, seed: int = 0) -> dict:
    pts, tri = jittered_grid_mesh(n_points, seed=seed)
    mesh0 = ControlMesh(pts, tri)
    rng = np.random.default_rng(seed)
    from diffffd._topology import Topology

    topo = Topology.from_triangles(mesh0.triangles, mesh0.n_points)
    interior = np.flatnonzero(~topo.is_boundary_vertex)
    border = np.flatnonzero(topo.is_boundary_vertex)
    tags = np.concatenate(
        [
            rng.choice(interior, n_tags // 2, replace=False),
            rng.choice(border, n_tags // 2, replace=False),
        ]
    )
    mesh = ControlMesh(pts, tri, interpolating=tags.tolist())

    t0 = time.perf_counter()
    surface = Surface(mesh, levels=levels)
    build_s = time.perf_counter() - t0

    pose = jnp.asarray(pts + rng.normal(scale=2.0, size=pts.shape), dtype=jnp.float32)
    fwd = lambda: surface.evaluate(pose).block_until_ready()  # noqa: E731
    jitted = jax.jit(surface.evaluate)  # traced: the factorized JAX path
    jit_fwd = lambda: jitted(pose).block_until_ready()  # noqa: E731

    @jax.jit
    def vjp(x, ct):
        return jax.vjp(surface.evaluate, x)[1](ct)[0]

    ct = jnp.ones((surface.n_vertices, 2), dtype=jnp.float32)
    bwd = lambda: vjp(pose, ct).block_until_ready()  # noqa: E731
    t_c = time.perf_counter()
    fwd()
    compile_fwd_s = time.perf_counter() - t_c
    jit_fwd()
    # Large surfaces compose their stencil in the background from the third concrete call.
    fwd()
    fwd()
    host_ready = _wait_for_host(surface)
    S = surface.limit_stencil.to_csr().astype(np.float32)
    St = S.T.tocsr()
    x_ext = surface.extended_points_numpy(np.asarray(pose, dtype=np.float64)).astype(np.float32)
    ct_np = np.ones((surface.n_vertices, 2), dtype=np.float32)
    t_fwd, t_jit, t_bwd, t_sp_fwd, t_sp_bwd = _timings(
        [fwd, jit_fwd, bwd, lambda: S @ x_ext, lambda: St @ ct_np]
    )
    err = float(np.abs(np.asarray(surface.evaluate(pose)) - S @ x_ext).max())
    return {
        "control_points": int(mesh.n_points),
        "levels": levels,
        "finest_vertices": int(surface.n_vertices),
        "finest_triangles": int(surface.triangles.shape[0]),
        "stencil_nnz": int(surface.limit_stencil.nnz),
        "build_s": build_s,
        "compile_forward_s": compile_fwd_s,
        "forward_path": "host CSR" if host_ready else "jitted",
        "jax_forward_s": t_fwd,
        "jitted_forward_s": t_jit,
        "jitted_ratio_vs_scipy": t_jit / t_sp_fwd,
        "jax_vjp_s": t_bwd,
        "scipy_forward_s": t_sp_fwd,
        "scipy_vjp_s": t_sp_bwd,
        "forward_ratio_jax_over_scipy": t_fwd / t_sp_fwd,
        "vjp_over_forward": t_bwd / t_fwd,
        "vjp_over_jitted_forward": t_bwd / t_jit,
        "max_abs_diff_vs_scipy": err,
    }


def _timings(fns, *, rounds: int = 7, round_s: float = 2e-3, warm: int = 3) -> list[float]:
    """Median seconds per call of each of ``fns`` (each blocks until its result is ready):
    ``warm`` untimed calls each, then ``rounds`` rounds that time every function in turn over
    ``number`` calls (chosen per function so that a round lasts about ``round_s``)."""
    numbers = []
    for fn in fns:
        for _ in range(warm):
            fn()
        t0 = time.perf_counter()
        fn()
        numbers.append(max(1, min(1000, int(round_s / max(time.perf_counter() - t0, 1e-7)))))
    times = [[] for _ in fns]
    for _ in range(rounds):
        for fn, number, out in zip(fns, numbers, times, strict=True):
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            out.append((time.perf_counter() - t0) / number)
    return [float(np.median(t)) for t in times]


def _wait_for_host(surface, timeout: float = 60.0) -> bool:
    """Wait (at most ``timeout`` s) until the surface evaluates concrete poses on the host."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if ("host", True) in surface._device:
            return True
        if ("composing", ("host", True)) not in surface._device:
            return False  # too large: it stays on the jitted path
        time.sleep(0.05)
    return False


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3, 4])
    args = parser.parse_args(argv)
    out = results_dir("bench_surface")
    write_json(out / "config.json", {"sizes": args.sizes, "levels": args.levels, **machine()})
    rows = []
    header = (
        f"{'points':>7} {'L':>2} {'fine verts':>10} {'nnz':>10} {'build s':>8} "
        f"{'fwd ms':>8} {'scipy ms':>9} {'fwd/scipy':>9} {'jit ms':>8} {'jit/scipy':>9} "
        f"{'vjp ms':>8} {'scipy vjp':>9} {'vjp/jit':>7}"
    )
    print(header)
    for n in args.sizes:
        for L in args.levels:
            r = run_case(n, L)
            rows.append(r)
            print(
                f"{r['control_points']:>7} {L:>2} {r['finest_vertices']:>10} {r['stencil_nnz']:>10} "
                f"{r['build_s']:>8.3f} {1e3 * r['jax_forward_s']:>8.3f} "
                f"{1e3 * r['scipy_forward_s']:>9.3f} {r['forward_ratio_jax_over_scipy']:>9.2f} "
                f"{1e3 * r['jitted_forward_s']:>8.3f} {r['jitted_ratio_vs_scipy']:>9.2f} "
                f"{1e3 * r['jax_vjp_s']:>8.3f} {1e3 * r['scipy_vjp_s']:>9.3f} "
                f"{r['vjp_over_jitted_forward']:>7.2f}",
                flush=True,
            )
            write_json(out / "metrics.json", rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
