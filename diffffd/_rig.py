"""Puppet evaluation and rendering: parts that follow their parents, draw order, clipping.

**Binding** (:func:`bind_points`, host, once per puppet). Each control point ``p`` of a part
with a parent is located in the parent's *rest* finest mesh (its rest limit positions and
finest triangles): inside, as the finest rest triangle that holds it and its barycentric
weights ``w`` (``q = p``); outside, at the nearest point ``q`` of the parent's border (on a
border edge of one finest triangle, weights on that edge), with the rest offset ``v = p - q``.

**Pose.** With the parent's finest positions ``X`` in a pose (deformed, canvas pixels), the
child's control point ``i`` is ``sum_j w_ij X[t_ij] + R_i v_i + (P_i - p_i)``: the same spot
on the parent's deformed surface, the rest offset turned by the rotation ``R_i`` of that
finest triangle's deformation (``R`` is the rotation of ``J = D_def D_rest^-1``, the angle of
``(J00 + J11, J10 - J01)``; the identity at rest), plus the child's own offset: its pose
points ``P_i`` minus its rest points ``p_i``. Inside points have ``v = 0``: they lie exactly on
the deformed parent. A chain is evaluated parents first, in one traced pass, so positions are
differentiable end to end (in every part's points, tensions and normals).

**Drawing.** Every part is push-rendered (:class:`~diffffd._render.Renderer`, its texture the
part's own picture, coordinates ``rest - offset``) over transparency onto the canvas, as
premultiplied RGBA, times its opacity; a part with a ``clip`` is multiplied by the clip
part's rendered alpha (its picture's alpha as deformed, whatever that part's own opacity or
visibility); hidden parts are not drawn. The parts are then composited bottom first with the
premultiplied "over" rule ``out = src + (1 - src_alpha) out`` over the background, in the
order of the frame's time (:meth:`~diffffd._puppet.Puppet.order_at`; the order is data, so
order changes do not recompile), and converted back to straight alpha. Each part's renderer
draws into a window of the canvas that holds its box (:func:`puppet_windows`: for a film, the
box its poses reach; by default the whole canvas), the box rounded up to a size bucket, so a
small part shades only about its own pixels; in a frame each step of the draw order
composites its part inside that window only.

**Compiled pieces** (docs/method.md, Puppets). A frame is stepped part by part from Python
through small compiled steps keyed by size buckets only (surface map, binding placement,
push render), then one compiled composite over the stack of windows whose order, origins,
opacity, clips and visibility are arrays: puppets of similar part sizes share them, and
reordering, binding, hiding or moving parts compiles nothing new.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from diffffd._errors import DiffffdError, ImageError
from diffffd._locate import locate_points
from diffffd._puppet import Puppet, part_poses, puppet_times
from diffffd._render import Renderer, _samples, render_unchecked, shared_plan
from diffffd._scene import Playback
from diffffd._stencil import shared_buckets, size_bucket
from diffffd._surface import Surface, SurfaceMap, _evaluate_jit, _pad_rows, evaluate_map

__all__ = [
    "Binding",
    "bind_points",
    "bound_points",
    "PuppetProgram",
    "render_puppet",
    "puppet_windows",
    "puppet_program_for",
]


@dataclasses.dataclass(frozen=True)
class Binding:
    """Where control points sit on a parent's rest finest mesh (host arrays).

    Attributes:
        vertices: ``(P, 3)`` the parent's finest vertices of each point's triangle.
        weights: ``(P, 3)`` barycentric weights (non-negative, summing to 1).
        offset: ``(P, 2)`` rest offset ``v = p - q`` (zero for points inside the parent).
        inside: ``(P,)`` whether the point lies on the parent's rest surface.
        rest_inverse: ``(P, 2, 2)`` inverse of the rest edge matrix of each point's triangle.

    Examples:
        >>> import numpy as np
        >>> from diffffd import bind_points
        >>> rest = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
        >>> b = bind_points([[1.0, 1.0], [6.0, 0.0]], rest, [[0, 1, 2]])
        >>> b.inside.tolist(), b.offset.tolist()
        ([True, False], [[0.0, 0.0], [2.0, 0.0]])
    """

    vertices: np.ndarray
    weights: np.ndarray
    offset: np.ndarray
    inside: np.ndarray
    rest_inverse: np.ndarray


def _border_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Border edges ``(E, 2)`` (in triangle order) and the triangle of each."""
    e = np.stack([triangles, np.roll(triangles, -1, axis=1)], axis=2).reshape(-1, 2)
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(
        key[:, 0] * (triangles.max() + 1) + key[:, 1], return_inverse=True, return_counts=True
    )
    border = cnt[inv] == 1
    return e[border], np.repeat(np.arange(len(triangles)), 3)[border]


