"""The page <-> server protocol: validation of every message, and the binary frames.

Page -> server: one JSON object per text message, ``{"op": NAME, "seq": int, ...fields}``,
at most :data:`MAX_MESSAGE_BYTES`. :func:`parse_message` checks it against :data:`OPS` (the
exact field set, types, ranges, list lengths, finite numbers) and raises
:class:`ProtocolError` otherwise; the server answers ``{"type": "error", ...}`` and touches
nothing.

Server -> page: JSON text messages (``doc``, ``error``, ``progress``, ``notice``, ``ack``,
``done``, ``cancelled``, ``confirm``, ``rest_ghosts``: the answer to a ``rest_ghosts`` message,
the rest mesh's ghosts for the rest-mode handle) and binary frames, little-endian, a header of 8
``uint32`` then the payload. A background job (``export``, ``fit``) answers ``ack``, then
``progress`` ``{"job", "done", "total", "message"}`` messages with ``done`` never decreasing (an export
counts frames; an image fit counts pyramid levels, one message as each level starts and one
as it ends, with the level's solver report), then ``done`` (the result; a fit's pose is
published first), ``error``, or ``cancelled`` after a ``cancel`` message (a fit stops when its
current pyramid level ends, an export after the frame it is writing; an auto-mesh or open
drops its result). ``ack`` and ``progress`` carry the job's ``id``; a ``cancel`` from another
page than the one that started the job must name that id. ``auto_mesh`` and ``open`` are jobs
too: they run outside the edit lock and apply their result as one undoable edit. ``confirm``
``{"op", "fields", "message"}`` asks before a ``save``/``export`` replaces a file this editor
did not write: the page sends ``op`` again with ``fields`` (which hold ``overwrite: true``).
Binary frames:

- ``FRAME_POSE`` ``[1, seq, topology, N, n, g, k, 0]`` then float32: finest positions
  ``(N, 2)``, control points ``(n, 2)``, ghosts ``(g, 2)``, handle bases ``(k, 2)``.
- ``FRAME_DELTA`` ``[3, seq, topology, m, n, g, k, N]`` then uint32 indices ``(m,)`` of the
  finest vertices that moved since the last pose frame, float32 their positions ``(m, 2)``,
  then control points, ghosts and handle bases as in ``FRAME_POSE``.
- ``FRAME_TOPOLOGY`` ``[2, seq, topology, N, M, L, nloops, g]`` then uint32 triangles
  ``(M, 3)`` in drawing order (by layer, then index), float32 rest positions ``(N, 2)``
  (texture coordinates, source pixels), uint32 loop lengths ``(nloops,)``, uint32 loop
  vertices ``(L,)`` (finest boundary loops), uint32 ghost owners ``(g,)``.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from diffffd import DiffffdError

__all__ = [
    "ProtocolError",
    "parse_message",
    "pose_frame",
    "delta_frame",
    "topology_frame",
    "MAX_MESSAGE_BYTES",
]

MAX_MESSAGE_BYTES = 1 << 20
MAX_POLYLINE = 2000
MAX_CLICK_POINTS = 20000
MAX_PATH = 4096
FRAME_POSE = 1
FRAME_TOPOLOGY = 2
FRAME_DELTA = 3


class ProtocolError(DiffffdError):
    """A message the server does not accept (malformed, oversized, unknown op)."""


# Field kinds: ("int", lo, hi), ("num", lo, hi), ("bool",), ("str", max_len),
# ("enum", values), ("xy", max_rows) (list of [x, y] finite numbers), ("ints", max_len, lo,
# hi) (list of integers), ("loops", max_loops, max_rows) (list of "xy" lists).
_VERTEX = ("int", 0, 10_000_000)
_COORD = ("num", -1e7, 1e7)
_PHASE = ("enum", ("start", "move", "end"))

OPS: dict[str, dict[str, tuple]] = {
    "hello": {},
    "undo": {},
    "redo": {},
    "drag": {
        "phase": _PHASE,
        "vertex": _VERTEX,
        "x": _COORD,
        "y": _COORD,
        "mode": ("enum", ("pose", "rest")),
    },
    "tag_drag": {
        "phase": _PHASE,
        "vertex": _VERTEX,
        "tension": ("num", 1e-3, 1e3),
        "normal": ("num", -4 * math.pi, 4 * math.pi),
    },
    "set_tag": {
        "vertex": _VERTEX,
        "tension": ("num", 1e-3, 1e3),
        "normal": ("num", -4 * math.pi, 4 * math.pi),
        "target": ("enum", ("pose", "rest")),
    },
    "toggle_tag": {"vertex": _VERTEX},
    "toggle_pin": {"vertex": _VERTEX},
    "auto_mesh": {
        "n_points": ("int", 8, 20000),
        "pin_border": ("bool",),
        "whole": ("enum", ("auto", "whole", "object")),
        "threshold": ("num", 0.0, 1.0),
        "dark": ("bool",),
    },
    "triangulate": {"points": ("xy", MAX_CLICK_POINTS), "pin_border": ("bool",)},
    # a selection moved, rotated or scaled (soft selection included): each vertex's target
    "move_points": {
        "phase": _PHASE,
        "vertices": ("ints", MAX_CLICK_POINTS, 0, _VERTEX[2]),
        "points": ("xy", MAX_CLICK_POINTS),
        "mode": ("enum", ("pose", "rest")),
    },
    "rest_ghosts": {},
    "mesh_preview": {  # auto_mesh's fields: the net and outlines sent back, nothing changed
        "n_points": ("int", 8, 20000),
        "pin_border": ("bool",),
        "whole": ("enum", ("auto", "whole", "object")),
        "threshold": ("num", 0.0, 1.0),
        "dark": ("bool",),
    },
    "fix_tag": {"vertex": _VERTEX},
    "add_point": {"x": _COORD, "y": _COORD},
    "remove_point": {"vertex": _VERTEX},
    "flip_edge": {"a": _VERTEX, "b": _VERTEX},
    "cut": {"polyline": ("xy", MAX_POLYLINE)},
    "set_layer": {"face": _VERTEX, "layer": ("int", -1000, 1000), "part": ("bool",)},
    "set_key": {"time": ("num", 0.0, 1e5)},
    "delete_key": {"time": ("num", 0.0, 1e5)},
    "set_method": {"method": ("enum", ("cubic", "linear"))},
    "set_key_method": {"time": ("num", 0.0, 1e5), "method": ("enum", ("cubic", "linear"))},
    "scrub": {"time": ("num", -1e5, 1e5)},
    "go_to": {"time": ("num", -1e5, 1e5)},
    "rest_pose": {},
    "save": {"path": ("str", MAX_PATH), "overwrite": ("bool",)},
    "open": {"path": ("str", MAX_PATH)},
    "recover": {},
    "export": {"path": ("str", MAX_PATH), "fps": ("num", 0.1, 240.0), "overwrite": ("bool",)},
    # how the keys play (saved, exported); a field left out stays as it is; frames 0: up to
    # the last key; background "none": black (transparent with alpha)
    "set_playback": {
        "fps": ("num", 0.1, 1000.0),
        "frames": ("int", 0, 100_000),
        "background": ("enum", ("source", "none")),
        "antialias": ("int", 1, 16),
    },
    "fit": {
        "target": ("str", MAX_PATH),
        "landmarks": ("xy4", 1000),
        "max_steps": ("int", 1, 500),
    },
    "cancel": {
        "job": ("enum", ("fit", "export", "auto_mesh", "open", "mesh_preview")),
        "id": ("int", 0, 2**31),
    },
    "discard_recovery": {},
    # net tools (diffffd._editor.netedit): triangles removed by index; a straight edge between
    # two vertices; re-Delaunay keeping the constrained edges; points inside a drawn outline
    "remove_triangles": {"faces": ("ints", MAX_CLICK_POINTS, 0, 10_000_000)},
    "connect": {"a": _VERTEX, "b": _VERTEX},
    "retriangulate": {},
    "triangulate_outline": {
        "points": ("xy", MAX_CLICK_POINTS),
        "outline": ("loops", 100, MAX_POLYLINE),
    },
    # puppets (diffffd._editor.puppetdoc): the active part; a part's visibility, parent and
    # clip ("": none); a step up (+) or down (-) the draw order; an order key at the time shown
    "part_select": {"name": ("str", 200)},
    "part_set": {
        "name": ("str", 200),
        "visible": ("bool",),
        "parent": ("str", 200),
        "clip": ("str", 200),
    },
    "part_move": {"name": ("str", 200), "step": ("int", -1000, 1000)},
    "order_key": {},
    "delete_order_key": {"time": ("num", 0.0, 1e5)},
}

# Fields that may be left out (with their default).
OPTIONAL: dict[str, dict[str, Any]] = {
    "save": {"path": "", "overwrite": False},
    "auto_mesh": {"whole": "auto", "threshold": None, "dark": False},
    "mesh_preview": {"whole": "auto", "threshold": None, "dark": False},
    "export": {"fps": None, "overwrite": False},  # fps None: the document's playback
    "set_playback": {"fps": None, "frames": None, "background": None, "antialias": None},
    "cancel": {"id": 0},
    "fit": {"landmarks": [], "max_steps": 100},
    "triangulate": {"pin_border": False},
    "part_set": {"visible": None, "parent": None, "clip": None},
}


def _fail(op: str, msg: str):
    raise ProtocolError(f"message {op!r}: {msg}")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_field(op: str, name: str, v, kind: tuple):
    t = kind[0]
    if t == "int":
        if not isinstance(v, int) or isinstance(v, bool) or not kind[1] <= v <= kind[2]:
            _fail(op, f"`{name}` must be an integer in [{kind[1]}, {kind[2]}]; got {v!r:.60}.")
        return v
    if t == "num":
        if not _number(v) or not kind[1] <= v <= kind[2]:
            _fail(
                op,
                f"`{name}` must be a finite number in [{kind[1]:g}, {kind[2]:g}]; got {v!r:.60}.",
            )
        return float(v)
    if t == "bool":
        if not isinstance(v, bool):
            _fail(op, f"`{name}` must be true or false; got {v!r:.60}.")
        return v
    if t == "str":
        if not isinstance(v, str) or len(v) > kind[1] or "\x00" in v:
            _fail(op, f"`{name}` must be a string of at most {kind[1]} characters.")
        return v
    if t == "enum":
        if v not in kind[1]:
            _fail(op, f"`{name}` must be one of {list(kind[1])}; got {v!r:.60}.")
        return v
    if t in ("xy", "xy4"):
        width = 2 if t == "xy" else 4
        if not isinstance(v, list) or len(v) > kind[1]:
            _fail(op, f"`{name}` must be a list of at most {kind[1]} rows.")
        for i, row in enumerate(v):
            ok = isinstance(row, list) and len(row) == width and all(_number(c) for c in row)
            if not ok or not all(abs(c) <= 1e7 for c in row):
                _fail(op, f"`{name}[{i}]` must be {width} finite numbers (pixels).")
        return np.array(v, dtype=np.float64).reshape(-1, width)
    if t == "ints":  # ("ints", max_len, lo, hi): a list of integers
        if not isinstance(v, list) or len(v) > kind[1]:
            _fail(op, f"`{name}` must be a list of at most {kind[1]} integers.")
        for i, x in enumerate(v):
            if not isinstance(x, int) or isinstance(x, bool) or not kind[2] <= x <= kind[3]:
                _fail(op, f"`{name}[{i}]` must be an integer in [{kind[2]}, {kind[3]}].")
        return np.array(v, dtype=np.int64)
    if t == "loops":  # ("loops", max_loops, max_rows): a list of "xy" lists
        if not isinstance(v, list) or len(v) > kind[1]:
            _fail(op, f"`{name}` must be a list of at most {kind[1]} loops of [x, y] points.")
        return [_check_field(op, f"{name}[{j}]", lp, ("xy", kind[2])) for j, lp in enumerate(v)]
    raise AssertionError(t)  # pragma: no cover (a bug in OPS)


def parse_message(text: str | bytes) -> tuple[str, int, dict]:
    """``(op, seq, fields)`` of a page message, or :class:`ProtocolError`."""
    if isinstance(text, bytes):
        raise ProtocolError("binary messages are not accepted; send JSON text.")
    if len(text) > MAX_MESSAGE_BYTES:
        raise ProtocolError(
            f"message of {len(text)} characters refused; at most {MAX_MESSAGE_BYTES} are accepted."
        )
    try:
        msg = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError):
        raise ProtocolError("message is not valid JSON.") from None
    if not isinstance(msg, dict):
        raise ProtocolError("message must be a JSON object with an `op` field.")
    op = msg.get("op")
    if not isinstance(op, str) or op not in OPS:
        raise ProtocolError(f"unknown op {op!r:.60}; known ops: {', '.join(sorted(OPS))}.")
    seq = msg.get("seq", 0)
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 2**32:
        _fail(op, "`seq` must be an integer in [0, 2**32).")
    spec = OPS[op]
    optional = OPTIONAL.get(op, {})
    extra = set(msg) - set(spec) - {"op", "seq"}
    if extra:
        _fail(op, f"unknown fields {sorted(extra)[:5]}.")
    fields = {}
    for name, kind in spec.items():
        if name not in msg:
            if name in optional:
                fields[name] = optional[name]
                continue
            _fail(op, f"missing field `{name}`.")
        fields[name] = _check_field(op, name, msg[name], kind)
    return op, seq, fields


def _no_constant(name: str):
    raise ValueError(name)


def _header(*values: int) -> bytes:
    h = np.zeros(8, dtype="<u4")
    h[: len(values)] = values
    return h.tobytes()


def pose_frame(seq: int, topology: int, finest, control, ghosts, bases) -> bytes:
    """The binary ``FRAME_POSE`` message (see the module docstring)."""
    parts = [np.asarray(a, dtype="<f4").reshape(-1, 2) for a in (finest, control, ghosts, bases)]
    head = _header(FRAME_POSE, seq, topology, *(len(p) for p in parts))
    return head + b"".join(p.tobytes() for p in parts)


def delta_frame(
    seq: int, topology: int, indices, values, control, ghosts, bases, n_finest: int
) -> bytes:
    """The binary ``FRAME_DELTA`` message (see the module docstring)."""
    idx = np.asarray(indices, dtype="<u4")
    parts = [np.asarray(a, dtype="<f4").reshape(-1, 2) for a in (values, control, ghosts, bases)]
    head = _header(FRAME_DELTA, seq, topology, len(idx), *(len(p) for p in parts[1:]), n_finest)
    return head + idx.tobytes() + b"".join(p.tobytes() for p in parts)


def topology_frame(seq: int, topology: int, surface) -> bytes:
    """The binary ``FRAME_TOPOLOGY`` message of a :class:`diffffd.Surface`."""
    tri = np.asarray(surface.triangles)
    layers = np.asarray(surface.layers)
    order = np.lexsort((np.arange(len(tri)), layers))
    tri = tri[order].astype("<u4")
    rest = np.asarray(surface.rest, dtype="<f4")
    loops = [np.asarray(lp, dtype="<u4") for lp in surface.boundary_loops]
    lens = np.array([len(lp) for lp in loops], dtype="<u4")
    verts = np.concatenate(loops) if loops else np.zeros(0, "<u4")
    owner = np.asarray(surface.ghost_owner, dtype="<u4")
    head = _header(
        FRAME_TOPOLOGY, seq, topology, len(rest), len(tri), len(verts), len(lens), len(owner)
    )
    return (
        head + tri.tobytes() + rest.tobytes() + lens.tobytes() + verts.tobytes() + owner.tobytes()
    )
