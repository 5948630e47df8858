"""Issue 22's "done when": a scene saved by the editor, the editor's own export, ``diffffd
animate`` of the saved scene and the editor's glTF export give the same frames (through the
server's socket, no browser: the page's export and save send these very messages)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image, ImageSequence
from test_editor_faults import _recv_json, connect, picture, reply, send, served  # noqa: F401, F811 (fixtures)
from test_gltf import _accessor

import diffffd
from diffffd._cli import main

pygltflib = pytest.importorskip("pygltflib")


def _gif(path) -> list[np.ndarray]:
    with Image.open(path) as im:
        return [np.asarray(f.convert("RGB"), np.float64) / 255 for f in ImageSequence.Iterator(im)]


def test_saved_scene_editor_export_animate_and_gltf_give_the_same_frames(served, tmp_path):  # noqa: F811
    app, _ = served(20)
    d = app.document
    d.set_key(0.0)
    p = np.array(d.state.points)
    inner = int(np.linalg.norm(p - p.mean(axis=0), axis=1).argmin())
    p[inner] += [5.0, -4.0]
    d.set_pose(p, d.state.tension, d.state.normal)
    d.set_key(0.5)
    with connect(app) as ws:
        send(ws, "set_playback", 1, fps=6.0, background="none")
        assert reply(ws, 1)["doc"]["playback"]["fps"] == 6.0
        send(ws, "save", 2, path="scene.json")
        assert "saved scene.json" in reply(ws, 2)["message"]
        for seq, name in ((3, "editor.gif"), (4, "editor.glb"), (5, "editor/")):
            send(ws, "export", seq, path=name)
            assert _recv_json(ws, "done", timeout=300)["job"] == "export"
    scene = tmp_path / "scene.json"
    assert main(["animate", str(scene), "-o", str(tmp_path / "animate.gif"), "--no-progress"]) == 0
    editor, animate = _gif(tmp_path / "editor.gif"), _gif(tmp_path / "animate.gif")
    assert len(editor) == len(animate) == 4  # 0.5 s at 6 fps, both ends: 4 frames
    for a, b in zip(editor, animate, strict=True):
        np.testing.assert_array_equal(a, b)
    # the glTF's frames, drawn with diffffd.render_mesh, against the editor's PNG frames
    gltf = pygltflib.GLTF2().load(str(tmp_path / "editor.glb"))
    blob = gltf.binary_blob()
    (prim,) = gltf.meshes[0].primitives
    sampler = gltf.animations[0].samplers[0]
    np.testing.assert_allclose(_accessor(gltf, blob, sampler.input)[:, 0], np.arange(4) / 6.0)
    base = _accessor(gltf, blob, prim.attributes.POSITION)
    tri = _accessor(gltf, blob, prim.indices).reshape(-1, 3)
    image = diffffd.read_image(diffffd.load_scene(scene).image)
    rest = _accessor(gltf, blob, prim.attributes.TEXCOORD_0) * image.shape[1::-1] - 0.5
    pngs = sorted((tmp_path / "editor").glob("*.png"))
    assert len(pngs) == 4
    for i, png in enumerate(pngs):
        xyz = base + _accessor(gltf, blob, prim.targets[i]["POSITION"])
        at = np.stack([xyz[:, 0], -xyz[:, 1]], axis=1)
        drawn = np.asarray(diffffd.render_mesh(at, image, rest, tri, background=0.0))
        want = diffffd.read_image(png)
        assert np.abs(drawn[..., :3] - want[..., :3]).mean() <= 2 / 255, i
