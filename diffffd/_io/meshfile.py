"""Mesh and scene files: a documented JSON format (``docs/file-format.md``).

A **mesh file** holds one :class:`~diffffd._mesh.ControlMesh`::

    {
      "format": "diffffd-mesh",
      "version": "1.0",
      "points": [[x, y], ...],                 # (n, 2) pixels, x right, y down
      "triangles": [[a, b, c], ...],           # (m, 3) indices into points
      "interpolating": [                       # optional, default []
        {"vertex": 3, "tension": 1.0, "normal": 0.0}, ...   # tension/normal optional
      ],
      "layers": [0, 0, 1, ...]                 # optional, one integer per triangle
    }

A **scene file** holds a mesh, the image it deforms, the subdivision level and a list of
poses::

    {
      "format": "diffffd-scene",
      "version": "1.2",
      "mesh": { points, triangles, interpolating, layers },   # as above, format/version optional
      "image": "horse.png",                    # optional; relative to the scene file's folder
      "levels": 3,                             # optional, default 3
      "poses": [                               # optional, default []
        {"time": 0.0, "points": [[x, y], ...], "tension": [...], "normal": [...],
         "method": "linear"}, ...              # method optional (version 1.2), see below
      ],
      "metadata": {...},                       # optional, free-form, kept verbatim
      "playback": {"fps": 12, "frames": 48,    # optional (version 1.1): how the poses play
                   "background": "source", "antialias": 3, "method": "cubic"}
    }

Scenes are written as version 1.2 (1.1 added ``playback``, 1.2 a pose's ``method``), meshes as
1.0; every 1.x version is read.

Every field of a pose is optional (a missing ``points``/``tension``/``normal`` means the
mesh's own; a missing ``method``, ``"cubic"`` or ``"linear"``, the interpolation from this pose
to the next, means the playback's); pose objects may carry further keys (e.g. an editor's
notes), which are kept verbatim in :attr:`Pose.extra <diffffd._keyframes.Pose.extra>`.

Reading validates everything and raises :class:`~diffffd._errors.FileFormatError` whose
message starts with the file name and the JSON path of the offending value
(``mesh.json: $.triangles[12]: expected 3 integer vertex indices, got [1, 2]``). Files of an
unknown *major* version are refused; a newer *minor* version is read, its unknown fields
ignored (in files up to version 1.2 an unknown field is an error, which catches typos). Writing
is atomic: the text goes to a temporary file in the target's folder, which then replaces the
target (``os.replace``); on failure nothing is left behind.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from diffffd._atomic import write_bytes_atomic
from diffffd._errors import FileFormatError, KeyframeError, MeshError
from diffffd._keyframes import Pose
from diffffd._mesh import TENSION_MAX, TENSION_MIN, ControlMesh
from diffffd._scene import (
    MAX_LEVELS,
    METHODS,
    PLAYBACK_KEYS,
    POSE_KEYS,
    Playback,
    Scene,
    ScenePose,
)

__all__ = [
    "MESH_FORMAT",
    "SCENE_FORMAT",
    "FORMAT_VERSION",
    "Playback",
    "Scene",
    "ScenePose",
    "load_mesh",
    "save_mesh",
    "load_scene",
    "load_scene_or_mesh",
    "save_scene",
    "mesh_to_json",
    "mesh_from_json",
]

MESH_FORMAT = "diffffd-mesh"
SCENE_FORMAT = "diffffd-scene"
#: The newest version this module writes (scene files); it reads every ``1.x``. Mesh files
#: are still written as ``1.0``: version 1.1 only adds the scene's optional ``playback``, 1.2
#: the optional ``method`` of a pose.
FORMAT_VERSION = "1.2"
MESH_VERSION = "1.0"
_MAJOR, _MINOR = 1, 2
_MESH_KEYS = ("points", "triangles", "interpolating", "layers")
_SCENE_KEYS = ("mesh", "image", "levels", "poses", "metadata")
_SCENE_KEYS_1_1 = ("playback",)
_MAX_LEVELS, _PLAYBACK_KEYS, _METHODS, _POSE_KEYS = MAX_LEVELS, PLAYBACK_KEYS, METHODS, POSE_KEYS


# =============================================================================================
# Reading: a path-aware validator
# =============================================================================================


def _describe(v: Any) -> str:
    """A short description of a JSON value for error messages."""
    if isinstance(v, float) and not math.isfinite(v):
        return "NaN" if math.isnan(v) else ("Infinity" if v > 0 else "-Infinity")
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, dict):
        return "an object" if v else "{}"
    if isinstance(v, list):
        if len(v) <= 4 and all(not isinstance(x, (list, dict)) for x in v):
            return "[" + ", ".join(_describe(x) for x in v) + "]"
        return f"a list of {len(v)} items"
    if isinstance(v, str):
        return json.dumps(v if len(v) <= 40 else v[:37] + "...")
    return repr(v)


class _Reader:
    def __init__(self, source: str, *, strict: bool):
        self.source = source
        self.strict = strict
        self.minor = _MINOR

    def fail(self, path: str, msg: str):
        raise FileFormatError(f"{self.source}: {path}: {msg}")

    def obj(self, v, path: str, what: str) -> dict:
        if not isinstance(v, dict):
            self.fail(path, f"expected {what} (a JSON object), got {_describe(v)}")
        return v

    def keys(self, v: dict, path: str, allowed: Sequence[str]) -> None:
        if not self.strict:
            return
        for key in v:
            if key not in allowed:
                self.fail(
                    f"{path}.{key}",
                    f"unknown field; expected one of {', '.join(allowed)} (check the spelling)",
                )

    def required(self, v: dict, key: str, path: str, what: str):
        if key not in v:
            self.fail(f"{path}.{key}", f"missing; expected {what}")
        return v[key]

    def number(self, v, path: str, *, tension: bool = False) -> float:
        want = (
            f"a finite number in [{TENSION_MIN:g}, {TENSION_MAX:g}] (a tension)"
            if tension
            else "a finite number"
        )
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(path, f"expected {want}, got {_describe(v)}")
        if tension and not TENSION_MIN <= v <= TENSION_MAX:
            self.fail(path, f"expected {want}; 1 is the rest spread; got {_describe(v)}")
        return float(v)

    def integer(self, v, path: str, what: str = "an integer") -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(path, f"expected {what}, got {_describe(v)}")
        return int(v)

    def array(self, v, path: str, what: str) -> list:
        if not isinstance(v, list):
            self.fail(path, f"expected {what} (a JSON list), got {_describe(v)}")
        return v

    def points(self, v, path: str, n: int | None = None) -> np.ndarray:
        rows = self.array(v, path, "a list of [x, y] points")
        if n is not None and len(rows) != n:
            self.fail(
                path, f"expected {n} points (one per control point of the mesh), got {len(rows)}"
            )
        out = np.empty((len(rows), 2), dtype=np.float64)
        for i, r in enumerate(rows):
            ok = (
                isinstance(r, list)
                and len(r) == 2
                and all(
                    not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x)
                    for x in r
                )
            )
            if not ok:
                self.fail(
                    f"{path}[{i}]", f"expected [x, y] with 2 finite numbers, got {_describe(r)}"
                )
            out[i] = r
        return out

    def values(self, v, path: str, k: int, *, tension: bool = False) -> np.ndarray:
        rows = self.array(v, path, "a list of numbers")
        if len(rows) != k:
            self.fail(
                path,
                f"expected {k} numbers (one per interpolating vertex, in the order of "
                f"`interpolating`), got {len(rows)}",
            )
        return np.array(
            [self.number(x, f"{path}[{i}]", tension=tension) for i, x in enumerate(rows)],
            dtype=np.float64,
        )


def _check_header(r: _Reader, doc, expected: str) -> None:
    doc = r.obj(doc, "$", f"a {expected} document")
    fmt = r.required(doc, "format", "$", f'"{expected}"')
    if fmt != expected:
        hint = ""
        if fmt == SCENE_FORMAT:
            hint = "; this is a scene file: use load_scene(path).mesh"
        elif fmt == MESH_FORMAT:
            hint = "; this is a mesh file: use load_mesh"
        r.fail("$.format", f'expected "{expected}", got {_describe(fmt)}{hint}')
    version = r.required(doc, "version", "$", f'"{FORMAT_VERSION}"')
    if expected == SCENE_FORMAT and isinstance(version, str) and version.startswith("2."):
        r.fail(
            "$.version",
            f"version {version} is a puppet scene (parts); read it with diffffd.load_puppet(path)"
            " (diffffd render and animate take it as it is)",
        )
    r.strict = _check_version(r, version, "$.version")
    r.minor = int(version.split(".")[1])


def _check_version(r: _Reader, version, path: str) -> bool:
    """Validate a ``"MAJOR.MINOR"`` version; return whether unknown fields are errors."""
    if not isinstance(version, str):
        r.fail(path, f'expected a version string like "{FORMAT_VERSION}", got {_describe(version)}')
    parts = version.split(".")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        r.fail(
            path,
            f'expected a version string "MAJOR.MINOR" like "{FORMAT_VERSION}", got '
            f"{_describe(version)}",
        )
    major, minor = int(parts[0]), int(parts[1])
    if major != _MAJOR:
        r.fail(
            path,
            f"version {version} is not supported: this diffffd reads version {_MAJOR}.x files "
            f"(it writes {FORMAT_VERSION}); "
            + ("upgrade diffffd to read it" if major > _MAJOR else "convert the file first"),
        )
    return minor <= _MINOR


def _read_mesh(r: _Reader, doc: dict, path: str) -> ControlMesh:
    r.keys(doc, path, ("format", "version", *_MESH_KEYS))
    pts = r.points(r.required(doc, "points", path, "a list of [x, y] points"), f"{path}.points")
    n = pts.shape[0]
    tri_rows = r.array(
        r.required(doc, "triangles", path, "a list of [a, b, c] vertex index triples"),
        f"{path}.triangles",
        "a list of [a, b, c] vertex index triples",
    )
    tri = np.empty((len(tri_rows), 3), dtype=np.int64)
    for i, t in enumerate(tri_rows):
        ok = (
            isinstance(t, list)
            and len(t) == 3
            and all(isinstance(x, int) and not isinstance(x, bool) for x in t)
        )
        if not ok:
            r.fail(
                f"{path}.triangles[{i}]", f"expected 3 integer vertex indices, got {_describe(t)}"
            )
        for j, x in enumerate(t):
            if not 0 <= x < n:
                r.fail(
                    f"{path}.triangles[{i}][{j}]",
                    f"vertex index {x} is out of range; the mesh has {n} points (valid indices "
                    f"0..{n - 1})",
                )
        tri[i] = t
    interp, ten, nor = [], [], []
    tags = r.array(doc.get("interpolating", []), f"{path}.interpolating", "a list of tags")
    for i, tag in enumerate(tags):
        tp = f"{path}.interpolating[{i}]"
        tag = r.obj(tag, tp, 'a tag {"vertex": i, "tension": t, "normal": a}')
        r.keys(tag, tp, ("vertex", "tension", "normal"))
        v = r.integer(
            r.required(tag, "vertex", tp, "a vertex index"), f"{tp}.vertex", "a vertex index"
        )
        if not 0 <= v < n:
            r.fail(f"{tp}.vertex", f"vertex index {v} is out of range; the mesh has {n} points")
        interp.append(v)
        ten.append(r.number(tag.get("tension", 1.0), f"{tp}.tension", tension=True))
        nor.append(r.number(tag.get("normal", 0.0), f"{tp}.normal"))
    layers = None
    if "layers" in doc and doc["layers"] is not None:
        rows = r.array(doc["layers"], f"{path}.layers", "a list of integer layers")
        if len(rows) != tri.shape[0]:
            r.fail(
                f"{path}.layers",
                f"expected {tri.shape[0]} integers (one per triangle), got {len(rows)}",
            )
        layers = np.array(
            [r.integer(x, f"{path}.layers[{i}]") for i, x in enumerate(rows)], dtype=np.int64
        )
    try:
        return ControlMesh(
            pts,
            tri,
            interpolating=interp,
            tension=np.asarray(ten, dtype=np.float64),
            normal=np.asarray(nor, dtype=np.float64),
            layers=layers,
        )
    except MeshError as exc:
        where = "$.mesh" if path != "$" else "$"
        raise FileFormatError(f"{r.source}: {where}: invalid mesh: {exc}") from exc


def _read_pose(r: _Reader, doc, path: str, mesh: ControlMesh) -> Pose:
    doc = r.obj(doc, path, "a pose")
    n, k = mesh.n_points, len(mesh.interpolating)
    t = None if doc.get("time") is None else r.number(doc["time"], f"{path}.time")
    pts = None if doc.get("points") is None else r.points(doc["points"], f"{path}.points", n)
    ten = (
        None
        if doc.get("tension") is None
        else r.values(doc["tension"], f"{path}.tension", k, tension=True)
    )
    nor = None if doc.get("normal") is None else r.values(doc["normal"], f"{path}.normal", k)
    method = doc.get("method")
    if method is not None and (not isinstance(method, str) or method not in _METHODS):
        r.fail(
            f"{path}.method",
            'expected "cubic" or "linear" (the interpolation from this pose to the next) or '
            f"null, got {_describe(method)}",
        )
    extra = {key: val for key, val in doc.items() if key not in _POSE_KEYS}
    return Pose(pts, ten, nor, time=t, method=method, extra=extra)


class _DuplicateKey(Exception):
    pass


def _no_duplicates(pairs):
    out = {}
    for key, val in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = val
    return out


def _parse(path: Path):
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read the file: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FileFormatError(
            f"{path}: not UTF-8 text (byte {exc.start}); a diffffd file is JSON text."
        ) from None
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise FileFormatError(
            f"{path}: not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}."
        ) from None
    except _DuplicateKey as exc:
        raise FileFormatError(
            f"{path}: the key {json.dumps(str(exc.args[0]))} appears twice in one object; "
            "each key may appear once."
        ) from None


def mesh_from_json(doc: Any, *, source: str = "<json>") -> ControlMesh:
    """The mesh of a parsed mesh document (a ``dict``), validated as :func:`load_mesh` does."""
    r = _Reader(source, strict=True)
    _check_header(r, doc, MESH_FORMAT)
    return _read_mesh(r, doc, "$")


def load_mesh(path: str | os.PathLike) -> ControlMesh:
    """Read a mesh file (``"format": "diffffd-mesh"``).

    Raises:
        FileNotFoundError: no such file.
        FileFormatError: broken JSON (with line and column), a wrong or missing field (with
            its JSON path and what was expected), an unsupported version, or an invalid mesh.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> from diffffd import load_mesh
        >>> doc = {"format": "diffffd-mesh", "version": "1.0",
        ...        "points": [[0, 0], [15, 0], [0, 15]], "triangles": [[0, 1, 2]]}
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = Path(folder) / "mesh.json"
        ...     _ = path.write_text(json.dumps(doc))
        ...     mesh = load_mesh(path)
        >>> mesh
        ControlMesh(n_points=3, n_triangles=1, interpolating=[])
    """
    path = Path(path)
    return mesh_from_json(_parse(path), source=str(path))


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene file (``"format": "diffffd-scene"``); the image path is made absolute.

    Raises:
        FileNotFoundError: no such file.
        FileFormatError: as :func:`load_mesh`; mesh errors carry the path ``$.mesh``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from diffffd import ControlMesh, Scene, load_scene, save_scene
        >>> mesh = ControlMesh([[0, 0], [15, 0], [0, 15]], [[0, 1, 2]])
        >>> poses = [{"time": 0.0}, {"time": 1.0, "points": mesh.points + 2.0}]
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = save_scene(Path(folder) / "scene.json", Scene(mesh, levels=1, poses=poses))
        ...     scene = load_scene(path)
        >>> scene.levels, len(scene.poses), scene.poses[1].time
        (1, 2, 1.0)
        >>> scene.poses[1].points[2]
        array([ 2., 17.])
    """
    path = Path(path)
    return _scene_from_json(_parse(path), path)