def bind_points(points: Any, rest: Any, triangles: Any) -> Binding:
    """Bind ``points`` ``(P, 2)`` to the rest finest mesh ``rest`` ``(N, 2)``, ``triangles``
    ``(M, 3)`` of a parent (see the module docstring). Host work, not differentiable.

    Examples:
        >>> import numpy as np
        >>> from diffffd import bind_points
        >>> rest = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
        >>> b = bind_points([[1.0, 2.0]], rest, [[0, 1, 2]])
        >>> print(b.weights @ rest)  # the point on the parent
        [[1. 2.]]
    """
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    rest = np.asarray(rest, np.float64)
    tri = np.asarray(triangles, np.int64)
    loc = locate_points(pts, rest, tri)
    t = loc.triangle.copy()
    w = loc.barycentric.copy()
    offset = np.zeros_like(pts)
    out = np.flatnonzero(~loc.inside)
    if len(out):
        edges, owner = _border_edges(tri)
        a, b = rest[edges[:, 0]], rest[edges[:, 1]]
        ab = b - a
        length2 = np.maximum((ab**2).sum(1), 1e-300)
        for start in range(0, len(out), 256):
            idx = out[start : start + 256]
            p = pts[idx][:, None, :]
            s = np.clip(((p - a) * ab).sum(2) / length2, 0.0, 1.0)
            q = a + s[..., None] * ab
            best = np.argmin(((p - q) ** 2).sum(2), axis=1)
            rows = np.arange(len(idx))
            sb, qb, eb = s[rows, best], q[rows, best], edges[best]
            t[idx] = owner[best]
            corners = tri[owner[best]]
            w[idx] = 0.0
            for k, col in ((0, 1.0 - sb), (1, sb)):
                w[idx, np.argmax(corners == eb[:, k : k + 1], axis=1)] += col
            offset[idx] = pts[idx] - qb
    corners = tri[t]
    c = rest[corners]
    d = np.stack([c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]], axis=2)  # columns e1, e2
    return Binding(corners, w, offset, loc.inside.copy(), np.linalg.inv(d))


class _BindingArrays(eqx.Module):
    vertices: jax.Array
    weights: jax.Array
    offset: jax.Array
    rest_inverse: jax.Array


def bound_points(binding: Any, parent_positions: Any) -> jax.Array:
    """The spots ``(P, 2)`` of bound points on the parent deformed to ``parent_positions``
    ``(N, 2)``: barycentric position plus the rest offset turned with the triangle
    (differentiable in ``parent_positions``)."""
    x = parent_positions
    dtype = x.dtype
    c = x[binding.vertices]  # (P, 3, 2)
    q = jnp.einsum("pk,pkd->pd", binding.weights.astype(dtype), c)
    d = jnp.stack([c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]], axis=2)
    j = d @ binding.rest_inverse.astype(dtype)
    cos, sin = j[:, 0, 0] + j[:, 1, 1], j[:, 1, 0] - j[:, 0, 1]
    r2 = cos**2 + sin**2
    ok = r2 > 0
    r = jnp.sqrt(jnp.where(ok, r2, 1.0))
    cos, sin = jnp.where(ok, cos / r, 1.0), jnp.where(ok, sin / r, 0.0)
    v = binding.offset.astype(dtype)
    turned = jnp.stack([cos * v[:, 0] - sin * v[:, 1], sin * v[:, 0] + cos * v[:, 1]], axis=1)
    return q + turned


def _eval_order(parents: Sequence[int]) -> tuple[int, ...]:
    order, done = [], set()

    def visit(i):
        if i in done:
            return
        if parents[i] >= 0:
            visit(parents[i])
        done.add(i)
        order.append(i)

    for i in range(len(parents)):
        visit(i)
    return tuple(order)


class _Geometry(eqx.Module):
    """Per part: the padded surface map, binding and rest points (what places a pose)."""

    maps: tuple[SurfaceMap, ...]
    bindings: tuple[_BindingArrays | None, ...]
    pad_rest: tuple[jax.Array, ...]
    parents: tuple[int, ...] = eqx.field(static=True)
    sizes: tuple[tuple[int, int, int, int, int], ...] = eqx.field(static=True)


def _geometry(puppet: Puppet, surfaces: Sequence[Surface]) -> tuple[_Geometry, list[int]]:
    """The padded geometry of ``puppet``'s parts and each padded map's output rows."""
    parents = tuple(-1 if p.parent is None else puppet.index(p.parent) for p in puppet.parts)
    real = jnp.result_type(float)
    maps, bindings, rests, sizes, rows = [], [], [], [], []
    for i, (part, surface) in enumerate(zip(puppet.parts, surfaces, strict=True)):
        surface.check_rest(f"rendering part {part.name!r}")
        smap, n_b, k_b = surface._padded_map(True)
        n, k = part.mesh.n_points, len(part.mesh.interpolating)
        out = jax.eval_shape(
            evaluate_map,
            smap,
            jax.ShapeDtypeStruct((n_b, 2), real),
            jax.ShapeDtypeStruct((k_b,), real),
            jax.ShapeDtypeStruct((k_b,), real),
        )
        maps.append(smap)
        rows.append(int(out.shape[0]))
        sizes.append((n, k, n_b, k_b, int(surface.n_vertices)))
        rests.append(jax.device_put(_pad_np(np.asarray(part.mesh.points), n_b).astype(real)))
        if parents[i] < 0:
            bindings.append(None)
            continue
        parent = surfaces[parents[i]]
        b = bind_points(part.mesh.points, parent.rest, parent.triangles)
        eye = np.broadcast_to(np.eye(2), (n_b - n, 2, 2))
        bindings.append(
            _BindingArrays(
                jax.device_put(_pad_np(b.vertices, n_b).astype(np.int32)),
                jax.device_put(_pad_np(b.weights, n_b).astype(real)),
                jax.device_put(_pad_np(b.offset, n_b).astype(real)),
                jax.device_put(np.concatenate([b.rest_inverse, eye]).astype(real)),
            )
        )
    return _Geometry(tuple(maps), tuple(bindings), tuple(rests), parents, tuple(sizes)), rows


def _pad_np(a: np.ndarray, rows: int, fill: float = 0.0) -> np.ndarray:
    a = np.asarray(a)
    extra = np.full((rows - a.shape[0],) + a.shape[1:], fill, a.dtype)
    return np.concatenate([a, extra])


def _window_side(n: int, limit: int) -> int:
    """A window side ``n`` rounded up to a size bucket (ratio at most 1.25), at most ``limit``."""
    return min(size_bucket(n, 8, steps=4), limit)


