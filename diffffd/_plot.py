"""Drawing helpers (matplotlib, no screen): control meshes, limit borders, ghosts over images.

Everything draws on a given ``Axes`` or builds a :class:`matplotlib.figure.Figure` with the Agg
canvas directly (no ``pyplot``, no GUI backend). Files are written by
:func:`diffffd._io.figures.save_figure` (the command layer, :mod:`diffffd._commands`, draws and
saves in one call).

Coordinates are diffffd's: ``(x, y)`` pixels, y down, pixel centres at integers; an image of
shape ``(H, W)`` spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from jaxtyping import Bool, Int, Real

from diffffd._deprecate import settings_keywords
from diffffd._errors import DiffffdError, ImageError, MeshError
from diffffd._mesh import ControlMesh
from diffffd._surface import Surface
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["OverlayStyle", "draw_mesh_overlay", "mesh_overlay_figure"]


@dataclass(frozen=True)
class OverlayStyle:
    """What :func:`draw_mesh_overlay` draws, and how.

    Attributes:
        show_mesh: the control mesh's edges (its border edges twice as thick).
        show_border: the limit border (needs a ``surface``).
        show_ghosts: the ghost points joined to their owners (needs a ``surface``).
        show_interpolating: rings on the interpolating vertices.
        show_indices: the control points' indices.
        mesh_color, border_color, ghost_color, interpolating_color: matplotlib colours.
        linewidth: line width of the mesh in points, ``> 0``.
        markersize: marker area (points^2) of vertex markers, ``> 0``.

    Raises:
        DiffffdError: a value of the wrong kind or out of range (the message names the field).

    Examples:
        >>> from diffffd._plot import OverlayStyle
        >>> style = OverlayStyle(show_ghosts=False, linewidth=0.5)
        >>> style.show_mesh, style.show_ghosts, style.linewidth, style.mesh_color
        (True, False, 0.5, 'tab:blue')
        >>> OverlayStyle(markersize=0)
        Traceback (most recent call last):
        ...
        diffffd._errors.DiffffdError: `markersize` must be a positive number; got 0.
    """

    show_mesh: bool = True
    show_border: bool = True
    show_ghosts: bool = True
    show_interpolating: bool = True
    show_indices: bool = False
    mesh_color: str = "tab:blue"
    border_color: str = "tab:red"
    ghost_color: str = "tab:orange"
    interpolating_color: str = "tab:red"
    linewidth: float | int = 0.7
    markersize: float | int = 12.0

    def __post_init__(self):
        from matplotlib.colors import is_color_like

        flags = ("show_mesh", "show_border", "show_ghosts", "show_interpolating", "show_indices")
        for name in flags:
            _check_flag(self, name)
        for name in ("mesh_color", "border_color", "ghost_color", "interpolating_color"):
            if not is_color_like(getattr(self, name)):
                raise DiffffdError(
                    f"`{name}` must be a matplotlib colour; got {getattr(self, name)!r}."
                )
        for name in ("linewidth", "markersize"):
            v = getattr(self, name)
            ok = isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)
            if not ok or not (math.isfinite(v) and v > 0):
                raise DiffffdError(f"`{name}` must be a positive number; got {v!r}.")
            object.__setattr__(self, name, float(v))


def _check_flag(style: OverlayStyle, name: str) -> None:
    value = getattr(style, name)
    if not isinstance(value, bool | np.bool_):
        raise DiffffdError(f"`{name}` must be True or False; got {value!r}.")
    object.__setattr__(style, name, bool(value))


def _edges(
    triangles: Int[np.ndarray, "m 3"], n: int
) -> tuple[Int[np.ndarray, "E 2"], Bool[np.ndarray, " E"]]:
    """Unique edges ``(E, 2)`` and whether each is a border edge (in one triangle)."""
    e = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq, counts == 1


def _as_image(image: ArrayInput) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3, 4)):
        raise ImageError(
            f"`image` must have shape (H, W) or (H, W, C), C in 1, 3, 4; got {img.shape}."
        )
    if img.dtype == bool:
        img = img.astype(np.float32)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    return img


@settings_keywords("style", OverlayStyle)
def draw_mesh_overlay(
    ax,
    mesh: ControlMesh,
    *,
    image: Real[AnyArray, "H W *C"] | ArrayInput | None = None,
    surface: Surface | None = None,
    points: Real[AnyArray, "n 2"] | ArrayInput | None = None,
    tension: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    style: OverlayStyle | None = None,
) -> dict:
    """Draw the control mesh, its limit border, ghost points and interpolating vertices.

    Args:
        ax: a matplotlib ``Axes``.
        mesh: the control mesh (drawn in the pose ``points``, default its own points).
        image: optional ``(H, W)`` / ``(H, W, C)`` image in [0, 1] drawn underneath (pixel
            centres at integer coordinates).
        surface: optional :class:`~diffffd._surface.Surface` of ``mesh``: gives the limit
            border (``surface.boundary_loops``, in the pose) and the ghost points
            (``surface.ghost_positions``) joined to their owners.
        points: ``(n, 2)`` pose to draw (default ``mesh.points``).
        tension, normal: ``(k,)`` the pose's tags (default the mesh's), for its limit border
            and ghost points.
        style: what to draw and how (colours, line width, marker size): an
            :class:`OverlayStyle`, default ``OverlayStyle()``. (Its fields given as keywords,
            as before, still work but are deprecated.)

    Returns:
        A dict of the artists drawn, keyed ``"image"``, ``"mesh"``, ``"control_border"``,
        ``"limit_border"``, ``"ghosts"``, ``"ghost_links"``, ``"interpolating"`` (those drawn).
    """
    from matplotlib.collections import LineCollection

    if not isinstance(mesh, ControlMesh):
        raise MeshError(f"`mesh` must be a diffffd.ControlMesh; got {type(mesh).__name__}.")
    pts = mesh.points if points is None else np.asarray(points, dtype=np.float64)
    if pts.shape != mesh.points.shape:
        raise MeshError(f"`points` must have shape {mesh.points.shape}; got {pts.shape}.")
    if surface is not None and getattr(surface, "mesh", mesh).n_points != mesh.n_points:
        raise MeshError("`surface` was built from a different mesh (control point counts differ).")
    st = OverlayStyle() if style is None else style
    if not isinstance(st, OverlayStyle):
        raise DiffffdError(f"`style` must be a diffffd OverlayStyle; got {type(st).__name__}.")
    linewidth, markersize = st.linewidth, st.markersize
    out: dict = {}
    if image is not None:
        img = _as_image(image)
        h, w = img.shape[:2]
        out["image"] = ax.imshow(
            img,
            extent=(-0.5, w - 0.5, h - 0.5, -0.5),
            cmap="gray" if img.ndim == 2 else None,
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
            zorder=0,
        )
    edges, border = _edges(mesh.triangles, mesh.n_points)
    if st.show_mesh:
        segs = pts[edges]
        out["mesh"] = ax.add_collection(
            LineCollection(segs[~border], colors=st.mesh_color, linewidths=linewidth, zorder=2)
        )
        out["control_border"] = ax.add_collection(
            LineCollection(segs[border], colors=st.mesh_color, linewidths=2 * linewidth, zorder=2)
        )
    if surface is not None and st.show_border:
        if points is None and tension is None and normal is None:
            fine = np.asarray(surface.rest)
        else:
            fine = np.asarray(surface.evaluate(pts, tension=tension, normal=normal))
        loops = [np.concatenate([fine[lp], fine[lp[:1]]]) for lp in surface.boundary_loops]
        out["limit_border"] = ax.add_collection(
            LineCollection(loops, colors=st.border_color, linewidths=1.5 * linewidth, zorder=3)
        )
    if surface is not None and st.show_ghosts and len(surface.ghost_owner):
        g = np.asarray(
            surface.ghost_positions(None if points is None else pts, tension=tension, normal=normal)
        )
        owner = np.asarray(surface.ghost_owner)
        links = np.stack([pts[owner], g], axis=1)
        out["ghost_links"] = ax.add_collection(
            LineCollection(links, colors=st.ghost_color, linewidths=0.6 * linewidth, zorder=4)
        )
        out["ghosts"] = ax.scatter(
            g[:, 0],
            g[:, 1],
            s=0.5 * markersize,
            c=st.ghost_color,
            marker="x",
            zorder=5,
            linewidths=0.8,
        )
    if st.show_interpolating and mesh.interpolating:
        ip = pts[list(mesh.interpolating)]
        out["interpolating"] = ax.scatter(
            ip[:, 0],
            ip[:, 1],
            s=markersize,
            facecolors="none",
            edgecolors=st.interpolating_color,
            linewidths=0.8,
            zorder=6,
        )
    if st.show_indices:
        for i, (x, y) in enumerate(pts):
            ax.annotate(str(i), (x, y), fontsize=6, color=st.mesh_color, zorder=7)
    if image is not None:
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
    else:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.05 * float(np.max(hi - lo) or 1.0)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(hi[1] + pad, lo[1] - pad)  # y down
    ax.set_aspect("equal")
    return out


@settings_keywords("style", OverlayStyle)
def mesh_overlay_figure(
    mesh: ControlMesh,
    *,
    image: Real[AnyArray, "H W *C"] | ArrayInput | None = None,
    surface: Surface | None = None,
    width: float | int = 6.0,
    dpi: float | int = 150.0,
    title: str | None = None,
    style: OverlayStyle | None = None,
    **pose,
):
    """A new Agg :class:`~matplotlib.figure.Figure` with :func:`draw_mesh_overlay` on it.

    Args:
        mesh, image, surface, style: as :func:`draw_mesh_overlay`.
        width: figure width in inches; the height follows the image (or mesh) aspect.
        dpi: resolution of the figure.
        title: optional axes title.
        pose: ``points``, ``tension``, ``normal`` of the pose to draw, passed to
            :func:`draw_mesh_overlay`.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh
        >>> from diffffd._plot import OverlayStyle, mesh_overlay_figure
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> fig = mesh_overlay_figure(
        ...     mesh, width=2.0, dpi=50, style=OverlayStyle(show_indices=True),
        ...     points=points + [1.0, 0.0],
        ... )
        >>> fig.get_size_inches().tolist(), len(fig.axes[0].texts)
        ([2.0, 2.0], 5)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if image is not None:
        h, w = np.asarray(image).shape[:2]
        aspect = h / max(w, 1)
    else:
        span = np.ptp(mesh.points, axis=0)
        aspect = float(span[1] / span[0]) if span[0] > 0 else 1.0
    aspect = float(np.clip(aspect, 0.2, 5.0))
    fig = Figure(figsize=(width, width * aspect), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.92 if title else 0.96))
    draw_mesh_overlay(ax, mesh, image=image, surface=surface, style=style, **pose)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    return fig
