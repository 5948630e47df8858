"""Benchmark: batch throughput (items per second) of a plain loop versus 1 and 2 Dask workers.

    python experiments/bench_batch.py [--pairs 16] [--size 128] [--scenes 8] [--workers 1 2]
        [--repeats 1] [--jobs fit register animate] [--name bench_batch]

Three jobs, each on the same items in every configuration:

- **fit**: ``--pairs`` registrations of ``--size``² pictures (scikit-image's ``camera`` and
  ``coins`` photos, shifted, under different smooth synthetic warps of up to 3 px), one shared
  control mesh (``diffffd.mesh_from_image`` of the whole picture, about 200 points), the
  defaults of ``diffffd fit`` (LM, 3 pyramid levels); each item writes the fitted scene, the
  warped picture and the difference, as ``diffffd fit`` does.
- **register**: the same ``--pairs`` pairs without a mesh: rows of ``diffffd fit --batch``
  with no mesh column, so each item is a :func:`diffffd.register` with its defaults (the mesh
  made from the pictures, host solvers, no JAX import), writing its files alike.
- **animate**: ``--scenes`` films (GIF, 12 frames at 12 fps) of scenes on that mesh with three
  keyed poses each.

Configurations, each in a **fresh Python process** (spawned by this script and timed by it from
spawn to exit, and by the child from before its first item to after its last):

- ``loop``: a plain Python loop in one process over the items, calling the same per-item
  function the workers run (:func:`~diffffd._commands.batch.fit_row` /
  :func:`~diffffd._commands.batch.animate_row`: read, fit or render, write);
- ``loop-x2`` (the control): two plain-loop processes at once, each on every other item: what
  this machine gives two processes without Dask (on a machine whose cores are busy with other
  work, two processes do not get twice the CPU);
- ``dask-N``: :func:`diffffd.batch_fit` / :func:`diffffd.batch_animate` with
  ``BatchSettings(workers=N)``: a fresh ``LocalCluster`` of N worker processes, started inside
  the timed span (its start is part of the cost a user pays).

Before the timed runs, untimed warm-up runs fill a compilation cache of its own (a folder in the
results, not the user's): one run of every configuration (``--warmup each``, the default; JAX
keys its persistent cache by the process's XLA flags too, so a configuration whose processes
differ gets entries of its own) or one plain loop (``--warmup loop``). The warm-up runs are
kept in ``metrics.json`` as ``JOB-warmup`` (a cold first run: what a first batch pays).
Configurations are interleaved (loop, loop-x2, dask-1, dask-2, loop, ...) ``--repeats`` times and the
median is kept. The load average is recorded before and after each run: the machine is shared,
and other processes on its cores depress the ratios (what a second worker can win depends on a
free core). Goal (issue 24): 2 workers >= 1.7x the loop's items per second (batch
registration: the fit and register jobs).

Writes ``config.json`` and ``metrics.json`` under ``experiments/results/<name>/`` and prints a
table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import machine, results_dir, write_json  # noqa: E402

# --- the data (made once by the parent) --------------------------------------------------------


def _photo(name: str, size: int) -> np.ndarray:
    from skimage import data, transform

    img = getattr(data, name)().astype(np.float64)
    img = img / img.max()
    return transform.resize(img, (size, size), anti_aliasing=True)


def _warped(img: np.ndarray, rng) -> np.ndarray:
    from scipy.ndimage import map_coordinates

    n = img.shape[0]
    yy, xx = np.mgrid[:n, :n].astype(np.float64)
    a = rng.uniform(-3.0, 3.0, 2)
    p = rng.uniform(0, 2 * np.pi, 2)
    dx = a[0] * np.sin(2 * np.pi * yy / n + p[0])
    dy = a[1] * np.cos(2 * np.pi * xx / n + p[1])
    return map_coordinates(img, [yy - dy, xx - dx], order=1, mode="nearest")


def make_data(folder: Path, *, pairs: int, size: int, scenes: int) -> dict:
    """Pictures, a mesh, scenes and the two batch CSVs under ``folder``."""
    import diffffd

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(24)
    photos = [_photo("camera", size), _photo("coins", size)]
    mesh, _ = diffffd.mesh_from_image(np.ones(photos[0].shape[:2], bool), n_points=200, levels=3)
    diffffd.save_mesh(folder / "mesh.json", mesh)
    fit_lines = ["source,target,mesh,output"]
    register_lines = ["source,target,output"]
    for i in range(pairs):
        src = photos[i % 2]
        diffffd.write_image(folder / f"src{i:03d}.png", src)
        diffffd.write_image(folder / f"tgt{i:03d}.png", _warped(src, rng))
        fit_lines.append(f"src{i:03d}.png,tgt{i:03d}.png,mesh.json,out/fit{i:03d}.json")
        register_lines.append(f"src{i:03d}.png,tgt{i:03d}.png,out/register{i:03d}.json")
    (folder / "pairs.csv").write_text("\n".join(fit_lines) + "\n")
    (folder / "registrations.csv").write_text("\n".join(register_lines) + "\n")
    film_lines = ["scene,output"]
    for i in range(scenes):
        d = rng.normal(0, 2.0, (3, mesh.n_points, 2))
        poses = [diffffd.Pose(mesh.points + d[k] * (k > 0), time=0.5 * k) for k in range(3)]
        scene = diffffd.Scene(
            mesh,
            image=folder / f"src{i % pairs:03d}.png",
            levels=3,
            poses=poses,
            playback=diffffd.Playback(fps=12, frames=12),
        )
        diffffd.save_scene(folder / f"scene{i:03d}.json", scene)
        film_lines.append(f"scene{i:03d}.json,out/film{i:03d}.gif")
    (folder / "scenes.csv").write_text("\n".join(film_lines) + "\n")
    (folder / "out").mkdir(exist_ok=True)
    return {"mesh_points": int(mesh.n_points), "pairs": pairs, "scenes": scenes, "size": size}


# --- a child process: one configuration ---------------------------------------------------------


_CSV = {"fit": "pairs.csv", "register": "registrations.csv", "animate": "scenes.csv"}


def child(args) -> dict:
    from diffffd._commands.batch import (
        AnimateSettings,
        BatchSettings,
        animate_row,
        batch_animate,
        batch_fit,
        fit_row,
        read_film_rows,
        read_fit_rows,
    )
    from diffffd._commands.fit import FitSettings

    csv = Path(args.data) / _CSV[args.job]
    t0 = time.perf_counter()
    if args.workers == 0:  # the plain loop (over every --child-parts-th row from --child-part)
        k, parts = args.child_part, args.child_parts
        if args.job in ("fit", "register"):
            outs = [fit_row(row, FitSettings()) for row in read_fit_rows(csv)[k::parts]]
        else:
            outs = [animate_row(row, AnimateSettings()) for row in read_film_rows(csv)[k::parts]]
        seconds = [o["seconds"] for o in outs]
        failed = [o["message"] for o in outs if o["status"] == "failed"]
        workers = sorted({o["worker"] for o in outs})
    else:
        batch = BatchSettings(workers=args.workers, resume=False, progress=False, results=None)
        run = batch_animate if args.job == "animate" else batch_fit
        report = run(csv, batch=batch)
        seconds = [i.seconds for i in report.items]
        failed = [i.message for i in report.items if i.status == "failed"]
        workers = sorted({i.worker for i in report.items})
    wall = time.perf_counter() - t0
    return {"work_s": wall, "item_s": seconds, "failed": failed, "workers": workers}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run_config(args, job: str, workers: int, env: dict, *, parts: int = 1) -> dict:
    """One configuration in fresh processes: ``workers`` Dask workers, or (``workers=0``)
    ``parts`` plain-loop processes at once, each on every ``parts``-th item (the control: what
    this machine gives two processes without Dask)."""
    cmds = []
    for k in range(parts):
        cmd = [sys.executable, __file__, "--child", job, "--child-workers", str(workers)]
        cmds.append(cmd + ["--data", str(args.data), "--child-part", str(k), "--child-parts", str(parts)])  # fmt: skip
    before = _load()
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]  # fmt: skip
    outs = [p.communicate() for p in procs]
    process_s = time.perf_counter() - t0
    results = []
    for cmd, p, (stdout, stderr) in zip(cmds, procs, outs, strict=True):
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{stderr[-3000:]}")
        results.append(json.loads(stdout.strip().splitlines()[-1]))
    out = {
        "work_s": max(r["work_s"] for r in results),
        "item_s": [s for r in results for s in r["item_s"]],
        "failed": [m for r in results for m in r["failed"]],
        "workers": sorted({w for r in results for w in r["workers"]}),
    }
    out.update(process_s=process_s, load_before=before, load_after=_load())
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=16)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--jobs", nargs="+", choices=tuple(_CSV), default=["fit", "register", "animate"])
    p.add_argument("--name", default="bench_batch")
    p.add_argument(
        "--warmup",
        choices=("each", "loop"),
        default="each",
        help="untimed warm-up runs before the timed ones: one of every configuration (each: "
        "the persistent cache then holds what every configuration compiles) or one plain loop",
    )
    p.add_argument(
        "--xla-flags",
        default=None,
        help="XLA_FLAGS of every configuration (e.g. --xla_cpu_multi_thread_eigen=false)",
    )
    p.add_argument("--child", choices=tuple(_CSV), default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-workers", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--data", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-part", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--child-parts", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        args.job, args.workers = args.child, args.child_workers
        print(json.dumps(child(args)))
        return {}

    out = results_dir(args.name)
    args.data = out / "data"
    data = make_data(args.data, pairs=args.pairs, size=args.size, scenes=args.scenes)
    env = {**os.environ, "DIFFFFD_CACHE_DIR": str(out / "cache")}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("DIFFFFD_NO_COMPILE_CACHE", None)
    if args.xla_flags is not None:
        env["XLA_FLAGS"] = args.xla_flags
    config = {**vars(args), "data": str(args.data), **data, "machine": machine()}
    write_json(out / "config.json", config)
    configs = [("loop", 0, 1), ("loop-x2", 0, 2), *((f"dask-{w}", w, 1) for w in args.workers)]
    runs: dict = {}
    for job in args.jobs:
        for name, w, parts in configs if args.warmup == "each" else configs[:1]:
            warm = run_config(args, job, w, env, parts=parts)  # fills the compilation cache
            runs.setdefault(f"{job}-warmup", {})[name] = [warm]
        for _ in range(args.repeats):
            for name, w, parts in configs:
                runs.setdefault(job, {}).setdefault(name, []).append(
                    run_config(args, job, w, env, parts=parts)
                )
    metrics = summarise(runs, args)
    write_json(out / "metrics.json", metrics)
    print_table(metrics)
    return metrics


def summarise(runs: dict, args) -> dict:
    metrics: dict = {"jobs": {}}
    for job, by_workers in runs.items():
        n = args.scenes if job.startswith("animate") else args.pairs
        rows = {}
        for w, rs in by_workers.items():
            work = float(np.median([r["work_s"] for r in rs]))
            process = float(np.median([r["process_s"] for r in rs]))
            items = [s for r in rs for s in r["item_s"]]
            rows[w] = {
                "items": n,
                "work_s": work,
                "process_s": process,
                "items_per_s": n / work,
                "items_per_s_process": n / process,
                "median_item_s": float(np.median(items)),
                "failed": sum(len(r["failed"]) for r in rs),
                "load_before": [r["load_before"] for r in rs],
                "load_after": [r["load_after"] for r in rs],
                "runs": rs,
            }
        loop = rows["loop"]
        for row in rows.values():
            row["ratio_vs_loop"] = row["items_per_s"] / loop["items_per_s"]
            row["ratio_vs_loop_process"] = row["items_per_s_process"] / loop["items_per_s_process"]
        metrics["jobs"][job] = rows
    for job in ("fit", "register"):
        rows = metrics["jobs"].get(job, {})
        if "dask-2" in rows:
            metrics[f"goal_{job}_2_workers_1.7x_loop"] = bool(
                rows["dask-2"]["ratio_vs_loop"] >= 1.7
            )
    return metrics


def print_table(metrics: dict) -> None:
    print(
        f"{'job':8} {'config':8} {'items/s':>8} {'ratio':>6} {'items/s (process)':>18} "
        f"{'ratio':>6} {'median item s':>13}  load before -> after"
    )
    for job, rows in metrics["jobs"].items():
        for name, r in rows.items():
            print(
                f"{job:8} {name:8} {r['items_per_s']:8.3f} {r['ratio_vs_loop']:6.2f} "
                f"{r['items_per_s_process']:18.3f} {r['ratio_vs_loop_process']:6.2f} "
                f"{r['median_item_s']:13.2f}  {r['load_before']} -> {r['load_after']}"
            )
    for job in ("fit", "register"):
        if f"goal_{job}_2_workers_1.7x_loop" in metrics:
            met = metrics[f"goal_{job}_2_workers_1.7x_loop"]
            print(f"goal ({job}, 2 workers >= 1.7x loop): {met}")


if __name__ == "__main__":
    main()
