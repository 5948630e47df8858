"""Tagging vertices as interpolating (docs/method.md §Ghosts): :func:`set_interpolating` and
:func:`unset_interpolating`; each returns a new mesh."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from diffffd._authoring._shared import (
    _as_indices,
    _per_entry,
    _require_mesh,
)
from diffffd._errors import MeshError
from diffffd._mesh import ControlMesh

__all__ = ["set_interpolating", "unset_interpolating"]


def set_interpolating(
    mesh: ControlMesh, vertices: Sequence[int], *, tension=1.0, normal=0.0
) -> ControlMesh:
    """``mesh`` with ``vertices`` tagged interpolating with the given tension and normal.

    Already tagged vertices keep their place in ``interpolating`` and get the new values; new
    ones are appended in the given order.

    Args:
        tension: one positive number or one per listed vertex (default 1, the rest spread).
        normal: one angle (radians) or one per listed vertex (default 0).

    Raises:
        MeshError: bad indices or values.

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> tagged = diffffd.set_interpolating(mesh, [4], tension=2.0)
        >>> tagged.interpolating, tagged.tension
        ((4,), array([2.]))
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(vertices, mesh.n_points, "vertices")
    ten = _per_entry(tension, idx.size, "tension", 1.0)
    nor = _per_entry(normal, idx.size, "normal", 0.0)
    interp = list(mesh.interpolating)
    t_all, n_all = list(mesh.tension), list(mesh.normal)
    where = {v: j for j, v in enumerate(interp)}
    for v, t, a in zip(idx.tolist(), ten.tolist(), nor.tolist(), strict=True):
        if v in where:
            t_all[where[v]], n_all[where[v]] = t, a
        else:
            where[v] = len(interp)
            interp.append(v)
            t_all.append(t)
            n_all.append(a)
    return mesh.replace(interpolating=interp, tension=np.array(t_all), normal=np.array(n_all))


def unset_interpolating(mesh: ControlMesh, vertices: Sequence[int]) -> ControlMesh:
    """``mesh`` with the tags of ``vertices`` removed (the others keep order and values).

    Raises:
        MeshError: bad indices, or a listed vertex that is not interpolating.

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> tagged = diffffd.set_interpolating(mesh, [4, 0])
        >>> diffffd.unset_interpolating(tagged, [4]).interpolating
        (0,)
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(vertices, mesh.n_points, "vertices")
    tagged = set(mesh.interpolating)
    for v in idx.tolist():
        if v not in tagged:
            raise MeshError(f"vertex {v} is not interpolating; nothing to unset.")
    drop = set(idx.tolist())
    keep = [j for j, v in enumerate(mesh.interpolating) if v not in drop]
    return mesh.replace(
        interpolating=[mesh.interpolating[j] for j in keep],
        tension=mesh.tension[keep],
        normal=mesh.normal[keep],
    )
