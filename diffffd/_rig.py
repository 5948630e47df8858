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
draws into a box of the canvas (:func:`puppet_windows`: for a film, the box its poses reach;
by default the whole canvas), so a small part shades only its own pixels; in a frame each
step of the draw order composites its part inside that box only (a switch over the parts).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from diffffd._errors import DiffffdError, ImageError
from diffffd._locate import locate_points
from diffffd._puppet import Puppet, part_poses, puppet_times
from diffffd._render import Renderer, _samples
from diffffd._scene import Playback
from diffffd._surface import Surface, SurfaceMap, evaluate_map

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


class PuppetProgram(eqx.Module):
    """Everything a puppet frame needs besides the poses: per part its surface map,
    renderer, picture and binding (device arrays), and the static parent, clip, visibility
    and opacity of every part. Build once (:meth:`build`), call per frame.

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
    renderers: tuple[Renderer, ...]
    images: tuple[jax.Array, ...]
    bindings: tuple[_BindingArrays | None, ...]
    rest_points: tuple[jax.Array, ...]
    rest_tension: tuple[jax.Array, ...]
    rest_normal: tuple[jax.Array, ...]
    parents: tuple[int, ...] = eqx.field(static=True)
    clips: tuple[int, ...] = eqx.field(static=True)
    visible: tuple[bool, ...] = eqx.field(static=True)
    opacity: tuple[float, ...] = eqx.field(static=True)
    shape: tuple[int, int] = eqx.field(static=True)
    windows: tuple[tuple[int, int, int, int], ...] = eqx.field(static=True)

    @classmethod
    def build(
        cls,
        puppet: Puppet,
        *,
        surfaces: Sequence[Surface] | None = None,
        windows: Sequence[tuple[int, int, int, int]] | None = None,
    ) -> PuppetProgram:
        """Set up ``puppet`` (host work: surfaces, renderers, bindings).

        ``windows``: per part, the canvas box ``(x0, y0, x1, y1)`` its renderer draws into
        (default the whole canvas); pixels of a part outside its box are not drawn, so a box
        must hold every pose it will render (:func:`puppet_windows` finds the boxes of a
        film). Smaller boxes shade fewer pixels.
        """
        if not isinstance(puppet, Puppet):
            raise DiffffdError(f"`puppet` must be a diffffd.Puppet; got {type(puppet).__name__}.")
        parts = puppet.parts
        if surfaces is None:
            surfaces = [Surface(p.mesh, levels=puppet.levels) for p in parts]
        parents = tuple(-1 if p.parent is None else puppet.index(p.parent) for p in parts)
        clips = tuple(-1 if p.clip is None else puppet.index(p.clip) for p in parts)
        real = jnp.result_type(float)
        h, w = puppet.shape
        windows = tuple((0, 0, w, h) for _ in parts) if windows is None else tuple(windows)
        maps, renderers, bindings = [], [], []
        for i, (part, surface) in enumerate(zip(parts, surfaces, strict=True)):
            surface.check_rest(f"rendering part {part.name!r}")
            maps.append(surface.surface_map())
            uv = np.asarray(surface.rest) - np.asarray(part.offset, np.float64)
            x0, y0, x1, y1 = windows[i]
            renderers.append(
                Renderer.build(uv, surface.triangles, surface.layers, shape=(y1 - y0, x1 - x0))
            )
            if parents[i] < 0:
                bindings.append(None)
                continue
            parent = surfaces[parents[i]]
            b = bind_points(part.mesh.points, parent.rest, parent.triangles)
            bindings.append(
                _BindingArrays(
                    jnp.asarray(b.vertices, jnp.int32),
                    jnp.asarray(b.weights, real),
                    jnp.asarray(b.offset, real),
                    jnp.asarray(b.rest_inverse, real),
                )
            )
        return cls(
            maps=tuple(maps),
            renderers=tuple(renderers),
            images=tuple(jnp.asarray(p.image) for p in parts),
            bindings=tuple(bindings),
            rest_points=tuple(jnp.asarray(p.mesh.points, real) for p in parts),
            rest_tension=tuple(jnp.asarray(p.mesh.tension, real) for p in parts),
            rest_normal=tuple(jnp.asarray(p.mesh.normal, real) for p in parts),
            parents=parents,
            clips=clips,
            visible=tuple(p.visible for p in parts),
            opacity=tuple(p.opacity for p in parts),
            shape=puppet.shape,
            windows=tuple(tuple(int(v) for v in box) for box in windows),
        )

    def rest_pose(self) -> tuple[tuple[jax.Array, ...], ...]:
        """``(points, tension, normal)``, each a tuple with one array per part: the rest."""
        return self.rest_points, self.rest_tension, self.rest_normal

    def control_points(self, points: Sequence[Any], tension: Sequence[Any], normal: Sequence[Any]):
        """Per part: the effective control points (bound parts placed on their parents) and
        the finest positions, parents first (JAX, differentiable in every input).

        ``points[i]`` is part ``i``'s own pose (canvas pixels); returns two tuples of arrays.
        """
        n = len(self.maps)
        ctrl: list[Any] = [None] * n
        fine: list[Any] = [None] * n
        for i in _eval_order(self.parents):
            p = jnp.asarray(points[i])
            if self.parents[i] >= 0:
                p = bound_points(self.bindings[i], fine[self.parents[i]]) + (
                    p - self.rest_points[i].astype(p.dtype)
                )
            ctrl[i] = p
            fine[i] = evaluate_map(
                self.maps[i], p, jnp.asarray(tension[i], p.dtype), jnp.asarray(normal[i], p.dtype)
            )
        return tuple(ctrl), tuple(fine)

    def layers(self, positions: Sequence[Any], *, antialias: int = 1) -> jax.Array:
        """The premultiplied RGBA ``(P, H, W, 4)`` of every part as drawn (opacity and clip
        applied; hidden parts zero) for finest ``positions`` (one array per part)."""
        h, w = self.shape
        need = {i for i, v in enumerate(self.visible) if v}
        need |= {self.clips[i] for i in need if self.clips[i] >= 0}
        straight: dict[int, jax.Array] = {}
        for i in sorted(need):
            x0, y0, x1, y1 = self.windows[i]
            shift = jnp.asarray([x0, y0], positions[i].dtype)
            s = self.renderers[i](positions[i] - shift, self.images[i], antialias=antialias)
            straight[i] = jnp.pad(s, ((y0, h - y1), (x0, w - x1), (0, 0)))
        dtype = jnp.result_type(*(v.dtype for v in straight.values()))
        out = []
        for i in range(len(self.maps)):
            if not self.visible[i]:
                out.append(jnp.zeros((h, w, 4), dtype))
                continue
            s = straight[i]
            a = s[..., 3:] * self.opacity[i]
            if self.clips[i] >= 0:
                a = a * straight[self.clips[i]][..., 3:]
            out.append(jnp.concatenate([s[..., :3] * a, a], axis=-1))
        return jnp.stack(out)

    def frame(self, points, tension, normal, *, order, background=None, antialias=1) -> jax.Array:
        """One frame ``(H, W, 4)`` (straight alpha) of a pose (one array per part of points,
        tensions, normals) drawn in ``order`` (part indices, bottom first), over
        ``background`` (``None``: transparent; else 4 straight RGBA values)."""
        bg = jnp.zeros(4) if background is None else jnp.asarray(background)
        return _frame_jit(
            self,
            tuple(points),
            tuple(tension),
            tuple(normal),
            jnp.asarray(order, jnp.int32),
            bg,
            _samples(antialias),
        )


def composite(layers: jax.Array, order: jax.Array, background: jax.Array) -> jax.Array:
    """Premultiplied ``layers`` ``(P, H, W, 4)`` composited bottom first in ``order`` over a
    straight-alpha ``background`` (4 values); returns straight RGBA ``(H, W, 4)``."""
    bg = jnp.concatenate([background[:3] * background[3:], background[3:]]).astype(layers.dtype)
    out = jnp.broadcast_to(bg, layers.shape[1:])

    def over(j, acc):
        src = layers[order[j]]
        return src + (1.0 - src[..., 3:]) * acc

    out = jax.lax.fori_loop(0, order.shape[0], over, out)
    a = out[..., 3:]
    ok = a > 0
    colour = jnp.where(ok, out[..., :3] / jnp.where(ok, a, 1.0), 0.0)
    return jnp.concatenate([colour, a], axis=-1)


def _reframed(image: jax.Array, source: tuple, target: tuple) -> jax.Array:
    """``image`` drawn in the canvas box ``source`` as seen in the box ``target`` (zero
    outside ``source``); boxes are static ``(x0, y0, x1, y1)``."""
    sx0, sy0, sx1, sy1 = source
    tx0, ty0, tx1, ty1 = target
    out = jnp.zeros((ty1 - ty0, tx1 - tx0, image.shape[-1]), image.dtype)
    x0, y0, x1, y1 = max(sx0, tx0), max(sy0, ty0), min(sx1, tx1), min(sy1, ty1)
    if x1 <= x0 or y1 <= y0:
        return out
    inner = image[y0 - sy0 : y1 - sy0, x0 - sx0 : x1 - sx0]
    return out.at[y0 - ty0 : y1 - ty0, x0 - tx0 : x1 - tx0].set(inner)


def _window_layers(program: PuppetProgram, positions, antialias: int) -> dict[int, jax.Array]:
    """Premultiplied RGBA of every visible part in its own window (opacity and clip
    applied): :meth:`PuppetProgram.layers` without the canvas-sized copies."""
    need = {i for i, v in enumerate(program.visible) if v}
    need |= {program.clips[i] for i in need if program.clips[i] >= 0}
    straight: dict[int, jax.Array] = {}
    for i in sorted(need):
        x0, y0, _, _ = program.windows[i]
        shift = jnp.asarray([x0, y0], positions[i].dtype)
        straight[i] = program.renderers[i](
            positions[i] - shift, program.images[i], antialias=antialias
        )
    out = {}
    for i, visible in enumerate(program.visible):
        if not visible:
            continue
        s = straight[i]
        a = s[..., 3:] * program.opacity[i]
        c = program.clips[i]
        if c >= 0:
            a = a * _reframed(straight[c][..., 3:], program.windows[c], program.windows[i])
        out[i] = jnp.concatenate([s[..., :3] * a, a], axis=-1)
    return out


def _composite_windows(program: PuppetProgram, layers: dict, order, background) -> jax.Array:
    """:func:`composite` of parts drawn in their windows: each step of the draw order is a
    switch over the parts, the chosen part composited "over" inside its own window only."""
    h, w = program.shape
    dtype = next(iter(layers.values())).dtype if layers else background.dtype
    bg = jnp.concatenate([background[:3] * background[3:], background[3:]]).astype(dtype)
    out = jnp.broadcast_to(bg, (h, w, 4))

    def over(i):
        def branch(acc):
            if i not in layers:
                return acc
            x0, y0, x1, y1 = program.windows[i]
            src = layers[i]
            return acc.at[y0:y1, x0:x1].set(src + (1.0 - src[..., 3:]) * acc[y0:y1, x0:x1])

        return branch

    branches = [over(i) for i in range(len(program.visible))]
    for j in range(len(branches)):
        out = jax.lax.switch(order[j], branches, out)
    a = out[..., 3:]
    ok = a > 0
    colour = jnp.where(ok, out[..., :3] / jnp.where(ok, a, 1.0), 0.0)
    return jnp.concatenate([colour, a], axis=-1)


def _frame(program, points, tension, normal, order, background, k):
    _, fine = program.control_points(points, tension, normal)
    return _composite_windows(program, _window_layers(program, fine, k), order, background)


_frame_jit = jax.jit(_frame, static_argnames=("k",))


def _batch(program, points, tension, normal, orders, background, k):
    def one(args):
        p, t, a, o = args
        return _frame(program, p, t, a, o, background, k)

    return jax.lax.map(one, (points, tension, normal, orders))


_batch_jit = jax.jit(_batch, static_argnames=("k",))


def _fine_batch(program, points, tension, normal):
    def one(args):
        return program.control_points(*args)[1]

    return jax.lax.map(one, (points, tension, normal))


_fine_batch_jit = jax.jit(_fine_batch)


def puppet_windows(program: PuppetProgram, poses: Sequence[Any]) -> tuple[tuple[int, ...], ...]:
    """Per part, the canvas box ``(x0, y0, x1, y1)`` that holds its finest mesh in every
    pose of ``poses`` (one :class:`~diffffd.PoseBatch` per part, bound parts placed on their
    parents), one pixel of margin, cut to the canvas (for :meth:`PuppetProgram.build`)."""
    dtype = jnp.result_type(float)
    args = [
        tuple(jnp.asarray(getattr(pb, f), dtype) for pb in poses)
        for f in ("points", "tension", "normal")
    ]
    fine = _fine_batch_jit(program, *args)
    h, w = program.shape
    boxes = []
    for x in fine:
        x = np.asarray(x).reshape(-1, 2)
        x = x[np.isfinite(x).all(1)]
        if len(x) == 0:
            boxes.append((0, 0, 1, 1))
            continue
        lo, hi = np.floor(x.min(0)) - 1, np.ceil(x.max(0)) + 2
        x0, y0 = int(np.clip(lo[0], 0, w - 1)), int(np.clip(lo[1], 0, h - 1))
        x1, y1 = int(np.clip(hi[0], x0 + 1, w)), int(np.clip(hi[1], y0 + 1, h))
        boxes.append((x0, y0, x1, y1))
    return tuple(boxes)


def puppet_program_for(puppet: Puppet, poses: Sequence[Any]) -> PuppetProgram:
    """A :class:`PuppetProgram` of ``puppet`` whose parts are drawn only in the boxes their
    ``poses`` (one :class:`~diffffd.PoseBatch` per part) reach (:func:`puppet_windows`)."""
    surfaces = [Surface(p.mesh, levels=puppet.levels) for p in puppet.parts]
    whole = PuppetProgram.build(puppet, surfaces=surfaces)
    return PuppetProgram.build(puppet, surfaces=surfaces, windows=puppet_windows(whole, poses))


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
    dtype = jnp.result_type(float)
    n, batch = len(orders), render.batch_size
    bgj = jnp.asarray(bg, dtype)
    for s in range(0, n, batch):
        sel = np.arange(s, min(s + batch, n))
        sel_p = np.concatenate([sel, np.repeat(sel[-1:], batch - len(sel))])
        args = [
            tuple(jnp.asarray(np.asarray(getattr(pb, f))[sel_p], dtype) for pb in poses)
            for f in ("points", "tension", "normal")
        ]
        out = np.asarray(
            _batch_jit(program, *args, jnp.asarray(orders[sel_p]), bgj, render.antialias)
        )
        for j, i in enumerate(sel):
            yield int(i), (out[j, ..., :3] if opaque else out[j])
