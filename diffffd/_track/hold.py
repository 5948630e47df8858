"""Where the picture holds a tracked mesh, and what holds it elsewhere (docs/method.md
§Tracking).

A region of the reference without texture (a flat sky) says nothing about where it went: its
photometric term is flat, the solver barely moves it from its start, an occluder crossing it
pushes it (its pixels avoid the occluder's), and a constant-velocity prediction then carries
the error on from frame to frame (a drift that feeds itself). Two pieces, built once per track
on the host:

- :func:`texture_confidence`: per control point, how firmly the reference's texture pins it
  (the smaller eigenvalue of its Gauss-Newton block, per unit of influence, less what noise
  alone gives) against the mesh's median: 1 held, 0 not (a flat or one-way ramp region).
- :class:`Filler`: the pose in which the control points that are not held follow those that
  are: the harmonic continuation (the graph Laplacian of the control mesh, a membrane) of the
  held points' displacement, which never feeds on the unheld points' own past; a translation
  is continued exactly, and by the maximum principle no unheld point moves further than the
  held ones do.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jaxtyping import Float, Int

__all__ = ["Filler", "Texture", "noise_level", "texture_confidence"]

_BLUR = 1.0  # px: the reference is blurred this much before its gradient is taken
_FLOOR = 1e-12  # intensity^2 / px^2: the smallest texture scale


def noise_level(image: Float[np.ndarray, "H W C"]) -> float:
    """The standard deviation of the image's noise (Immerkaer 1996: the mean absolute response
    to a Laplacian difference mask that cancels smooth content), averaged over channels.

    Examples:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> round(noise_level(0.5 + rng.normal(0, 0.02, (64, 64, 1))), 3)
        0.02
    """
    from scipy.ndimage import convolve

    mask = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
    out = []
    for ch in range(image.shape[2]):
        r = convolve(np.asarray(image[:, :, ch], np.float64), mask, mode="reflect")[1:-1, 1:-1]
        out.append(np.sqrt(np.pi / 2) * np.mean(np.abs(r)) / 6.0)
    return float(np.mean(out))


def _gradient_tensors(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` per pixel ``(gx^2, gy^2, gx gy)`` of the image blurred by ``_BLUR`` px,
    channels summed."""
    from scipy.ndimage import gaussian_filter

    out = np.zeros(image.shape[:2] + (3,))
    for ch in range(image.shape[2]):
        gy, gx = np.gradient(gaussian_filter(np.asarray(image[:, :, ch], np.float64), _BLUR))
        out += np.stack([gx * gx, gy * gy, gx * gy], axis=2)
    return out


class Texture:
    """How firmly the reference's texture pins each control point (see
    :func:`texture_confidence`), built once per track; :meth:`confidence` also for a frame in
    which only some object pixels are seen (an occluder hides the others)."""

    def __init__(self, reference, pixels, influence, *, noise: float = 1.0, relative=0.08):
        from scipy.ndimage import gaussian_filter

        self.T = _gradient_tensors(reference).reshape(-1, 3)[np.asarray(pixels)]
        self.A2 = sp.csr_matrix(influence).power(2)
        self.mass = np.asarray(self.A2.sum(axis=0)).ravel()
        unit = np.random.default_rng(0).normal(0.0, 1.0, (64, 64))
        k = float(np.var(np.gradient(gaussian_filter(unit, _BLUR))[0][8:-8, 8:-8]))
        self.floor = reference.shape[2] * noise_level(reference) ** 2 * k
        s = self._signal(None)
        held = s[self.mass > 0]
        median = float(np.median(held)) if held.size else 0.0
        self.s0 = max(noise * self.floor, relative * median, _FLOOR)

    def _signal(self, seen) -> np.ndarray:
        if seen is None:
            H, m = self.A2.T @ self.T, self.mass
        else:
            w = np.asarray(seen, np.float64)
            H, m = self.A2.T @ (self.T * w[:, None]), self.A2.T @ w
        H = np.asarray(H)
        half = (H[:, 0] + H[:, 1]) / 2
        lam = half - np.sqrt(np.maximum(half * half - (H[:, 0] * H[:, 1] - H[:, 2] ** 2), 0.0))
        lam = lam - self.floor * np.asarray(m).ravel()
        return np.maximum(np.divide(lam, self.mass, out=np.zeros_like(lam),
                                    where=self.mass > 0), 0.0)  # fmt: skip

    def unseen(self, seen: np.ndarray) -> Float[np.ndarray, " n"]:
        """``(n,)`` the share of each point's influence on pixels not ``seen`` (weights in
        [0, 1] per object pixel)."""
        hidden = self.A2.T @ (1.0 - np.asarray(seen, np.float64))
        return np.divide(hidden, self.mass, out=np.zeros_like(self.mass), where=self.mass > 0)

    def confidence(self, seen: np.ndarray | None = None) -> Float[np.ndarray, " n"]:
        """``(n,)`` in [0, 1]; ``seen``: optional ``(P,)`` weights of the object pixels seen in
        a frame (a point whose pixels are hidden loses their share)."""
        s = self._signal(seen)
        return np.where(self.mass > 0, s / (s + self.s0), 0.0)


