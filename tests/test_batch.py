"""Batches (diffffd/_commands/batch.py): ``diffffd fit --batch`` / ``animate --batch`` /
``track --batch`` on Dask write what single ``diffffd fit`` (with ``--field``: the ``field``
column) / ``animate`` / ``track`` calls write, report a bad row without stopping,
skip the rows done on a second run, and say how to install Dask when it is missing.

The Dask runs go to a one-worker in-process cluster (``processes=False``) through
``--scheduler``, so the CLI's scheduler path is the one tested and no worker process is
spawned; the doctests of :func:`diffffd.batch_fit` run a ``LocalCluster`` of their own."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from zoo import textured_disk

import diffffd
from diffffd._cli import main

FIT_OPTIONS = ["--levels", "1", "--max-steps", "3", "--subdiv", "1", "--no-progress"]


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    """Three small pairs (shifted copies of a textured disk, three shifts), one mesh file."""
    from scipy.ndimage import shift

    f = tmp_path_factory.mktemp("batch")
    src = textured_disk(32)
    diffffd.write_image(f / "src.png", src)
    for i, d in enumerate([(0.8, 0.0), (0.0, -0.7), (0.5, 0.5)]):
        diffffd.write_image(f / f"tgt{i}.png", shift(src, (*d, 0), order=1))
    mesh, _ = diffffd.mesh_from_image(np.ones((32, 32), bool), n_points=24, levels=1)
    diffffd.save_mesh(f / "mesh.json", mesh)
    (f / "out").mkdir()
    return f


def _fit_csv(f: Path) -> Path:
    rows = [
        "source,target,mesh,output,field",
        "src.png,tgt0.png,mesh.json,out/a.json,out/a.field.npz",  # and its displacement field
        "src.png,missing.png,mesh.json,out/bad.json,out/bad.npz",  # a bad row: no such target
        "# a comment line",
        "src.png,tgt1.png,mesh.json,out/b.json,",
        ",tgt1.png,mesh.json,out/empty.json,",  # a bad row: no source
        "src.png,tgt2.png,,out/c.json,out/c.npz",  # no mesh: register makes one
    ]
    (f / "pairs.csv").write_text("\n".join(rows) + "\n")
    return f / "pairs.csv"


def _results(path: Path) -> dict[str, dict]:
    with open(path, newline="") as fh:
        return {Path(r["output"]).name: r for r in csv.DictReader(fh)}


def _single_fit(f: Path, target: str, mesh: Path | None, out: Path) -> Path:
    args = ["fit", "--source", str(f / "src.png"), "--target", str(f / target)]
    args += [] if mesh is None else ["--mesh", str(mesh)]
    args += ["--field", str(out.with_suffix(".npz"))]
    assert main([*args, "-o", str(out), *FIT_OPTIONS]) in (0, 1)
    return out


def test_fit_batch_matches_single_fits_reports_bad_rows_and_resumes(pairs, cluster, capsys):
    f = pairs
    table = _fit_csv(f)
    argv = ["fit", "--batch", str(table), "--scheduler", cluster, *FIT_OPTIONS]
    assert main(argv) == 1  # two bad rows: not every row succeeded
    err = capsys.readouterr().err
    assert "missing.png" in err and "empty source" in err
    results = _results(f / "pairs.results.csv")
    assert {k: r["status"] for k, r in results.items()} == {
        "a.json": "done", "bad.json": "failed", "b.json": "done", "empty.json": "failed",
        "c.json": "done",
    }  # fmt: skip
    assert "missing.png" in results["bad.json"]["message"]
    assert not (f / "out" / "bad.json").exists() and not (f / "out" / "empty.json").exists()
    assert not (f / "out" / "bad.npz").exists()

    # The same files as single `diffffd fit` calls (the row without a mesh: register's mesh).
    singles = f / "singles"
    singles.mkdir()
    for name, target, mesh in [("a", "tgt0.png", "mesh.json"), ("c", "tgt2.png", None)]:
        one = _single_fit(f, target, mesh and f / mesh, singles / f"{name}.json")
        batch_pose = diffffd.load_scene(f / "out" / f"{name}.json").poses[1]
        np.testing.assert_array_equal(batch_pose.points, diffffd.load_scene(one).poses[1].points)
        warped = iio.imread(f / "out" / f"{name}.warped.png")
        np.testing.assert_array_equal(warped, iio.imread(singles / f"{name}.warped.png"))
        field = f / "out" / ("a.field.npz" if name == "a" else "c.npz")  # the field column
        with np.load(field) as batch_field, np.load(one.with_suffix(".npz")) as single_field:
            assert sorted(batch_field.files) == sorted(single_field.files)
            for k in single_field.files:
                np.testing.assert_array_equal(batch_field[k], single_field[k])
    moved = diffffd.load_scene(f / "out" / "b.json").poses[1].points
    assert np.abs(moved - diffffd.load_mesh(f / "mesh.json").points).max() > 0.05

    # Resume: the rows done are skipped (their files untouched), the bad rows run again.
    stamps = {p.name: p.stat().st_mtime_ns for p in (f / "out").iterdir()}
    assert main(argv) == 1
    results = _results(f / "pairs.results.csv")
    assert [results[k]["status"] for k in ("a.json", "b.json", "c.json")] == ["skipped"] * 3
    assert results["bad.json"]["status"] == "failed"
    assert {p.name: p.stat().st_mtime_ns for p in (f / "out").iterdir()} == stamps
    (f / "out" / "c.npz").unlink()  # an output gone: its row runs again
    assert main(argv) == 1
    assert _results(f / "pairs.results.csv")["c.json"]["status"] == "done"
    assert (f / "out" / "c.npz").exists()
    # A changed input runs its row again; --redo runs every row.
    diffffd.write_image(f / "tgt1.png", diffffd.read_image(f / "tgt0.png"))
    assert main(argv) == 1
    results = _results(f / "pairs.results.csv")
    assert [results[k]["status"] for k in ("a.json", "b.json", "c.json")] == [
        "skipped", "done", "skipped",
    ]  # fmt: skip


@pytest.fixture(scope="module")
def scenes(pairs) -> Path:
    mesh = diffffd.load_mesh(pairs / "mesh.json")
    for i in range(2):
        poses = [diffffd.Pose(time=0.0), diffffd.Pose(mesh.points + [1.0 + i, -1.0], time=1.0)]
        scene = diffffd.Scene(mesh, image=pairs / "src.png", levels=1, poses=poses)
        diffffd.save_scene(pairs / f"scene{i}.json", scene)
    rows = ["scene,output", "scene0.json,film0.gif", "nothere.json,film1.gif", "scene1.json,f1/"]
    (pairs / "scenes.csv").write_text("\n".join(rows) + "\n")
    return pairs / "scenes.csv"


def test_animate_batch_matches_single_animate(scenes, cluster, capsys):
    f = scenes.parent
    argv = ["animate", "--batch", str(scenes), "--scheduler", cluster, "--fps", "4"]
    assert main([*argv, "--no-progress"]) == 1
    assert "nothere.json" in capsys.readouterr().err
    for scene, out in [("scene0.json", "film0.gif"), ("scene1.json", "f1/")]:
        single = f / f"single_{out}"
        assert main(["animate", str(f / scene), "-o", str(single), "--fps", "4", "--no-progress"]) == 0  # fmt: skip
        if out.endswith("/"):
            names = sorted(p.name for p in single.glob("frame_*.png"))
            assert len(names) == 5 and names == sorted(p.name for p in (f / out).glob("frame_*"))
            for n in names:
                np.testing.assert_array_equal(iio.imread(f / out / n), iio.imread(single / n))
        else:
            np.testing.assert_array_equal(iio.imread(f / out, index=None), iio.imread(single, index=None))  # fmt: skip
    assert main([*argv, "--no-progress"]) == 1
    statuses = [r["status"] for r in _results(f / "scenes.results.csv").values()]
    assert sorted(statuses) == ["failed", "skipped", "skipped"]


def test_missing_dask_is_a_clear_error(pairs, monkeypatch, capsys, tmp_path):
    table = tmp_path / "pairs.csv"
    table.write_text(f"source,target,output\n{pairs / 'src.png'},{pairs / 'tgt0.png'},o.json\n")
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    monkeypatch.setitem(sys.modules, "distributed", None)
    assert main(["fit", "--batch", str(table), "--workers", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'diffffd[batch]'" in err and "--workers 0" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pairs.csv"]  # nothing written


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("source,target\na.png,b.png\n", "header must name the columns source,target,output"),
        ("source,target,output,ouput\na,b,c.json,d\n", "unknown: ouput"),
        ("source,target,output\na,b,o.json\nc,d,o.json\n", "also the output of line 2"),
        ("source,target,output\n", "a header but no rows"),
        ("source,target,output\na,b\n", "expected 3 fields"),
        ("# only a comment\n", "no header line"),
    ],
)
def test_a_csv_that_is_not_a_batch_is_refused_before_any_work(tmp_path, capsys, text, words):
    table = tmp_path / "pairs.csv"
    table.write_text(text)
    assert main(["fit", "--batch", str(table), "--workers", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert words in err and "pairs.csv" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pairs.csv"]


def test_single_and_batch_options_do_not_mix(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:  # argparse's usage error, as before
        main(["fit", "--mesh", "m.json", "--target", "b.png", "-o", "o.json"])
    assert info.value.code == 2
    assert "required: --source" in capsys.readouterr().err
    (tmp_path / "p.csv").write_text("source,target,output\na.png,b.png,o.json\n")
    assert main(["fit", "--batch", str(tmp_path / "p.csv"), "--source", "a.png"]) == 2
    assert "--source name a single job" in capsys.readouterr().err


def test_a_second_item_in_a_worker_process_compiles_nothing(pairs, tmp_path, caplog):
    """What a worker runs per row (fit_row): the second row of the same sizes reuses every
    compiled program of the first (one warm-up per worker process, not per item)."""
    import logging

    import jax

    from diffffd._commands.batch import FitRow, fit_row
    from diffffd._commands.fit import FitSettings

    settings = FitSettings(levels=1, max_steps=3)
    rows = [
        FitRow(str(pairs / "src.png"), str(pairs / f"tgt{i}.png"), str(tmp_path / f"{i}.json"),
               mesh=str(pairs / "mesh.json"))
        for i in range(2)
    ]  # fmt: skip
    assert fit_row(rows[0], settings, 1)["status"] == "done"
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        caplog.clear()
        assert fit_row(rows[1], settings, 1)["status"] == "done"
    assert not [r.message for r in caplog.records if "Compiling" in r.message]


def test_track_batch_matches_single_tracks_reports_bad_rows_and_resumes(tmp_path, cluster, capsys):
    """``diffffd track --batch``: a row per film through the same batch layer; the scene of a
    row is the scene of a single ``diffffd track``; a missing film fails alone; rows done are
    skipped on a second run."""
    f = tmp_path
    yy, xx = np.mgrid[0:32, 0:32]
    (f / "film").mkdir()
    for i in range(4):  # a smooth texture moving right 0.3 px a frame
        frame = 0.5 + 0.4 * np.sin((xx - 0.3 * i) / 3.0) * np.cos(yy / 4.0)
        diffffd.write_image(f / "film" / f"frame_{i:03d}.png", frame)
    mesh = diffffd.ControlMesh([[-4, -4], [36, -4], [-4, 36], [36, 36]], [[0, 1, 3], [0, 3, 2]])
    diffffd.save_mesh(f / "mesh.json", mesh)
    diffffd.write_image(f / "picture.png", np.full((32, 32), 0.5))
    rows = ["film,mesh,image,output", "film/,mesh.json,,a.json", "nothere.gif,mesh.json,,bad.json"]
    rows.append("film/,mesh.json,picture.png,b.json")  # its own picture: no reference written
    (f / "films.csv").write_text("\n".join(rows) + "\n")
    options = ["--levels", "1", "--fps", "10", "--no-progress"]
    argv = ["track", "--batch", str(f / "films.csv"), "--scheduler", cluster, *options]
    assert main(argv) == 1  # one bad row
    assert "nothere.gif" in capsys.readouterr().err
    results = _results(f / "films.results.csv")
    assert {k: (r["status"], r["success"]) for k, r in results.items()} == {
        "a.json": ("done", "true"), "bad.json": ("failed", "false"), "b.json": ("done", "true"),
    }  # fmt: skip
    assert sorted(p.name for p in f.glob("*.json")) == ["a.json", "b.json", "mesh.json"]
    assert (f / "a.reference.png").exists() and not (f / "b.reference.png").exists()
    single = f / "single.json"
    assert main(["track", str(f / "film"), "-o", str(single), "--mesh", str(f / "mesh.json"), *options]) == 0  # fmt: skip
    for name in ("a.json", "b.json"):
        batch_scene, one = diffffd.load_scene(f / name), diffffd.load_scene(single)
        assert [p.time for p in batch_scene.poses] == [p.time for p in one.poses]
        for got, want in zip(batch_scene.poses, one.poses, strict=True):
            np.testing.assert_array_equal(got.points, want.points)
    assert diffffd.load_scene(f / "b.json").image.name == "picture.png"
    np.testing.assert_array_equal(
        iio.imread(f / "a.reference.png"), iio.imread(f / "single.reference.png")
    )
    stamps = {p.name: p.stat().st_mtime_ns for p in f.glob("*.json")}
    assert main(argv) == 1
    statuses = {k: r["status"] for k, r in _results(f / "films.results.csv").items()}
    assert statuses == {"a.json": "skipped", "bad.json": "failed", "b.json": "skipped"}
    assert {p.name: p.stat().st_mtime_ns for p in f.glob("*.json")} == stamps
    # A single job's options are refused with --batch (exit 2, nothing run).
    assert main([*argv, "--mesh", str(f / "mesh.json")]) == 2
    assert "--mesh name a single job" in capsys.readouterr().err
