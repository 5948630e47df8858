"""A catalogue of bad input (issue 13), table-driven, per surface: the command line, files and
the Python API. Each case asserts the exit code or exception type, the words of the message,
and that nothing was written or changed.

The command-line cases run in-process through ``diffffd._cli.main``; a few run in
subprocesses (signals, startup without JAX).
"""

from __future__ import annotations

import copy
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zoo

from diffffd import (
    ControlMesh,
    DiffffdError,
    FileFormatError,
    ImageError,
    KeyframeError,
    Keyframes,
    MeshError,
    OutputError,
    Playback,
    Pose,
    Scene,
    Surface,
    load_mesh,
    load_scene,
    render,
    save_mesh,
    save_scene,
    write_image,
)
from diffffd._cli import main

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------
# a small workspace


def small_mesh() -> ControlMesh:
    pts, tri = zoo.grid(3, 3, h=10.0)
    return ControlMesh(pts + 2.0, tri, interpolating=[4], tension=[1.0], normal=[0.0])


@pytest.fixture
def ws(tmp_path):
    """A folder with an image, a mesh, scenes (with and without poses) and sub-folders."""
    rng = np.random.default_rng(0)
    write_image(tmp_path / "img.png", rng.uniform(0, 1, (26, 24, 3)))
    mesh = small_mesh()
    save_mesh(tmp_path / "mesh.json", mesh)
    moved = mesh.points.copy()
    moved[4] += [1.0, -1.0]
    save_scene(
        tmp_path / "scene.json",
        Scene(
            mesh,
            image=tmp_path / "img.png",
            levels=1,
            poses=({"time": 0.0}, {"time": 1.0, "points": moved}),
        ),
    )
    save_scene(tmp_path / "rest.json", Scene(mesh, image=tmp_path / "img.png", levels=1))
    save_scene(tmp_path / "noimage.json", Scene(mesh, levels=1, poses=({"time": 0.0},)))
    save_scene(
        tmp_path / "longtimes.json",
        Scene(mesh, image=tmp_path / "img.png", levels=1, poses=({"time": -5.0}, {"time": 1e9})),
    )
    yy, xx = np.mgrid[0:40, 0:40]
    disc = np.zeros((40, 40, 4))
    disc[..., :3] = 0.7
    disc[..., 3] = (np.hypot(xx - 20, yy - 20) < 14).astype(float)
    write_image(tmp_path / "disc.png", disc)
    (tmp_path / "broken.json").write_text('{"format": "diffffd-mesh", ')
    (tmp_path / "afile").write_text("not a folder")
    (tmp_path / "sub").mkdir()
    return tmp_path