def _scene_from_json(doc: Any, path: Path) -> Scene:
    r = _Reader(str(path), strict=True)
    _check_header(r, doc, SCENE_FORMAT)
    r.keys(doc, "$", ("format", "version", *_SCENE_KEYS, *(_SCENE_KEYS_1_1 if r.minor else ())))
    mdoc = r.obj(r.required(doc, "mesh", "$", "a mesh object"), "$.mesh", "a mesh object")
    if "format" in mdoc and mdoc["format"] != MESH_FORMAT:
        r.fail(
            "$.mesh.format",
            f'expected "{MESH_FORMAT}" or no field, got {_describe(mdoc["format"])}',
        )
    if "version" in mdoc:
        _check_version(r, mdoc["version"], "$.mesh.version")
    mesh = _read_mesh(r, mdoc, "$.mesh")
    image = doc.get("image")
    if image is not None:
        if not isinstance(image, str) or not image:
            r.fail("$.image", f"expected a file path string or null, got {_describe(image)}")
        image = (path.parent / image).resolve()
    levels = 3
    if "levels" in doc:
        levels = r.integer(doc["levels"], "$.levels", f"an integer in [0, {_MAX_LEVELS}]")
        if not 0 <= levels <= _MAX_LEVELS:
            r.fail("$.levels", f"expected an integer in [0, {_MAX_LEVELS}], got {levels}")
    poses = r.array(doc.get("poses", []), "$.poses", "a list of poses")
    pose_list = tuple(_read_pose(r, p, f"$.poses[{i}]", mesh) for i, p in enumerate(poses))
    metadata = r.obj(doc.get("metadata", {}), "$.metadata", "a metadata object")
    playback = None
    if r.minor >= 1 and doc.get("playback") is not None:
        playback = _read_playback(r, doc["playback"], "$.playback")
    return Scene(
        mesh=mesh,
        image=image,
        levels=levels,
        poses=pose_list,
        metadata=metadata,
        playback=playback,
    )


