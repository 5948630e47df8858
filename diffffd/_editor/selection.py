"""The editor's selection edits: many control points moved at once (a box or lasso selection
moved, rotated or scaled about its pivot, soft selection included), as ONE undo step; the
rest tension/normal handle's ghosts.

The page computes where each point goes (the transform about the pivot, each point's share
``w`` of it from :func:`soft_weight`) and sends absolute targets; the document applies them:

- pose mode: the listed points go to their targets; with pins, every other point follows as
  rigidly as possible (:meth:`Document.pinned_points`: the solve's reference shape is the pose
  the edit started from, so earlier edits are kept);
- rest mode: the rest mesh's points (texture coordinates) move when the edit ends, the pose of
  each moved vertex by the same amount (an unposed vertex stays unposed).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

import diffffd
from diffffd._mesh import ControlMesh

from .document import Document, EditorError, State, _check_vertex, _frozen

__all__ = ["soft_weight", "move_selection", "rest_ghosts"]


def soft_weight(distance, radius: float) -> np.ndarray:
    """The soft selection's falloff: ``w = (1 - (d / r)^2)^2`` for ``d < r``, else 0 (``d``:
    a point's distance to the nearest selected point, so a selected point has ``w = 1``;
    smooth: ``w`` and its slope are continuous, the slope 0 at the selection and at the
    radius). ``radius <= 0``: only the selection moves."""
    d = np.asarray(distance, dtype=np.float64)
    if not radius > 0:
        return (d <= 0).astype(np.float64)
    t = np.clip(d / radius, 0.0, 1.0)
    return (1.0 - t * t) ** 2


def _checked(mesh: ControlMesh, vertices, points) -> tuple[np.ndarray, np.ndarray]:
    idx = np.asarray(vertices, dtype=np.int64).reshape(-1)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if idx.size == 0:
        raise EditorError("select some points first (drag a box, or Shift+click points).")
    if idx.size != len(pts):
        raise EditorError(
            f"`points` must have one row per listed vertex: {idx.size} vertices, {len(pts)} points."
        )
    for v in idx:
        _check_vertex(int(v), mesh.n_points)
    if np.unique(idx).size != idx.size:
        raise EditorError("`vertices` lists a vertex twice; list each moved vertex once.")
    return idx, pts


def move_selection(
    document: Document, phase: str, vertices, points, *, mode: str, owner=None
) -> State:
    """Move control points ``vertices`` to ``points`` ``(k, 2)`` (a selection's transform):
    ``phase`` ``"start"``, ``"move"``, ``"end"``; one undo step per transform (see the module
    docstring for pose and rest mode). Ending where it started is no edit."""
    d = document
    mesh = d._require_mesh()
    idx, pts = _checked(mesh, vertices, points)
    before = d._begin_drag(phase, owner)
    if mode == "pose":
        same = np.array_equal(before.points[idx], pts)
        if phase == "end" and same:
            d._drag_before = d.drag_owner = None
            if d.state is not before:
                d.state = before
                d.version += 1
            return d.state
        cur = replace(d.state, points=_frozen(d.pinned_points(before, idx, pts)))
        d.state = cur
        if phase != "end":
            d.version += 1
            return d.state
        d._drag_before = d.drag_owner = None
        d.state = before
        if not np.array_equal(before.points, cur.points):
            d.commit(cur)
        return d.state
    if phase != "end":  # rest mode: the page shows the move; the mesh changes at the end
        return d.state
    d._drag_before = d.drag_owner = None
    delta = pts - mesh.points[idx]
    if not np.any(delta):
        return d.state
    new_mesh = diffffd.move_points(mesh, idx, pts)
    posed = np.array(d.state.points)
    posed[idx] += delta
    return d.commit(replace(d.state, mesh=new_mesh, points=_frozen(posed)))


def rest_ghosts(document: Document) -> dict:
    """The ``rest_ghosts`` message: the rest mesh's ghost points, their owners and each tag's
    handle base (as the pose frame carries the pose's), for the rest mode's tension/normal
    handle."""
    s = document.state
    mesh = document._require_mesh()
    rest = replace(
        s,
        points=_frozen(mesh.points),
        tension=_frozen(mesh.tension),
        normal=_frozen(mesh.normal),
    )
    ghosts, bases = document.ghosts(rest)
    owner = np.asarray(document.surface(mesh).layout.ghost_owner)
    return {
        "type": "rest_ghosts",
        "version": document.version,
        "ghosts": np.asarray(ghosts, dtype=np.float64).ravel().tolist(),
        "bases": np.asarray(bases, dtype=np.float64).ravel().tolist(),
        "owner": owner.astype(int).tolist(),
    }
