"""diffffd/_authoring/picture.py and the meshing policy of diffffd/_commands/mesh.py: a
photograph is meshed whole with a pinned frame (every border vertex, the corners included,
interpolating), so its rest pose covers every pixel (no black corners); an object on alpha or
a plain background, or asked for (``--object``, a threshold, a dark object), is cut out. The
CLI and the editor's Auto-mesh give the same mesh."""

from __future__ import annotations

import numpy as np
import pytest
from skimage import data, transform
from zoo import textured_disk

import diffffd
from diffffd._authoring.picture import plain_background
from diffffd._cli import main
from diffffd._commands.mesh import auto_mesh


@pytest.fixture(scope="module")
def photo():
    return transform.resize(data.chelsea(), (60, 90), anti_aliasing=True)  # RGB, no alpha


@pytest.mark.parametrize("shape, n", [((60, 90), 80), ((17, 5), 12), ((64, 64), 300)])
def test_the_whole_picture_mesh_pins_its_frame_and_covers_every_pixel(shape, n):
    h, w = shape
    mesh = diffffd.mesh_from_picture(shape, n_points=n)
    lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
    np.testing.assert_array_equal(lo, [-0.5, -0.5])
    np.testing.assert_array_equal(hi, [w - 0.5, h - 0.5])
    on_frame = np.flatnonzero(
        np.isin(mesh.points[:, 0], [-0.5, w - 0.5]) | np.isin(mesh.points[:, 1], [-0.5, h - 0.5])
    )
    assert set(on_frame.tolist()) <= set(mesh.interpolating)  # every frame vertex pinned
    corners = [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]
    assert all((mesh.points == c).all(axis=1).any() for c in corners)
    surface = diffffd.Surface(mesh, levels=2)
    picture = np.random.default_rng(1).random((h, w, 3))
    rest = surface.evaluate(mesh.points, tension=mesh.tension, normal=mesh.normal)
    out = np.asarray(diffffd.render(surface, rest, picture, background=-1.0))
    assert (out >= 0).all()  # every pixel covered, the corners too
    assert np.abs(out - picture).max() < 1e-3  # the rest pose is the picture


def test_photographs_and_plain_backgrounds_are_told_apart(photo):
    assert not plain_background(photo)
    assert plain_background(textured_disk(48))  # an object on black
    rgba = np.concatenate([photo, np.ones(photo.shape[:2] + (1,))], axis=2)
    assert plain_background(rgba)
    mesh, report = auto_mesh(photo, n_points=60, levels=1)
    assert mesh.points.max(axis=0).tolist() == [89.5, 59.5] and report.pinned > 0
    mesh, _ = auto_mesh(textured_disk(48), n_points=30, levels=1)
    assert mesh.points.min() > 0  # the disk's cut-out, not the frame


def test_diffffd_mesh_meshes_a_photo_whole_and_cuts_out_when_asked(photo, tmp_path, capsys):
    path = diffffd.write_image(tmp_path / "cat.png", photo)
    assert main(["mesh", str(path), "-o", str(tmp_path / "a.json"), "--points", "60", "--levels", "1"]) == 0  # fmt: skip
    assert "over the whole picture; its frame pinned" in capsys.readouterr().out
    whole = diffffd.load_mesh(tmp_path / "a.json")
    assert whole.points.min(axis=0).tolist() == [-0.5, -0.5]
    for extra in (["--object"], ["--threshold", "0.4"], ["--dark"]):
        out = tmp_path / f"b{len(extra)}{extra[0][2]}.json"
        args = ["mesh", str(path), "-o", str(out), "--points", "60", "--levels", "1", *extra]
        assert main(args) == 0, extra
        cut = diffffd.load_mesh(out)
        assert not np.array_equal(cut.points, whole.points)
    with pytest.raises(SystemExit) as refused:
        main(["mesh", str(path), "-o", str(tmp_path / "c.json"), "--whole", "--object"])
    assert refused.value.code == 2
