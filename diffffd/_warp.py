"""Pull warp (for fitting) and a differentiable bilinear sampler.

The *pull warp* follows every source pixel inside the rest surface to where the deformation
takes it: pixel ``p`` has fixed barycentric weights ``w`` in a fixed finest rest triangle
``(i, j, k)`` (found once on the host by :func:`diffffd._locate.locate_pixels`), and its deformed
position is ``w_0 X_i + w_1 X_j + w_2 X_k`` for deformed finest positions ``X``. Sampling a
target image there (:func:`sample_bilinear`) is differentiable in ``X`` -- hence in control
points, tensions and normals through ``Surface.evaluate`` -- and in the target image.

Image convention: ``(H, W)`` or ``(H, W, C)`` arrays; the pixel ``(i, j)`` has its centre at
``(x, y) = (j, i)`` and covers the square ``[j - 1/2, j + 1/2] x [i - 1/2, i + 1/2]``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real

from diffffd._errors import ImageError
from diffffd._locate import pixel_rows
from diffffd._typing import ArrayInput, RestMesh

__all__ = ["PullWarp", "pixel_rows", "sample_bilinear"]


def _check_image(image: Array) -> None:
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 2, 3, 4)):
        raise ImageError(
            "`image` must have shape (H, W) or (H, W, C) with C in {1, 2, 3, 4}; "
            f"got {tuple(image.shape)}."
        )
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ImageError(f"`image` must not be empty; got shape {tuple(image.shape)}.")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise ImageError(
            f"`image` must be a float array with values in [0, 1]; got dtype {image.dtype} "
            "(divide 8-bit data by 255, or use diffffd.read_image)."
        )


def sample_bilinear(
    image: Float[ArrayLike, "H W *C"] | ArrayInput,
    xy: Real[ArrayLike, "*P 2"] | ArrayInput,
    *,
    fill: float | int | Float[ArrayLike, " C"] | ArrayInput = 0.0,
) -> tuple[Float[Array, "*P C"] | Float[Array, " *P"], Bool[Array, " *P"]]:
    """Sample ``image`` bilinearly at points ``xy``.

    A sample is *valid* where it lies on the image, i.e. in the union of the pixel squares:
    ``-1/2 <= x <= W - 1/2`` and ``-1/2 <= y <= H - 1/2``. Between the outermost pixel centres
    and the image edge the border pixels are extended (constant), so ``x`` in ``[0, W - 1]``
    gives exactly ``scipy.ndimage.map_coordinates(order=1)``. Invalid samples (off the image,
    or NaN coordinates) give ``fill``.

    Args:
        image: ``(H, W)`` or ``(H, W, C)`` float image.
        xy: ``(..., 2)`` sample points ``(x, y)`` in pixels (y down, ``(0, 0)`` is the centre
            of the top-left pixel).
        fill: value of invalid samples, a scalar or ``(C,)``.

    Returns:
        ``(values, valid)``: values ``(...)`` for a 2-D image or ``(..., C)``, and the bool
        mask ``(...)`` of valid samples. Differentiable in ``xy`` and ``image``, with finite
        gradients everywhere (zero for invalid samples and across the border extension).

    Examples:
        >>> import numpy as np
        >>> from diffffd import sample_bilinear
        >>> image = np.arange(12.0, dtype=np.float32).reshape(3, 4)  # value = 4 y + x
        >>> xy = np.array([[0.5, 0.0], [1.0, 1.5], [9.0, 0.0]])
        >>> values, valid = sample_bilinear(image, xy)
        >>> print(np.round(np.asarray(values), 3))  # the last point is off the image: fill 0
        [0.5 7.  0. ]
        >>> np.asarray(valid)
        array([ True,  True, False])
    """
    image = jnp.asarray(image)
    _check_image(image)
    xy = jnp.asarray(xy)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise ImageError(f"`xy` must have shape (..., 2); got {tuple(xy.shape)}.")
    h, w = image.shape[:2]
    dtype = jnp.result_type(image.dtype, xy.dtype, jnp.float32)
    image = image.astype(dtype)
    xy = xy.astype(dtype)
    flat = image.reshape(h * w, -1)
    x, y = xy[..., 0], xy[..., 1]
    valid = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    # Double where: invalid points are moved to a safe place before any arithmetic.
    x = jnp.clip(jnp.where(valid, x, 0.0), 0.0, w - 1.0)
    y = jnp.clip(jnp.where(valid, y, 0.0), 0.0, h - 1.0)
    x0 = jnp.clip(jnp.floor(x), 0.0, max(w - 2, 0))
    y0 = jnp.clip(jnp.floor(y), 0.0, max(h - 2, 0))
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    ix0 = jax.lax.stop_gradient(x0).astype(jnp.int32)
    iy0 = jax.lax.stop_gradient(y0).astype(jnp.int32)
    ix1 = jnp.minimum(ix0 + 1, w - 1)
    iy1 = jnp.minimum(iy0 + 1, h - 1)
    v00 = flat[iy0 * w + ix0]
    v01 = flat[iy0 * w + ix1]
    v10 = flat[iy1 * w + ix0]
    v11 = flat[iy1 * w + ix1]
    top = v00 + fx * (v01 - v00)
    bottom = v10 + fx * (v11 - v10)
    values = top + fy * (bottom - top)
    fill = jnp.broadcast_to(jnp.asarray(fill, dtype), (flat.shape[1],))
    values = jnp.where(valid[..., None], values, fill)
    if image.ndim == 2:
        values = values[..., 0]
    return values, valid


class PullWarp(eqx.Module):
    """Fixed barycentric rows of the object's pixels: the pull warp of one rest surface.

    Build it once on the host with :meth:`build` (or :meth:`from_surface`); then
    :meth:`positions` maps deformed finest positions to the deformed positions of the object's
    pixels, in JAX. The object is the set of pixel centres inside the rest mesh (closed
    triangles, see :mod:`diffffd._locate`).

    Attributes:
        shape: ``(H, W)`` of the source image grid.
        pixels: ``(P,)`` int32 flat row-major indices ``i * W + j`` of the object's pixels.
        vertices: ``(P, 3)`` int32 finest vertex indices of each pixel's rest triangle.
        weights: ``(P, 3)`` barycentric weights (rows sum to 1).

    Examples:
        A square mesh over an 8 x 8 image; moving every vertex 1 px right moves every
        object pixel 1 px right:

        >>> import numpy as np
        >>> import diffffd
        >>> points = [[0, 0], [7, 0], [7, 7], [0, 7], [3.5, 3.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> warp = diffffd.PullWarp.from_surface(surface, (8, 8))
        >>> warp.mask().shape, bool(warp.mask()[2:6, 2:6].all())  # the centre is covered
        ((8, 8), True)
        >>> moved = warp.positions(surface.rest + np.array([1.0, 0.0]))
        >>> bool(np.allclose(moved - warp.rest_positions(), [1.0, 0.0], atol=1e-4))
        True
    """

    shape: tuple[int, int] = eqx.field(static=True)
    pixels: Int[Array, " P"]
    vertices: Int[Array, "P 3"]
    weights: Float[Array, "P 3"]

    @classmethod
    def build(
        cls,
        rest: Real[ArrayLike, "N 2"] | ArrayInput,
        triangles: Int[ArrayLike, "M 3"] | ArrayInput,
        shape: tuple[int, ...],
    ) -> PullWarp:
        """Locate the pixel centres of an image of ``shape`` in the rest mesh (host NumPy).

        Args:
            rest: ``(N, 2)`` rest finest positions = texture coordinates, pixels.
            triangles: ``(M, 3)`` finest triangles (positive signed area).
            shape: ``(H, W)`` or ``(H, W, C)`` of the source image.
        """
        pix, vertices, weights = pixel_rows(rest, triangles, shape)
        # converted on the host (``jnp.asarray`` with a new dtype compiles one small XLA
        # conversion per shape: three per pyramid level in a fresh process)
        float_dtype = jax.dtypes.canonicalize_dtype(np.float64)
        return cls(
            shape=(int(shape[0]), int(shape[1])),
            pixels=jax.device_put(pix.astype(np.int32)),
            vertices=jax.device_put(vertices.astype(np.int32)),
            weights=jax.device_put(weights.astype(float_dtype)),
        )

    @classmethod
    def from_surface(cls, surface: RestMesh, shape: tuple[int, ...]) -> PullWarp:
        """:meth:`build` from a ``diffffd.Surface`` (reads ``rest`` and ``triangles``; refuses a
        surface whose rest folds, naming the control triangle, when it has ``check_rest``)."""
        check = getattr(surface, "check_rest", None)
        if check is not None:
            check("the pull warp")
        return cls.build(np.asarray(surface.rest), np.asarray(surface.triangles), shape)

    @property
    def n_pixels(self) -> int:
        """Number ``P`` of object pixels."""
        return int(self.pixels.shape[0])

    def mask(self) -> Bool[np.ndarray, "H W"]:
        """``(H, W)`` bool host mask of the object's pixels."""
        m = np.zeros(self.shape[0] * self.shape[1], bool)
        m[np.asarray(self.pixels)] = True
        return m.reshape(self.shape)

    def rest_positions(self) -> Float[Array, "P 2"]:
        """``(P, 2)`` pixel centres ``(x, y)`` of the object's pixels (the rest pull warp)."""
        w = self.shape[1]
        return jnp.stack([self.pixels % w, self.pixels // w], axis=-1).astype(self.weights.dtype)

    def positions(self, positions: Float[ArrayLike, "N 2"]) -> Float[Array, "P 2"]:
        """Deformed positions ``(P, 2)`` of the object's pixels, pixels.

        Args:
            positions: ``(N, 2)`` deformed finest vertex positions (e.g. ``surface.evaluate``).

        Differentiable in ``positions`` (the map is linear in them).
        """
        positions = jnp.asarray(positions)
        w = self.weights.astype(jnp.result_type(positions.dtype, jnp.float32))
        corners = positions[self.vertices]  # (P, 3, 2)
        return jnp.einsum("pk,pkd->pd", w, corners)

    def sample(
        self,
        image: Float[ArrayLike, "H2 W2 *C"] | ArrayInput,
        positions: Float[ArrayLike, "N 2"],
        *,
        fill: float | int | Float[ArrayLike, " C"] | ArrayInput = 0.0,
    ) -> tuple[Float[Array, " P *C"], Bool[Array, " P"]]:
        """Sample a (target) image at the deformed object pixels.

        Returns ``sample_bilinear(image, self.positions(positions), fill=fill)``: values
        ``(P,)`` or ``(P, C)`` and the valid mask ``(P,)``. Differentiable in ``positions``
        and ``image``. ``image`` may have any size (its own pixel grid).
        """
        return sample_bilinear(image, self.positions(positions), fill=fill)

    def source(self, image: Float[ArrayLike, "H W *C"] | ArrayInput) -> Float[Array, " P *C"]:
        """Values ``(P,)`` or ``(P, C)`` of a source-grid image at the object's pixels."""
        image = jnp.asarray(image)
        _check_image(image)
        if tuple(image.shape[:2]) != self.shape:
            raise ImageError(
                f"`image` must have the warp's shape {self.shape} (H, W); "
                f"got {tuple(image.shape[:2])}."
            )
        return image.reshape(self.shape[0] * self.shape[1], *image.shape[2:])[self.pixels]

    def to_image(
        self, values: Float[ArrayLike, " P *C"] | ArrayInput, *, fill: float | int = 0.0
    ) -> Float[Array, "H W *C"]:
        """Scatter per-pixel ``values`` ``(P,)`` or ``(P, C)`` back into an ``(H, W[, C])``
        image, ``fill`` elsewhere. Differentiable in ``values``."""
        values = jnp.asarray(values)
        if values.ndim not in (1, 2) or values.shape[0] != self.n_pixels:
            raise ImageError(
                f"`values` must have shape ({self.n_pixels},) or ({self.n_pixels}, C); "
                f"got {tuple(values.shape)}."
            )
        h, w = self.shape
        out = jnp.full((h * w, *values.shape[1:]), fill, values.dtype)
        return out.at[self.pixels].set(values).reshape(h, w, *values.shape[1:])