def _padded_renderer(uv, surface: Surface, shape: tuple[int, int], rows: int) -> Renderer:
    """A renderer of ``surface`` textured at ``uv``, into ``shape``, with ``rows`` vertices
    (the padded map's output) and its triangles padded to a size bucket (padded triangles are
    degenerate, never drawn): parts of similar size share one compiled render."""
    tri, layers = np.asarray(surface.triangles), np.asarray(surface.layers)
    m_b = shared_buckets(("puppet render", shape, rows), (len(tri),), steps=8, headroom=1.05)[0]
    r = shared_plan(
        ("puppet", shape, rows, m_b),
        lambda tile: Renderer.build(uv, tri, layers, shape=shape, tile=tile),
    )
    fields = ("triangles", "rest", "key", "by_key", "lo", "hi", "sign", "closed")
    return eqx.tree_at(
        lambda r: tuple(getattr(r, f) for f in fields),
        r,
        tuple(
            jax.device_put(_pad_np(np.asarray(getattr(r, f)), rows if f == "rest" else m_b))
            for f in fields
        ),
    )


def _padded_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``image`` padded to a size bucket by repeating its last row and column, where that
    changes no sample: every texture coordinate ``uv`` lies on the picture (a triangle's
    samples stay in its corners' hull). Else the picture as it is."""
    h, w = image.shape[:2]
    lo, hi = uv.min(0), uv.max(0)
    if lo.min() < -0.5 or hi[0] > w - 0.5 or hi[1] > h - 0.5:
        return image
    hb, wb = size_bucket(h, 8, steps=4), size_bucket(w, 8, steps=4)
    return np.pad(image, ((0, hb - h), (0, wb - w), (0, 0)), mode="edge")


class PuppetProgram(eqx.Module):
    """Everything a puppet frame needs besides the poses, as data: per part its padded surface
    map, binding, renderer and picture, and the window, opacity, clip and visibility of every
    part (arrays). Build once (:meth:`build`), call per frame.

    Nothing about the puppet's structure is compiled in: a frame runs one compiled step per
    part (surface, binding, render; keyed only by the part's size buckets and window shape,
    so parts and puppets of similar size share them) and one compiled composite over the
    stack of the parts' windows, in a draw order given as data. Reordering, binding, hiding
    or clipping a part compiles nothing new (a new binding at most its small placement step).

    Attributes:
        windows: per part, the canvas box ``(x0, y0, x1, y1)`` that holds it (static).
        origins: ``(P, 2)`` the top-left canvas pixel ``(x, y)`` of each part's render window
            (the box rounded up to a size bucket, kept on the canvas).
        opacity, clips, visible: ``(P,)`` arrays (a clip is a part index, ``-1`` none).
        stack: ``(Hs, Ws)`` the common window shape of the composite's stack of layers.
        slot_part, part_slot: ``(P,)`` which part each slot of that stack holds (the parts
            sorted by window shape), and each part's slot.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part, Puppet, PuppetProgram
        >>> mesh = ControlMesh([[1, 1], [10, 1], [10, 10], [1, 10]], [[0, 1, 2], [0, 2, 3]])
        >>> red = np.zeros((12, 12, 4)); red[..., 0] = red[..., 3] = 1
        >>> puppet = Puppet([Part("a", mesh, red)], (12, 12), levels=1)
        >>> program = PuppetProgram.build(puppet)
        >>> frame = program.frame(*program.rest_pose(), order=[0])
        >>> frame.shape, float(frame[5, 5, 0]), float(frame[0, 0, 3])
        ((12, 12, 4), 1.0, 0.0)
    """

    maps: tuple[SurfaceMap, ...]
    bindings: tuple[_BindingArrays | None, ...]
    pad_rest: tuple[jax.Array, ...]
    renderers: tuple[Renderer, ...]
    images: tuple[jax.Array, ...]
    rest_points: tuple[jax.Array, ...]
    rest_tension: tuple[jax.Array, ...]
    rest_normal: tuple[jax.Array, ...]
    origins: jax.Array
    opacity: jax.Array
    clips: jax.Array
    visible: jax.Array
    slot_part: jax.Array
    part_slot: jax.Array
    part_origins: tuple[jax.Array, ...]
    parents: tuple[int, ...] = eqx.field(static=True)
    sizes: tuple[tuple[int, int, int, int, int], ...] = eqx.field(static=True)
    drawn: tuple[bool, ...] = eqx.field(static=True)
    shape: tuple[int, int] = eqx.field(static=True)
    windows: tuple[tuple[int, int, int, int], ...] = eqx.field(static=True)
    stack: tuple[int, int] = eqx.field(static=True)
    slots: tuple[int, ...] = eqx.field(static=True)

    @classmethod
    def build(
        cls,
        puppet: Puppet,
        *,
        surfaces: Sequence[Surface] | None = None,
        windows: Sequence[tuple[int, int, int, int]] | None = None,
    ) -> PuppetProgram:
        """Set up ``puppet`` (host work: surfaces, renderers, bindings).

        ``windows``: per part, the canvas box ``(x0, y0, x1, y1)`` it is drawn in (default
        the whole canvas); the part renders into that box rounded up to a size bucket (kept
        on the canvas), so a box must hold every pose it will render (:func:`puppet_windows`
        finds the boxes of a film). Smaller boxes shade fewer pixels.
        """
        if not isinstance(puppet, Puppet):
            raise DiffffdError(f"`puppet` must be a diffffd.Puppet; got {type(puppet).__name__}.")
        if surfaces is None:
            surfaces = [Surface(p.mesh, levels=puppet.levels) for p in puppet.parts]
        return cls._assemble(puppet, surfaces, _geometry(puppet, surfaces), windows)

    @classmethod
    def _assemble(cls, puppet, surfaces, geometry, windows) -> PuppetProgram:
        geo, rows = geometry
        parts = puppet.parts
        h, w = puppet.shape
        windows = tuple((0, 0, w, h) for _ in parts) if windows is None else tuple(windows)
        windows = tuple(tuple(int(v) for v in box) for box in windows)
        real = jnp.result_type(float)
        renderers, images, origins = [], [], []
        for part, surface, box, n_rows in zip(parts, surfaces, windows, rows, strict=True):
            x0, y0, x1, y1 = box
            if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
                raise DiffffdError(
                    f"the window {box} of part {part.name!r} is not a box on the {w} x {h} "
                    "canvas; give (x0, y0, x1, y1) with 0 <= x0 < x1 <= W, 0 <= y0 < y1 <= H."
                )
            hb, wb = _window_side(y1 - y0, h), _window_side(x1 - x0, w)
            origins.append((min(x0, w - wb), min(y0, h - hb)))
            uv = np.asarray(surface.rest) - np.asarray(part.offset, np.float64)
            renderers.append(_padded_renderer(uv, surface, (hb, wb), n_rows))
            images.append(jax.device_put(_padded_image(np.asarray(part.image), uv)))
        clips = [-1 if p.clip is None else puppet.index(p.clip) for p in parts]
        drawn = {i for i, p in enumerate(parts) if p.visible}
        drawn |= {clips[i] for i in drawn if clips[i] >= 0}
        # The composite's stack holds the parts sorted by window shape (a canonical order:
        # reordering parts does not change its compiled shapes); which part is in which
        # slot is data.
        slots = sorted(range(len(parts)), key=lambda i: (renderers[i].shape, i))
        return cls(
            maps=geo.maps,
            bindings=geo.bindings,
            pad_rest=geo.pad_rest,
            renderers=tuple(renderers),
            images=tuple(images),
            rest_points=tuple(jnp.asarray(p.mesh.points, real) for p in parts),
            rest_tension=tuple(jnp.asarray(p.mesh.tension, real) for p in parts),
            rest_normal=tuple(jnp.asarray(p.mesh.normal, real) for p in parts),
            origins=jax.device_put(np.asarray(origins, np.int32).reshape(-1, 2)),
            opacity=jax.device_put(np.asarray([p.opacity for p in parts], real)),
            clips=jax.device_put(np.asarray(clips, np.int32)),
            visible=jax.device_put(np.asarray([p.visible for p in parts], bool)),
            slot_part=jax.device_put(np.asarray(slots, np.int32)),
            part_slot=jax.device_put(np.argsort(slots).astype(np.int32)),
            part_origins=tuple(jax.device_put(np.asarray(o, np.int32)) for o in origins),
            parents=geo.parents,
            sizes=geo.sizes,
            drawn=tuple(i in drawn for i in range(len(parts))),
            shape=puppet.shape,
            windows=windows,
            stack=(max(r.shape[0] for r in renderers), max(r.shape[1] for r in renderers)),
            slots=tuple(slots),
        )

    def rest_pose(self) -> tuple[tuple[jax.Array, ...], ...]:
        """``(points, tension, normal)``, each a tuple with one array per part: the rest."""
        return self.rest_points, self.rest_tension, self.rest_normal

    def control_points(self, points: Sequence[Any], tension: Sequence[Any], normal: Sequence[Any]):
        """Per part: the effective control points (bound parts placed on their parents) and
        the finest positions, parents first (JAX, differentiable in every input).

        ``points[i]`` is part ``i``'s own pose (canvas pixels); returns two tuples of arrays.
        """
        ctrl, fine = _placed(self, points, tension, normal)
        return (
            tuple(c[: s[0]] for c, s in zip(ctrl, self.sizes, strict=True)),
            tuple(f[: s[4]] for f, s in zip(fine, self.sizes, strict=True)),
        )

    def render_part(self, i: int, positions: Any, *, antialias: bool | int = 1) -> jax.Array:
        """Part ``i`` deformed to its finest ``positions`` ``(N, 2)``, straight RGBA
        ``(H, W, 4)`` on the canvas (transparent outside its window; no opacity or clip)."""
        s = self._window_render(i, positions, antialias)
        return _on_canvas(_fit_to(s, self.stack), self.part_origins[i], self.shape)

    def _window_render(self, i: int, positions: Any, antialias) -> jax.Array:
        x = positions if isinstance(positions, jax.Array) else jnp.asarray(positions)
        x = _pad_rows(x, self.renderers[i].rest.shape[0], 0.0)
        return _shifted_render(
            self.renderers[i], x, self.images[i], self.part_origins[i], antialias
        )

    def layers(self, positions: Sequence[Any], *, antialias: int = 1) -> jax.Array:
        """The premultiplied RGBA ``(P, H, W, 4)`` of every part as drawn (opacity and clip
        applied; hidden parts zero) for finest ``positions`` (one array per part)."""
        dtype = jnp.result_type(*(jnp.asarray(p).dtype for p in positions), jnp.float32)
        straight = [
            self._window_render(i, positions[i], antialias)
            if self.drawn[i]
            else _zeros(self.renderers[i].shape + (4,), jnp.dtype(dtype))
            for i in range(len(self.maps))
        ]
        return _canvas_layers(tuple(straight[i] for i in self.slots), self._data(), self.shape)

    def _data(self) -> tuple[jax.Array, ...]:
        return (
            self.origins,
            self.opacity,
            self.clips,
            self.visible,
            self.slot_part,
            self.part_slot,
        )

    def frame(self, points, tension, normal, *, order, background=None, antialias=1) -> jax.Array:
        """One frame ``(H, W, 4)`` (straight alpha) of a pose (one array per part of points,
        tensions, normals) drawn in ``order`` (part indices, bottom first), over
        ``background`` (``None``: transparent; else 4 straight RGBA values)."""
        dtype = jnp.result_type(float)
        bg = np.zeros(4) if background is None else np.asarray(background, np.float64)
        return _frame_one(
            self,
            (points, tension, normal),
            jax.device_put(np.asarray(order, np.int32)),
            jax.device_put(bg.astype(dtype)),
            _samples(antialias),
        )


def _shifted_render(renderer, x, image, origin, antialias):
    """``renderer`` of finest positions ``x`` (canvas pixels) in its window at ``origin``."""
    if isinstance(x, jax.core.Tracer):
        return render_unchecked(renderer, x - origin.astype(x.dtype), image, antialias=antialias)
    return _shifted_render_jit(renderer, x, image, origin, _samples(antialias))


@functools.partial(jax.jit, static_argnames=("k",))
def _shifted_render_jit(renderer, x, image, origin, k):
    return render_unchecked(renderer, x - origin.astype(x.dtype), image, antialias=k)


def _fit_to(s: jax.Array, stack: tuple[int, int]) -> jax.Array:
    """A window's image padded (transparent) to the stack's window shape."""
    return jnp.pad(s, ((0, stack[0] - s.shape[0]), (0, stack[1] - s.shape[1]), (0, 0)))


def _on_canvas(s: jax.Array, origin: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """A window's image ``(Hs, Ws, C)`` at ``origin`` ``(x, y)`` on a zero canvas ``shape``
    (padded by the window, so any window fits, and cut back)."""
    h, w = shape
    canvas = jnp.zeros((h + s.shape[0], w + s.shape[1], s.shape[2]), s.dtype)
    zero = jnp.zeros((), origin.dtype)
    return jax.lax.dynamic_update_slice(canvas, s, (origin[1], origin[0], zero))[:h, :w]


def _placed(geo, points, tension, normal) -> tuple[list, list]:
    """Padded control points and finest positions of every part, parents first (traced)."""
    n = len(geo.maps)
    ctrl: list[Any] = [None] * n
    fine: list[Any] = [None] * n
    for i in _eval_order(geo.parents):
        _, _, n_b, k_b, _ = geo.sizes[i]
        p = points[i] if isinstance(points[i], jax.Array) else np.asarray(points[i])
        dtype = p.dtype if jnp.issubdtype(p.dtype, jnp.floating) else jnp.result_type(float)
        p = _pad_rows(_as(p, dtype), n_b, 0.0)
        if geo.parents[i] >= 0:
            p = _place_one(geo.bindings[i], fine[geo.parents[i]], p, geo.pad_rest[i])
        t = _pad_rows(_as(tension[i], dtype), k_b, 1.0)
        a = _pad_rows(_as(normal[i], dtype), k_b, 0.0)
        ctrl[i] = p
        fine[i] = _evaluate_jit()(geo.maps[i], p, t, a)
    return ctrl, fine


def _place(binding, parent_fine, points, rest):
    """A bound part's control points: its spots on the parent plus its own offset."""
    return bound_points(binding, parent_fine) + (points - rest.astype(points.dtype))


_place_one = jax.jit(_place)


def _as(x, dtype):
    """``x`` in ``dtype``: a host cast for concrete arrays (no eager XLA op per shape)."""
    if isinstance(x, jax.core.Tracer) or (isinstance(x, jax.Array) and x.dtype == dtype):
        return x if x.dtype == dtype else x.astype(dtype)
    return jax.device_put(np.asarray(x, dtype))


def _groups(layers) -> list[tuple[int, jax.Array]]:
    """The window images (in slot order: sorted by shape) as stacks of equal shape, each with
    the slot of its first image."""
    out, start = [], 0
    while start < len(layers):
        end = start
        while end < len(layers) and layers[end].shape == layers[start].shape:
            end += 1
        out.append((start, jnp.stack(layers[start:end])))
        start = end
    return out


def _group_of(groups) -> jax.Array:
    """The group of every slot, as an array (to switch on a slot that is data)."""
    return jnp.asarray(sum(([g] * len(x) for g, (_, x) in enumerate(groups)), []), jnp.int32)


def _drawn(groups, view: Any) -> list[tuple[int, jax.Array]]:
    """Premultiplied RGBA of the parts' straight window renders (``groups``, see
    :func:`_groups`) as drawn: times the opacity, times the clip part's alpha (placed from its
    window into this one), zero where hidden. Slot ``j`` holds part ``view.slot_part[j]``
    (part ``i`` is in slot ``view.part_slot[i]``); all of it data."""
    h, w = view.shape
    origins, clips = view.origins, view.clips
    group_of = _group_of(groups)

    def clip_canvas(c, dtype):
        """Part ``c``'s alpha on the canvas (a switch over the groups of its slot)."""
        slot = view.part_slot[c]

        def place(start, stack):
            def branch(slot):
                alpha = stack[slot - start, ..., 3].astype(dtype)
                return jax.lax.dynamic_update_slice(
                    jnp.zeros((h, w), dtype), alpha, (origins[c, 1], origins[c, 0])
                )

            return branch

        return jax.lax.switch(group_of[slot], [place(*g) for g in groups], slot)

    out = []
    for start, stack in groups:
        _, hs, ws, _ = stack.shape
        pre = []
        for local in range(stack.shape[0]):
            i = view.slot_part[start + local]
            s = stack[local]
            a = s[..., 3:] * view.opacity[i].astype(s.dtype)

            def clipped(a, i=i, hs=hs, ws=ws):
                win = jax.lax.dynamic_slice(
                    clip_canvas(clips[i], a.dtype), (origins[i, 1], origins[i, 0]), (hs, ws)
                )
                return a * win[..., None]

            a = jax.lax.cond(clips[i] >= 0, clipped, lambda a: a, a)
            a = jnp.where(view.visible[i], a, jnp.zeros((), a.dtype))
            pre.append(jnp.concatenate([s[..., :3] * a, a], axis=-1))
        out.append((start, jnp.stack(pre)))
    return out


def composite(layers: jax.Array, order: jax.Array, background: jax.Array) -> jax.Array:
    """Premultiplied ``layers`` ``(P, H, W, 4)`` composited bottom first in ``order`` over a
    straight-alpha ``background`` (4 values); returns straight RGBA ``(H, W, 4)``."""
    bg = jnp.concatenate([background[:3] * background[3:], background[3:]]).astype(layers.dtype)
    out = jnp.broadcast_to(bg, layers.shape[1:])

    def over(j, acc):
        src = layers[order[j]]
        return src + (1.0 - src[..., 3:]) * acc

    out = jax.lax.fori_loop(0, order.shape[0], over, out)
    return _straight(out)


def _straight(out: jax.Array) -> jax.Array:
    a = out[..., 3:]
    ok = a > 0
    colour = jnp.where(ok, out[..., :3] / jnp.where(ok, a, 1.0), 0.0)
    return jnp.concatenate([colour, a], axis=-1)


# The side of the blocks the composite steps over, in pixels (measured on the puppet of
# experiments/bench_puppet.py: 16 and 64 are no faster).
_COMPOSITE_TILE = 32


def _composite_windows(pre, view, order, background, tile: int = _COMPOSITE_TILE) -> jax.Array:
    """:func:`composite` of premultiplied window layers ``pre`` (see :func:`_drawn`): each
    step of the draw order composites its part "over" inside its own window only.

    Every window is cut into ``tile x tile`` blocks (the last ones padded with transparency,
    which "over" leaves exactly as it is: ``0 + (1 - 0) acc``), and a step composites its
    part's blocks one after the other. Every update has the one block shape, so the canvas
    (padded by a block, cut at the end) is updated in place: no branch over window shapes
    (which copied the whole canvas in and out of the branch at every step)."""
    t = tile
    h, w = view.shape
    dtype = pre[0][1].dtype
    bg = jnp.concatenate([background[:3] * background[3:], background[3:]]).astype(dtype)
    out = jnp.broadcast_to(bg, (h + t, w + t, 4))
    blocks, first, across, count = [], [], [], []
    for _, stack in pre:
        n, hs, ws, _ = stack.shape
        ny, nx = -(-hs // t), -(-ws // t)
        padded = jnp.pad(stack, ((0, 0), (0, ny * t - hs), (0, nx * t - ws), (0, 0)))
        padded = padded.reshape(n, ny, t, nx, t, 4).transpose(0, 1, 3, 2, 4, 5)
        for _ in range(n):  # per slot: its first block, blocks per row, blocks
            first.append(sum(count))
            across.append(nx)
            count.append(ny * nx)
        blocks.append(padded.reshape(n * ny * nx, t, t, 4))
    blocks = jnp.concatenate(blocks)
    first, across, count = (jnp.asarray(np.asarray(v, np.int32)) for v in (first, across, count))
    origins = view.origins
    zero = jnp.zeros((), origins.dtype)

    def step(j, acc):
        i = order[j]
        s = view.part_slot[i]
        b0, nx = first[s], across[s]

        def block(m, acc):
            src = jax.lax.dynamic_index_in_dim(blocks, b0 + m, keepdims=False)
            at = (origins[i, 1] + (m // nx) * t, origins[i, 0] + (m % nx) * t, zero)
            win = jax.lax.dynamic_slice(acc, at, (t, t, 4))
            return jax.lax.dynamic_update_slice(acc, src + (1.0 - src[..., 3:]) * win, at)

        return jax.lax.fori_loop(0, count[s], block, acc)

    out = jax.lax.fori_loop(0, order.shape[0], step, out)
    return _straight(out[:h, :w])


# -- the compiled steps: one per part's size buckets, one composite per stack of windows ------
# Frames are stepped one by one from Python (a few dispatches per part and frame, small next
# to a frame's work), so no compiled step depends on the batch size or on the puppet.


@functools.partial(jax.jit, static_argnames=("shape",))
def _composite_one(layers, program_data, order, background, shape):
    view = _CompositeView(*program_data, shape)
    return _composite_windows(_drawn(_groups(layers), view), view, order, background)


@functools.partial(jax.jit, static_argnames=("shape",))
def _canvas_layers(layers, program_data, shape):
    view = _CompositeView(*program_data, shape)
    slots = []
    for start, stack in _drawn(_groups(layers), view):
        for local in range(stack.shape[0]):
            origin = view.origins[view.slot_part[start + local]]
            slots.append(_on_canvas(stack[local], origin, shape))
    return jnp.stack(slots)[view.part_slot]


class _CompositeView(NamedTuple):
    origins: Any
    opacity: Any
    clips: Any
    visible: Any
    slot_part: Any
    part_slot: Any
    shape: tuple[int, int]


def _fine_one(geo, points, tension, normal) -> list:
    """Padded finest positions ``(R, 2)`` of every part for one pose (per part ``(n, 2)``,
    ``(k,)``, ``(k,)`` host arrays), one compiled step per part's size buckets."""
    dtype = jnp.result_type(float)
    fine: list[Any] = [None] * len(geo.maps)
    for i in _eval_order(geo.parents):
        _, _, n_b, k_b, _ = geo.sizes[i]
        p = _pad_host(points[i], n_b, 0.0, dtype)
        if geo.parents[i] >= 0:
            p = _place_one(geo.bindings[i], fine[geo.parents[i]], p, geo.pad_rest[i])
        t, a = _pad_host(tension[i], k_b, 1.0, dtype), _pad_host(normal[i], k_b, 0.0, dtype)
        fine[i] = _evaluate_jit()(geo.maps[i], p, t, a)
    return fine


def _pad_host(x, rows: int, fill: float, dtype) -> jax.Array:
    x = np.asarray(x, dtype)
    extra = np.full((rows - x.shape[0],) + x.shape[1:], fill, dtype)
    return jax.device_put(np.concatenate([x, extra]))


def _frame_one(program: PuppetProgram, pose, order, background, k: int) -> jax.Array:
    """One frame ``(H, W, 4)`` (a device array, not waited for) of one pose (``pose``:
    points, tensions, normals, each a list per part of host arrays) drawn in ``order``."""
    fine = _fine_one(program, *pose)
    layers = _slot_layers(program, fine, lambda r, x, img, o: _shifted_render_jit(r, x, img, o, k))
    return _composite_one(layers, program._data(), order, background, program.shape)


def _slot_layers(program: PuppetProgram, fine, render, batch: tuple[int, ...] = ()) -> tuple:
    """Every part's window drawn by ``render(renderer, positions, image, origin)`` (zeros
    for a part not drawn; ``batch``: leading frame axes), in the composite's slot order."""
    zero = jnp.dtype(jnp.result_type(float))
    layers = tuple(
        render(r, x, img, o) if drawn else _zeros((*batch, *r.shape, 4), zero)
        for r, x, img, o, drawn in zip(
            program.renderers,
            fine,
            program.images,
            program.part_origins,
            program.drawn,
            strict=True,
        )
    )
    return tuple(layers[i] for i in program.slots)


# Films: each compiled step mapped (lax.map: a loop inside one program; vmapped gathers and
# scatters are slower on the CPU) over a batch of frames (``RenderSettings.batch_size``,
# the last batch padded by repeating its last frame), so a frame costs a few dispatches per part
# and batch instead of per frame. Used for films of at least two batches; shorter ones step
# frame by frame (no compile for the batch size).


@jax.jit
def _fine_batch(surface_map, points, tension, normal):
    return jax.lax.map(lambda a: evaluate_map(surface_map, *a), (points, tension, normal))


@jax.jit
def _place_batch(binding, parent_fine, points, rest):
    return jax.lax.map(lambda a: _place(binding, *a, rest), (parent_fine, points))


@functools.partial(jax.jit, static_argnames=("k",))
def _render_batch(renderer, x, image, origin, k):
    def one(xx):
        return render_unchecked(renderer, xx - origin.astype(xx.dtype), image, antialias=k)

    return jax.lax.map(one, x)


@functools.partial(jax.jit, static_argnames=("shape",))
def _composite_batch(layers, program_data, orders, background, shape):
    view = _CompositeView(*program_data, shape)

    def one(frame_layers, order):
        return _composite_windows(_drawn(_groups(frame_layers), view), view, order, background)

    return jax.lax.map(lambda a: one(*a), (layers, orders))


def _frames_batch(program: PuppetProgram, poses, orders, background, k: int) -> jax.Array:
    """Frames ``(B, H, W, 4)`` (a device array) of ``B`` poses: ``poses`` is (points,
    tensions, normals), each a list per part of host arrays ``(B, ...)``; ``orders (B, P)``."""
    dtype = jnp.result_type(float)
    points, tension, normal = poses
    fine: list[Any] = [None] * len(program.maps)
    for i in _eval_order(program.parents):
        _, _, n_b, k_b, _ = program.sizes[i]
        p = _pad_batch(points[i], n_b, 0.0, dtype)
        if program.parents[i] >= 0:
            p = _place_batch(program.bindings[i], fine[program.parents[i]], p, program.pad_rest[i])
        t = _pad_batch(tension[i], k_b, 1.0, dtype)
        a = _pad_batch(normal[i], k_b, 0.0, dtype)
        fine[i] = _fine_batch(program.maps[i], p, t, a)
    render = functools.partial(_render_batch, k=k)
    layers = _slot_layers(program, fine, render, (len(orders),))
    orders = jax.device_put(np.asarray(orders, np.int32))
    return _composite_batch(layers, program._data(), orders, background, program.shape)


def _pad_batch(x, rows: int, fill: float, dtype) -> jax.Array:
    """Host ``(B, n, ...)`` padded along axis 1 to ``rows`` rows of ``fill``, on the device."""
    x = np.asarray(x, dtype)
    extra = np.full((x.shape[0], rows - x.shape[1]) + x.shape[2:], fill, dtype)
    return jax.device_put(np.concatenate([x, extra], axis=1))


@functools.lru_cache(maxsize=64)
def _zeros(shape: tuple[int, ...], dtype) -> jax.Array:
    return jax.device_put(np.zeros(shape, dtype))


def puppet_windows(program: PuppetProgram, poses: Sequence[Any]) -> tuple[tuple[int, ...], ...]:
    """Per part, the canvas box ``(x0, y0, x1, y1)`` that holds its finest mesh in every
    pose of ``poses`` (one :class:`~diffffd.PoseBatch` per part, bound parts placed on their
    parents), one pixel of margin, cut to the canvas (for :meth:`PuppetProgram.build`)."""
    return _boxes(program, poses, program.shape)


def _boxes(geo, poses: Sequence[Any], shape: tuple[int, int]) -> tuple[tuple[int, ...], ...]:
    h, w = shape
    n = len(np.asarray(poses[0].points))
    lo = np.full((len(poses), 2), np.inf)
    hi = np.full((len(poses), 2), -np.inf)
    fields = [[np.asarray(getattr(pb, f)) for pb in poses] for f in ("points", "tension", "normal")]
    for j in range(n):
        fine = _fine_one(geo, *([x[j] for x in field] for field in fields))
        for i, x in enumerate(fine):
            x = np.asarray(x)[: geo.sizes[i][4]]
            x = x[np.isfinite(x).all(1)]
            if len(x):
                lo[i] = np.minimum(lo[i], x.min(0))
                hi[i] = np.maximum(hi[i], x.max(0))
    boxes = []
    for a, b in zip(lo, hi, strict=True):
        if not np.isfinite(a).all():
            boxes.append((0, 0, 1, 1))
            continue
        a, b = np.floor(a) - 1, np.ceil(b) + 2
        x0, y0 = int(np.clip(a[0], 0, w - 1)), int(np.clip(a[1], 0, h - 1))
        x1, y1 = int(np.clip(b[0], x0 + 1, w)), int(np.clip(b[1], y0 + 1, h))
        boxes.append((x0, y0, x1, y1))
    return tuple(boxes)


def puppet_program_for(puppet: Puppet, poses: Sequence[Any]) -> PuppetProgram:
    """A :class:`PuppetProgram` of ``puppet`` whose parts are drawn only in the boxes their
    ``poses`` (one :class:`~diffffd.PoseBatch` per part) reach (:func:`puppet_windows`)."""
    surfaces = [Surface(p.mesh, levels=puppet.levels) for p in puppet.parts]
    geometry = _geometry(puppet, surfaces)
    windows = _boxes(geometry[0], poses, puppet.shape)
    return PuppetProgram._assemble(puppet, surfaces, geometry, windows)


def _background_rgba(background: Any) -> tuple[np.ndarray, bool]:
    """Straight RGBA of a background setting, and whether it is opaque."""
    if background is None:
        return np.zeros(4), False
    if isinstance(background, str) or (isinstance(background, np.ndarray) and background.ndim > 1):
        raise ImageError(
            "a puppet's background must be a colour (1, 3 or 4 values in [0, 1]) or none; a "
            "backdrop image ('source') is for one-picture scenes."
        )
    v = np.atleast_1d(np.asarray(background, np.float64))
    if v.size == 1:
        v = np.repeat(v, 3)
    if v.size == 2:
        v = np.array([v[0], v[0], v[0], v[1]])
    if v.size == 3:
        v = np.append(v, 1.0)
    if v.size != 4:
        raise ImageError(f"a puppet's background needs 1 to 4 values; got {v.size}.")
    return v, bool(v[3] >= 1.0)


def render_puppet(
    puppet: Puppet,
    times: Any = None,
    *,
    render: Any = None,
    program: PuppetProgram | None = None,
    method: str | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """The frames of ``puppet`` at ``times`` (default its playback's,
    :func:`~diffffd._puppet.puppet_times`), as ``(index, frame)`` pairs: each part's poses
    interpolated (``method``, default the playback's), bound parts on their parents, the
    draw order of each time. Frames are ``(H, W, 3)`` over an opaque background, else
    ``(H, W, 4)`` straight RGBA; ``render`` is a :class:`~diffffd.RenderSettings` (background,
    antialias, batch size).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part, Pose, Puppet, render_puppet
        >>> mesh = ControlMesh([[1, 1], [8, 1], [8, 8], [1, 8]], [[0, 1, 2], [0, 2, 3]])
        >>> part = Part("a", mesh, np.ones((10, 10)), poses=[Pose(time=0.0),
        ...                                                  Pose(mesh.points + 1, time=1.0)])
        >>> frames = dict(render_puppet(Puppet([part], (10, 10), levels=1), [0.0, 1.0]))
        >>> frames[1].shape, float(frames[0][4, 4, 3]), float(frames[0][0, 0, 3])
        ((10, 10, 4), 1.0, 0.0)
    """
    from diffffd._animate import RenderSettings

    render = RenderSettings() if render is None else render
    pb = puppet.playback or Playback()
    method = pb.method if method is None else method
    t = puppet_times(puppet) if times is None else np.atleast_1d(np.asarray(times, np.float64))
    bg, opaque = _background_rgba(render.background)
    if render.shape is not None and tuple(render.shape[:2]) != puppet.shape:
        raise ImageError(
            f"a puppet renders at its canvas shape {puppet.shape}; got {render.shape}."
        )
    poses = [part_poses(p, t, method) for p in puppet.parts]
    program = puppet_program_for(puppet, poses) if program is None else program
    orders = np.array([puppet.order_at(float(x)) for x in t], np.int32)
    return _frames(program, poses, orders, bg, opaque, render)


def _frames(program, poses, orders, bg, opaque, render) -> Iterator[tuple[int, np.ndarray]]:
    """The frames, dispatched ``render.batch_size`` at a time (then fetched in order)."""
    dtype = jnp.result_type(float)
    n, batch = len(orders), render.batch_size
    k = _samples(render.antialias)
    bgj = jax.device_put(np.asarray(bg, dtype))
    fields = [[np.asarray(getattr(pb, f)) for pb in poses] for f in ("points", "tension", "normal")]
    if n >= 2 * batch > 2:  # a film: batches of frames (see _frames_batch)
        for s in range(0, n, batch):
            sel = list(range(s, min(s + batch, n)))
            pick = sel + [sel[-1]] * (batch - len(sel))  # the last batch padded
            pose = [[x[pick] for x in field] for field in fields]
            out = np.asarray(_frames_batch(program, pose, orders[pick], bgj, k))
            for m, j in enumerate(sel):
                yield int(j), (out[m][..., :3] if opaque else out[m])
        return
    for s in range(0, n, batch):
        sel = range(s, min(s + batch, n))
        out = [
            _frame_one(
                program,
                [[x[j] for x in field] for field in fields],
                jax.device_put(np.asarray(orders[j], np.int32)),
                bgj,
                k,
            )
            for j in sel
        ]
        for j, frame in zip(sel, out, strict=True):
            frame = np.asarray(frame)
            yield int(j), (frame[..., :3] if opaque else frame)
