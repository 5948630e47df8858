"""Benchmark: ``diffffd.Pins`` versus libigl's ``arap_solve`` (as-rigid-as-possible pins).

    python experiments/bench_pins.py [--points 1000] [--pins 12] [--iterations 10] [--updates 40]

A control mesh is built with ``diffffd.mesh_from_points`` from ``--points`` random points in a
disc of radius 256 px. ``--pins`` vertices near a circle of radius 0.8 R are pinned: those on
the left stay, those on the right are dragged along a path of ``--updates`` target sets
(rotated up to 40 degrees about their centre and moved up to 80 px), as a user drags a handle.

Both solvers do ``--iterations`` local-global iterations per update from the rest shape:
diffffd ``Pins(mesh, pins, iterations=...)(targets)`` in float32 (JAX's default) and in
float64, libigl ``arap_solve(targets, data, V)`` (``ARAPData.max_iter``; libigl's 2D default
energy is the per-triangle "elements" energy with cotangent weights, the energy Pins minimises).
Time per update: the median over ``--repeat`` passes over all target sets, each call blocking
until its result is ready (host input to host-readable output); the solvers take turns call by
call, so a busy shared machine slows them alike. The ARAP energy of every
result is evaluated by one common NumPy function (``sum_f area_f min_R ||J_f - R||_F^2`` with
``R`` from an SVD); also reported: the energy after 500 iterations (near the minimum) for the
last target set. Then ``--pin-sets`` new pin sets of varying counts on the same mesh (``Pins(...)`` and its first
update against libigl's ``arap_precomputation`` and its first solve; no compile after the
first set: sizes are bucketed). Then, float64 only, the same on larger meshes (``--scale-sizes``, where
``solver="auto"`` switches to the sparse host LU). Then ``fit_pose`` with ``rigidity=1`` on a ``--fit-points`` mesh (level 2, 20
observed finest vertices): the local-global path (``rigidity_model="arap"``, the default)
versus Levenberg-Marquardt (``"triangles"``; ``--no-lm`` skips it), cold and warm call times,
costs and the largest control point difference. Writes ``config.json`` and ``metrics.json`` under
``experiments/results/bench_pins/``. libigl is an optional benchmark dependency
(``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine, results_dir, write_json  # noqa: E402

RADIUS = 256.0


def arap_energy_numpy(rest: np.ndarray, triangles: np.ndarray, points: np.ndarray) -> float:
    """``sum_f area_f min_R ||J_f - R||_F^2`` (R in SO(2) from an SVD), px^2."""
    x, p = rest[triangles], np.asarray(points, np.float64)[triangles]
    E = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]], -1)
    D = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], -1)
    J = D @ np.linalg.inv(E)
    U, _, Vt = np.linalg.svd(J)
    flip = np.linalg.det(U @ Vt) < 0
    U[flip, :, -1] *= -1
    R = U @ Vt
    area = 0.5 * np.abs(np.linalg.det(E))
    return float(np.sum(area * np.sum((J - R) ** 2, axis=(-2, -1))))


def disc_points(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = RADIUS * np.sqrt(rng.uniform(0, 1, n))
    t = rng.uniform(0, 2 * np.pi, n)
    return np.stack([RADIUS + r * np.cos(t), RADIUS + r * np.sin(t)], 1)


def choose_pins(points: np.ndarray, k: int) -> np.ndarray:
    angles = 2 * np.pi * (np.arange(k) + 0.5) / k
    ring = RADIUS + 0.8 * RADIUS * np.stack([np.cos(angles), np.sin(angles)], 1)
    pins = []
    for c in ring:
        d = ((points - c) ** 2).sum(1)
        d[pins] = np.inf
        pins.append(int(np.argmin(d)))
    return np.array(pins)


def drag_path(points: np.ndarray, pins: np.ndarray, updates: int) -> np.ndarray:
    """``(updates, k, 2)`` targets: right-hand pins rotated and moved, left-hand ones fixed."""
    base = points[pins]
    handle = base[:, 0] > RADIUS
    centre = base[handle].mean(0)
    out = np.repeat(base[None], updates, 0)
    for u in range(updates):
        s = (u + 1) / updates
        a = np.deg2rad(40.0) * s
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        out[u, handle] = (base[handle] - centre) @ rot.T + centre + s * np.array([80.0, -40.0])
    return out


def _median_times(fns: dict, path, repeat) -> dict:
    """Median seconds per call of each ``fns[name](targets)``, interleaved call by call so that
    every solver sees the same machine load (this machine is shared)."""
    for fn in fns.values():
        for t in path[:2]:
            fn(t)
    times = {name: [] for name in fns}
    for _ in range(repeat):
        for t in path:
            for name, fn in fns.items():
                t0 = time.perf_counter()
                fn(t)
                times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(v)) for name, v in times.items()}


def scaling(n_points: int, args, diffffd, igl) -> dict:
    """Float64 time per update of ``Pins`` (``solver="auto"``) and libigl on a larger mesh."""
    import jax.numpy as jnp

    mesh = diffffd.mesh_from_points(disc_points(n_points, args.seed))
    pins = choose_pins(mesh.points, args.pins)
    path = drag_path(mesh.points, pins, 10)
    t0 = time.perf_counter()
    solver = diffffd.Pins(mesh, pins, iterations=args.iterations, dtype=jnp.float64)
    out = {
        "n_points": mesh.n_points,
        "solver": "sparse" if solver.host_solve is not None else "dense",
        "prefactor_s": time.perf_counter() - t0,
    }
    fns = {"diffffd": lambda t: np.asarray(solver(t))}
    if igl is not None:
        data = igl.ARAPData()
        data.max_iter = args.iterations
        V = np.ascontiguousarray(mesh.points, np.float64)
        igl.arap_precomputation(V, mesh.triangles.astype(np.int64), 2, pins.astype(np.int32), data)
        fns["libigl"] = lambda t: igl.arap_solve(np.ascontiguousarray(t, np.float64), data, V)
    med = _median_times(fns, path, 3)
    out["update_ms"] = 1e3 * med["diffffd"]
    if igl is not None:
        out["libigl_update_ms"] = 1e3 * med["libigl"]
        out["time_ratio_vs_libigl"] = out["update_ms"] / out["libigl_update_ms"]
    return out


def new_pin_sets(mesh, args, diffffd, igl) -> dict:
    """A new pin set on the same mesh, as the editor makes one: ``Pins(mesh, pins)`` and its
    first update (float32), against libigl's ``arap_precomputation`` and its first
    ``arap_solve``, taking turns, for ``--pin-sets`` sets of ``--pins`` to ``--pins + 7`` pins
    (different counts). One untimed set first (diffffd compiles its solve once per process)."""
    rng = np.random.default_rng(args.seed + 2)
    V = np.ascontiguousarray(mesh.points, np.float64)
    F = mesh.triangles.astype(np.int64)
    t0 = time.perf_counter()
    warm = diffffd.Pins(mesh, choose_pins(V, args.pins), iterations=args.iterations)
    warm(V[choose_pins(V, args.pins)]).block_until_ready()
    out = {"first_pin_set_with_compile_s": time.perf_counter() - t0, "pin_sets": args.pin_sets}
    times: dict = {"diffffd_setup": [], "diffffd_total": [], "libigl_setup": [], "libigl_total": []}
    for j in range(args.pin_sets):
        k = args.pins + int(rng.integers(0, 8))
        pins = np.sort(rng.choice(mesh.n_points, k, replace=False))
        targets = V[pins] + rng.normal(0, 5.0, (k, 2))
        order = ("diffffd", "libigl") if j % 2 == 0 else ("libigl", "diffffd")
        for name in order:
            if name == "diffffd":
                t0 = time.perf_counter()
                p = diffffd.Pins(mesh, pins, iterations=args.iterations)
                t1 = time.perf_counter()
                np.asarray(p(targets))
            elif igl is not None:
                t0 = time.perf_counter()
                data = igl.ARAPData()
                data.max_iter = args.iterations
                igl.arap_precomputation(V, F, 2, pins.astype(np.int32), data)
                t1 = time.perf_counter()
                igl.arap_solve(np.ascontiguousarray(targets), data, V)
            else:
                continue
            t2 = time.perf_counter()
            times[f"{name}_setup"].append(t1 - t0)
            times[f"{name}_total"].append(t2 - t0)
    for key, v in times.items():
        if v:
            out[f"{key}_ms"] = 1e3 * float(np.median(v))
    if igl is not None:
        out["setup_ratio_vs_libigl"] = out["diffffd_setup_ms"] / out["libigl_setup_ms"]
        out["setup_and_first_update_ratio_vs_libigl"] = (
            out["diffffd_total_ms"] / out["libigl_total_ms"]
        )
    return out


def fit_comparison(args, diffffd) -> dict:
    """``fit_pose`` with rigidity: local-global (``rigidity_model="arap"``) versus the nonlinear
    solver (``"triangles"``, Levenberg-Marquardt) on the same surface, pose and weights."""
    mesh = diffffd.mesh_from_points(disc_points(args.fit_points, args.seed + 1))
    surface = diffffd.Surface(mesh, levels=2)
    rest = np.asarray(surface.rest)
    rng = np.random.default_rng(args.seed)
    vertices = rng.choice(rest.shape[0], 20, replace=False)
    a = np.deg2rad(15.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    targets = (rest[vertices] - RADIUS) @ rot.T + RADIUS + rng.normal(0, 4.0, (20, 2))
    out = {"n_points": mesh.n_points, "levels": 2, "observed_vertices": 20, "rigidity": 1.0}
    models = ["arap"] + ([] if args.no_lm else ["triangles"])
    for model in models:
        runs = []
        for shift in (0.0, 0.5):
            t0 = time.perf_counter()
            r = diffffd.fit_pose(
                surface, targets + shift, vertices=vertices, rigidity=1.0, rigidity_model=model
            )
            runs.append((time.perf_counter() - t0, r))
        out[model] = {
            "cold_seconds": runs[0][0],
            "seconds": runs[1][0],
            "cost": float(runs[1][1].cost),
            "steps": int(runs[1][1].steps),
            "success": bool(runs[1][1].success),
            "points": runs[1][1].points,
        }
    if "triangles" in out:
        out["max_point_difference_px"] = float(
            np.abs(out["arap"]["points"] - out["triangles"]["points"]).max()
        )
        out["time_ratio_arap_vs_lm"] = out["arap"]["seconds"] / out["triangles"]["seconds"]
    for model in models:
        del out[model]["points"]
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--pins", type=int, default=12)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--updates", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pin-sets", type=int, default=20, help="new pin sets timed (0: skip)")
    ap.add_argument(
        "--fit-points", type=int, default=100, help="fit_pose comparison mesh size (0: skip)"
    )
    ap.add_argument("--no-lm", action="store_true", help="skip the slow nonlinear fit_pose peer")
    ap.add_argument(
        "--scale-sizes", type=int, nargs="*", default=[3000, 10000], help="larger meshes"
    )
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import diffffd

    try:
        import igl
    except ImportError:
        igl = None
        print("libigl not installed (pip install -e '.[bench]'): diffffd only")

    mesh = diffffd.mesh_from_points(disc_points(args.points, args.seed))
    V, F = mesh.points, mesh.triangles
    pins = choose_pins(V, args.pins)
    path = drag_path(V, pins, args.updates)
    out = results_dir("bench_pins")
    config = {**vars(args), "n_points": mesh.n_points, "n_triangles": mesh.n_triangles}
    write_json(out / "config.json", {**config, "machine": machine()})

    metrics: dict = {**config}
    results, fns = {}, {}
    for name, dtype in (("diffffd_float32", jnp.float32), ("diffffd_float64", jnp.float64)):
        t0 = time.perf_counter()
        solver = diffffd.Pins(mesh, pins, iterations=args.iterations, dtype=dtype)
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        solver(path[0]).block_until_ready()
        first = time.perf_counter() - t0

        def call(t, solver=solver):
            return np.asarray(solver(t))

        fns[name] = call
        res = [call(t) for t in path]
        results[name] = res
        metrics[name] = {
            "prefactor_s": build,
            "first_call_s": first,
            "blocks": list(solver.block_inverse.shape),
            "separator": int(solver.schur_inverse.shape[0]),
            "max_pin_error_px": float(
                max(np.abs(r[pins] - t).max() for r, t in zip(res, path, strict=True))
            ),
        }
    if igl is not None:
        data = igl.ARAPData()
        data.max_iter = args.iterations
        t0 = time.perf_counter()
        igl.arap_precomputation(
            np.ascontiguousarray(V, np.float64), F.astype(np.int64), 2, pins.astype(np.int32), data
        )
        build = time.perf_counter() - t0
        V64 = np.ascontiguousarray(V, np.float64)

        def call_igl(t):
            return igl.arap_solve(np.ascontiguousarray(t, np.float64), data, V64)

        fns["libigl"] = call_igl
        res = [call_igl(t) for t in path]
        results["libigl"] = res
        metrics["libigl"] = {
            "precomputation_s": build,
            "max_pin_error_px": float(
                max(np.abs(r[pins] - t).max() for r, t in zip(res, path, strict=True))
            ),
        }

    for name, seconds in _median_times(fns, path, args.repeat).items():
        metrics[name]["update_ms"] = 1e3 * seconds
    for name, res in results.items():
        e = np.array([arap_energy_numpy(V, F, r) for r in res])
        metrics[name]["energy_mean"] = float(e.mean())
        metrics[name]["energy_last"] = float(e[-1])
        metrics[name]["_energies"] = e
    converged = diffffd.Pins(mesh, pins, iterations=500, dtype=jnp.float64)(path[-1])
    metrics["energy_last_500_iterations"] = arap_energy_numpy(V, F, np.asarray(converged))
    if "libigl" in results:
        e_igl = metrics["libigl"]["_energies"]
        for name in ("diffffd_float32", "diffffd_float64"):
            m = metrics[name]
            m["time_ratio_vs_libigl"] = m["update_ms"] / metrics["libigl"]["update_ms"]
            ratio = m["_energies"] / e_igl
            m["energy_ratio_vs_libigl_mean"] = float(ratio.mean())
            m["energy_ratio_vs_libigl_max"] = float(ratio.max())
    for name in results:
        del metrics[name]["_energies"]
    if args.pin_sets:
        metrics["new_pin_set"] = new_pin_sets(mesh, args, diffffd, igl)
    metrics["scaling"] = [scaling(n, args, diffffd, igl) for n in args.scale_sizes]
    if args.fit_points:
        metrics["fit_pose_rigidity"] = fit_comparison(args, diffffd)
    write_json(out / "metrics.json", metrics)

    print(
        f"mesh: {mesh.n_points} points, {mesh.n_triangles} triangles; {len(pins)} pins; "
        f"{args.iterations} iterations; {args.updates} updates"
    )
    print(f"{'solver':<17}{'ms/update':>10}{'vs libigl':>11}{'mean E':>12}{'E / libigl':>12}")
    for name in results:
        m = metrics[name]
        print(
            f"{name:<17}{m['update_ms']:>10.2f}{m.get('time_ratio_vs_libigl', 1.0):>11.2f}"
            f"{m['energy_mean']:>12.2f}{m.get('energy_ratio_vs_libigl_mean', 1.0):>12.5f}"
        )
    for row in metrics["scaling"]:
        peer = f", libigl {row['libigl_update_ms']:.1f} ms" if "libigl_update_ms" in row else ""
        print(
            f"{row['n_points']} points ({row['solver']} solve, prefactor "
            f"{row['prefactor_s']:.2f} s): {row['update_ms']:.1f} ms/update{peer}"
        )
    if args.pin_sets:
        ps = metrics["new_pin_set"]
        peer = (
            f"; libigl arap_precomputation {ps['libigl_setup_ms']:.1f} ms, with its first solve "
            f"{ps['libigl_total_ms']:.1f} ms (ratios {ps['setup_ratio_vs_libigl']:.1f}x, "
            f"{ps['setup_and_first_update_ratio_vs_libigl']:.1f}x)"
            if "libigl_setup_ms" in ps
            else ""
        )
        print(
            f"new pin set ({args.pins}-{args.pins + 7} pins, median of {args.pin_sets}): Pins() "
            f"{ps['diffffd_setup_ms']:.1f} ms, with its first update {ps['diffffd_total_ms']:.1f} "
            f"ms{peer}; the first set in the process (compile) {ps['first_pin_set_with_compile_s']:.2f} s"
        )
    if args.fit_points:
        f = metrics["fit_pose_rigidity"]
        print(
            f"fit_pose with rigidity, {f['n_points']} control points, level {f['levels']}: "
            + "; ".join(
                f"{k} {v['seconds']:.3f} s (cold {v['cold_seconds']:.2f} s), cost {v['cost']:.6g}, "
                f"{v['steps']} steps"
                for k, v in f.items()
                if isinstance(v, dict)
            )
        )
    last = ", ".join(f"{k} {metrics[k]['energy_last']:.2f}" for k in results)
    e500 = metrics["energy_last_500_iterations"]
    print(f"last update energy: {last}; 500 iterations: {e500:.2f}")
    print(f"wrote {out / 'metrics.json'}")
    return metrics


if __name__ == "__main__":
    main()
