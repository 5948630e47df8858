"""The problem a solver sees: parameters, pose map, weighted residuals (docs/method.md §Fitting).

**Parameters.** Any subset of the control points (``Unknowns.points``; the rest stay at their
start values), and optionally the tension and normal of chosen interpolating vertices. The
solver sees one pytree ``{"displacement": (n_free, 2), "log_tension": (k_t,), "normal": (k_n,)}``
(keys present only when fitted). Points are optimised as displacements from the start pose, so
the step tolerance ``atol`` is in pixels wherever the image origin is. Tension is optimised as
``log(tension)``: it stays positive without bounds, and equal ratios (x2, /2) are equal steps.
Normals are angles in radians.

**Objective.** A weighted sum of *mean* squared residuals (see :mod:`diffffd._fit.residuals`):
``cost = sum_t weight_t * mean_t ||r_t||^2``. Means make the weights independent of the number
of pixels, landmarks, control points and pyramid level. Units: landmark, pose and smoothness
residuals are pixels; the rigidity term is the area-weighted mean of ``||J_f - R_f||_F^2``
over control triangles (dimensionless); the fold-over barrier is the mean over finest
triangles; photometric residuals are intensities (images in [0, 1]).

Host-side data built from a surface's topology (Laplacian, rigidity arrays, rest areas, device
stencil arrays) is cached per surface (weakly) in :func:`cached`.
"""

from __future__ import annotations

import weakref

import numpy as np

from diffffd._errors import FitError
from diffffd._fit.linear_maps import rigidity_arrays
from diffffd._fit.options import Regularisation, Unknowns
from diffffd._lazy import jax_loaded, lazy
from diffffd._mesh import ControlMesh
from diffffd._surface import Surface

# Imported on first use: the host solvers set up their problems without JAX. The compiled
# problem (the equinox modules the optimistix solvers see) is in :mod:`diffffd._fit.compiled`.
jax, jnp = lazy("jax"), lazy("jax.numpy")
_COMPILED = (
    "_PoseMap",
    "_Problem",
    "_weighted_residuals",
    "_jacobian_gain",
    "_half_cost",
    "_report",
    "regulariser_terms",
)