def _read_playback(r: _Reader, doc, path: str) -> Playback:
    doc = r.obj(doc, path, "a playback object")
    r.keys(doc, path, _PLAYBACK_KEYS)
    fields: dict[str, Any] = {}
    if doc.get("fps") is not None:
        fields["fps"] = r.number(doc["fps"], f"{path}.fps")
    if doc.get("frames") is not None:
        fields["frames"] = r.integer(doc["frames"], f"{path}.frames", "an integer >= 1")
    if doc.get("duration") is not None:
        fields["duration"] = r.number(doc["duration"], f"{path}.duration")
    if doc.get("antialias") is not None:
        fields["antialias"] = r.integer(doc["antialias"], f"{path}.antialias", "an integer")
    for key in ("background", "method"):
        if doc.get(key) is not None:
            fields[key] = doc[key]
    for key, value in fields.items():
        try:
            Playback(**{key: value})
        except KeyframeError as exc:
            r.fail(f"{path}.{key}", str(exc).replace("playback ", "", 1))
    return Playback(**fields)


def load_scene_or_mesh(path: str | os.PathLike) -> Scene:
    """Read a scene file, or a mesh file as a scene without image or poses (levels 3).

    Raises:
        FileNotFoundError, FileFormatError: as :func:`load_scene` / :func:`load_mesh`.
    """
    path = Path(path)
    doc = _parse(path)
    if isinstance(doc, dict) and doc.get("format") == SCENE_FORMAT:
        return _scene_from_json(doc, path)
    return Scene(mesh=mesh_from_json(doc, source=str(path)))


