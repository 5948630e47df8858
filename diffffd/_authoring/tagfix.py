"""A refused tag's local fix, applied on request: :func:`fix_tag` (docs/method.md §Rest spread
and folds).

A tag the ghost builder refuses (:class:`~diffffd.GhostError`) names a local edit in its
message: the widest angle of the vertex's triangles faces a border edge (remove that cap, the
vertex then lies on the border) or an interior edge (flip it). :func:`fix_tag` tries that edit
first, then the other local edits of the vertex's one-ring (flip each edge facing it, widest
angle first; remove each border cap; split the widest triangle's far edge at its midpoint),
and keeps the first after which the tag builds: a :class:`~diffffd._surface.Surface` with the
tag has no rest fold the edited mesh without it lacks.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from diffffd._authoring._shared import _require_mesh
from diffffd._authoring.editing import add_points, flip_edge, remove_triangles
from diffffd._authoring.tagging import set_interpolating
from diffffd._errors import GhostError, MeshError
from diffffd._mesh import ControlMesh, corner_angles

__all__ = ["fix_tag"]


def _one_ring(mesh: ControlMesh, v: int):
    """The faces around ``v`` widest angle first, with the edge each faces and its angle."""
    tri = mesh.triangles
    faces = np.flatnonzero((tri == v).any(axis=1))
    t = tri[faces]
    k = np.argmax(t == v, axis=1)
    rows = np.arange(t.shape[0])
    far = np.stack([t[rows, (k + 1) % 3], t[rows, (k + 2) % 3]], axis=1)
    angle = corner_angles(mesh.points, t)[rows, k]
    order = np.argsort(-angle, kind="stable")
    return [(int(faces[j]), (int(far[j, 0]), int(far[j, 1])), float(angle[j])) for j in order]


def _faces_on(tri: np.ndarray, edge) -> int:
    return int(np.sum(np.isin(tri, edge).sum(axis=1) == 2))


def _edits(mesh: ControlMesh, v: int) -> Iterator[tuple[str, object]]:
    """Local edits around ``v``, the one its refusal names first (as ``_widest_hint`` does)."""
    ring = _one_ring(mesh, v)
    tri = mesh.triangles
    caps = [(f, e) for f, e, _ in ring if _faces_on(tri, e) == 1]
    inner = [e for _, e, _ in ring if _faces_on(tri, e) == 2]
    if ring and _faces_on(tri, ring[0][1]) == 1:
        yield "remove", ring[0][0]
    for e in inner:
        yield "flip", e
    for f, _ in caps:
        if f != ring[0][0]:
            yield "remove", f
    for _, (a, c), _ in ring[:3]:
        yield "split", 0.5 * (mesh.points[a] + mesh.points[c])


def _apply(mesh: ControlMesh, kind: str, arg) -> ControlMesh:
    if kind == "flip":
        return flip_edge(mesh, arg)
    if kind == "remove":
        return remove_triangles(mesh, [arg])
    return add_points(mesh, np.asarray(arg)[None, :], delaunay=False)


def _holds(mesh: ControlMesh, v: int, levels: int, tension, normal) -> ControlMesh | None:
    """``mesh`` with ``v`` tagged if its Surface builds without a fold of its own, else None."""
    from diffffd._surface import Surface, untagged_rest_folds

    tagged = set_interpolating(mesh, [v], tension=tension, normal=normal)
    try:
        surface = Surface(tagged, levels=levels)
    except GhostError:
        return None
    if not set(surface.rest_folds) <= set(untagged_rest_folds(mesh, levels)):
        return None
    return tagged


def fix_tag(
    mesh: ControlMesh,
    vertex: int,
    *,
    tension: float = 1.0,
    normal: float = 0.0,
    levels: int = 3,
) -> ControlMesh:
    """``mesh`` with ``vertex`` tagged interpolating, after the local edit its refusal names.

    Where :func:`set_interpolating` alone gives a tag the surface builds, that is returned
    unchanged. Otherwise (the :class:`~diffffd.GhostError` of ``Surface(...)``) the local
    edits of the vertex's one-ring are tried in turn: the one the refusal's message names
    (remove the border cap its widest angle faces, or flip the edge it faces), then flipping
    each other edge facing the vertex (widest angle first), removing each border cap at it,
    and splitting the far edge of its three widest triangles at the midpoint (a new vertex,
    appended untagged). The first edit after which a ``Surface(mesh, levels=levels)`` with the
    tag builds, with no rest fold the edited mesh without tags lacks, is kept. Vertex
    ``vertex`` keeps its index, other tags are kept; a removal that would drop a vertex is not
    tried.

    Args:
        vertex: the vertex to tag.
        tension, normal: its tag's values (as :func:`set_interpolating`).
        levels: subdivision levels of the surface the tag must hold at.

    Raises:
        MeshError: bad ``vertex`` or values. GhostError: no local edit lets the tag hold
            (names the vertex and the edits tried).

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [20, 0], [20, 20], [0, 20], [10, 1]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> fixed = diffffd.fix_tag(mesh, 4)  # its 169-degree angle faces the border edge (0, 1)
        >>> fixed.interpolating, fixed.triangles.tolist()  # that cap removed, vertex 4 tagged
        ((4,), [[1, 2, 4], [2, 3, 4], [3, 0, 4]])
    """
    mesh = _require_mesh(mesh)
    if isinstance(vertex, bool) or not isinstance(vertex, (int, np.integer)):
        raise MeshError(f"`vertex` must be a vertex index; got {vertex!r}.")
    v = int(vertex)
    if not 0 <= v < mesh.n_points:
        raise MeshError(f"`vertex` {v} does not exist (0..{mesh.n_points - 1}).")
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise MeshError(f"`levels` must be an integer >= 1; got {levels!r}.")
    done = _holds(mesh, v, int(levels), tension, normal)
    if done is not None:
        return done
    tried = []
    for kind, arg in _edits(mesh, v):
        try:
            edited = _apply(mesh, kind, arg)
        except MeshError:
            continue
        if kind == "remove" and edited.n_points != mesh.n_points:
            continue
        tried.append(f"{kind} {np.round(arg, 2).tolist() if kind == 'split' else arg}")
        done = _holds(edited, v, int(levels), tension, normal)
        if done is not None:
            return done
    raise GhostError(
        f"interpolating vertex {v}: no local edit lets its tag hold (tried: "
        f"{'; '.join(tried) or 'none applies'}). Move it or its neighbours to make its "
        "triangles rounder, or do not tag it.",
        vertex=v,
    )
