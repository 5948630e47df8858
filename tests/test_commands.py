"""The command layer (diffffd/_commands): every job the CLI and the editor share -- mesh, render,
animate / export, fit -- run both ways, through ``diffffd.main`` argv and through the editor's
WebSocket, gives the same files."""

from __future__ import annotations

import json
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import websockets.sync.client as wsc
from zoo import textured_disk

import diffffd
from diffffd._cli import main
from diffffd._editor.cli import open_document
from diffffd._editor.server import EditorApp, start_in_thread


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("commands")
    diffffd.write_image(out / "disk.png", textured_disk(48))
    return out


@pytest.fixture(scope="module")
def scene_file(folder) -> Path:
    """A scene with two keys (the second moves the centre), made by the CLI's mesh job."""
    assert main(["mesh", str(folder / "disk.png"), "-o", str(folder / "mesh.json"), "--points", "24", "--levels", "2"]) == 0  # fmt: skip
    mesh = diffffd.load_mesh(folder / "mesh.json")
    centre = np.linalg.norm(mesh.points - mesh.points.mean(axis=0), axis=1).argmin()
    moved = mesh.points.copy()
    moved[centre] += [3.0, -2.0]
    scene = diffffd.Scene(
        mesh,
        image=folder / "disk.png",
        levels=2,
        poses=[diffffd.Pose(time=0.0), diffffd.Pose(moved, time=1.0, method="linear")],
        playback=diffffd.Playback(fps=4, background="source"),
    )
    return diffffd.save_scene(folder / "scene.json", scene)


class _Editor:
    """An editor session on a file, driven over its WebSocket like the page drives it."""

    def __init__(self, path: Path, out: Path):
        doc, _ = open_document(str(path))
        self.app = EditorApp(doc, output=out, recovery=out.with_suffix(".recovery.json"))
        self.url, self.stop = start_in_thread(self.app)
        self.seq = 0

    def run(self, op: str, kind: str = "doc", **fields) -> dict:
        self.seq += 1
        app = self.app
        with wsc.connect(
            f"ws://127.0.0.1:{app.port}/ws?token={app.token}",
            origin=f"http://127.0.0.1:{app.port}",
            max_size=None,
        ) as ws:
            ws.send(json.dumps({"op": op, "seq": self.seq, **fields}))
            deadline = time.monotonic() + 300
            while True:
                msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                if not isinstance(msg, str):
                    continue
                obj = json.loads(msg)
                if obj.get("type") == "error" and obj.get("seq") == self.seq:
                    raise AssertionError(obj["message"])
                if obj.get("type") == kind and obj.get("seq", self.seq) == self.seq:
                    return obj


@pytest.fixture()
def editor(request, tmp_path):
    sessions = []

    def start(path: Path) -> _Editor:
        sessions.append(_Editor(path, tmp_path / "edited.json"))
        return sessions[-1]

    yield start
    for s in sessions:
        s.stop()


def test_mesh_job_gives_the_same_mesh_both_ways(folder, scene_file, editor, tmp_path):
    ed = editor(folder / "disk.png")
    ed.app.document.levels = 2
    ed.run("auto_mesh", n_points=24, pin_border=True)
    ed.run("save", kind="notice", path=str(tmp_path / "edited.json"))
    by_cli = diffffd.load_mesh(folder / "mesh.json")
    by_editor = diffffd.load_scene(tmp_path / "edited.json").mesh
    np.testing.assert_array_equal(by_editor.points, by_cli.points)
    np.testing.assert_array_equal(by_editor.triangles, by_cli.triangles)
    np.testing.assert_array_equal(by_editor.interpolating, by_cli.interpolating)


def _frames(path: Path) -> np.ndarray:
    if path.is_dir():
        return np.stack([iio.imread(p) for p in sorted(path.glob("frame_*.png"))])
    return iio.imread(path, index=None)


@pytest.mark.parametrize("suffix", ["gif", "png"])
def test_animate_and_export_give_the_same_film(scene_file, editor, tmp_path, suffix):
    out_cli = tmp_path / ("cli.gif" if suffix == "gif" else "cli/")
    out_ed = tmp_path / ("editor.gif" if suffix == "gif" else "editor/")
    args = ["animate", str(scene_file), "-o", str(out_cli), "--fps", "6", "--no-progress"]
    assert main(args) == 0
    ed = editor(scene_file)
    ed.run("export", kind="done", path=str(out_ed), fps=6)
    a, b = _frames(out_cli), _frames(out_ed)
    assert a.shape == b.shape and a.shape[0] == 7  # 1 s at 6 fps, both ends
    np.testing.assert_array_equal(a, b)
    # The scene's playback is kept: the source picture is behind the object in both.
    assert a[0].mean() > 0