def texture_confidence(
    reference: Float[np.ndarray, "H W C"],
    pixels: Int[np.ndarray, " P"],
    influence: sp.spmatrix,
    *,
    noise: float = 1.0,
    relative: float = 0.08,
) -> Float[np.ndarray, " n"]:
    """How firmly the reference's texture pins each control point, in [0, 1].

    ``influence (P, n)``: how far object pixel ``pixels[p]`` (flat index) moves per pixel of
    control point ``i`` (the pull-warp rows times the limit map). The Gauss-Newton block of
    point ``i`` is ``H_i = sum_p A_pi^2 g_p g_p^T`` (``g`` the gradient of the reference
    blurred by 1 px); ``s_i`` its smaller eigenvalue less what the reference's noise alone
    gives (:func:`noise_level` squared times the gradient variance of unit noise under the
    same blur, times ``sum_p A_pi^2``), per unit ``sum_p A_pi^2``; ``c = s / (s + s0)``,
    ``s0`` the larger of ``noise`` times that noise floor and ``relative`` times the median
    ``s`` of the mesh's points (a point pinned far less firmly than most is pushed by what
    pushes the rest, an occluder).

    Examples:
        >>> import numpy as np, scipy.sparse as sp
        >>> yy, xx = np.mgrid[0:48, 0:48]
        >>> img = np.where(xx < 24, 0.5 + 0.3 * np.sin(xx / 2.0) * np.cos(yy / 3.0), 0.6)
        >>> pix = np.arange(48 * 48)
        >>> A = sp.csr_matrix(np.stack([xx.ravel() < 24, xx.ravel() >= 28], 1).astype(float))
        >>> c = texture_confidence(img[:, :, None], pix, A)  # the left, the flat right part
        >>> bool(c[0] > 0.7), bool(c[1] < 0.05)
        (True, True)
    """
    return Texture(reference, pixels, influence, noise=noise, relative=relative).confidence()


def _dirichlet_matrix(triangles: np.ndarray, n: int) -> sp.csr_matrix:
    """``(n, n)`` graph Laplacian ``D - A`` of the control edges (each edge weight 1)."""
    t = triangles
    i = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0]])
    j = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2]])
    A = sp.csr_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    A.data[:] = 1.0
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()


class Filler:
    """A pose with the control points the texture does not hold following those it does (see
    the module docstring).

    Points of confidence ``c >= 1/2`` are held: they keep their displacement ``u``. The others
    get ``b u + (1 - b) u_fill``, ``b = 2 c``, with ``u_fill`` the displacement that minimises
    the membrane energy ``sum_edges ||u_i - u_j||^2`` of the control mesh with the held points
    fixed (each unheld point the mean of its neighbours). With fewer than three held points,
    or none unheld, nothing changes (``active`` is False); a component of the mesh without a
    held point keeps its displacement too.

    Args:
        rest: ``(n, 2)`` rest control points.
        triangles: ``(m, 3)`` control triangles.
        confidence: ``(n,)`` :func:`texture_confidence` of each control point.
    """

    def __init__(self, rest, triangles, confidence):
        self.rest = np.asarray(rest, np.float64)
        n = self.rest.shape[0]
        c = np.asarray(confidence, np.float64).clip(0.0, 1.0)
        self.held = np.flatnonzero(c >= 0.5)
        self.free = np.flatnonzero(c < 0.5)
        self.blend = 2.0 * c[self.free]
        self._solve = None
        self.active = bool(self.held.size >= 3 and self.free.size)
        if self.active:
            K = _dirichlet_matrix(np.asarray(triangles), n)
            A = (K[self.free][:, self.free] + 1e-12 * sp.identity(self.free.size)).tocsc()
            self._solve, self._rhs = spla.factorized(A), K[self.free][:, self.held].tocsr()
            # A group of unheld points with no held neighbour anywhere keeps its displacement.
            from scipy.sparse.csgraph import connected_components

            _, label = connected_components(K[self.free][:, self.free], directed=False)
            anchored = np.asarray(abs(self._rhs).sum(axis=1)).ravel() > 0
            ok = np.zeros(label.max() + 1, bool)
            ok[label[anchored]] = True
            self.blend[~ok[label]] = 1.0

    def __call__(self, points: Float[np.ndarray, "n 2"]) -> Float[np.ndarray, "n 2"]:
        """``points`` with the unheld control points moved onto the held ones' continuation
        (a copy).

        Examples:
            >>> import numpy as np
            >>> rest = np.array([[0.0, 0], [10, 0], [0, 10], [10, 10], [5, 5]])
            >>> tri = [[0, 1, 4], [1, 3, 4], [3, 2, 4], [2, 0, 4]]
            >>> fill = Filler(rest, tri, [1, 1, 1, 1, 0])
            >>> moved = rest + [2.0, 1.0]; moved[4] += 7.0  # the unheld centre went astray
            >>> bool(np.allclose(fill(moved), rest + [2.0, 1.0]))
            True
        """
        points = np.asarray(points, np.float64)
        if self._solve is None:
            return points.copy()
        u = points - self.rest
        rhs = -(self._rhs @ u[self.held])
        filled = np.stack([self._solve(rhs[:, 0]), self._solve(rhs[:, 1])], axis=1)
        b = self.blend[:, None]
        u[self.free] = b * u[self.free] + (1.0 - b) * filled
        return self.rest + u