def snapshot(folder: Path) -> dict:
    """Every file and folder under ``folder`` (hidden ones too) with size and mtime."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = Path(root) / name
            st = p.stat()
            out[str(p.relative_to(folder))] = (p.is_dir(), st.st_size, st.st_mtime_ns)
    return out


def run_cli(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse errors
        return int(exc.code)


# --------------------------------------------------------------------------------------------
# the command line: (argv with {ws} for the workspace, exit code, words of the message)

CLI_CASES = [
    # render: option values blamed by name, before any work
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--background", "2"],
        2,
        "argument --background: expected one value or 1 to 4 comma-separated channel values in [0, 1]",
    ),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--background", "red"],
        2,
        "argument --background",
    ),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--background", "0.5,0.5"],
        2,
        "background has 2 values but",
    ),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--antialias", "99"],
        2,
        "argument --antialias: expected a sample count per axis in [0, 16]",
    ),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--antialias", "x"],
        2,
        "argument --antialias",
    ),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--levels", "9"],
        2,
        "argument --levels: expected an integer in [0, 8]",
    ),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--pose", "7"],
        2,
        "--pose: pose 7 is out of range: the scene has 2 poses",
    ),
    (["render", "{ws}/rest.json", "-o", "{ws}/o.png", "--pose", "3"], 2, "the scene has no poses"),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.json"],
        2,
        "-o {ws}/o.json: the suffix '.json' does not match an image",
    ),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/nodir/o.png"],
        2,
        "folder {ws}/nodir does not exist; create it",
    ),
    (["render", "{ws}/scene.json", "-o", "{ws}/sub"], 2, "is a folder; an image is a file"),
    (["render", "{ws}/scene.json", "-o", "{ws}/sub/"], 2, "is a folder"),
    (
        ["render", "{ws}/scene.json", "-o", "{ws}/o.jpg", "--bits", "16"],
        2,
        "--bits 16 needs a .png output",
    ),
    (["render", "{ws}/missing.json", "-o", "{ws}/o.png"], 2, "missing.json"),
    (["render", "{ws}/mesh.json", "-o", "{ws}/o.png"], 2, "names no image; pass --image PATH"),
    (["render", "{ws}/broken.json", "-o", "{ws}/o.png"], 2, "not valid JSON"),
    (["render", "{ws}/scene.json", "-o", "{ws}/o.png", "--image", "{ws}/nope.png"], 2, "nope.png"),
    # mesh: outputs checked before any work, the overlay too
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}/m.png"],
        2,
        "the suffix '.png' does not match a mesh file (JSON); use a name ending in .json",
    ),
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}/m.json", "--overlay", "{ws}/ov.txt"],
        2,
        "--overlay {ws}/ov.txt: the suffix '.txt' does not match a figure",
    ),
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}/nodir/m.json", "--overlay", "{ws}/ov.png"],
        2,
        "does not exist",
    ),
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}", "--points", "20"],
        2,
        "is a folder; a mesh file (JSON) is a file",
    ),
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}/m.json", "--points", "0"],
        2,
        "argument --points: expected a positive integer",
    ),
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}/m.json", "--threshold", "2"],
        2,
        "argument --threshold: expected a number in [0, 1]",
    ),
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}/m.json", "--cut", "1,2,3"],
        2,
        "a cut needs an even number",
    ),
    (
        ["mesh", "{ws}/img.png", "-o", "{ws}/m.json", "--cut", "1,2,inf,4"],
        2,
        "a cut needs finite coordinates",
    ),
    (["mesh", "{ws}/none.png", "-o", "{ws}/m.json"], 2, "none.png"),
    # show
    (
        ["show", "{ws}/mesh.json", "-o", "{ws}/x.bmpx"],
        2,
        "the suffix '.bmpx' does not match a figure",
    ),
    (
        ["show", "{ws}/scene.json", "-o", "{ws}/x.png", "--pose", "5"],
        2,
        "pose 5 is out of range: the scene has 2 poses",
    ),
    (["show", "{ws}/mesh.json", "-o", "{ws}/x.png", "--dpi", "0"], 2, "argument --dpi"),
    (["show", "{ws}/broken.json", "-o", "{ws}/x.png"], 2, "not valid JSON"),
    # animate
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.avi"],
        2,
        "the suffix '.avi' is not an animation format; use a .gif or .mp4",
    ),
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--fps", "0"],
        2,
        "argument --fps: expected a number in (0, 1000]",
    ),
    (["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--fps", "nan"], 2, "argument --fps"),
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--duration", "-1"],
        2,
        "argument --duration",
    ),
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--background", "2"],
        2,
        "argument --background",
    ),
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--background", "1,0"],
        2,
        "the background has 2 values but the image has 3 channel(s)",
    ),
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--antialias", "17"],
        2,
        "argument --antialias",
    ),
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--batch-size", "0"],
        2,
        "argument --batch-size",
    ),
    (
        ["animate", "{ws}/longtimes.json", "-o", "{ws}/out.gif"],
        2,
        "the animation would have 24000000121 frames (1e+09 s at 24 fps); at most 100000",
    ),
    (["animate", "{ws}/rest.json", "-o", "{ws}/out.gif"], 2, "the scene has no poses to animate"),
    (["animate", "{ws}/noimage.json", "-o", "{ws}/out.gif"], 2, "the scene names no image"),
    (["animate", "{ws}/scene.json", "-o", "{ws}/nodir/out.gif"], 2, "does not exist"),
    (
        ["animate", "{ws}/scene.json", "-o", "{ws}/out.gif", "--frames-dir", "{ws}/afile"],
        2,
        "--frames-dir {ws}/afile: exists and is not a folder",
    ),
    (["animate", "{ws}/scene.json", "-o", "{ws}/afile/"], 2, "exists and is not a folder"),
    (["animate", "{ws}/mesh.json", "-o", "{ws}/out.gif"], 2, 'expected "diffffd-scene"'),
    # demo
    (["demo", "-o", "{ws}/d", "--fps", "0"], 2, "argument --fps"),
    (["demo", "-o", "{ws}/d", "--duration", "1e9"], 2, "argument --duration"),
    (["demo", "-o", "{ws}/d", "--levels", "12"], 2, "argument --levels"),
    (["demo", "-o", "{ws}/afile", "--no-animation"], 2, "exists and is not a folder"),
    (["demo", "-o", "{ws}/nodir/d", "--no-animation"], 2, "does not exist"),
    # the parser itself
    (["frobnicate"], 2, "invalid choice: 'frobnicate'"),
    (["render"], 2, "the following arguments are required"),
]


@pytest.mark.parametrize(
    "argv, code, words", CLI_CASES, ids=[f"{c[0][0]}-{i}" for i, c in enumerate(CLI_CASES)]
)
def test_cli_bad_input(ws, capsys, argv, code, words):
    before = snapshot(ws)
    argv = [a.replace("{ws}", str(ws)) for a in argv]
    assert run_cli(argv) == code
    err = capsys.readouterr().err
    assert words.replace("{ws}", str(ws)) in err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if "usage:" not in err:  # argparse prints its usage line first
        assert len(lines) == 1 and lines[0].startswith(f"diffffd {argv[0]}: error: "), err
    assert snapshot(ws) == before, "nothing may be written or changed"


# --------------------------------------------------------------------------------------------
# operating-system errors while writing: one line, exit 2


def test_unwritable_folder_is_refused_before_work(ws, capsys, monkeypatch):
    import tempfile

    real = tempfile.mkstemp

    def denied(*args, dir=None, **kwargs):
        if dir is not None and Path(dir) == ws / "sub":
            raise PermissionError(errno.EACCES, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    before = snapshot(ws)
    assert run_cli(["render", str(ws / "scene.json"), "-o", str(ws / "sub" / "o.png")]) == 2
    err = capsys.readouterr().err
    assert f"cannot write {ws}/sub/o.png: folder {ws}/sub: permission denied" in err
    assert snapshot(ws) == before


@pytest.mark.parametrize(
    "code, words",
    [
        (errno.ENOSPC, "no space left on the device (disk full)"),
        (errno.EROFS, "read-only file system"),
    ],
)
def test_os_errors_while_writing_are_one_line(ws, capsys, monkeypatch, code, words):
    def failing_replace(src, dst):
        raise OSError(code, os.strerror(code), str(dst))

    monkeypatch.setattr(os, "replace", failing_replace)
    before = snapshot(ws)
    assert run_cli(["render", str(ws / "scene.json"), "-o", str(ws / "o.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"diffffd render: error: cannot write {ws}/o.png: {words}." in err
    assert snapshot(ws) == before  # the temporary file is gone


def test_mesh_with_overlay_writes_both_or_neither(ws, capsys, monkeypatch):
    def boom(fig, path, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr("diffffd._commands.mesh.save_figure", boom)
    before = snapshot(ws)
    argv = ["mesh", str(ws / "disc.png"), "-o", str(ws / "m.json"), "--points", "30"]
    assert run_cli(argv + ["--overlay", str(ws / "ov.png")]) == 2
    assert "no space left" in capsys.readouterr().err
    assert snapshot(ws) == before  # m.json was not written either


# --------------------------------------------------------------------------------------------
# files: (JSON edit of a valid document, words of the FileFormatError)


def _set(doc, path, value):
    *head, last = path
    for key in head:
        doc = doc[key]
    if value is _DELETE:
        del doc[last]
    else:
        doc[last] = value


_DELETE = object()

MESH_FILE_CASES = [
    (
        ("interpolating", 0, "tension"),
        1e-9,
        "$.interpolating[0].tension: expected a finite number in [0.001, 1000] (a tension)",
    ),
    (("interpolating", 0, "tension"), 1e9, "got 1000000000.0"),
    (("interpolating", 0, "tension"), 0, "(a tension); 1 is the rest spread; got 0"),
    (("interpolating", 0, "normal"), "up", "$.interpolating[0].normal: expected a finite number"),
    (("points", 0), [0, None], "$.points[0]: expected [x, y] with 2 finite numbers"),
    (("triangles", 0), [0, 1, 99], "vertex index 99 is out of range"),
    (("version",), "2.0", "version 2.0 is not supported"),
    (("format",), "diffffd-scene", 'expected "diffffd-mesh"'),
    (
        ("triangles",),
        [[0, 1, 4], [1, 0, 3], [0, 1, 2], [1, 0, 5]],
        "non-manifold edge (0, 1): it is shared by 4 triangles",
    ),
]


@pytest.fixture
def mesh_doc(tmp_path):
    doc = json.loads(
        json.dumps(
            {
                "format": "diffffd-mesh",
                "version": "1.0",
                "points": [[0, 0], [10, 0], [5, 8], [5, -8], [12, 5.0], [4, -12.0]],
                "triangles": [[0, 1, 2], [1, 0, 3], [1, 4, 2], [3, 5, 1]],
                "interpolating": [{"vertex": 2, "tension": 1.0, "normal": 0.0}],
            }
        )
    )
    return doc


@pytest.mark.parametrize(
    "path, value, words", MESH_FILE_CASES, ids=[str(i) for i in range(len(MESH_FILE_CASES))]
)
def test_mesh_file_bad_input(tmp_path, mesh_doc, path, value, words):
    load_mesh_ok = tmp_path / "ok.json"
    load_mesh_ok.write_text(json.dumps(mesh_doc))
    load_mesh(load_mesh_ok)  # the unedited document is valid
    doc = copy.deepcopy(mesh_doc)
    _set(doc, path, value)
    p = tmp_path / "m.json"
    p.write_text(json.dumps(doc))
    text = p.read_bytes()
    before = snapshot(tmp_path)
    with pytest.raises(FileFormatError) as info:
        load_mesh(p)
    assert words in str(info.value)
    assert str(info.value).startswith(str(p))
    assert p.read_bytes() == text and snapshot(tmp_path) == before


SCENE_FILE_CASES = [
    (("playback", "fps"), 0, "$.playback.fps: `fps` must be a number in (0, 1000]"),
    (("playback", "fps"), "fast", "$.playback.fps: expected a finite number"),
    (("playback", "frames"), 0, "$.playback.frames: `frames` must be an integer >= 1"),
    (("playback", "frames"), 1.5, "$.playback.frames: expected an integer >= 1"),
    (("playback", "duration"), -1, "$.playback.duration: `duration` must be a finite number"),
    (("playback", "background"), 2, "$.playback.background: `background` 2 is out of range"),
    (("playback", "background"), "red", "`background` 'red' is not understood"),
    (("playback", "background"), [0.1, 0.2, 0.3, 0.4, 0.5], "is out of range"),
    (("playback", "antialias"), 0, "$.playback.antialias: `antialias` must be a sample count"),
    (("playback", "method"), "spline", "$.playback.method: `method` must be one of cubic, linear"),
    (("playback", "fsp"), 12, "$.playback.fsp: unknown field"),
    (("playback",), [], "$.playback: expected a playback object"),
    (("poses", 1, "tension"), [0.0], "$.poses[1].tension[0]: expected a finite number in [0.001"),
    (("poses", 1, "points"), [[0, 0]], "$.poses[1].points: expected 9 points"),
    (("levels",), 9, "$.levels: expected an integer in [0, 8]"),
    (("version",), "1.0", "$.playback: unknown field"),  # playback is a 1.1 field
]


@pytest.mark.parametrize(
    "path, value, words", SCENE_FILE_CASES, ids=[str(i) for i in range(len(SCENE_FILE_CASES))]
)
def test_scene_file_bad_input(ws, path, value, words):
    good = json.loads((ws / "scene.json").read_text())
    good["playback"] = {"fps": 12, "frames": 5, "background": "source", "antialias": 1}
    doc = copy.deepcopy(good)
    _set(doc, path, value)
    p = ws / "s.json"
    p.write_text(json.dumps(doc))
    (ws / "good.json").write_text(json.dumps(good))
    load_scene(ws / "good.json")
    before = snapshot(ws)
    with pytest.raises(FileFormatError) as info:
        load_scene(p)
    assert words in str(info.value)
    assert snapshot(ws) == before


# --------------------------------------------------------------------------------------------
# the Python API: (callable, exception type, words)


@pytest.fixture(scope="module")
def surface():
    return Surface(small_mesh(), levels=1)


def _nan_points():
    p = small_mesh().points.copy()
    p[3, 1] = np.nan
    return p


def _fin_flipped():
    pts, _ = zoo.fin()
    return pts, np.array([[0, 1, 2], [1, 0, 3], [1, 0, 4]])  # the third is also "flipped"


def _keys(**kw):
    m = small_mesh()
    base = dict(time=0.0, points=m.points)
    return Keyframes(m, [Pose(**{**base, **kw})])


API_CASES = [
    (
        "mesh NaN point",
        lambda s: ControlMesh(_nan_points(), small_mesh().triangles),
        MeshError,
        "not finite",
    ),
    (
        "mesh tension 1e-9",
        lambda s: ControlMesh(*zoo.grid(3, 3), interpolating=[4], tension=[1e-9]),
        MeshError,
        "tension of interpolating vertex 4 (entry 0) is 1e-09; tension must be a finite "
        "number in [0.001, 1000]",
    ),
    (
        "mesh tension 0",
        lambda s: ControlMesh(*zoo.grid(3, 3), interpolating=[4], tension=[0.0]),
        MeshError,
        "tension must be a finite number in [0.001, 1000]",
    ),
    (
        "mesh tension -1",
        lambda s: ControlMesh(*zoo.grid(3, 3), interpolating=[4], tension=[-1.0]),
        MeshError,
        "is -1.0",
    ),
    (
        "mesh tension inf",
        lambda s: ControlMesh(*zoo.grid(3, 3), interpolating=[4], tension=[np.inf]),
        MeshError,
        "is inf",
    ),
    (
        "mesh tension 1e4",
        lambda s: ControlMesh(*zoo.grid(3, 3), interpolating=[4], tension=[1e4]),
        MeshError,
        "[0.001, 1000]",
    ),
    ("fin edge", lambda s: ControlMesh(*zoo.fin()), MeshError, "non-manifold edge (0, 1)"),
    (
        "fin edge, not flipped",
        lambda s: ControlMesh(*_fin_flipped()),
        MeshError,
        "non-manifold edge (0, 1): it is shared by 3 triangles",
    ),
    (
        "evaluate NaN points",
        lambda s: s.evaluate(_nan_points()),
        MeshError,
        "`points` has NaN or infinite values (row 3 is",
    ),
    (
        "evaluate tension 1e-9",
        lambda s: s.evaluate(s.mesh.points, tension=[1e-9]),
        MeshError,
        "`tension` entry 0 is 1e-09; tension must be a finite number in [0.001, 1000]",
    ),
    (
        "evaluate tension 0",
        lambda s: s.evaluate(s.mesh.points, tension=[0.0]),
        MeshError,
        "`tension` entry 0 is 0.0",
    ),
    (
        "evaluate tension nan",
        lambda s: s.evaluate(s.mesh.points, tension=[np.nan]),
        MeshError,
        "`tension` entry 0 is nan",
    ),
    (
        "evaluate normal inf",
        lambda s: s.evaluate(s.mesh.points, normal=[np.inf]),
        MeshError,
        "`normal` has NaN or infinite values",
    ),
    (
        "render NaN positions",
        lambda s: render(s, np.full((s.n_vertices, 2), np.nan), _img()),
        DiffffdError,
        "`positions` has NaN or infinite values",
    ),
    (
        "render image 0-255",
        lambda s: render(s, s.rest, _img() * 255),
        ImageError,
        "outside [0, 1]; an image holds floats in [0, 1]: divide 8-bit data (0-255) by 255",
    ),
    (
        "render image NaN",
        lambda s: render(s, s.rest, _img() * np.nan),
        ImageError,
        "`image` has NaN or infinite values",
    ),
    (
        "render image negative",
        lambda s: render(s, s.rest, _img() - 0.5),
        ImageError,
        "outside [0, 1]",
    ),
    (
        "frames image 0-255",
        lambda s: __import__("diffffd").render_frames(
            s, _img() * 255, Keyframes(s.mesh, [Pose(time=0.0, points=s.mesh.points)]).sample([0.0])
        ),
        ImageError,
        "`image` has values in [0",
    ),
    (
        "render absurd size",
        lambda s: render(s, s.rest, _img(), shape=(100_000, 100_000)),
        ImageError,
        "is 10000000000 pixels; at most 67108864",
    ),
    (
        "keyframe tension 1e-9",
        lambda s: _keys(tension=[1e-9]),
        KeyframeError,
        "key 0: tension entry 0 is 1e-09; tension must be a finite number in [0.001, 1000]",
    ),
    (
        "keyframe NaN point",
        lambda s: _keys(points=_nan_points()),
        KeyframeError,
        "key 0: point 3 is not finite",
    ),
    (
        "frame count",
        lambda s: __import__("diffffd").frame_times(1e9, 24.0),
        KeyframeError,
        "the animation would have 24000000001 frames (1e+09 s at 24 fps)",
    ),
    ("playback fps", lambda s: Playback(fps=0), KeyframeError, "playback `fps` must be a number"),
    ("playback frames", lambda s: Playback(frames=0), KeyframeError, "`frames` must be an integer"),
    (
        "playback background",
        lambda s: Playback(background=2.0),
        KeyframeError,
        "`background` 2.0 is out of range",
    ),
    (
        "playback antialias",
        lambda s: Playback(antialias=0),
        KeyframeError,
        "`antialias` must be a sample count per axis in [1, 16]",
    ),
    ("playback method", lambda s: Playback(method="spline"), KeyframeError, "`method` must be one"),
    (
        "scene pose dict NaN",
        lambda s: Scene(small_mesh(), poses=[{"points": _nan_points()}]),
        KeyframeError,
        "poses[0].points has non-finite values",
    ),
    (
        "scene pose object",
        lambda s: Scene(small_mesh(), poses=[object()]),
        KeyframeError,
        "poses[0] must be a diffffd.Pose, or a dict",
    ),
    (
        "scene pose tension",
        lambda s: Scene(small_mesh(), poses=[{"tension": [1e-9]}]),
        KeyframeError,
        "poses[0].tension[0] is 1e-09",
    ),
    (
        "scene playback field",
        lambda s: Scene(small_mesh(), playback={"fsp": 12}),
        KeyframeError,
        "`playback` has unknown fields ['fsp']",
    ),
]


def _img():
    return np.random.default_rng(1).uniform(0, 1, (26, 24, 3))


@pytest.mark.parametrize("name, call, kind, words", API_CASES, ids=[c[0] for c in API_CASES])
def test_api_bad_input(surface, tmp_path, name, call, kind, words):
    before = snapshot(tmp_path)
    with pytest.raises(kind) as info:
        call(surface)
    assert isinstance(info.value, ValueError)
    assert words in str(info.value)
    assert snapshot(tmp_path) == before


def test_check_output_cases(tmp_path):
    from diffffd._atomic import check_output

    (tmp_path / "f").write_text("x")
    cases = [
        (dict(path=tmp_path), "is a folder"),
        (dict(path=tmp_path / "o.txt", suffixes=(".png",)), "the suffix '.txt' does not match"),
        (dict(path=tmp_path / "o", suffixes=(".png",)), "no suffix does not match"),
        (dict(path=tmp_path / "no" / "o.png"), "does not exist"),
        (dict(path=tmp_path / "f", folder=True), "exists and is not a folder"),
        (dict(path=tmp_path / "f" / "o.png"), "is not a folder"),
    ]
    before = snapshot(tmp_path)
    for kwargs, words in cases:
        with pytest.raises(OutputError, match=None) as info:
            check_output(**kwargs)
        assert words in str(info.value), (kwargs, str(info.value))
    assert snapshot(tmp_path) == before
    assert check_output(tmp_path / "o.png", suffixes=(".png",)) == tmp_path / "o.png"


def test_checks_inside_jit_use_the_same_words(surface):
    surface = Surface(surface.mesh, levels=surface.levels)  # fresh: nothing cached yet
    pts = jnp.asarray(surface.mesh.points)
    # The first evaluate happens under the caller's jit: the cached device arrays must be
    # concrete, so a second jitted call (and an eager one) still works.
    jax.jit(lambda p: surface.evaluate(p))(pts).block_until_ready()
    jax.jit(lambda p: surface.evaluate(2 * p))(pts).block_until_ready()
    surface.evaluate(pts)
    with pytest.raises(Exception, match="`points` has NaN or infinite values"):
        jax.jit(lambda p: surface.evaluate(p))(pts.at[0, 0].set(jnp.nan)).block_until_ready()
    with pytest.raises(Exception, match="`tension` is out of range; tension must be a finite"):
        jax.jit(lambda t: surface.evaluate(pts, tension=t))(jnp.array([1e-9])).block_until_ready()
    # Finite input passes through the checks unchanged, with gradients.
    g = jax.grad(lambda p: surface.evaluate(p).sum())(pts)
    assert np.isfinite(np.asarray(g)).all()


def test_evaluate_map_stays_unchecked(surface):
    from diffffd import evaluate_map

    sm = surface.surface_map()
    t = jnp.asarray(surface.mesh.tension)
    out = evaluate_map(sm, jnp.asarray(_nan_points()), t, jnp.asarray(surface.mesh.normal))
    assert not np.isfinite(np.asarray(out)).all()  # garbage in, garbage out: documented
    assert "Unchecked" in evaluate_map.__doc__


# --------------------------------------------------------------------------------------------
# subprocesses: startup without JAX, signals


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["DIFFFFD_NO_COMPILE_CACHE"] = "1"
    return env


def _own_stderr(err: str, package: str = str(REPO / "diffffd")) -> list[str]:
    """The non-blank lines of a subprocess's stderr, less the reports of exceptions the
    interpreter ignores ("Exception ignored in: ..." and the traceback under it) that come from
    outside diffffd, such as JAX's garbage-collection callback at interpreter shutdown. A report
    with a frame in ``package`` stays, and so does every other traceback."""
    lines = err.splitlines()
    kept: list[str] = []
    i = 0
    while i < len(lines):
        if not lines[i].startswith("Exception ignored"):
            if lines[i].strip():
                kept.append(lines[i])
            i += 1
            continue
        j = i + 1
        if j < len(lines) and lines[j].startswith("Traceback (most recent call last):"):
            j += 1
            while j < len(lines) and lines[j].startswith(" "):  # frames and their source
                j += 1
        j += 1  # the exception's own line ends the report
        report = lines[i:j]
        if any(package + os.sep in ln for ln in report):
            kept.extend(ln for ln in report if ln.strip())
        i = j
    return kept


def test_own_stderr_drops_foreign_shutdown_noise_only():
    noise = (
        "Exception ignored in: <function _xla_gc_callback at 0x7f00>\n"
        "Traceback (most recent call last):\n"
        '  File "/site-packages/jax/_src/lib/__init__.py", line 133, in _xla_gc_callback\n'
        "    _jax.collect_garbage()\n"
        "TypeError: 'NoneType' object is not callable\n"
    )
    ours = f'  File "{REPO / "diffffd" / "_cli.py"}", line 1, in main\n'
    message = "diffffd animate: interrupted; the finished frames are kept in x"
    assert _own_stderr(f"{noise}{message}\n{noise}") == [message]
    assert _own_stderr("Exception ignored in: <object>\nRuntimeError: x\n\n") == []
    traceback = f"Traceback (most recent call last):\n{ours}KeyboardInterrupt\n"
    assert "Traceback (most recent call last):" in _own_stderr(noise + traceback + message)
    own_report = noise.replace(noise.splitlines()[2], ours.rstrip())
    assert _own_stderr(own_report) == own_report.splitlines()


def test_help_and_argument_errors_do_not_import_jax():
    code = (
        "import sys\n"
        "from diffffd._cli import main\n"
        "for argv in (['--help'], ['render', '--help'], ['render', 'x.json', '-o', 'y.png', "
        "'--background', '2']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit as e:\n"
        "        assert e.code in (0, 2), e.code\n"
        "heavy = [m for m in ('jax', 'numpy', 'matplotlib', 'scipy') if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert "HEAVY []" in out.stdout
    assert "argument --background" in out.stderr
    # The package itself is lazy, and every public name still resolves.
    code = (
        "import sys, diffffd\n"
        "assert 'jax' not in sys.modules\n"
        "assert len(diffffd.__all__) > 50\n"
        "assert set(diffffd.__all__) <= set(dir(diffffd))\n"
        "from diffffd import Surface, render, OutputError, Playback, ScenePose\n"
        "assert 'jax' in sys.modules\n"
        "try:\n"
        "    import diffffd.render\n"
        "except ImportError:\n"
        "    print('PRIVATE OK')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "PRIVATE OK" in out.stdout


def _long_scene(ws: Path) -> Path:
    mesh = small_mesh()
    moved = mesh.points.copy()
    moved[4] += [2.0, 1.0]
    p = ws / "long.json"
    save_scene(
        p,
        Scene(
            mesh,
            image=ws / "img.png",
            levels=1,
            poses=({"time": 0.0}, {"time": 1.0, "points": moved}),
            playback=Playback(fps=1000.0, frames=4000),
        ),
    )
    return p


@pytest.mark.parametrize(
    "sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_signals_stop_animate_cleanly_and_say_how_to_resume(ws, sig, code, word):
    scene = _long_scene(ws)
    out = ws / "film.gif"
    frames = ws / "film.gif.frames"
    cmd = [
        sys.executable,
        "-m",
        "diffffd",
        "animate",
        str(scene),
        "-o",
        str(out),
        "--no-progress",
        "--batch-size",
        "1",
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ws
    )
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if len(list(frames.glob("frame_*.png"))) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    # diffffd's promise: one line of its own and no traceback; what the interpreter and JAX
    # print at shutdown about exceptions they ignore is not diffffd's (_own_stderr).
    lines = _own_stderr(err)
    assert not any("Traceback" in ln for ln in lines), err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"diffffd animate: {word}; the finished frames are kept in")
    assert "run the same command with --resume to continue" in lines[0]
    assert not out.exists()
    assert not [p for p in ws.iterdir() if p.name.startswith(".film.gif")]  # no temporaries
    done = len(list(frames.glob("frame_*.png")))
    assert done >= 2


@pytest.mark.parametrize(
    "how, code, word", [("sigint", 130, "interrupted"), ("sigterm", 143, "terminated")]
)
def test_interrupted_render_writes_nothing(ws, capsys, monkeypatch, how, code, word):
    import diffffd._animate

    def interrupted(*args, **kwargs):
        if how == "sigint":
            raise KeyboardInterrupt
        os.kill(os.getpid(), signal.SIGTERM)  # main's handler turns it into an exception
        time.sleep(5)
        raise AssertionError("SIGTERM was not handled")

    import diffffd._commands.render

    monkeypatch.setattr(diffffd._commands.render, "render_scene", interrupted)
    before = snapshot(ws)
    assert run_cli(["render", str(ws / "scene.json"), "-o", str(ws / "o.png")]) == code
    err = capsys.readouterr().err
    assert err == f"diffffd render: {word}; nothing was written.\n"
    assert snapshot(ws) == before
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored after the command
