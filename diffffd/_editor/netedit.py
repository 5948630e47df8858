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


def outline_triangulated(state: State, points: np.ndarray, loops: list[np.ndarray]) -> State:
    """A new rest state: ``points`` triangulated inside the outline ``loops`` (concave, holes)."""
    if not loops:
        raise EditorError("draw an outline first (Outline tool: click its corners, Enter).")
    for j, loop in enumerate(loops):
        if len(loop) < 3:
            raise EditorError(f"outline loop {j} has {len(loop)} corners; it needs at least 3.")
    mesh = diffffd.mesh_from_outline(np.asarray(points).reshape(-1, 2), loops)
    return rest_state(mesh, method=state.method, playback=state.playback)


#: The page's net ops (:data:`~diffffd._editor.protocol.OPS`) -> ``(state, fields) -> State``.
NET_EDITS = {
    "remove_triangles": lambda s, f: triangles_removed(s, f["faces"]),
    "connect": lambda s, f: connected(s, f["a"], f["b"]),
    "retriangulate": lambda s, f: retriangulated(s),
    "triangulate_outline": lambda s, f: outline_triangulated(s, f["points"], f["outline"]),
}
