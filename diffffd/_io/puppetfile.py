"""Puppet scene files: scene format 2.0 (docs/file-format.md §Puppet scene, version 2.0).

A 2.0 scene holds a :class:`~diffffd._puppet.Puppet`: its canvas, levels, parts (each with
its picture, offset, opacity, visibility, groups, parent, clip, control mesh and its own
poses), order keys, playback and metadata. :func:`load_puppet` reads 2.0 files, and 1.x
scene files as one-part puppets; :func:`save_puppet` writes 2.0 (atomically; a part whose
picture comes from no file is written as a PNG next to the scene first).

The mesh, pose and playback objects are those of format 1.2 (:mod:`diffffd._io.meshfile`),
read by the same validator, so every error names the file and the JSON path.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from diffffd._errors import DiffffdError, FileFormatError
from diffffd._io.images import read_image, write_image
from diffffd._io.layers import read_layers
from diffffd._io.meshfile import (
    SCENE_FORMAT,
    _describe,
    _json_safe,
    _parse,
    _pretty,
    _read_mesh,
    _read_playback,
    _read_pose,
    _Reader,
    _scene_from_json,
    _write_text,
    mesh_to_json,
)
from diffffd._puppet import OrderKey, Part, Puppet, puppet_from_scene
from diffffd._scene import MAX_LEVELS, POSE_KEYS

__all__ = ["PUPPET_VERSION", "load_puppet", "save_puppet", "is_puppet_file"]

#: The version of puppet scene files.
PUPPET_VERSION = "2.0"
_TOP_KEYS = ("format", "version", "canvas", "levels", "parts", "order_keys", "metadata", "playback")
_PART_KEYS = (
    "name",
    "picture",
    "offset",
    "opacity",
    "visible",
    "group",
    "parent",
    "clip",
    "mesh",
    "poses",
)


def is_puppet_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a scene file of version 2.x (a puppet); False for anything else
    (the readers then say what is wrong)."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8-sig"))
    except (OSError, ValueError):
        return False
    return (
        isinstance(doc, dict)
        and doc.get("format") == SCENE_FORMAT
        and isinstance(doc.get("version"), str)
        and doc["version"].split(".")[0] == "2"
    )


def load_puppet(path: str | os.PathLike) -> Puppet:
    """Read a puppet scene (version 2.0), or a 1.x scene as a one-part puppet (its image
    read, the part named after it).

    Raises:
        FileNotFoundError: no such file (or a picture file it names).
        FileFormatError: as :func:`~diffffd.load_scene`, with the JSON path of the offender.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part, Puppet, load_puppet, save_puppet
        >>> mesh = ControlMesh([[1, 1], [8, 1], [1, 8]], [[0, 1, 2]])
        >>> puppet = Puppet([Part("a", mesh, np.ones((10, 10)))], (10, 10), levels=1)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     back = load_puppet(save_puppet(Path(folder) / "p.json", puppet))
        >>> back.names, back.shape, back.parts[0].source["image"].endswith("a.png")
        (('a',), (10, 10), True)
    """
    path = Path(path)
    doc = _parse(path)
    if not (isinstance(doc, dict) and str(doc.get("version", "")).startswith("2.")):
        scene = _scene_from_json(doc, path)
        if scene.image is None:
            raise FileFormatError(f"{path}: $.image: the scene names no image; a part needs one.")
        return puppet_from_scene(scene, read_image(scene.image), name=Path(scene.image).stem)
    return _puppet_from_json(doc, path)


def _puppet_from_json(doc: dict, path: Path) -> Puppet:
    r = _Reader(str(path), strict=True)
    if doc.get("format") != SCENE_FORMAT:
        r.fail("$.format", f'expected "{SCENE_FORMAT}", got {_describe(doc.get("format"))}')
    strict = doc["version"] == PUPPET_VERSION
    if not strict and doc["version"].split(".")[1].isdigit() is False:
        r.fail("$.version", f'expected "MAJOR.MINOR", got {_describe(doc["version"])}')
    r.strict = strict
    if "mesh" in doc and "parts" not in doc:
        r.fail(
            "$.version",
            f'version {doc["version"]} is not supported for a one-mesh scene (it has "mesh", '
            'no "parts"): one-mesh scenes are version 1.x, a 2.0 scene holds "parts"; set '
            '"version": "1.2"',
        )
    r.keys(doc, "$", _TOP_KEYS)
    canvas = r.array(
        r.required(doc, "canvas", "$", "[height, width]"), "$.canvas", "[height, width]"
    )
    if len(canvas) != 2 or not all(
        isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in canvas
    ):
        r.fail(
            "$.canvas", f"expected [height, width], two positive integers, got {_describe(canvas)}"
        )
    levels = r.integer(doc.get("levels", 3), "$.levels", f"an integer in [0, {MAX_LEVELS}]")
    if not 0 <= levels <= MAX_LEVELS:
        r.fail("$.levels", f"expected an integer in [0, {MAX_LEVELS}], got {levels}")
    rows = r.array(r.required(doc, "parts", "$", "a list of parts"), "$.parts", "a list of parts")
    if not rows:
        r.fail("$.parts", "expected at least one part, got []")
    layered: dict[Path, Any] = {}
    parts = [_read_part(r, row, f"$.parts[{i}]", path, layered) for i, row in enumerate(rows)]
    keys = []
    for i, k in enumerate(
        r.array(doc.get("order_keys", []), "$.order_keys", "a list of order keys")
    ):
        kp = f"$.order_keys[{i}]"
        k = r.obj(k, kp, 'an order key {"time": t, "order": [names]}')
        r.keys(k, kp, ("time", "order"))
        t = r.number(r.required(k, "time", kp, "a time in seconds"), f"{kp}.time")
        order = r.array(
            r.required(k, "order", kp, "part names, bottom first"), f"{kp}.order", "part names"
        )
        if not all(isinstance(n, str) for n in order):
            r.fail(f"{kp}.order", "expected part names (strings), bottom first")
        keys.append(OrderKey(t, order))
    metadata = r.obj(doc.get("metadata", {}), "$.metadata", "a metadata object")
    playback = None
    if doc.get("playback") is not None:
        playback = _read_playback(r, doc["playback"], "$.playback")
    try:
        return Puppet(
            parts,
            tuple(canvas),
            levels=levels,
            order_keys=keys,
            playback=playback,
            metadata=metadata,
        )
    except DiffffdError as exc:
        raise FileFormatError(f"{path}: $: invalid puppet: {exc}") from exc


def _read_picture(r: _Reader, doc, where: str, path: Path, layered: dict):
    """The part's picture and its source (paths absolute) from a picture object."""
    doc = r.obj(doc, where, 'a picture {"image": path} or {"file": path, "layer": index}')
    if "image" in doc:
        r.keys(doc, where, ("image",))
        name = doc["image"]
        if not isinstance(name, str) or not name:
            r.fail(f"{where}.image", f"expected an image path, got {_describe(name)}")
        file = (path.parent / name).resolve()
        return read_image(file), {"image": str(file)}, None
    r.keys(doc, where, ("file", "layer", "name"))
    name = r.required(doc, "file", where, "the path of a layered file (.ora, .psd or a folder)")
    if not isinstance(name, str) or not name:
        r.fail(f"{where}.file", f"expected a file path, got {_describe(name)}")
    file = (path.parent / name).resolve()
    if file not in layered:
        layered[file] = read_layers(file)
    stack = layered[file].layers
    i = r.integer(
        r.required(doc, "layer", where, "a layer index"), f"{where}.layer", "a layer index"
    )
    if not 0 <= i < len(stack):
        r.fail(
            f"{where}.layer",
            f"layer {i} is out of range; {name} has {len(stack)} layers (0..{len(stack) - 1}, bottom first)",
        )
    want = doc.get("name")
    if want is not None and want != stack[i].name:
        r.fail(
            f"{where}.name",
            f"layer {i} of {name} is called {stack[i].name!r}, not {want!r}; was the file changed?",
        )
    return stack[i].image, {"file": str(file), "layer": i}, stack[i]


