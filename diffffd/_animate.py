"""Animation frames: render a batch of poses with the push renderer (docs/method.md §Keyframes
and animation).

:func:`render_frames` turns a :class:`~diffffd._keyframes.PoseBatch` (keyframed or scripted,
see :func:`~diffffd._keyframes.poses_at`) into image frames. Per frame it evaluates the limit
surface of the pose (:meth:`Surface.evaluate`) and push-renders it
(:class:`~diffffd._render.Renderer`); both run in one jitted function that is compiled once per
surface topology, output shape, image shape and dtype, batch size, antialias and ``vmap``, and
reused for every frame and every later call with the same setup.

Frames are rendered ``batch_size`` at a time, one compiled call per batch; the last batch is
padded (with copies of its last pose, whose frames are dropped) so it reuses the compiled batch.
Within a batch the frames are vectorized with :func:`jax.vmap` on GPU/TPU; on CPU they run one
after another inside the same call (:func:`jax.lax.map`), because there a vmapped frame was
measured to cost about 1.5 times a sequential one (the batched rasterizer loops as long as its
slowest frame and scatters into a batch of z-buffers; ``experiments/bench_animation.py``). The
accelerator default is not measured here; ``vmap=True``/``False`` overrides the choice.

When JAX sees several devices (``jax.device_count() > 1``) each batch is split across them:
the poses are placed with a :class:`jax.sharding.NamedSharding` over a one-axis device mesh
(axis ``"frames"``) and every device renders its share with :func:`jax.shard_map` (the image
and the topology are replicated); the batch size is rounded up to a multiple of the device
count. While the caller handles the frames of one batch, the next batch is already computing.

This module does no file I/O; :func:`diffffd._io.film.write_animation` writes GIF, MP4 or
PNG frames.

Conventions: frames are NumPy arrays like the renderer's output -- ``(H, W)`` or
``(H, W, C)`` floats in [0, 1] with the source image's channels (straight alpha), pixel
``(i, j)`` centred at ``(x, y) = (j, i)``. Their dtype follows JAX's default float
(float32 unless x64 is enabled) and the image's.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, ArrayLike, Float

from diffffd._checks import UNIT_TOLERANCE, checked_unit_range
from diffffd._deprecate import settings_keywords
from diffffd._errors import DiffffdError, FoldWarning, ImageError, KeyframeError
from diffffd._keyframes import MAX_FRAMES, PoseBatch, check_frame_count, frame_times
from diffffd._render import Renderer, render_unchecked
from diffffd._scene import Scene, keyframes_from_scene, playback_times, scene_pose
from diffffd._surface import Surface, SurfaceMap, evaluate_map
from diffffd._typing import ArrayInput

__all__ = [
    "FrameProgram",
    "RenderSettings",
    "render_frames",
    "frame_times",
    "check_frame_count",
    "MAX_FRAMES",
    "keyframes_from_scene",
    "playback_times",
    "scene_pose",
    "render_scene",
    "effective_batch_size",
    "use_vmap",
]

_AXIS = "frames"


def _is_integer(v: object) -> bool:
    return not isinstance(v, bool | np.bool_) and isinstance(v, int | np.integer)


def _checked_shape(shape: object) -> tuple[int, ...] | None:
    if shape is None:
        return None
    try:
        dims = tuple(shape)  # type: ignore[arg-type]
    except TypeError:
        dims = ()
    if len(dims) not in (2, 3) or not all(_is_integer(d) for d in dims):
        raise ImageError(f"`shape` must be (H, W) or (H, W, C) integers; got {shape!r}.")
    if dims[0] <= 0 or dims[1] <= 0:
        raise ImageError(f"`shape` must have positive height and width; got {shape!r}.")
    return tuple(int(d) for d in dims)


def _checked_background(bg: object) -> Any:
    """``None``, ``"source"``, a float, a tuple of channel values, or a read-only backdrop
    array ``(H, W[, C])``; every value in [0, 1]."""
    if bg is None or (isinstance(bg, str) and bg == "source"):
        return bg
    fix = "give a number, channel values or a backdrop image in [0, 1], 'source' or None"
    if isinstance(bg, str):
        raise DiffffdError(f"`background` {bg!r} is not understood; {fix}.")
    try:
        a = np.asarray(bg)
    except (TypeError, ValueError):
        a = np.asarray(None)
    if a.dtype.kind not in "iuf" or a.ndim > 3 or (a.ndim == 1 and not 1 <= a.size <= 4):
        raise DiffffdError(f"`background` {bg!r} is not understood; {fix}.")
    lo, hi = -UNIT_TOLERANCE, 1.0 + UNIT_TOLERANCE
    if a.size and not (np.all(np.isfinite(a)) and a.min() >= lo and a.max() <= hi):
        raise DiffffdError(f"`background` has values outside [0, 1]; {fix}.")
    if a.ndim == 0:
        return float(a)
    if a.ndim == 1:
        return tuple(float(v) for v in a)
    backdrop = np.array(a)  # a private copy, read-only: the settings are immutable
    backdrop.flags.writeable = False
    return backdrop


def _checked_antialias(antialias: object) -> int:
    if isinstance(antialias, bool | np.bool_):
        return 3 if antialias else 1
    if _is_integer(antialias) and 1 <= antialias <= 16:
        return int(antialias)
    raise DiffffdError(
        f"`antialias` must be False, True or a sample count per axis in [1, 16]; got {antialias!r}."
    )


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """How :func:`render_frames` (and :func:`diffffd.write_animation`) render each frame.

    Attributes:
        shape: output ``(H, W)`` (or ``(H, W, C)``; C is ignored); ``None``: the image's.
        background: what shows outside the object: ``None`` (0: black, or transparent for
            images with alpha), a number in [0, 1] for every channel, channel values in [0, 1]
            in the image's layout (straight alpha; kept as a tuple), ``"source"`` (the source
            image itself as the backdrop, resolved by the call that has the image), or a
            backdrop image ``(H, W[, C])`` of the output's shape (kept as a read-only copy).
        antialias: samples per pixel and axis, ``1`` (off) to ``16``; ``False`` is 1 and
            ``True`` is 3 (stored as the count).
        batch_size: frames per compiled call, ``>= 1`` (rounded up to a multiple of the device
            count, :func:`effective_batch_size`).
        vmap: vectorize the frames of a batch with :func:`jax.vmap` (``True``) or render them
            one after the other in the same call (``False``); ``None``: :func:`use_vmap`.

    Raises:
        ImageError: a bad ``shape``.
        DiffffdError: another value out of range (the message names the field).

    Examples:
        >>> from diffffd._animate import RenderSettings
        >>> RenderSettings(antialias=True, background=[1, 0.5, 0])
        RenderSettings(shape=None, background=(1.0, 0.5, 0.0), antialias=3, batch_size=8, vmap=None)
        >>> RenderSettings(batch_size=0)
        Traceback (most recent call last):
        ...
        diffffd._errors.DiffffdError: `batch_size` must be at least 1; got 0.
    """

    # (`background` is loose on purpose: __post_init__ checks it and says what is wrong.)
    shape: tuple[int, ...] | None = None
    background: Any = None
    antialias: bool | int = 1
    batch_size: int = 8
    vmap: bool | None = None

    def __post_init__(self):
        object.__setattr__(self, "shape", _checked_shape(self.shape))
        object.__setattr__(self, "background", _checked_background(self.background))
        object.__setattr__(self, "antialias", _checked_antialias(self.antialias))
        object.__setattr__(self, "batch_size", _check_batch_size(self.batch_size))
        if self.vmap is not None and not isinstance(self.vmap, bool | np.bool_):
            raise DiffffdError(f"`vmap` must be True, False or None; got {self.vmap!r}.")
        object.__setattr__(self, "vmap", None if self.vmap is None else bool(self.vmap))

    def _key(self) -> tuple:
        bg = self.background
        if isinstance(bg, np.ndarray):
            bg = ("backdrop", bg.dtype.str, bg.shape, bg.tobytes())
        return (self.shape, bg, self.antialias, self.batch_size, self.vmap)

    def __eq__(self, other: object):
        if other.__class__ is not self.__class__:
            return NotImplemented
        return self._key() == other._key()  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash(self._key())


def background_of(render: RenderSettings, image: ArrayInput) -> Any:
    """``render.background`` with ``"source"`` replaced by ``image`` (as a NumPy array)."""
    if isinstance(render.background, str):
        return np.asarray(image)
    return render.background


class _Plan(NamedTuple):
    """The static knobs of one compiled batch call (hashable: a static ``jit`` argument)."""

    antialias: int  # samples per axis
    vmap: bool
    mesh: Mesh | None = None


class FrameProgram(eqx.Module):
    """Everything one frame needs besides the pose and the image: evaluation stencil, ghost
    layout and renderer (device arrays; static topology).

    Built once per surface and output shape by :meth:`build`; call :meth:`render_batch` with
    ``(B, n, 2)`` points. Usually used through :func:`render_frames`.
    """

    surface_map: SurfaceMap
    renderer: Renderer
    n_control: int = eqx.field(static=True)
    n_tags: int = eqx.field(static=True)

    @classmethod
    def build(cls, surface: Surface, *, shape: tuple[int, ...]) -> FrameProgram:
        """Set up rendering ``surface`` into frames of ``shape`` ``(H, W)`` (host work)."""
        if not isinstance(surface, Surface):
            raise DiffffdError(
                f"`surface` must be a diffffd.Surface; got {type(surface).__name__}."
            )
        return cls(
            surface_map=surface.surface_map(),
            renderer=Renderer.from_surface(surface, shape=shape),
            n_control=surface.mesh.n_points,
            n_tags=len(surface.mesh.interpolating),
        )

    @property
    def shape(self) -> tuple[int, int]:
        return self.renderer.shape

    def render_batch(
        self,
        image: Float[ArrayLike, "Hs Ws *C"],
        points: Float[ArrayLike, "B n 2"],
        tension: Float[ArrayLike, "B k"],
        normal: Float[ArrayLike, "B k"],
        *,
        background: Float[ArrayLike, ""] | Float[ArrayLike, " C"] | Float[ArrayLike, "H W *C"],
        antialias: bool | int = False,
        vmap: bool = True,
        mesh: Mesh | None = None,
    ) -> Float[Array, "B H W *C"]:
        """Frames ``(B, H, W[, C])`` of ``B`` poses in one jitted call: vmapped over the poses,
        or (``vmap=False``) one after the other with :func:`jax.lax.map`.

        With a device ``mesh`` (one axis named ``"frames"``) the batch is split across its
        devices; ``B`` must then be a multiple of the device count.
        """
        plan = _Plan(_checked_antialias(antialias), bool(vmap), mesh)
        return _render_batch(self, image, points, tension, normal, background, plan)


def _frames_of(program, image, points, tension, normal, background, antialias, vmap):
    def one(p, t, a):
        positions = evaluate_map(program.surface_map, p, t, a)
        # (Unchecked: the image and poses were checked on the host; a traced check would
        # keep the film's program out of the persistent cache.)
        return render_unchecked(
            program.renderer, positions, image, background=background, antialias=antialias
        )

    if vmap:
        return jax.vmap(one)(points, tension, normal)
    return jax.lax.map(lambda pose: one(*pose), (points, tension, normal))


@functools.partial(jax.jit, static_argnames=("plan",))
def _render_batch(program, image, points, tension, normal, background, plan: _Plan):
    if plan.mesh is None:
        return _frames_of(
            program, image, points, tension, normal, background, plan.antialias, plan.vmap
        )
    split = P(_AXIS)
    return jax.shard_map(
        functools.partial(_frames_of, antialias=plan.antialias, vmap=plan.vmap),
        mesh=plan.mesh,
        in_specs=(P(), P(), split, split, split, P()),
        out_specs=split,
        # Frames are independent; the renderer's error checks (equinox `error_if`) would
        # otherwise trip the varying-manual-axes type check.
        check_vma=False,
    )(program, image, points, tension, normal, background)


def _device_mesh() -> Mesh | None:
    devices = jax.devices()
    if len(devices) < 2:
        return None
    return Mesh(np.array(devices), (_AXIS,))


def _default_background(image: Array) -> np.ndarray:
    """The renderer's default background made explicit: 0 in every channel (black, or
    transparent for images with alpha)."""
    c = 1 if image.ndim == 2 else image.shape[2]
    return np.zeros((c,))


def _check_poses(poses: object, program: FrameProgram) -> PoseBatch:
    if not isinstance(poses, PoseBatch):
        raise KeyframeError(
            "`poses` must be a diffffd.PoseBatch (from Keyframes.sample or poses_at); got "
            f"{type(poses).__name__}."
        )
    n, k = program.n_control, program.n_tags
    t = len(poses)
    for name, arr, want in (
        ("points", poses.points, (t, n, 2)),
        ("tension", poses.tension, (t, k)),
        ("normal", poses.normal, (t, k)),
    ):
        if np.shape(arr) != want:
            raise KeyframeError(
                f"`poses.{name}` has shape {np.shape(arr)}; expected {want} for {t} frames of "
                f"a mesh with {n} control points and {k} interpolating vertices."
            )
    return poses


def _check_indices(indices: Sequence[int] | None, n_frames: int) -> list[int]:
    if indices is None:
        return list(range(n_frames))
    out = []
    for j, i in enumerate(indices):
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < n_frames:
            raise DiffffdError(
                f"`indices` entry {j} is {i!r}; frame indices are integers in [0, {n_frames})."
            )
        out.append(int(i))
    if len(set(out)) != len(out):
        raise DiffffdError("`indices` lists a frame twice; give each frame index once.")
    return out


def _check_batch_size(batch_size: object) -> int:
    if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
        raise DiffffdError(f"`batch_size` must be a positive integer; got {batch_size!r}.")
    if batch_size < 1:
        raise DiffffdError(f"`batch_size` must be at least 1; got {batch_size}.")
    return int(batch_size)


@settings_keywords("render", RenderSettings)
def render_frames(
    surface: Surface,
    image: Float[ArrayLike, "Hs Ws *C"] | ArrayInput,
    poses: PoseBatch | object,
    *,
    render: RenderSettings | None = None,
    indices: Sequence[int] | None = None,
    progress: bool = True,
) -> Iterator[tuple[int, Float[np.ndarray, "H W *C"]]]:
    """Render the frames of an animation, in order, as ``(index, frame)`` pairs.

    Args:
        surface: the :class:`~diffffd._surface.Surface` of the control mesh (its rest limit
            positions are the texture coordinates).
        image: source ``(Hs, Ws)`` or ``(Hs, Ws, C)`` image, ``C`` in {1, 2, 3, 4}, values in
            [0, 1] (2 and 4 channels carry straight alpha).
        poses: ``T`` poses (:class:`~diffffd._keyframes.PoseBatch`, e.g.
            ``Keyframes.sample(times)`` or ``poses_at(mesh, fn, times)``): ``points (T, n, 2)``
            in output pixels, ``tension (T, k)``, ``normal (T, k)``.
        render: a :class:`RenderSettings` (output shape, background, antialiasing, batch
            size, vmap); default ``RenderSettings()``: the image's shape, background 0 (black,
            or transparent for images with alpha), no antialiasing, 8 frames per compiled
            call, vmap except on CPU. (The settings' fields given as keywords, as before,
            still work but are deprecated.)
        indices: render only these frames (e.g. the unfinished ones of a resumed render), in
            the order given; default all ``range(T)``.
        progress: show a tqdm progress bar (on stderr).

    Yields:
        ``(index, frame)``: ``frame`` is a NumPy ``(H, W)`` or ``(H, W, C)`` float array, equal
        to ``render(surface, surface.evaluate(points, tension=..., normal=...), image)`` of
        pose ``index``.

    Raises:
        KeyframeError: ``poses`` does not match the surface's mesh.
        DiffffdError, ImageError: bad image, settings or indices (checked when called, before
            any frame is rendered; errors of the renderer itself come with the first frame).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Surface, poses_at, render_frames
        >>> from diffffd._animate import RenderSettings
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> image = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(16, 16)
        >>> poses = poses_at(mesh, lambda t: (points + [t, 0.0], None, None), [0.0, 1.0, 2.0])
        >>> render = RenderSettings(background=1.0, batch_size=2)
        >>> surface = Surface(mesh, levels=1)
        >>> frames = dict(render_frames(surface, image, poses, render=render, progress=False))
        >>> sorted(frames), frames[2].shape
        ([0, 1, 2], (16, 16))
        >>> print(round(float(frames[2][8, 9]), 4), round(float(image[8, 7]), 4))  # 2 px right
        0.5294 0.5294
        >>> print(float(frames[2][8, 0]))  # uncovered: the background
        1.0
    """
    image = jnp.asarray(image)
    if image.ndim not in (2, 3):
        raise ImageError(f"`image` must have shape (H, W) or (H, W, C); got {tuple(image.shape)}.")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise DiffffdError(
            f"`image` must be a float array in [0, 1]; got dtype {image.dtype}. Scale 8-bit "
            "data by 1/255 first."
        )
    image = checked_unit_range(image, "image", ImageError)  # before any frame is rendered
    render = _check_settings(render)
    shape = tuple(image.shape[:2]) if render.shape is None else render.shape
    program = FrameProgram.build(surface, shape=shape)
    poses = _check_poses(poses, program)
    todo = _check_indices(indices, len(poses))
    bg = _background_for(render, image)
    plan = _Plan(render.antialias, use_vmap() if render.vmap is None else render.vmap)
    return _frames(program, image, poses, todo, bg, plan, render.batch_size, progress)


def _background_for(render: RenderSettings, image: Array) -> np.ndarray:
    """The background array the frames are composited over (checked against the image's
    channels before any frame is rendered; one channel value stands for all channels)."""
    bg = background_of(render, image)
    if bg is None:
        return _default_background(image)
    c = 1 if image.ndim == 2 else image.shape[2]
    if isinstance(bg, tuple):
        if len(bg) not in (1, c):
            raise DiffffdError(
                f"the background has {len(bg)} values but the image has {c} channel(s); "
                f"give 1 or {c} values."
            )
        bg = bg if len(bg) == c else bg[0]
    return np.asarray(bg)


def _check_settings(render: object) -> RenderSettings:
    if render is None:
        return RenderSettings()
    if not isinstance(render, RenderSettings):
        raise DiffffdError(
            f"`render` must be a diffffd RenderSettings; got {type(render).__name__}."
        )
    return render


def use_vmap() -> bool:
    """Whether :func:`render_frames` vmaps the frames of a batch by default: on every backend
    but CPU (see the module docstring)."""
    return jax.default_backend() != "cpu"


def effective_batch_size(batch_size: int) -> int:
    """``batch_size`` rounded up to a multiple of ``jax.device_count()`` (what
    :func:`render_frames` uses). Frames are bit-identical for equal effective batch sizes,
    wherever a frame sits in its batch; a different batch size may change the last bits."""
    ndev = len(jax.devices())
    return -(-_check_batch_size(batch_size) // ndev) * ndev


def _frames(program, image, poses, todo, background, plan: _Plan, batch: int, progress: bool):
    from tqdm.auto import tqdm

    mesh = _device_mesh()
    plan = plan._replace(mesh=mesh)
    batch = effective_batch_size(batch)
    if mesh is not None:
        split = NamedSharding(mesh, P(_AXIS))
        whole = NamedSharding(mesh, P())
        image = jax.device_put(image, whole)
    dtype = jnp.result_type(float)
    background = jnp.asarray(background, dtype)

    def launch(chunk: list[int]):
        sel = np.asarray(chunk + [chunk[-1]] * (batch - len(chunk)))
        args = [np.asarray(a, dtype)[sel] for a in (poses.points, poses.tension, poses.normal)]
        if mesh is not None:
            args = [jax.device_put(a, split) for a in args]
        return _render_batch(program, image, *args, background, plan)

    chunks = [todo[s : s + batch] for s in range(0, len(todo), batch)]
    bar = tqdm(total=len(todo), disable=not progress, unit="frame", desc="render", leave=False)
    try:
        pending = launch(chunks[0]) if chunks else None
        for c, chunk in enumerate(chunks):
            current = pending
            # Dispatch the next batch before handing out this one (JAX runs asynchronously).
            pending = launch(chunks[c + 1]) if c + 1 < len(chunks) else None
            frames = np.asarray(current)
            for j, index in enumerate(chunk):
                yield index, frames[j]
                bar.update(1)
    finally:
        bar.close()


def render_scene(
    scene: Scene,
    image: Float[ArrayLike, "Hs Ws *C"],
    *,
    pose: int | None = None,
    levels: int | None = None,
    background: float | tuple[float, ...] | Float[ArrayLike, " C"] | str | None = None,
    antialias: bool | int = False,
) -> Float[np.ndarray, "Hs Ws *C"]:
    """Render one pose of a scene (what ``diffffd render`` does): ``image`` deformed to
    ``scene.poses[pose]`` (default the last; the rest pose without poses), on the image's grid.

    Args:
        scene: a :class:`diffffd.Scene`.
        image: the scene's source image, float in [0, 1].
        pose: pose index (negative counts from the end).
        levels: subdivision levels (default the scene's).
        background: as :meth:`Renderer.__call__ <diffffd._render.Renderer.__call__>`, or
            ``"source"`` for ``image`` itself as the backdrop.
        antialias: ``False``, ``True`` (3 x 3) or samples per axis.

    Raises:
        KeyframeError: ``pose`` out of range; others as :class:`Surface` and the renderer.
    """
    p = scene_pose(scene, pose)
    surface = Surface(scene.mesh, levels=scene.levels if levels is None else levels)
    image = jnp.asarray(image)
    if isinstance(background, str):
        if background != "source":
            raise DiffffdError(
                f"`background` {background!r} is not understood; give a number, channel "
                "values or 'source'."
            )
        bg = image
    elif isinstance(background, tuple | list):
        bg = np.asarray(background, dtype=np.float64)
    else:
        bg = background
    renderer = Renderer.from_surface(surface, shape=tuple(image.shape[:2]))
    positions = surface.evaluate(p.points, tension=p.tension, normal=p.normal)
    folded = surface.fold_message(positions)
    if folded:
        warnings.warn(folded, FoldWarning, stacklevel=2)
    return np.asarray(renderer(positions, image, background=bg, antialias=antialias))
