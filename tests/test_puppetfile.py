"""Scene format 2.0 (puppets): round trips from layered files, 1.x scenes as one-part
puppets, bad files, and the CLI on puppets (diffffd._io.puppetfile, diffffd._commands.puppet)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from diffffd._cli import main
from diffffd._errors import FileFormatError
from diffffd._io.images import read_image, write_image
from diffffd._io.layers import read_layers, write_ora
from diffffd._io.meshfile import load_scene, save_scene
from diffffd._io.puppetfile import load_puppet, save_puppet
from diffffd._keyframes import Pose
from diffffd._puppet import Layer, LayeredImage, OrderKey, puppet_from_layers
from diffffd._rig import render_puppet
from diffffd._scene import Playback, Scene


def _blob(h, w, seed):
    rng = np.random.default_rng(seed)
    a = np.zeros((h, w, 4))
    yy, xx = np.mgrid[:h, :w]
    inside = ((yy - h / 2) / (h / 2.4)) ** 2 + ((xx - w / 2) / (w / 2.4)) ** 2 < 1
    a[inside] = np.concatenate([rng.random((inside.sum(), 3)), np.ones((inside.sum(), 1))], 1)
    return np.round(a * 255) / 255


@pytest.fixture(scope="module")
def layered():
    return LayeredImage(
        (40, 40),
        [
            Layer("torso", _blob(30, 20, 0), offset=(10, 5)),
            # 0.6 is 153/255: the same after a PSD's 8 bits, so the ORA and PSD puppets are
            # the same program (compiled once)
            Layer("arm", _blob(10, 22, 1), offset=(15, 14), opacity=0.6, group=("limbs",)),
            Layer("eye", _blob(8, 8, 2), offset=(14, 8), visible=False),
        ],
    )


def _rigged(pic):
    puppet = puppet_from_layers(
        pic, n_points=25, levels=1, parents={"arm": "torso"}, clips={"eye": "torso"}
    )
    arm = puppet.parts[1]
    poses = [
        Pose(time=0.0),
        Pose(arm.mesh.points + [3.0, 4.0], time=1.0, method="linear", extra={"note": "up"}),
    ]
    puppet = puppet.replace_part("arm", poses=poses)
    import dataclasses

    return dataclasses.replace(
        puppet,
        order_keys=[OrderKey(0.5, ["arm", "torso", "eye"])],
        playback=Playback(fps=4, background=[1, 1, 1]),
        metadata={"title": "t"},
    )


def _same_puppet(a, b):
    assert (a.names, a.shape, a.levels, a.metadata) == (b.names, b.shape, b.levels, b.metadata)
    assert [(k.time, k.order) for k in a.order_keys] == [(k.time, k.order) for k in b.order_keys]
    assert a.playback == b.playback
    for p, q in zip(a.parts, b.parts, strict=True):
        assert (p.offset, p.opacity, p.visible, p.parent, p.clip, p.group) == (
            q.offset,
            q.opacity,
            q.visible,
            q.parent,
            q.clip,
            q.group,
        )
        np.testing.assert_array_equal(p.image, q.image)
        for f in ("points", "triangles", "tension", "normal", "layers", "interpolating"):
            np.testing.assert_array_equal(getattr(p.mesh, f), getattr(q.mesh, f))
        assert len(p.poses) == len(q.poses)
        for x, y in zip(p.poses, q.poses, strict=True):
            assert (x.time, x.method, dict(x.extra)) == (y.time, y.method, dict(y.extra))
            np.testing.assert_array_equal(x.points, y.points)


@pytest.mark.parametrize("kind", ["ora", "psd"])
def test_layered_file_to_scene_2_and_back_is_the_same_puppet(tmp_path, layered, kind):
    if kind == "ora":
        path = write_ora(tmp_path / "c.ora", layered)
    else:
        psd_tools = pytest.importorskip("psd_tools")
        from psd_tools.api.layers import Group, PixelLayer

        psd = psd_tools.PSDImage.new("RGBA", (40, 40))
        for layer in layered.layers:
            pil = Image.fromarray(np.round(layer.image * 255).astype(np.uint8), "RGBA")
            parent = Group.new(psd, layer.group[0]) if layer.group else psd
            px = PixelLayer.frompil(pil, parent, layer.name, layer.offset[1], layer.offset[0])
            px.visible, px.opacity = layer.visible, round(layer.opacity * 255)
            if layer.group:
                parent.append(px)
            psd.append(parent if layer.group else px)
        path = tmp_path / "c.psd"
        psd.save(path)
    pic = read_layers(path)
    puppet = _rigged(pic)
    scene = save_puppet(tmp_path / "scene.json", puppet)
    doc = json.loads(scene.read_text())
    assert doc["version"] == "2.0" and doc["parts"][1]["picture"] == {
        "file": path.name,
        "layer": 1,
        "name": "arm",
    }
    back = load_puppet(scene)
    _same_puppet(puppet, back)
    a = [f for _, f in render_puppet(puppet, [0.0, 0.7, 1.0])]
    b = [f for _, f in render_puppet(back, [0.0, 0.7, 1.0])]
    np.testing.assert_array_equal(np.stack(a), np.stack(b))


def test_parts_without_a_file_are_written_as_pngs(tmp_path, layered):
    puppet = puppet_from_layers(LayeredImage(layered.shape, layered.layers), n_points=25, levels=1)
    assert puppet.parts[0].source is None
    back = load_puppet(save_puppet(tmp_path / "s.json", puppet))
    assert (tmp_path / "s.parts" / "torso.png").is_file()
    _same_puppet(puppet, back)


def test_a_1x_scene_loads_as_a_one_part_puppet_and_plays_alike(tmp_path):
    from diffffd._commands.film import write_scene_animation
    from diffffd._mesh import ControlMesh

    rng = np.random.default_rng(4)
    write_image(tmp_path / "pic.png", rng.random((24, 24, 3)))
    pts = np.array([[2, 2], [20, 2], [20, 20], [2, 20], [11, 11]], float)
    mesh = ControlMesh(pts, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]], interpolating=[4])
    moved = pts.copy()
    moved[4] += [3, 1]
    scene = Scene(
        mesh,
        image=tmp_path / "pic.png",
        levels=1,
        poses=[Pose(time=0.0), Pose(moved, time=1.0)],
        playback=Playback(fps=2, background=0.0),
    )
    path = save_scene(tmp_path / "one.json", scene)
    puppet = load_puppet(path)
    assert puppet.names == ("pic",) and len(puppet.parts[0].poses) == 2
    write_scene_animation(tmp_path / "old", load_scene(path), progress=False)
    assert main(["animate", str(path), "-o", str(tmp_path / "old_cli"), "--no-progress"]) == 0
    frames = [f for _, f in render_puppet(puppet, render=None)]
    for i, f in enumerate(frames):
        old = read_image(tmp_path / "old" / f"frame_{i:05d}.png")
        differ = np.abs(np.round(f[..., :3] * 255) - np.round(old * 255)).max(-1) > 1
        assert differ.mean() < 0.01


def test_the_cli_renders_and_animates_a_puppet(tmp_path, layered):
    write_ora(tmp_path / "c.ora", layered)
    scene = save_puppet(tmp_path / "p.json", _rigged(read_layers(tmp_path / "c.ora")))
    assert main(["render", str(scene), "-o", str(tmp_path / "t1.png"), "--time", "1"]) == 0
    assert main(["animate", str(scene), "-o", str(tmp_path / "film.gif"), "--no-progress"]) == 0
    assert main(["animate", str(scene), "-o", str(tmp_path / "frames") + "/", "--no-progress"]) == 0
    still = read_image(tmp_path / "t1.png")
    last = read_image(tmp_path / "frames" / "frame_00004.png")  # 4 fps, 0..1 s: 5 frames
    np.testing.assert_array_equal(still, last)
    assert still.shape == (40, 40, 3)  # over the playback's white
    assert Image.open(tmp_path / "film.gif").n_frames == 5
    assert main(["render", str(scene), "-o", str(tmp_path / "t2.png"), "--pose", "1"]) == 2
    assert not (tmp_path / "t2.png").exists()
    other = ["animate", str(scene), "-o", str(tmp_path / "f2.gif"), "--image", str(scene)]
    assert main([*other, "--no-progress"]) == 2  # a puppet's parts hold their own pictures
    assert not (tmp_path / "f2.gif").exists()


def test_bad_puppet_files_name_the_json_path(tmp_path, layered):
    write_ora(tmp_path / "c.ora", layered)
    scene = save_puppet(tmp_path / "p.json", _rigged(read_layers(tmp_path / "c.ora")))
    doc = json.loads(scene.read_text())
    cases = [
        (
            ("parts", 1, "parent"),
            "nobody",
            r"\$: invalid puppet: part 'arm': parent 'nobody' names no part",
        ),
        (
            ("parts", 0, "picture", "layer"),
            7,
            r"\$\.parts\[0\]\.picture\.layer: layer 7 is out of range",
        ),
        (("parts", 0, "picture", "name"), "legs", r"called 'torso', not 'legs'"),
        (("parts", 0, "opacity"), 2, r"\$\.parts\[0\]\.opacity: expected a number in \[0, 1\]"),
        (("parts", 0, "wings"), 1, r"\$\.parts\[0\]\.wings: unknown field"),
        (("order_keys", 0, "order"), ["arm"], r"must list every part once"),
        (("canvas",), [0, 3], r"\$\.canvas: expected \[height, width\]"),
    ]
    for keys, value, match in cases:
        bad = json.loads(json.dumps(doc))
        target = bad
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(FileFormatError, match=match):
            load_puppet(tmp_path / "bad.json")
    with pytest.raises(FileFormatError, match="puppet scene.*load_puppet"):
        load_scene(scene)
    assert main(["render", str(tmp_path / "bad.json"), "-o", str(tmp_path / "x.png")]) == 2