def _read_part(r: _Reader, doc, where: str, path: Path, layered: dict) -> Part:
    doc = r.obj(doc, where, "a part")
    r.keys(doc, where, _PART_KEYS)
    name = r.required(doc, "name", where, "the part's name")
    if not isinstance(name, str) or not name:
        r.fail(f"{where}.name", f"expected a non-empty string, got {_describe(name)}")
    image, source, layer = _read_picture(
        r, r.required(doc, "picture", where, "a picture object"), f"{where}.picture", path, layered
    )
    offset = doc.get("offset", list(layer.offset) if layer is not None else [0, 0])
    if not (
        isinstance(offset, list)
        and len(offset) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in offset)
    ):
        r.fail(f"{where}.offset", f"expected [x, y] integers, got {_describe(offset)}")
    opacity = r.number(doc.get("opacity", 1.0), f"{where}.opacity")
    if not 0 <= opacity <= 1:
        r.fail(f"{where}.opacity", f"expected a number in [0, 1], got {opacity}")
    visible = doc.get("visible", True)
    if not isinstance(visible, bool):
        r.fail(f"{where}.visible", f"expected true or false, got {_describe(visible)}")
    group = r.array(doc.get("group", []), f"{where}.group", "a list of group names")
    for role in ("parent", "clip"):
        v = doc.get(role)
        if v is not None and not isinstance(v, str):
            r.fail(f"{where}.{role}", f"expected a part name or null, got {_describe(v)}")
    mdoc = r.obj(r.required(doc, "mesh", where, "a mesh object"), f"{where}.mesh", "a mesh object")
    try:
        mesh = _read_mesh(r, mdoc, f"{where}.mesh")
    except FileFormatError as exc:
        raise FileFormatError(
            str(exc).replace(": $.mesh: ", f": {where}.mesh: ", 1)
        ) from exc.__cause__
    poses = r.array(doc.get("poses", []), f"{where}.poses", "a list of poses")
    pose_list = [_read_pose(r, p, f"{where}.poses[{i}]", mesh) for i, p in enumerate(poses)]
    for i, p in enumerate(pose_list):
        if p.time is None:
            r.fail(
                f"{where}.poses[{i}].time", "missing; every pose of a part needs a time (seconds)"
            )
    try:
        return Part(
            name,
            mesh,
            image,
            offset=tuple(offset),
            opacity=opacity,
            visible=visible,
            parent=doc.get("parent"),
            clip=doc.get("clip"),
            group=tuple(str(g) for g in group),
            poses=pose_list,
            source=source,
        )
    except DiffffdError as exc:
        raise FileFormatError(f"{r.source}: {where}: {exc}") from exc


