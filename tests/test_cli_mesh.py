"""``diffffd mesh`` and ``diffffd show``: files written, report printed, bad input exits 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffffd import Scene, load_mesh, save_scene
from diffffd._cli import main
from diffffd._io.images import write_image


@pytest.fixture
def rgba_png(tmp_path):
    """A 120 x 100 RGBA image: an opaque ring on a transparent background."""
    yy, xx = np.mgrid[0:100, 0:120]
    r = np.hypot(xx - 60, yy - 50)
    alpha = ((r < 42) & (r > 16)).astype(float)
    img = np.zeros((100, 120, 4))
    img[..., 0] = 0.9
    img[..., 1] = xx / 120
    img[..., 3] = alpha
    p = tmp_path / "ring.png"
    write_image(p, img)
    return p


def test_mesh_writes_a_mesh_and_prints_the_report(tmp_path, rgba_png, capsys):
    out = tmp_path / "ring.json"
    rc = main(["mesh", str(rgba_png), "-o", str(out), "--points", "150", "--levels", "2"])
    assert rc == 0
    text = capsys.readouterr().out
    for word in ("control points:", "triangles:", "border error:", "max", "mean"):
        assert word in text
    mesh = load_mesh(out)
    n = int(text.split("control points:")[1].split()[0])
    assert mesh.n_points == n
    assert mesh.interpolating  # border pinned by default


def test_mesh_options_no_pin_cut_and_overlay(tmp_path, rgba_png, capsys):
    out = tmp_path / "m.json"
    overlay = tmp_path / "m.png"
    rc = main(
        [
            "mesh",
            str(rgba_png),
            "-o",
            str(out),
            "--points",
            "150",
            "--no-pin-border",
            "--cut",
            "60,8,60,30",
            "--overlay",
            str(overlay),
        ]
    )
    assert rc == 0
    mesh = load_mesh(out)
    assert mesh.interpolating == ()
    assert overlay.stat().st_size > 1000
    assert overlay.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_show_draws_a_mesh_or_a_scene(tmp_path, rgba_png):
    mesh_path = tmp_path / "m.json"
    assert main(["mesh", str(rgba_png), "-o", str(mesh_path), "--points", "100"]) == 0
    png = tmp_path / "show.png"
    assert main(["show", str(mesh_path), "-o", str(png), "--image", str(rgba_png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    scene = tmp_path / "scene.json"
    save_scene(scene, Scene(mesh=load_mesh(mesh_path), image=rgba_png, levels=1))
    svg = tmp_path / "show.svg"
    assert main(["show", str(scene), "-o", str(svg), "--indices"]) == 0
    assert b"<svg" in svg.read_bytes()[:400]


def test_bad_input_exits_2(tmp_path, rgba_png, capsys):
    empty = tmp_path / "empty.png"
    write_image(empty, np.zeros((40, 40, 4)))
    assert main(["mesh", str(empty), "-o", str(tmp_path / "x.json")]) == 2
    assert "mask is empty" in capsys.readouterr().err
    assert main(["mesh", str(tmp_path / "nope.png"), "-o", str(tmp_path / "x.json")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "diffffd-mesh", "version": "1.0", "points": [[0, 0]]}))
    assert main(["show", str(bad), "-o", str(tmp_path / "x.png")]) == 2
    assert "$.triangles: missing" in capsys.readouterr().err
    good = tmp_path / "good.json"
    assert main(["mesh", str(rgba_png), "-o", str(good), "--points", "80"]) == 0
    assert main(["show", str(good), "-o", str(tmp_path / "x.bmpx")]) == 2
    assert not (tmp_path / "x.json").exists()
    with pytest.raises(SystemExit) as info:
        main(["mesh", str(rgba_png), "-o", str(tmp_path / "y.json"), "--cut", "1,2,3"])
    assert info.value.code == 2


def test_show_draws_the_control_mesh_when_the_surface_cannot_be_built(tmp_path, capsys):
    import zoo

    from diffffd import ControlMesh, save_mesh

    pts, tri = zoo.grid(3, 3)
    p = save_mesh(tmp_path / "m.json", ControlMesh(pts, tri, interpolating=[1], normal=[1.0]))
    png = tmp_path / "m.png"
    assert main(["show", str(p), "-o", str(png)]) == 1
    assert "warning: no limit surface" in capsys.readouterr().err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_show_pose_draws_the_posed_scene(tmp_path, rgba_png, capsys):
    mesh_path = tmp_path / "m.json"
    assert main(["mesh", str(rgba_png), "-o", str(mesh_path), "--points", "60"]) == 0
    mesh = load_mesh(mesh_path)
    moved = mesh.points + np.array([6.0, -3.0])
    scene = tmp_path / "scene.json"
    save_scene(
        scene,
        Scene(mesh, image=rgba_png, levels=1, poses=({"time": 0.0}, {"time": 1, "points": moved})),
    )
    rest, posed = tmp_path / "rest.png", tmp_path / "posed.png"
    assert main(["show", str(scene), "-o", str(rest)]) == 0
    assert main(["show", str(scene), "-o", str(posed), "--pose", "1"]) == 0
    assert main(["show", str(scene), "-o", str(tmp_path / "p0.png"), "--pose", "0"]) == 0
    from PIL import Image

    a = np.asarray(Image.open(rest), dtype=float)
    b = np.asarray(Image.open(posed), dtype=float)
    c = np.asarray(Image.open(tmp_path / "p0.png"), dtype=float)
    assert a.shape == b.shape and np.abs(a - b).mean() > 1.0  # the pose moved mesh and picture
    assert np.abs(a - c).mean() < np.abs(a - b).mean()
    capsys.readouterr()
    assert main(["show", str(scene), "-o", str(tmp_path / "x.png"), "--pose", "2"]) == 2
    assert "pose 2 is out of range: the scene has 2 poses" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_mesh_writes_nothing_when_the_overlay_cannot_be_written(tmp_path, rgba_png, capsys):
    out = tmp_path / "m.json"
    rc = main(["mesh", str(rgba_png), "-o", str(out), "--overlay", str(tmp_path / "o.json")])
    assert rc == 2
    assert "--overlay" in capsys.readouterr().err
    assert not out.exists()


def test_render_writes_the_pose_and_uses_the_scene_playback_background(tmp_path, rgba_png):
    from diffffd import Playback, read_image
    from diffffd._animate import render_scene

    mesh_path = tmp_path / "m.json"
    assert main(["mesh", str(rgba_png), "-o", str(mesh_path), "--points", "60"]) == 0
    mesh = load_mesh(mesh_path)
    scene_path = tmp_path / "scene.json"
    scene = Scene(
        mesh,
        image=rgba_png,
        levels=1,
        poses=({"time": 0.0}, {"time": 1, "points": mesh.points + [4.0, 2.0]}),
        playback=Playback(background=(1.0, 1.0, 1.0, 1.0)),
    )
    save_scene(scene_path, scene)
    out = tmp_path / "out.png"
    assert main(["render", str(scene_path), "-o", str(out), "--antialias", "2"]) == 0
    got = read_image(out)
    want = render_scene(scene, read_image(rgba_png), background=(1.0, 1.0, 1.0, 1.0), antialias=2)
    np.testing.assert_allclose(got, want, atol=0.5 / 255 + 1e-9)
    assert got[0, 0, 3] == 1.0  # outside the object: the scene's opaque white background
    assert main(["render", str(scene_path), "-o", str(out), "--background", "0"]) == 0
    assert read_image(out)[0, 0, 3] == 0.0  # the option overrides the scene


def test_render_and_show_warn_in_one_line_about_a_folded_pose(tmp_path, rgba_png, capsys):
    mesh_path = tmp_path / "m.json"
    assert main(["mesh", str(rgba_png), "-o", str(mesh_path), "--points", "60"]) == 0
    mesh = load_mesh(mesh_path)
    folded = mesh.points.copy()
    folded[:, 0] = 2 * folded[:, 0].mean() - folded[:, 0]  # a mirror folds every triangle
    scene = Scene(mesh, image=rgba_png, levels=1, poses=({"time": 0.0, "points": folded},))
    scene_path = tmp_path / "scene.json"
    save_scene(scene_path, scene)
    capsys.readouterr()
    assert main(["render", str(scene_path), "-o", str(tmp_path / "r.png")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("diffffd render: warning: the pose folds")
    assert "control triangles" in err[0]
    assert main(["show", str(scene_path), "-o", str(tmp_path / "s.png"), "--pose", "0"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("diffffd show: warning: the pose folds")
    # The rest pose does not fold: no warning.
    argv = ["render", str(mesh_path), "--image", str(rgba_png), "-o", str(tmp_path / "r2.png")]
    assert main(argv) == 0
    assert capsys.readouterr().err == ""
