"""Authoring and editing control meshes (host-side NumPy/SciPy).

Building:

- :func:`mesh_from_points` — Delaunay triangulation of user points, optionally restricted to a
  polygon set (outer borders and holes) or a boolean mask, cleaned up into a valid
  :class:`~diffffd._mesh.ControlMesh` in a documented way (see its docstring; the settings of
  the clean-up are a :class:`Cleanup`).
- :func:`mesh_from_image` — outline(s) of an object in an image (alpha, mask or threshold),
  resampled to a control density, interior points on a jittered hexagonal lattice, triangulated
  with :func:`mesh_from_points`, border pinned (interpolating) so the limit border follows the
  outline (how the outline is found: :class:`OutlineOptions`); returns the mesh and an
  :class:`ImageMeshReport` (border error in pixels, measured on a :class:`~diffffd._surface.Surface`, which also checks the ghost points).

Layout (one module per seam): :mod:`~diffffd._authoring.points` (building from points),
:mod:`~diffffd._authoring.image` (building from an image's outline),
:mod:`~diffffd._authoring.editing` (topology and geometry edits),
:mod:`~diffffd._authoring.tagging` (interpolating tags), and
:mod:`~diffffd._authoring._shared` (checks, connectivity, the face set of local edits). The
one-ring walk lives in :func:`diffffd._topology.ring_from_links`.

Editing (each returns a **new** validated mesh and leaves its input unchanged; an invalid edit
raises :class:`~diffffd._errors.MeshError` naming the offending index, in the *input* mesh's
numbering): :func:`remove_triangles`, :func:`cut`, :func:`add_points`, :func:`remove_points`,
:func:`move_points`, :func:`flip_edge`, :func:`set_interpolating`, :func:`unset_interpolating`,
:func:`set_layers`; with constrained edges (:mod:`~diffffd._authoring.constrained`):
:func:`connect_vertices`, :func:`delaunay_flips`, :func:`mesh_from_outline` (Shewchuk's
Triangle) :func:`constraint_path`, and :func:`fix_tag` (a refused tag with the local edit its refusal names).

Index bookkeeping. Tags (``interpolating`` with ``tension`` and ``normal``) and per-face
``layers`` are carried through every index change: a vertex that survives keeps its tag, a
vertex copy (bowtie split, cut) inherits the tag of its original (appended at the end of
``interpolating``), a removed vertex loses it. Unless a function says otherwise, surviving
vertices keep their relative order and new vertices are appended at the end.

Orientation: every triangle produced here has positive signed area in ``(x, y)`` (the
orientation of :mod:`diffffd._mesh`); "right of a path" below means right-hand side on screen
(y down) when walking along the path, which is the side where ``(q - p) x (r - p) > 0``.
"""

from diffffd._authoring.constrained import connect_vertices as connect_vertices
from diffffd._authoring.constrained import constraint_path as constraint_path
from diffffd._authoring.constrained import delaunay_flips as delaunay_flips
from diffffd._authoring.constrained import mesh_from_outline as mesh_from_outline
from diffffd._authoring.editing import add_points as add_points
from diffffd._authoring.editing import cut as cut
from diffffd._authoring.editing import flip_edge as flip_edge
from diffffd._authoring.editing import move_points as move_points
from diffffd._authoring.editing import remove_points as remove_points
from diffffd._authoring.editing import remove_triangles as remove_triangles
from diffffd._authoring.editing import set_layers as set_layers
from diffffd._authoring.image import ImageMeshReport as ImageMeshReport
from diffffd._authoring.image import OutlineOptions as OutlineOptions
from diffffd._authoring.image import mesh_from_image as mesh_from_image
from diffffd._authoring.image import object_mask as object_mask
from diffffd._authoring.picture import mesh_from_picture as mesh_from_picture
from diffffd._authoring.points import Cleanup as Cleanup
from diffffd._authoring.points import TriangulationReport as TriangulationReport
from diffffd._authoring.points import mesh_from_points as mesh_from_points
from diffffd._authoring.tagfix import fix_tag as fix_tag
from diffffd._authoring.tagging import set_interpolating as set_interpolating
from diffffd._authoring.tagging import unset_interpolating as unset_interpolating

__all__ = [
    "mesh_from_picture",
    "Cleanup",
    "OutlineOptions",
    "TriangulationReport",
    "ImageMeshReport",
    "mesh_from_points",
    "mesh_from_image",
    "object_mask",
    "remove_triangles",
    "cut",
    "add_points",
    "remove_points",
    "move_points",
    "flip_edge",
    "set_interpolating",
    "fix_tag",
    "unset_interpolating",
    "set_layers",
    "connect_vertices",
    "constraint_path",
    "delaunay_flips",
    "mesh_from_outline",
]