def __getattr__(name: str):
    if name in _COMPILED:  # their home before the split; importing them imports JAX
        from diffffd._fit import compiled

        return getattr(compiled, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --- host-side caches per surface (topology only) --------------------------------------------


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def cached(surface: Surface, key, build):
    per = _CACHE.setdefault(surface, {})
    if key not in per:
        per[key] = build()
    return per[key]


def cached_latest(surface: Surface, slot: str, key, build):
    """Like :func:`cached`, but ``slot`` keeps only the value of the latest ``key`` (for
    per-image-shape arrays, whose size grows with the image: a process fitting many shapes
    with one surface holds one set)."""
    per = _CACHE.setdefault(surface, {})
    hit = per.get(slot)
    if hit is None or hit[0] != key:
        per[slot] = hit = (key, build())
    return hit[1]


def default_dtype(*, host: bool = False):
    """The float dtype of a fit's arrays: ``jnp.float64`` with ``jax_enable_x64``, else
    ``jnp.float32``; ``np.float64`` for a host fit (``host=True``) while JAX is not imported
    (the host solvers compute in float64).

    Examples:
        >>> default_dtype(host=True) in (np.float64, np.float32)
        True
    """
    if host and not jax_loaded():
        return np.float64
    return jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32


# --- input checks ------------------------------------------------------------------------------


def check_surface(surface) -> Surface:
    if not isinstance(surface, Surface):
        raise FitError(f"`surface` must be a diffffd.Surface; got {type(surface).__name__}.")
    return surface


def _as_xy(name: str, value, rows: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FitError(f"`{name}` must be a numeric array of shape (P, 2).") from None
    if a.ndim != 2 or a.shape[1] != 2:
        raise FitError(f"`{name}` must have shape (P, 2); got {a.shape}.")
    if rows is not None and a.shape[0] != rows:
        raise FitError(f"`{name}` must have shape ({rows}, 2); got {a.shape}.")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise FitError(f"`{name}` row {i} is not finite: {tuple(a[i])}.")
    return a


def _as_row_weights(value, p: int) -> np.ndarray:
    if value is None:
        return np.ones(p)
    w = np.asarray(value, dtype=np.float64)
    if w.shape != (p,):
        raise FitError(f"`weights` must have shape ({p},), one per landmark; got {w.shape}.")
    if not np.all(np.isfinite(w) & (w >= 0)):
        i = int(np.flatnonzero(~(np.isfinite(w) & (w >= 0)))[0])
        raise FitError(f"`weights[{i}]` = {w[i]} must be finite and non-negative.")
    return w


def _free_points(free, n: int) -> np.ndarray:
    if free is None:
        return np.arange(n)
    f = np.asarray(free)
    if f.dtype == bool:
        if f.shape != (n,):
            raise FitError(f"`free` as a mask must have shape ({n},); got {f.shape}.")
        return np.flatnonzero(f)
    if f.ndim != 1 or (f.size and not np.issubdtype(f.dtype, np.integer)):
        raise FitError("`free` must be None, a bool mask (n,) or control vertex indices (k,).")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= n):
        bad = int(f[(f < 0) | (f >= n)][0])
        raise FitError(f"`free` holds control vertex {bad}, outside [0, {n}).")
    if np.unique(f).size != f.size:
        raise FitError("`free` repeats a control vertex index.")
    return np.sort(f)


def _tag_slots(name: str, value, mesh: ControlMesh) -> np.ndarray:
    k = len(mesh.interpolating)
    if value is False or value is None:
        return np.zeros(0, np.int64)
    if value is True:
        return np.arange(k)
    slot = {v: j for j, v in enumerate(mesh.interpolating)}
    out = []
    for v in np.asarray(value).ravel().tolist():
        if v not in slot:
            raise FitError(
                f"`{name}` names vertex {v}, which is not interpolating; tension and normal "
                f"exist only for mesh.interpolating = {list(mesh.interpolating)}."
            )
        out.append(slot[v])
    return np.asarray(sorted(set(out)), np.int64)


def _start(surface: Surface, points0, tension0, normal0):
    mesh = surface.mesh
    k = len(mesh.interpolating)
    p = mesh.points if points0 is None else np.asarray(points0, dtype=np.float64)
    t = mesh.tension if tension0 is None else np.asarray(tension0, dtype=np.float64)
    a = mesh.normal if normal0 is None else np.asarray(normal0, dtype=np.float64)
    if p.shape != (mesh.n_points, 2):
        raise FitError(f"`points0` must have shape ({mesh.n_points}, 2); got {p.shape}.")
    for name, v in (("tension0", t), ("normal0", a)):
        if v.shape != (k,):
            raise FitError(f"`{name}` must have shape ({k},); got {v.shape}.")
    # NaN starts are allowed on purpose: they give a non-finite *result*, not an exception.
    if np.any(np.isfinite(t) & (t <= 0)):
        raise FitError("`tension0` must be positive.")
    return p, t, a


# --- problem assembly --------------------------------------------------------------------------


class _Setup:
    """Host description of one fit: which parameters, start pose, regulariser weights."""

    def __init__(self, surface, unknowns: Unknowns, points0=None, tension0=None, normal0=None):
        mesh = surface.mesh
        self.surface = surface
        self.free = _free_points(unknowns.points, mesh.n_points)
        self.tension_slots = _tag_slots("fit_tension", unknowns.tension, mesh)
        self.normal_slots = _tag_slots("fit_normal", unknowns.normal, mesh)
        if not (self.free.size or self.tension_slots.size or self.normal_slots.size):
            raise FitError("nothing to fit: `free` is empty and no tension or normal is fitted.")
        self.points0, self.tension0, self.normal0 = _start(surface, points0, tension0, normal0)

    @property
    def linear_possible(self) -> bool:
        return not (self.tension_slots.size or self.normal_slots.size)

    def y0(self, points=None, dtype=None) -> dict:
        """The start parameters (:meth:`y0_host`) as JAX arrays of ``dtype``."""
        return {k: jnp.asarray(v, dtype) for k, v in self.y0_host(points).items()}

    def y0_host(self, points=None) -> dict:
        """The start parameters at ``points`` (default the start points), NumPy float64 (the
        host solvers' form): displacement of the free points, log tension, normal."""
        p = self.points0 if points is None else np.asarray(points, np.float64)
        y = {}
        if self.free.size:
            y["displacement"] = p[self.free] - self.points0[self.free]
        if self.tension_slots.size:
            with np.errstate(invalid="ignore", divide="ignore"):
                y["log_tension"] = np.log(self.tension0[self.tension_slots])
        if self.normal_slots.size:
            y["normal"] = self.normal0[self.normal_slots].copy()
        return y

    def pose_map(self, dtype):
        """The compiled problem's pose map (a :class:`diffffd._fit.compiled._PoseMap`)."""
        from diffffd._fit.compiled import _PoseMap

        return _PoseMap(
            jnp.asarray(self.points0, dtype),
            jnp.asarray(self.tension0, dtype),
            jnp.asarray(self.normal0, dtype),
            jnp.asarray(self.free, jnp.int32),
            jnp.asarray(self.tension_slots, jnp.int32),
            jnp.asarray(self.normal_slots, jnp.int32),
        )

    def unpack(self, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.points0.copy()
        t = self.tension0.copy()
        a = self.normal0.copy()
        if "displacement" in y:
            p[self.free] += np.asarray(y["displacement"], np.float64)
        if "log_tension" in y:
            t[self.tension_slots] = np.exp(np.asarray(y["log_tension"], np.float64))
        if "normal" in y:
            a[self.normal_slots] = np.asarray(y["normal"], np.float64)
        return p, t, a

    def relevel(self, surface: Surface) -> _Setup:
        """The same parameters and start pose on another subdivision level of the same mesh."""
        new = object.__new__(_Setup)
        new.__dict__.update(self.__dict__)
        new.surface = surface
        return new


def regulariser_scales(surface: Surface, reg: Regularisation) -> dict:
    """``sqrt(weight / count)`` of each regulariser with a positive weight (host floats)."""
    mesh = surface.mesh
    scales = {}
    if reg.smoothness > 0:
        scales["smoothness"] = float(np.sqrt(reg.smoothness / mesh.n_points))
    if reg.rigidity > 0:
        _, sqa = cached(surface, "rigidity", lambda: rigidity_arrays(mesh.points, mesh.triangles))
        # Normalise by the mean area so the weight is per triangle, in px^2 of displacement.
        mean_area = float(np.mean(sqa**2))
        scales["rigidity"] = float(np.sqrt(reg.rigidity / (mesh.n_triangles * mean_area)))
    if reg.foldover > 0:
        scales["foldover"] = float(np.sqrt(reg.foldover / surface.triangles.shape[0]))
    return scales
