"""Mesh and scene files (diffffd._io.meshfile): exact round trips, documented errors with JSON
paths for malformed files, atomic writes."""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st

from diffffd import (
    ControlMesh,
    FileFormatError,
    KeyframeError,
    Scene,
    load_mesh,
    load_scene,
    mesh_from_points,
    save_mesh,
    save_scene,
)
from diffffd._io import meshfile
from diffffd._io.meshfile import load_scene_or_mesh, mesh_to_json
from diffffd._keyframes import Pose


def small_mesh() -> ControlMesh:
    pts, tri = zoo.grid(3, 3)
    return ControlMesh(
        pts + 0.125,
        tri,
        interpolating=[0, 4],
        tension=[2.0, 0.5],
        normal=[0.25, -1.0],
        layers=np.arange(tri.shape[0]) % 2,
    )


def mesh_doc() -> dict:
    return mesh_to_json(small_mesh())


def assert_meshes_equal(a: ControlMesh, b: ControlMesh) -> None:
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    assert a.interpolating == b.interpolating
    np.testing.assert_array_equal(a.tension, b.tension)
    np.testing.assert_array_equal(a.normal, b.normal)
    np.testing.assert_array_equal(a.layers, b.layers)


def write(tmp_path, doc, name="m.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


# --------------------------------------------------------------------------------------------
# round trips


def test_mesh_round_trip_is_exact(tmp_path):
    mesh = small_mesh()
    p = save_mesh(tmp_path / "mesh.json", mesh)
    doc = json.loads(p.read_text())
    assert doc["format"] == "diffffd-mesh" and doc["version"] == "1.0"
    assert_meshes_equal(load_mesh(p), mesh)


@given(
    st.integers(4, 40),
    st.integers(0, 2**31 - 1),
    st.floats(-1e6, 1e6, allow_nan=False),
    st.floats(1e-3, 1e4),
)
def test_random_meshes_round_trip_bit_exactly(tmp_path_factory, n, seed, offset, scale):
    rng = np.random.default_rng(seed)
    try:
        mesh = mesh_from_points(offset + scale * rng.random((n, 2)))
    except Exception:
        return  # degenerate draw (collinear)
    k = int(rng.integers(0, mesh.n_points + 1))
    tags = rng.permutation(mesh.n_points)[:k]
    mesh = mesh.replace(
        interpolating=tags.tolist(),
        tension=rng.uniform(0.1, 10, k),
        normal=rng.normal(0, 1, k),
        layers=rng.integers(-3, 4, mesh.n_triangles),
    )
    p = save_mesh(tmp_path_factory.mktemp("rt") / "m.json", mesh)
    assert_meshes_equal(load_mesh(p), mesh)


def test_scene_round_trip_with_relative_image_and_generic_poses(tmp_path):
    mesh = small_mesh()
    (tmp_path / "img").mkdir()
    image = tmp_path / "img" / "face.png"
    poses = (
        Pose(time=0.0),
        Pose(time=1.5, points=mesh.points + 1.0, tension=[1.0, 3.0], normal=[0.0, 0.5]),
        Pose(points=mesh.points * 2, extra={"interpolation": "cubic", "label": [1, 2]}),
    )
    scene = Scene(mesh=mesh, image=image, levels=2, poses=poses, metadata={"author": "x"})
    p = save_scene(tmp_path / "scene.json", scene)
    doc = json.loads(p.read_text())
    assert doc["image"] == "img/face.png"
    back = load_scene(p)
    assert_meshes_equal(back.mesh, mesh)
    assert back.image == image.resolve() and back.levels == 2
    assert back.metadata == {"author": "x"}
    assert [q.time for q in back.poses] == [0.0, 1.5, None]
    assert back.poses[0].points is None and back.poses[0].tension is None
    np.testing.assert_array_equal(back.poses[1].points, mesh.points + 1.0)
    np.testing.assert_array_equal(back.poses[1].normal, [0.0, 0.5])
    assert back.poses[2].extra == {"interpolation": "cubic", "label": [1, 2]}
    # moving the scene folder keeps the image next to it
    moved = tmp_path / "moved"
    os.rename(tmp_path / "img", tmp_path / "img2")
    moved.mkdir()
    save_scene(moved / "s.json", Scene(mesh=mesh, image=tmp_path / "img2" / "face.png"))
    assert json.loads((moved / "s.json").read_text())["image"] == "../img2/face.png"


def test_scene_without_image_and_defaults(tmp_path):
    p = save_scene(tmp_path / "s.json", Scene(mesh=small_mesh()))
    s = load_scene(p)
    assert s.image is None and s.levels == 3 and s.poses == () and s.metadata == {}


def test_load_scene_or_mesh(tmp_path):
    mp = save_mesh(tmp_path / "m.json", small_mesh())
    sp = save_scene(tmp_path / "s.json", Scene(mesh=small_mesh(), levels=1))
    assert load_scene_or_mesh(mp).levels == 3
    assert load_scene_or_mesh(sp).levels == 1


# --------------------------------------------------------------------------------------------
# malformed mesh files: each error names the JSON path and what was expected


def _set(doc, path, value):
    d = doc
    for key in path[:-1]:
        d = d[key]
    if value is _DELETE:
        del d[path[-1]]
    else:
        d[path[-1]] = value


_DELETE = object()

_MESH_CASES = [
    (("points",), _DELETE, r"\$\.points: missing; expected a list of \[x, y\] points"),
    (("triangles",), _DELETE, r"\$\.triangles: missing"),
    (("format",), _DELETE, r"\$\.format: missing"),
    (("version",), _DELETE, r"\$\.version: missing"),
    (("points",), "abc", r"\$\.points: expected a list of \[x, y\] points .*got \"abc\""),
    (
        ("points", 3),
        [1.0],
        r"\$\.points\[3\]: expected \[x, y\] with 2 finite numbers, got \[1\.0\]",
    ),
    (("points", 3), [1.0, "a"], r"\$\.points\[3\]: expected \[x, y\]"),
    (("points", 3), [True, 1.0], r"\$\.points\[3\]: .*got \[true, 1\.0\]"),
    (
        ("triangles", 2),
        [1, 2],
        r"\$\.triangles\[2\]: expected 3 integer vertex indices, got \[1, 2\]",
    ),
    (("triangles", 2), [1, 2, 3.0], r"\$\.triangles\[2\]: expected 3 integer vertex indices"),
    (("triangles", 2), [1, 2, 99], r"\$\.triangles\[2\]\[2\]: vertex index 99 is out of range"),
    (("triangles", 2), [1, -1, 2], r"\$\.triangles\[2\]\[1\]: vertex index -1 is out of range"),
    (("interpolating",), {"vertex": 1}, r"\$\.interpolating: expected a list of tags"),
    (("interpolating", 0, "vertex"), 9, r"\$\.interpolating\[0\]\.vertex: vertex index 9"),
    (("interpolating", 0, "vertex"), _DELETE, r"\$\.interpolating\[0\]\.vertex: missing"),
    (
        ("interpolating", 1, "tension"),
        -2.0,
        r"\$\.interpolating\[1\]\.tension: expected a finite number in \[0.001, 1000\] \(a tension\)",
    ),
    (("interpolating", 1, "tension"), "big", r"\$\.interpolating\[1\]\.tension: expected a finite"),
    (("interpolating", 1, "spin"), 1, r"\$\.interpolating\[1\]\.spin: unknown field"),
    (("layers",), [0, 1], r"\$\.layers: expected 8 integers \(one per triangle\), got 2"),
    (("layers", 3), 0.5, r"\$\.layers\[3\]: expected an integer, got 0\.5"),
    (("colour",), "red", r"\$\.colour: unknown field; expected one of"),
    (("format",), "diffffd-scene", r"\$\.format: expected \"diffffd-mesh\".*use load_scene"),
    (("format",), "obj", r"\$\.format: expected \"diffffd-mesh\", got \"obj\""),
    (("version",), "2.0", r"\$\.version: version 2\.0 is not supported.*upgrade diffffd"),
    (("version",), "0.9", r"\$\.version: version 0\.9 is not supported"),
    (("version",), 1.0, r"\$\.version: expected a version string"),
    (("version",), "one", r"\$\.version: expected a version string \"MAJOR\.MINOR\""),
    (("triangles", 1), [0, 3, 1], r"\$: invalid mesh: .*triangle"),
]


@pytest.mark.parametrize("path, value, match", _MESH_CASES)
def test_malformed_mesh_files_name_the_json_path(tmp_path, path, value, match):
    doc = mesh_doc()
    _set(doc, path, value)
    p = write(tmp_path, doc)
    with pytest.raises(FileFormatError, match=match) as info:
        load_mesh(p)
    assert str(info.value).startswith(str(p))


@pytest.mark.parametrize(
    "text, match",
    [
        (
            '{"format": "diffffd-mesh",\n "version": "1.0",\n "points": [[0, 0],, ]}',
            "line 3, column",
        ),
        ("", "line 1, column 1"),
        ("[1, 2, 3]", r"\$: expected a diffffd-mesh document \(a JSON object\)"),
        ('{"format": "diffffd-mesh", "format": "x"}', "appears twice"),
    ],
)
def test_broken_json_reports_line_and_column(tmp_path, text, match):
    with pytest.raises(FileFormatError, match=match):
        load_mesh(write(tmp_path, text))


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinity_tokens_are_refused_with_their_path(tmp_path, token):
    text = json.dumps(mesh_doc())
    text = text.replace("[0.125, 0.125]", f"[0.125, {token}]", 1)
    with pytest.raises(FileFormatError, match=rf"\$\.points\[0\]: .*got \[0\.125, {token}\]"):
        load_mesh(write(tmp_path, text))
    doc = mesh_doc()
    doc["interpolating"][0]["normal"] = 0.0
    text = json.dumps(doc).replace('"normal": 0.0', f'"normal": {token}', 1)
    with pytest.raises(FileFormatError, match=rf"\$\.interpolating\[0\]\.normal: .*{token}"):
        load_mesh(write(tmp_path, text))


def test_newer_minor_version_is_read_and_its_new_fields_ignored(tmp_path):
    doc = mesh_doc()
    doc["version"] = "1.7"
    doc["creases"] = [[0, 1]]
    assert_meshes_equal(load_mesh(write(tmp_path, doc)), small_mesh())


def test_not_utf8_and_missing_files(tmp_path):
    p = tmp_path / "bad.json"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(FileFormatError, match="not UTF-8"):
        load_mesh(p)
    with pytest.raises(FileNotFoundError):
        load_mesh(tmp_path / "nope.json")


# --------------------------------------------------------------------------------------------
# malformed scene files


def scene_doc() -> dict:
    m = mesh_doc()
    del m["format"], m["version"]
    return {
        "format": "diffffd-scene",
        "version": "1.0",
        "mesh": m,
        "image": "face.png",
        "levels": 3,
        "poses": [{"time": 0.0, "points": m["points"], "tension": [1.0, 2.0], "normal": [0, 0]}],
    }


_SCENE_CASES = [
    (("mesh",), _DELETE, r"\$\.mesh: missing; expected a mesh object"),
    (("mesh",), [1], r"\$\.mesh: expected a mesh object"),
    (("mesh", "points", 0), [0], r"\$\.mesh\.points\[0\]: expected \[x, y\]"),
    (("mesh", "triangles", 0), [0, 4, 1], r"\$\.mesh: invalid mesh: "),
    (("mesh", "format"), "diffffd-scene", r"\$\.mesh\.format: expected \"diffffd-mesh\""),
    (("mesh", "version"), "3.0", r"\$\.mesh\.version: version 3\.0 is not supported"),
    (("levels",), 11, r"\$\.levels: expected an integer in \[0, 8\], got 11"),
    (("levels",), "3", r"\$\.levels: expected an integer in \[0, 8\], got \"3\""),
    (("image",), 5, r"\$\.image: expected a file path string or null"),
    (("poses",), {}, r"\$\.poses: expected a list of poses"),
    (("poses", 0), 3, r"\$\.poses\[0\]: expected a pose"),
    (("poses", 0, "time"), "noon", r"\$\.poses\[0\]\.time: expected a finite number"),
    (("poses", 0, "points"), [[0, 0]], r"\$\.poses\[0\]\.points: expected 9 points .*got 1"),
    (("poses", 0, "tension"), [1.0], r"\$\.poses\[0\]\.tension: expected 2 numbers"),
    (
        ("poses", 0, "tension"),
        [1.0, 0.0],
        r"\$\.poses\[0\]\.tension\[1\]: expected a finite number in \[0.001, 1000\] \(a tension\)",
    ),
    (
        ("poses", 0, "normal", 1),
        None,
        r"\$\.poses\[0\]\.normal\[1\]: expected a finite number, got null",
    ),
    (("metadata",), [1], r"\$\.metadata: expected a metadata object"),
    (("speed",), 2, r"\$\.speed: unknown field"),
    (("format",), "diffffd-mesh", r"\$\.format: expected \"diffffd-scene\".*use load_mesh"),
]


@pytest.mark.parametrize("path, value, match", _SCENE_CASES)
def test_malformed_scene_files_name_the_json_path(tmp_path, path, value, match):
    doc = scene_doc()
    _set(doc, path, value)
    with pytest.raises(FileFormatError, match=match):
        load_scene(write(tmp_path, doc, "s.json"))


def test_valid_scene_doc_loads(tmp_path):
    s = load_scene(write(tmp_path, scene_doc(), "s.json"))
    assert s.image == (tmp_path / "face.png").resolve()
    np.testing.assert_array_equal(s.poses[0].tension, [1.0, 2.0])


def test_scene_constructor_checks_poses():
    mesh = small_mesh()
    with pytest.raises(KeyframeError, match=r"poses\[0\]\.points has shape"):
        Scene(mesh=mesh, poses=(Pose(points=np.zeros((3, 2))),))
    with pytest.raises(KeyframeError, match=r"tension\[1\] is -1.0; tension must be a finite"):
        Scene(mesh=mesh, poses=(Pose(tension=[1.0, -1.0]),))


# --------------------------------------------------------------------------------------------
# atomic writes


def test_failed_write_leaves_no_partial_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    p = save_mesh(tmp_path / "m.json", small_mesh())
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(meshfile.os, "replace", boom)
    pts, tri = zoo.grid(4, 4)
    with pytest.raises(OSError, match="disk full"):
        save_mesh(p, ControlMesh(pts, tri))
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.json"]


def test_unserialisable_scene_writes_nothing(tmp_path):
    scene = Scene(mesh=small_mesh(), metadata={"bad": float("nan")})
    with pytest.raises(FileFormatError, match="not JSON-serialisable"):
        save_scene(tmp_path / "s.json", scene)
    assert os.listdir(tmp_path) == []
    with pytest.raises(FileFormatError, match="does not exist"):
        save_mesh(tmp_path / "no" / "m.json", small_mesh())


def test_written_file_is_readable_json_with_one_row_per_line(tmp_path):
    p = save_mesh(tmp_path / "m.json", small_mesh())
    lines = p.read_text().splitlines()
    assert lines[0] == "{" and lines[-1] == "}"
    assert sum(line.strip().startswith("[0.125,") for line in lines) == 3
    doc = copy.deepcopy(json.loads(p.read_text()))
    assert len(doc["triangles"]) == 8


def test_the_examples_in_the_format_doc_load(tmp_path):
    import re
    from pathlib import Path

    doc = Path(__file__).resolve().parents[1] / "docs" / "file-format.md"
    blocks = re.findall(r"```json\n(.*?)```", doc.read_text(), flags=re.S)
    assert len(blocks) == 2
    mesh = load_mesh(write(tmp_path, blocks[0], "mesh.json"))
    assert mesh.n_points == 4 and mesh.interpolating == (0, 3) and mesh.reoriented == ()
    scene = load_scene(write(tmp_path, blocks[1], "scene.json"))
    assert scene.image == (tmp_path / "images" / "face.png").resolve()
    assert scene.poses[2].extra == {"note": "eyes shut"}
    assert [p.method for p in scene.poses] == ["linear", None, None]


# --------------------------------------------------------------------------------------------
# version 1.1: playback; scenes from plain poses


def test_scene_from_plain_dicts_and_pose_objects():
    from diffffd import Pose

    mesh = small_mesh()
    k = len(mesh.interpolating)
    s = Scene(
        mesh,
        poses=[
            {"time": 0.0},
            {"time": 1.0, "points": mesh.points + 1, "interpolation": "cubic"},
            Pose(time=2.0, points=mesh.points * 1.0, tension=np.full(k, 2.0)),
            Pose(mesh.points * 1.0, np.ones(k), np.zeros(k)),
        ],
    )
    assert all(isinstance(p, Pose) for p in s.poses)
    assert s.poses[1].extra == {"interpolation": "cubic"}
    assert s.poses[2].time == 2.0 and s.poses[3].time is None
    np.testing.assert_array_equal(s.poses[2].tension, np.full(k, 2.0))


def test_playback_round_trips_and_is_written_as_the_newest_version(tmp_path):
    from diffffd import Playback

    pb = Playback(fps=12, frames=48, background=(0.2, 0.4, 0.6), antialias=3, method="linear")
    s = Scene(small_mesh(), poses=[{"time": 0.0}], playback=pb)
    p = save_scene(tmp_path / "s.json", s)
    doc = json.loads(p.read_text())
    assert doc["version"] == "1.2"
    assert doc["playback"] == {
        "fps": 12.0,
        "frames": 48,
        "background": [0.2, 0.4, 0.6],
        "antialias": 3,
        "method": "linear",
    }
    back = load_scene(p).playback
    assert back == pb
    assert Scene(small_mesh(), playback={"fps": 5, "background": "source"}).playback == Playback(
        fps=5.0, background="source"
    )


def test_version_1_0_scenes_still_load_without_playback(tmp_path):
    p = save_scene(tmp_path / "s.json", Scene(small_mesh(), poses=[{"time": 0.0}]))
    doc = json.loads(p.read_text())
    doc["version"] = "1.0"
    p.write_text(json.dumps(doc))
    s = load_scene(p)
    assert s.playback is None and len(s.poses) == 1
    # A newer minor version's unknown fields are ignored.
    doc["version"] = "1.7"
    doc["playback"] = {"fps": 10, "shutter": 0.5}
    doc["lights"] = []
    p.write_text(json.dumps(doc))
    assert load_scene(p).playback.fps == 10.0


# --------------------------------------------------------------------------------------------
# version 1.2: the interpolation of each pose (the segment to the next one)
# --------------------------------------------------------------------------------------------


def test_pose_methods_round_trip_and_are_written_only_when_given(tmp_path):
    from diffffd import Pose

    mesh = small_mesh()
    poses = [
        Pose(time=0.0, method="linear"),
        {"time": 1.0, "method": "cubic", "note": "x"},
        Pose(time=2.0, points=mesh.points + 1.0, method="linear"),
        Pose(time=3.0),
    ]
    s = Scene(mesh, poses=poses)
    assert [p.method for p in s.poses] == ["linear", "cubic", "linear", None]
    assert s.poses[1].extra == {"note": "x"}
    p = save_scene(tmp_path / "s.json", s)
    doc = json.loads(p.read_text())
    assert doc["version"] == "1.2"
    assert [q.get("method") for q in doc["poses"]] == ["linear", "cubic", "linear", None]
    assert "method" not in doc["poses"][3]
    back = load_scene(p)
    assert [q.method for q in back.poses] == ["linear", "cubic", "linear", None]
    assert back.poses[1].extra == {"note": "x"}
    assert save_scene(tmp_path / "t.json", back).read_text() == p.read_text()


def test_version_1_0_and_1_1_scenes_load_with_no_pose_methods(tmp_path):
    mesh = small_mesh()
    p = save_scene(tmp_path / "s.json", Scene(mesh, poses=[{"time": 0.0}, {"time": 1.0}]))
    doc = json.loads(p.read_text())
    for version in ("1.0", "1.1"):
        doc["version"] = version
        p.write_text(json.dumps(doc))
        s = load_scene(p)
        assert [q.method for q in s.poses] == [None, None]
        assert all(q.extra == {} for q in s.poses)
    # a pose's method is read in every 1.x version (docs/file-format.md), not as an extra key
    doc["poses"][0]["method"] = "linear"
    for version in ("1.0", "1.1"):
        doc["version"] = version
        p.write_text(json.dumps(doc))
        s = load_scene(p)
        assert [q.method for q in s.poses] == ["linear", None]
        assert "method" not in s.poses[0].extra


@pytest.mark.parametrize("value", ["quadratic", "Linear", 3, True, ["cubic"], {}])
def test_bad_pose_method_is_refused_with_its_path(tmp_path, value):
    mesh = small_mesh()
    p = save_scene(tmp_path / "s.json", Scene(mesh, poses=[{"time": 0.0}, {"time": 1.0}]))
    doc = json.loads(p.read_text())
    doc["poses"][1]["method"] = value
    p.write_text(json.dumps(doc))
    with pytest.raises(
        FileFormatError, match=r"s\.json: \$\.poses\[1\]\.method: expected \"cubic\""
    ):
        load_scene(p)
    with pytest.raises(KeyframeError, match=r"poses\[1\]\.method must be one of cubic, linear"):
        Scene(mesh, poses=[{"time": 0.0}, {"time": 1.0, "method": value}])
