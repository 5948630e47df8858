"""The bundled demo: the rig is valid and the command writes every file (small settings)."""

import numpy as np
import pytest
from PIL import Image

from diffffd import Surface, load_scene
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
    # The written scene replays frame for frame through `diffffd animate` (same frame rate,
    # frame count, backdrop and antialiasing, recorded in the scene's playback).
    scene = load_scene(out / "scene.json")
    assert scene.playback.fps == 4 and scene.playback.frames == 4
    assert scene.playback.background == "source"
    replay = tmp_path / "replay.gif"
    frames = tmp_path / "replay"
    rc = main(["animate", str(out / "scene.json"), "-o", str(frames) + "/", "--no-progress"])
    assert rc == 0
    rc = main(["animate", str(out / "scene.json"), "-o", str(replay), "--no-progress"])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    assert replay.read_bytes() == (out / "animation.gif").read_bytes()
    with Image.open(out / "animation.gif") as gif:
        gif.seek(2)
        demo_frame = np.asarray(gif.convert("RGB"), dtype=float) / 255
    with Image.open(frames / "frame_00002.png") as png:
        replay_frame = np.asarray(png.convert("RGB"), dtype=float) / 255
    # The GIF palette quantizes; the PNG frame is the exact render.
    assert np.abs(demo_frame - replay_frame).mean() < 0.02


def test_write_demo_from_python_writes_all_or_nothing(tmp_path, monkeypatch):
    import diffffd._demo as demo

    out = tmp_path / "d"

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("diffffd._io.figures.save_figure", boom)
    with pytest.raises(KeyboardInterrupt):
        demo.write_demo(out, levels=1, duration=1, fps=2, animation=False, progress=False)
    assert not out.exists()  # no file, no temporary, no scratch folder, no empty folder
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(KeyboardInterrupt):
        demo.write_demo(out, levels=1, duration=1, fps=2, animation=False, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_demo_rejects_bad_options(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["demo", "-o", str(tmp_path / "x"), "--fps", "0"])
    assert info.value.code == 2
    assert "argument --fps: expected a number in (0, 1000]" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_overlay_titles_lie_inside_the_figure():
    from types import SimpleNamespace

    from diffffd._demo import overlay_figure

    rig = astronaut_face_rig()
    surface = Surface(rig.mesh, levels=1)
    image = np.zeros((512, 512, 3))
    fig = overlay_figure(surface, image, image, SimpleNamespace(points=rig.mesh.points))
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.draw(renderer)  # the layout as saved
    page = fig.bbox
    for ax in fig.axes:
        box = ax.title.get_window_extent(renderer)
        assert box.y1 <= page.y1 and box.y0 >= page.y0 and box.x0 >= 0 and box.x1 <= page.x1