def test_render_job_matches_the_exported_key_frame(scene_file, editor, tmp_path):
    assert main(["render", str(scene_file), "-o", str(tmp_path / "posed.png")]) == 0
    ed = editor(scene_file)
    ed.run("export", kind="done", path=str(tmp_path / "film/"), fps=4)
    last = sorted((tmp_path / "film").glob("frame_*.png"))[-1]  # t = 1 s, the last key
    rendered = iio.imread(tmp_path / "posed.png").astype(int)
    exported = iio.imread(last).astype(int)
    assert rendered.shape == exported.shape
    assert np.abs(rendered - exported).max() <= 1  # one 8-bit level (float rounding)


def test_fit_job_gives_the_same_pose_both_ways(scene_file, folder, editor, tmp_path):
    # A grey target for a colour source: both front ends compare luminance (one policy).
    from skimage.color import rgb2gray
    from skimage.transform import AffineTransform, warp

    grey = rgb2gray(diffffd.read_image(folder / "disk.png"))
    target = warp(grey, AffineTransform(translation=(-1.5, 1.0)).inverse, order=1)
    diffffd.write_image(tmp_path / "target.png", target)
    out = tmp_path / "fitted.json"
    args = ["fit", "--mesh", str(scene_file), "--source", str(folder / "disk.png")]
    args += ["--target", str(tmp_path / "target.png"), "-o", str(out), "--max-steps", "5"]
    assert main([*args, "--no-progress"]) in (0, 1)
    by_cli = diffffd.load_scene(out).poses[1]
    ed = editor(scene_file)
    ed.run("fit", kind="done", target=str(tmp_path / "target.png"), landmarks=[], max_steps=5)
    state = ed.app.document.state
    np.testing.assert_allclose(state.points, by_cli.points, atol=1e-5)
    np.testing.assert_allclose(state.tension, by_cli.tension, atol=1e-6)
    assert np.abs(state.points - diffffd.load_scene(scene_file).mesh.points).max() > 0.3


def test_an_editor_scene_its_export_and_animate_give_the_same_film(folder, editor, tmp_path):
    """The film is the document's: set in the editor, saved with the scene, exported, and
    replayed by ``diffffd animate`` frame for frame -- and kept when the scene is reopened
    and saved again."""
    ed = editor(folder / "disk.png")
    ed.app.document.levels = 2
    ed.run("auto_mesh", n_points=24, pin_border=True)
    ed.run("set_key", time=0.0)
    mesh = ed.app.document.state.mesh
    v = int(np.linalg.norm(mesh.points - mesh.points.mean(axis=0), axis=1).argmin())
    x, y = mesh.points[v] + [4.0, -3.0]
    ed.run("drag", phase="end", vertex=v, x=float(x), y=float(y), mode="pose")
    ed.run("set_key", time=1.0)
    doc = ed.run("set_playback", fps=6.0, background="source", antialias=2)
    assert doc["doc"]["playback"]["n_frames"] == 7 and doc["doc"]["playback"]["note"] is None
    film_ed = tmp_path / "editor/"
    done = ed.run("export", kind="done", path=str(film_ed))
    assert "7 frames at 6 fps" in done["message"]
    saved = tmp_path / "film.json"
    ed.run("save", kind="notice", path=str(saved))
    pb = diffffd.load_scene(saved).playback
    assert (pb.fps, pb.frames, pb.background, pb.antialias) == (6.0, None, "source", 2)
    film_cli = tmp_path / "cli/"
    assert main(["animate", str(saved), "-o", str(film_cli), "--no-progress"]) == 0
    a, b = _frames(film_ed), _frames(film_cli)
    assert a.shape[0] == 7
    np.testing.assert_array_equal(a, b)
    # the last frame is the last key rendered over the picture with 2 x 2 samples
    state = ed.app.document.state
    surface = diffffd.Surface(state.mesh, levels=2)
    key = state.keys[-1]
    image = diffffd.read_image(folder / "disk.png")
    want = diffffd.render(
        surface,
        surface.evaluate(key.points, tension=key.tension, normal=key.normal),
        image,
        background=image,  # the picture behind
        antialias=2,
    )
    got = a[-1][..., :3].astype(float) / 255
    assert np.abs(got - np.asarray(want)).max() <= 1.5 / 255
    # reopened and saved again, the scene keeps its film; undo takes a film change back
    again = editor(saved)
    assert again.app.document.playback == pb
    again.run("set_playback", fps=12.0)
    assert again.app.document.playback.fps == 12.0
    again.run("undo")
    again.run("save", kind="notice", path=str(tmp_path / "again.json"))
    assert diffffd.load_scene(tmp_path / "again.json").playback == pb