def _relative(file: str | os.PathLike, folder: Path) -> str:
    try:
        return Path(os.path.relpath(Path(file).resolve(), folder)).as_posix()
    except ValueError:
        return Path(file).resolve().as_posix()


def _pose_json(p, where: str) -> dict:
    d: dict[str, Any] = {"time": float(p.time)}
    for name in ("points", "tension", "normal"):
        arr = getattr(p, name)
        if arr is not None:
            d[name] = np.asarray(arr, dtype=np.float64).tolist()
    if p.method is not None:
        d["method"] = p.method
    for key, val in p.extra.items():
        if key in POSE_KEYS:
            raise FileFormatError(f"{where}.extra must not use the reserved key {key!r}.")
        d[key] = _json_safe(val, f"{where}.extra[{key!r}]")
    return d


def save_puppet(path: str | os.PathLike, puppet: Puppet) -> Path:
    """Write ``puppet`` as a 2.0 scene file (atomically); picture paths relative to its
    folder. A part without a ``source`` has its picture written first as
    ``<scene stem>.parts/<part name>.png`` (8 bits per channel). Returns the path.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part, Puppet, save_puppet
        >>> mesh = ControlMesh([[1, 1], [8, 1], [1, 8]], [[0, 1, 2]])
        >>> puppet = Puppet([Part("a", mesh, np.ones((10, 10)))], (10, 10), levels=1)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     doc = json.loads(save_puppet(Path(folder) / "p.json", puppet).read_text())
        >>> doc["version"], doc["parts"][0]["picture"]
        ('2.0', {'image': 'p.parts/a.png'})
    """
    if not isinstance(puppet, Puppet):
        raise FileFormatError(f"`puppet` must be a diffffd.Puppet; got {type(puppet).__name__}.")
    path = Path(path)
    folder = path.parent.resolve()
    parts = []
    for i, part in enumerate(puppet.parts):
        src = part.source
        if src is None:
            png = path.with_name(f"{path.stem}.parts") / f"{part.name}.png"
            png.parent.mkdir(exist_ok=True)
            write_image(png, part.image)
            src = {"image": str(png)}
        if "image" in src:
            picture = {"image": _relative(src["image"], folder)}
        else:
            picture = {
                "file": _relative(src["file"], folder),
                "layer": int(src["layer"]),
                "name": part.name,
            }
        d: dict[str, Any] = {
            "name": part.name,
            "picture": picture,
            "offset": list(part.offset),
            "opacity": part.opacity,
            "visible": part.visible,
            "group": list(part.group),
            "parent": part.parent,
            "clip": part.clip,
            "mesh": mesh_to_json(part.mesh, header=False),
            "poses": [_pose_json(p, f"parts[{i}].poses[{j}]") for j, p in enumerate(part.poses)],
        }
        parts.append(d)
    doc: dict[str, Any] = {
        "format": SCENE_FORMAT,
        "version": PUPPET_VERSION,
        "canvas": list(puppet.shape),
        "levels": puppet.levels,
        "parts": parts,
        "order_keys": [{"time": k.time, "order": list(k.order)} for k in puppet.order_keys],
    }
    if puppet.metadata:
        doc["metadata"] = _json_safe(dict(puppet.metadata), "puppet.metadata")
    if puppet.playback is not None:
        pb = puppet.playback
        d = {"fps": pb.fps, "antialias": pb.antialias, "method": pb.method}
        if pb.frames is not None:
            d["frames"] = pb.frames
        if pb.duration is not None:
            d["duration"] = pb.duration
        bg = pb.background
        d["background"] = list(bg) if isinstance(bg, tuple) else bg
        doc["playback"] = d
    return _write_text(path, _pretty(doc) + "\n")
