"""The bundled demo: the rig is valid and the command writes every file (small settings)."""

import numpy as np
from PIL import Image

from diffffd import Surface
from diffffd._cli import main
from diffffd._demo import astronaut_face_rig


def test_rig_slit_keeps_the_nose_still_when_the_lip_moves():
    rig = astronaut_face_rig()
    s = Surface(rig.mesh, levels=2)
    lip = [v for k, v in rig.index.items() if k.startswith("lip:")]
    assert lip, "the cut must have duplicated the slit's middle vertices"
    pts = rig.mesh.points
    moved = pts.copy()
    moved[lip] += [0.0, 5.0]
    a = np.asarray(s.evaluate(pts))
    b = np.asarray(s.evaluate(moved))
    changed = np.abs(a - b).max(axis=1) > 1e-9
    # Finest vertices of faces above the slit line that descend from the nose's control faces
    # do not move; some below it do.
    nose = rig.index["nose_tip"]
    nose_faces = np.flatnonzero((rig.mesh.triangles == nose).any(axis=1))
    nose_fine = np.unique(s.triangles[np.isin(s.face_parent, nose_faces)])
    assert not changed[nose_fine].any()
    assert changed.any()
    # Interpolating vertices (eyes, brows, nose tip, border) are hit exactly in every key.
    for t in rig.keyframes.times:
        p = rig.keyframes(t)
        out = np.asarray(s.evaluate(p.points, tension=p.tension, normal=p.normal))
        tags = list(rig.mesh.interpolating)
        np.testing.assert_allclose(out[tags], p.points[tags], atol=1e-9)


def test_demo_command_writes_its_files(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(
        ["demo", "-o", str(out), "--levels", "1", "--duration", "1", "--fps", "4", "--no-progress"]
    )
    assert rc == 0
    for name in (
        "deformed.png",
        "overlay.png",
        "contact_sheet.png",
        "animation.gif",
        "scene.json",
        "astronaut.png",
    ):
        assert (out / name).stat().st_size > 0, name
    with Image.open(out / "animation.gif") as gif:
        assert gif.n_frames == 4
    deformed = np.asarray(Image.open(out / "deformed.png"), dtype=float) / 255
    source = np.asarray(Image.open(out / "astronaut.png"), dtype=float) / 255
    assert deformed.shape == source.shape
    # Outside the head the backdrop is the source itself; inside the face it moved.
    np.testing.assert_allclose(deformed[400:, :100], source[400:, :100], atol=1 / 255)
    assert np.abs(deformed[80:160, 190:270] - source[80:160, 190:270]).max() > 0.1
    # The written scene reproduces through `diffffd animate`.
    rc = main(
        [
            "animate",
            str(out / "scene.json"),
            "-o",
            str(tmp_path / "again.gif"),
            "--fps",
            "2",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "wrote" in capsys.readouterr().out


def test_demo_rejects_bad_options(tmp_path):
    assert main(["demo", "-o", str(tmp_path / "x"), "--fps", "0"]) == 2