def test_animate_fps_keeps_the_films_length_and_frames_sets_the_count(scene_file, tmp_path, capsys):
    scene = diffffd.load_scene(scene_file)
    four = diffffd.Scene(
        scene.mesh,
        image=scene.image,
        levels=scene.levels,
        poses=scene.poses,
        playback=diffffd.Playback(fps=4, frames=4),  # 1 s of film, ending before the last key
    )
    path = diffffd.save_scene(tmp_path / "four.json", four)
    assert main(["animate", str(path), "-o", str(tmp_path / "a/"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert len(list((tmp_path / "a").glob("frame_*.png"))) == 4
    notes = [line for line in out.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and "the keys run to 1 s but the film ends at 0.75 s" in notes[0]
    assert "--frames 5" in notes[0]
    # --fps 8: the same 1 s of film, twice the frames (not 0.5 s of it)
    assert main(["animate", str(path), "-o", str(tmp_path / "b/"), "--fps", "8", "--no-progress"]) == 0  # fmt: skip
    assert len(list((tmp_path / "b").glob("frame_*.png"))) == 8
    assert "the film ends at 0.875 s (8 frames at 8 fps)" in capsys.readouterr().out
    # --frames sets the count; with the last key played there is no note
    assert main(["animate", str(path), "-o", str(tmp_path / "c/"), "--frames", "5", "--no-progress"]) == 0  # fmt: skip
    assert len(list((tmp_path / "c").glob("frame_*.png"))) == 5
    assert "note:" not in capsys.readouterr().out
    a, c = _frames(tmp_path / "a"), _frames(tmp_path / "c")
    np.testing.assert_array_equal(a, c[:4])  # the same frame times, one more at the end


def test_the_editors_fit_holds_its_pins_and_says_when_it_fails(scene_file, folder, editor, tmp_path):  # fmt: skip
    ed = editor(scene_file)
    mesh = ed.app.document.state.mesh
    centre = mesh.points.mean(axis=0)
    far = np.argsort(-np.linalg.norm(mesh.points - centre, axis=1))[:6]  # six border points
    for v in far:
        ed.run("toggle_pin", vertex=int(v))
    assert ed.app.document.state.pins == tuple(sorted(int(v) for v in far))
    # two landmark pairs that pull everything 4 px right: only the unpinned points follow
    src = mesh.points[np.argsort(np.linalg.norm(mesh.points - centre, axis=1))[:2]]
    pairs = np.concatenate([src, src + [4.0, 0.0]], axis=1).tolist()
    done = ed.run("fit", kind="done", target="", landmarks=pairs, max_steps=20)
    assert done["success"] is True and done["warnings"] == []
    state = ed.app.document.state
    np.testing.assert_array_equal(state.points[far], mesh.points[far])  # held exactly
    free = np.setdiff1d(np.arange(mesh.n_points), far)
    assert np.abs(state.points[free] - mesh.points[free]).max() > 1.0
    # an unrelated picture of the same size: the fit is applied, and says it failed
    from skimage import color, data, transform

    cup = transform.resize(color.rgb2gray(data.coffee()), (48, 48), anti_aliasing=True)
    diffffd.write_image(tmp_path / "cup.png", cup)
    ed.run("undo")
    for v in far:
        ed.run("toggle_pin", vertex=int(v))
    done = ed.run("fit", kind="done", target=str(tmp_path / "cup.png"), landmarks=[], max_steps=30)  # fmt: skip
    assert done["success"] is False and done["warnings"]
    assert "did not succeed" in done["message"]


def test_a_photo_meshes_whole_the_same_both_ways(editor, tmp_path):
    """The meshing policy is one: a photograph (no alpha, no plain background) is meshed whole
    with a pinned frame by ``diffffd mesh`` and by the editor's Auto-mesh alike; asked for the
    object, both cut it out."""
    photo = np.random.default_rng(4).random((40, 56, 3))
    diffffd.write_image(tmp_path / "photo.png", photo)
    assert main(["mesh", str(tmp_path / "photo.png"), "-o", str(tmp_path / "m.json"), "--points", "40", "--levels", "2"]) == 0  # fmt: skip
    by_cli = diffffd.load_mesh(tmp_path / "m.json")
    ed = editor(tmp_path / "photo.png")
    ed.app.document.levels = 2
    ed.run("auto_mesh", n_points=40, pin_border=True)  # "auto"
    by_editor = ed.app.document.state.mesh
    np.testing.assert_array_equal(by_editor.points, by_cli.points)
    np.testing.assert_array_equal(by_editor.interpolating, by_cli.interpolating)
    assert by_cli.points.max(axis=0).tolist() == [55.5, 39.5]
    ed.run("auto_mesh", n_points=40, pin_border=True, whole="object", threshold=0.5)
    assert ed.app.document.state.mesh.n_points != by_cli.n_points or not np.array_equal(
        ed.app.document.state.mesh.points, by_cli.points
    )
