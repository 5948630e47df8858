"""The live auto-mesh preview and the fix of a refused tag (editor side).

``mesh_preview`` is a job like ``auto_mesh`` (same fields): it meshes the picture as
``diffffd mesh`` and the Auto-mesh button do (:func:`~diffffd._commands.mesh.auto_mesh`), on the
document's picture, outside the edit lock, and sends only the page that asked a ``preview``
message ``{"points", "triangles", "outlines", "n_points"}``: the control net and the object's
outlines (for the whole picture: the net's border loops), drawn over the picture until the
mesh is applied. The document is not changed; a newer preview cancels the one running (its
thread runs to its end, its result is dropped, then the newer one starts: the page waits for
the ``cancelled`` message).

``fix_tag`` ``{"vertex"}`` applies :func:`diffffd.fix_tag` (the local edit a refused tag's
message names, then the tag) as one undo step.
"""

from __future__ import annotations

import numpy as np

import diffffd

__all__ = ["preview_message", "mesh_preview"]


def _border_loops(mesh) -> list[np.ndarray]:
    from diffffd._authoring._shared import _boundary_loops_of

    return [mesh.points[loop] for loop in _boundary_loops_of(mesh.triangles, mesh.n_points)]


def mesh_preview(document, f: dict):
    """``(mesh, outlines)`` of the picture meshed with the Auto-mesh fields ``f`` (as
    :meth:`~diffffd._editor.document.Document.meshed` makes it; the document is not touched)."""
    from diffffd._commands.mesh import auto_mesh

    outline = None
    if f["threshold"] is not None or f["dark"]:
        outline = diffffd.OutlineOptions(threshold=f["threshold"], dark=f["dark"])
    mesh, report = auto_mesh(
        document.image,
        whole={"auto": None, "whole": True, "object": False}[f["whole"]],
        n_points=f["n_points"],
        pin_border=f["pin_border"],
        outline=outline,
        levels=document.levels,
    )
    outlines = list(getattr(report, "outlines", ())) or _border_loops(mesh)
    return mesh, outlines


def preview_message(result, seq: int) -> dict:
    """The ``preview`` message of a :func:`mesh_preview` result (pixels, 2 decimals)."""
    mesh, outlines = result
    return {
        "type": "preview",
        "job": "mesh_preview",
        "seq": seq,
        "n_points": mesh.n_points,
        "points": np.round(mesh.points, 2).tolist(),
        "triangles": mesh.triangles.tolist(),
        "outlines": [np.round(np.asarray(o), 2).tolist() for o in outlines],
    }
