"""The editor's net edits with constrained edges (remove triangles, connect two vertices,
re-Delaunay keeping the constraints, triangulate inside an outline); the constraints
themselves: :mod:`diffffd._editor.constraints`.

Each function maps a :class:`~diffffd._editor.document.State` to a new one (the document
commits it) or raises a :class:`~diffffd.DiffffdError` naming the offender.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

import diffffd
from diffffd._editor.constraints import edge_key
from diffffd._editor.document import EditorError, State, carry_state, rest_state
from diffffd._mesh import ControlMesh

__all__ = [
    "NET_EDITS",
    "connected",
    "outline_triangulated",
    "retriangulated",
    "triangles_removed",
]


def _require(state: State) -> ControlMesh:
    if state.mesh is None:
        raise EditorError("there is no mesh yet; make one (Auto-mesh or click points).")
    return state.mesh


def triangles_removed(state: State, faces) -> State:
    """``state`` without the triangles ``faces`` (indices of its mesh's triangles)."""
    mesh = _require(state)
    faces = [int(f) for f in faces]
    if not faces:
        raise EditorError("no triangle to remove: click a triangle or drag a box over some.")
    return carry_state(state, diffffd.remove_triangles(mesh, faces))


def connected(state: State, a: int, b: int) -> State:
    """``state`` with a straight edge from vertex ``a`` to ``b`` (the edges it crosses
    flipped away, or split where they are constraints or change layer); the edge (its path)
    joins the constraints."""
    mesh = _require(state)
    for v in (a, b):
        if not 0 <= v < mesh.n_points:
            raise EditorError(f"vertex {v} does not exist; the mesh has {mesh.n_points}.")
    new, cons = diffffd.connect_vertices(
        mesh, a, b, constraints=state.constraints, return_constraints=True
    )
    out = carry_state(state, new)
    return replace(out, constraints=tuple(edge_key(u, w) for u, w in cons.tolist()))


def retriangulated(state: State) -> State:
    """``state`` with its net re-Delaunayed (Lawson flips), keeping its border, holes, slits,
    layers and constrained edges."""
    mesh = _require(state)
    return carry_state(state, diffffd.delaunay_flips(mesh, constraints=state.constraints))


def outline_triangulated(state: State, points: np.ndarray, loops: list[np.ndarray]):
    """A new rest state: ``points`` triangulated inside the outline ``loops`` (concave, holes),
    and a note of what was left out (points outside, peeled border triangles) or None."""
    if not loops:
        raise EditorError("draw an outline first (Outline tool: click its corners, Enter).")
    for j, loop in enumerate(loops):
        if len(loop) < 3:
            raise EditorError(f"outline loop {j} has {len(loop)} corners; it needs at least 3.")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    mesh, rep = diffffd.mesh_from_outline(pts, loops, return_report=True)
    out = [f"{mesh.n_points} points meshed inside the outline"]
    outside = [i for i in rep.dropped_points if i < len(pts)]
    if outside:
        out.append(f"{len(outside)} clicked points outside it (or on it) left out")
    peeled = rep.n_slivers + rep.n_caps + len(rep.folded)
    if peeled:
        out.append(
            f"{peeled} border triangles peeled (thin, or the rest surface folds there: click "
            "points near sharp corners)"
        )
    note = "; ".join(out) if len(out) > 1 else None
    return rest_state(mesh, method=state.method, playback=state.playback), note


#: The page's net ops (:data:`~diffffd._editor.protocol.OPS`) -> ``(state, fields) ->
#: (State, note or None)``; the server commits the state and shows the note.
NET_EDITS = {
    "remove_triangles": lambda s, f: (triangles_removed(s, f["faces"]), None),
    "connect": lambda s, f: (connected(s, f["a"], f["b"]), None),
    "retriangulate": lambda s, f: (retriangulated(s), None),
    "triangulate_outline": lambda s, f: outline_triangulated(s, f["points"], f["outline"]),
}