# =============================================================================================
# Writing
# =============================================================================================


def mesh_to_json(mesh: ControlMesh, *, header: bool = True) -> dict:
    """The JSON document (a ``dict``) of ``mesh``; without ``format``/``version`` if not header."""
    if not isinstance(mesh, ControlMesh):
        raise MeshError(f"`mesh` must be a diffffd.ControlMesh; got {type(mesh).__name__}.")
    doc: dict[str, Any] = {}
    if header:
        doc.update(format=MESH_FORMAT, version=MESH_VERSION)
    doc["points"] = mesh.points.tolist()
    doc["triangles"] = mesh.triangles.tolist()
    doc["interpolating"] = [
        {"vertex": int(v), "tension": float(t), "normal": float(a)}
        for v, t, a in zip(mesh.interpolating, mesh.tension, mesh.normal, strict=True)
    ]
    doc["layers"] = mesh.layers.tolist()
    return doc


def _pretty(v: Any, indent: int = 0) -> str:
    """JSON text with one row per line for lists of rows (compact but diff-friendly)."""
    pad = "  " * indent
    if isinstance(v, dict):
        if not v:
            return "{}"
        if all(not isinstance(x, (list, dict)) for x in v.values()):
            return json.dumps(v, allow_nan=False)
        items = [f"{pad}  {json.dumps(k)}: {_pretty(x, indent + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(v, list):
        if not v or all(not isinstance(x, (list, dict)) for x in v):
            return json.dumps(v, allow_nan=False)
        items = [f"{pad}  {_pretty(x, indent + 1)}" for x in v]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(v, allow_nan=False)


def _write_text(path: Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"), error=FileFormatError)


def save_mesh(path: str | os.PathLike, mesh: ControlMesh) -> Path:
    """Write ``mesh`` as a mesh file (atomically). Returns the path written.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from diffffd import ControlMesh, load_mesh, save_mesh
        >>> mesh = ControlMesh([[0, 0], [15, 0], [0, 15]], [[0, 1, 2]], interpolating=[1])
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = save_mesh(Path(folder) / "mesh.json", mesh)
        ...     back = load_mesh(path)
        >>> path.name, back.interpolating, bool((back.points == mesh.points).all())
        ('mesh.json', (1,), True)
    """
    text = _pretty(mesh_to_json(mesh)) + "\n"
    return _write_text(Path(path), text)


def _json_safe(v: Any, where: str) -> Any:
    try:
        json.dumps(v, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise FileFormatError(
            f"{where} is not JSON-serialisable (finite numbers only): {exc}"
        ) from None
    return v


def save_scene(path: str | os.PathLike, scene: Scene) -> Path:
    """Write ``scene`` as a scene file (atomically); the image path is written relative to
    the scene file's folder (absolute if no relative path exists, e.g. another drive).

    Returns the path written.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> from diffffd import ControlMesh, Scene, save_scene
        >>> mesh = ControlMesh([[0, 0], [15, 0], [0, 15]], [[0, 1, 2]])
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     scene = Scene(mesh, image=Path(folder) / "images" / "horse.png")
        ...     path = save_scene(Path(folder) / "scene.json", scene)
        ...     doc = json.loads(path.read_text())
        >>> doc["format"], doc["image"], doc["levels"]  # the image path relative to the file
        ('diffffd-scene', 'images/horse.png', 3)
    """
    if not isinstance(scene, Scene):
        raise FileFormatError(f"`scene` must be a diffffd Scene; got {type(scene).__name__}.")
    path = Path(path)
    doc: dict[str, Any] = {"format": SCENE_FORMAT, "version": FORMAT_VERSION}
    doc["mesh"] = mesh_to_json(scene.mesh, header=False)
    if scene.image is None:
        doc["image"] = None
    else:
        img = Path(scene.image)
        folder = path.parent.resolve()
        try:
            doc["image"] = Path(os.path.relpath(img.resolve(), folder)).as_posix()
        except ValueError:
            doc["image"] = img.resolve().as_posix()
    doc["levels"] = scene.levels
    poses = []
    for i, p in enumerate(scene.poses):
        d: dict[str, Any] = {}
        if p.time is not None:
            d["time"] = float(p.time)
        for name in ("points", "tension", "normal"):
            arr = getattr(p, name)
            if arr is not None:
                d[name] = np.asarray(arr, dtype=np.float64).tolist()
        if p.method is not None:
            d["method"] = p.method
        for key, val in p.extra.items():
            if key in _POSE_KEYS:
                raise FileFormatError(f"poses[{i}].extra must not use the reserved key {key!r}.")
            d[key] = _json_safe(val, f"poses[{i}].extra[{key!r}]")
        poses.append(d)
    doc["poses"] = poses
    if scene.metadata:
        doc["metadata"] = _json_safe(dict(scene.metadata), "scene.metadata")
    if scene.playback is not None:
        pb = scene.playback
        d = {"fps": pb.fps}
        if pb.frames is not None:
            d["frames"] = pb.frames
        if pb.duration is not None:
            d["duration"] = pb.duration
        bg = pb.background
        d["background"] = list(bg) if isinstance(bg, tuple) else bg
        d["antialias"] = pb.antialias
        d["method"] = pb.method
        doc["playback"] = d
    return _write_text(path, _pretty(doc) + "\n")
