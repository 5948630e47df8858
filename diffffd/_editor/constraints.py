"""The constrained edges of an editor state: the edges the user connected or flipped by
hand, ``(a, b)`` vertex pairs with ``a < b``, kept by Add and Triangulate
(:mod:`diffffd._authoring.constrained`), part of the undo state and saved with the scene
(``metadata.editor.constraints``). Pure functions of meshes (no document)."""

from __future__ import annotations

import numpy as np

import diffffd
from diffffd._mesh import ControlMesh

__all__ = ["carried_constraints", "edge_key", "flipped_constraints", "valid_constraints"]


def edge_key(a: int, b: int) -> tuple[int, int]:
    """The undirected edge ``(min, max)``."""
    return (int(a), int(b)) if a < b else (int(b), int(a))


def carried_constraints(
    new: ControlMesh, constraints, same: np.ndarray
) -> tuple[tuple[int, int], ...]:
    """``constraints`` of the old mesh on ``new`` (``same[i]``: the old vertex at new vertex ``i``'s
    rest position, or -1): a constraint whose two ends survive is kept as the path of ``new``'s
    edges along it (two halves where a point was added on it); one that is no longer a
    straight path of edges (an end removed, a cut across it) is dropped."""
    if not constraints:
        return ()
    inverse = {int(o): i for i, o in enumerate(same) if o >= 0}
    out = set()
    for a, b in constraints:
        if a in inverse and b in inverse:
            path = diffffd.constraint_path(new, inverse[a], inverse[b])
            if path is not None:
                out.update(edge_key(u, w) for u, w in path.tolist())
    return tuple(sorted(out))


def valid_constraints(mesh: ControlMesh, pairs) -> tuple[tuple[int, int], ...]:
    """The pairs of ``pairs`` (a loaded scene's) that are edges of ``mesh``; others dropped."""
    out = set()
    n = mesh.n_points
    edges = set()
    for t in mesh.triangles.tolist():
        for j in range(3):
            edges.add(edge_key(t[j], t[(j + 1) % 3]))
    for p in pairs if isinstance(pairs, list) else ():
        ok = isinstance(p, list) and len(p) == 2
        ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < n for v in p)
        if ok and edge_key(*p) in edges:
            out.add(edge_key(*p))
    return tuple(sorted(out))


def flipped_constraints(constraints, old: ControlMesh, new: ControlMesh):
    """``constraints`` after ``new`` flipped an edge of ``old``: the new diagonal joins them
    (a constraint flipped away leaves)."""
    before = {edge_key(t[j], t[(j + 1) % 3]) for t in old.triangles.tolist() for j in range(3)}
    after = {edge_key(t[j], t[(j + 1) % 3]) for t in new.triangles.tolist() for j in range(3)}
    keep = set(constraints) & after
    return tuple(sorted(keep | (after - before)))
