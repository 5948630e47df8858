"""The nonlinear fits on the host: Levenberg-Marquardt / Gauss-Newton on sparse normal
equations, float64, nothing traced or compiled (docs/method.md §Solvers).

With the tension and normal fixed, every limit position is linear in the control points
(docs/method.md §Ghost points): ``finest = M x`` with ``M = kron(S, I2) E`` (the limit stencil
and the ghost map, both sparse). With tension and normal unknowns, ``G = d finest / d y`` adds
closed-form columns: a ghost ``g`` of a tag at ``P`` is ``P + R(normal) v / tension`` with ``v``
linear in the points, so ``d g / d log(tension) = -(g - P)`` and ``d g / d normal =
R(pi/2) (g - P)``. A pixel's deformed position is a barycentric combination of three finest
vertices, so the photometric Gauss-Newton matrix is

    J^T J = G^T Hn G,    Hn[(a, b)] = sum_p w_pa w_pb D_p,    D_p = sum_c j_pc j_pc^T

(``j_pc`` the gradient of channel ``c`` at the sample) with ``Hn`` a sparse ``(2N, 2N)``
matrix on the *finest mesh edges*: the pixels are summed into the 3x3 vertex blocks of their
triangle (``np.bincount`` over a pattern fixed per surface and image shape,
:class:`PixelPattern`), then two sparse products give
the sparse system of the free parameters, factored by SuperLU. One step costs one pass over
the pixels (sample the image and its gradient, accumulate), no compilation: a fresh process
fits as fast as a warm one. Terms:

- photometric / mask (:class:`diffffd._fit.residuals.Photometric`), with the robust penalties
  as iteratively reweighted least squares (weight ``rho'(|r|^2)``; exact gradient);
- landmarks, poses: ``rows @ finest - target`` through ``G``;
- smoothness: linear in the points, assembled once;
- rigidity: ``sqrt(area) (J_f - R_f)`` with the closest rotation ``R_f`` held fixed in the
  Jacobian (its gradient is exact: ``R_f`` minimises the term, so its derivative drops out);
- fold-over barrier: on the few active finest triangles each step.

The objective is exactly that of the compiled path (:mod:`diffffd._fit.solve`): weighted means
of the same residuals, so both have the same minimiser (``tests/test_fit.py`` checks the
gradient against JAX's). Each step solves ``(H + lambda diag H) dy = -g`` (Marquardt's scaling,
Nielsen's damping update; ``"gn"``: ``lambda ~ 0``) and halves the step up to four times until
the cost decreases; when none does, LM retries with ten times the damping while the model still
promises a decrease (twice at most), else the point is converged (for images the
central-difference Jacobian is not the exact derivative, and the model's accuracy ends there). It also stops when
no parameter moves more than ``atol`` (for images ``atol * 2^l`` px on the pyramid level
downscaled ``2^l``: a warm start needs no finer answer than its pixels) or the cost decreases
by less than ``rtol`` relatively. On image levels the factored matrix is kept across steps as
the preconditioner of CG on each step's current matrix (:func:`_iterate`; docs/method.md
§Solvers).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from diffffd._fit.linear_maps import extended_point_map, laplacian_matrix, rigidity_arrays
from diffffd._fit.problem import cached
from diffffd._fit.report import HOST_RESULTS
from diffffd._mesh import signed_areas

__all__ = ["HostImageTerm", "HostOptions", "Penalty", "PixelPattern", "host_solve", "point_map"]

_BACKTRACKS = 4  # halvings of a step that does not decrease the cost
# Image levels solve each step's damped system by CG preconditioned with a kept factor, to
# this relative (preconditioned) residual; past this many iterations the matrix is refactored.
_CG_RTOL = 3e-1
_CG_STEPS = 20
AUTO_SCALE = 4.0  # penalty_scale="auto": this many robust standard deviations of the residuals

TRACES = {"host": 0}  # host solves run (no tracing at all; counted for the tests)


def limit_map2(surface) -> sp.csr_matrix:
    """``kron(S, I2)`` ``(2N, 2(n + g))``: the limit stencil on flattened coordinates."""
    return cached(
        surface,
        "limit_csr2",
        lambda: sp.kron(surface.limit_stencil.to_csr(), sp.identity(2), format="csr"),
    )


def point_map(surface, tension, normal) -> sp.csr_matrix:
    """``M (2N, 2n)``: flattened control points to flattened finest limit positions."""
    key = ("point_map", np.asarray(tension).tobytes(), np.asarray(normal).tobytes())

    def build():
        return (limit_map2(surface) @ extended_point_map(surface, tension, normal)).tocsr()

    return cached(surface, key, build)


# --- the photometric term ----------------------------------------------------------------------


class PixelPattern:
    """The fixed sparse structure of one level's pull-warp rows (``vertices (P, 3)``,
    ``weights (P, 3)`` over ``n_vertices`` finest vertices), shared by the fits of one surface
    and image shape (cached with the rows, :func:`diffffd._fit.problem.cached_latest`).

    ``rows``: the ``(P, N)`` sparse barycentric rows (a pixel's position is ``rows @
    finest``), ``rows_t`` their transpose; :meth:`pairs`: per pixel and vertex pair ``(k, l)``
    the index of the pair ``(V_k, V_l)`` in the level's Gauss-Newton pattern, the products
    ``w_k w_l`` and the CSR structure of the ``(2N, 2N)`` block matrix (built on first use).
    """

    def __init__(self, vertices, weights, n_vertices: int):
        self.V = np.asarray(vertices, np.int64)
        self.W = np.asarray(weights, np.float64)
        self.n_vertices = int(n_vertices)
        p = self.V.shape[0]
        self.rows = sp.csr_matrix(
            (self.W.reshape(-1), self.V.reshape(-1), np.arange(0, 3 * p + 1, 3)),
            shape=(p, self.n_vertices),
        )
        self.rows_t = self.rows.T.tocsr()  # (N, P): pixel values summed onto their vertices
        self._pairs = None

    def pairs(self):
        """``(a, b, sums, structure)``: the level's vertex pairs ``(a, b)``, ``sums`` the
        sparse ``(pairs, P)`` matrix of the products ``w_k w_l`` (a pixel's contribution to
        each of its nine pairs: ``sums @ d`` adds per-pixel values ``d`` into the pairs) and
        the CSR structure of the ``(2N, 2N)`` block matrix; see the class."""
        if self._pairs is None:
            n = self.n_vertices
            key = (self.V[:, :, None] * n + self.V[:, None, :]).reshape(-1)
            pairs, slot = np.unique(key, return_inverse=True)
            ww = (self.W[:, :, None] * self.W[:, None, :]).reshape(-1)
            a, b = pairs // n, pairs % n
            p = self.V.shape[0]
            pixel = np.repeat(np.arange(p), 9)
            sums = sp.csr_matrix((ww, (slot.reshape(-1), pixel)), shape=(a.size, p))
            self._pairs = (a, b, sums, _block_structure(a, b, n))
        return self._pairs


@dataclasses.dataclass(frozen=True)
class Penalty:
    """A photometric penalty and its scale, as :func:`diffffd._fit.residuals.robust_residual`
    takes them (``ImageTerm.penalty`` and ``ImageTerm.penalty_scale``); ``scale="auto"``:
    estimated at the start of each level (:meth:`HostImageTerm.estimate_scale`)."""

    name: str = "l2"
    scale: float | str = 0.05


@dataclasses.dataclass(frozen=True)
class HostOptions:
    """The resolved settings of one host solve: ``method`` (``"lm"`` or ``"gn"``), its step
    limit and its stopping tolerances (relative cost decrease, largest parameter move)."""

    method: str
    max_steps: int | np.integer
    rtol: float
    atol: float


class HostImageTerm:
    """One photometric (or mask) term of one pyramid level, host float64.

    ``pattern``: the level's pull-warp rows (:class:`PixelPattern`, ``P`` pixels);
    ``source (P, C)``; ``target (H, W, C)``, ``gradient (H, W, C, 2)`` or None (exact bilinear
    derivative); ``scale (2,)`` full-resolution pixels per target pixel; ``pixel_scale (P,)``;
    ``penalty``: a :class:`Penalty`.
    """

    def __init__(
        self, name, pattern: PixelPattern, source, target, scale, pixel_scale, gradient,
        penalty: Penalty,
    ):  # fmt: skip
        self.name = name
        self.source = np.asarray(source, np.float64)
        self.scale = np.asarray(scale, np.float64)
        self.pixel_sq = np.asarray(pixel_scale, np.float64) ** 2
        self.penalty = penalty.name
        s = penalty.scale
        self.s = None if s == "auto" else float(s)  # "auto": set by :meth:`estimate_scale`
        t = np.asarray(target, np.float64)
        self.h, self.w, self.c = t.shape
        self.central = gradient is not None
        # Channel-major tables ``(k C, H W)``: values, then (central) x and y derivatives;
        # ``np.take`` of whole columns is twice as fast as row gathers of a pixel-major table.
        parts = [t.reshape(self.h * self.w, self.c).T]
        if self.central:
            g = np.asarray(gradient, np.float64).reshape(self.h * self.w, self.c, 2)
            parts += [g[:, :, 0].T, g[:, :, 1].T]
        self.table = np.ascontiguousarray(np.concatenate(parts, axis=0))
        self.source_t = np.ascontiguousarray(self.source.T)  # (C, P)
        self.pattern = pattern

    def _positions(self, finest):
        """``(qx, qy, inside_x, inside_y)``: the pixels' positions in the target level's grid,
        clipped as ``Photometric.positions``, and where the clip is not active (its
        derivative)."""
        rows = self.pattern.rows
        out = []
        for k, (n, sc) in enumerate(((self.w, self.scale[0]), (self.h, self.scale[1]))):
            v = (rows @ finest[:, k] + 0.5) / sc - 0.5
            hi = n - 0.5
            out.append(np.clip(v, -0.5, hi))
            out.append((v >= -0.5) & (v <= hi))
        return out[0], out[2], out[1], out[3]

    def _sample(self, qx, qy, derivative: bool):
        """Bilinear samples at ``(qx, qy)``, border pixels extended: ``values (C, P)`` and,
        with ``derivative``, ``(dx, dy)`` each ``(C, P)`` (the central-difference images
        sampled, or the exact derivative of the interpolant, 0 where the border clamps)."""
        h, w, c = self.h, self.w, self.c
        x = np.clip(qx, 0.0, w - 1.0)
        y = np.clip(qy, 0.0, h - 1.0)
        x0 = np.clip(np.floor(x), 0.0, max(w - 2, 0))
        y0 = np.clip(np.floor(y), 0.0, max(h - 2, 0))
        fx, fy = x - x0, y - y0
        i00 = (y0 * w + x0).astype(np.intp)
        dx1 = 1 if w > 1 else 0
        dy1 = w if h > 1 else 0
        table = self.table if (self.central and derivative) else self.table[:c]
        v00 = np.take(table, i00, axis=1)
        v01 = np.take(table, i00 + dx1, axis=1)
        v10 = np.take(table, i00 + dy1, axis=1)
        v11 = np.take(table, i00 + (dx1 + dy1), axis=1)
        top = v00 + fx * (v01 - v00)
        bottom = v10 + fx * (v11 - v10)
        out = top + fy * (bottom - top)
        if not derivative:
            return out, None, None
        if self.central:
            return out[:c], out[c : 2 * c], out[2 * c :]
        dx = ((1.0 - fy) * (v01 - v00) + fy * (v11 - v10)) * ((qx >= 0.0) & (qx <= w - 1.0))
        dy = (bottom - top) * ((qy >= 0.0) & (qy <= h - 1.0))
        return out, dx, dy

    def _residual_norms(self, finest):
        qx, qy, _, _ = self._positions(finest)
        v, _, _ = self._sample(qx, qy, False)
        r = v - self.source_t
        return np.einsum("cp,cp->p", r, r)

    def estimate_scale(self, finest) -> float:
        """``penalty_scale="auto"``: ``AUTO_SCALE`` robust standard deviations of the residual
        norms at ``finest`` (the level's start), ``1.4826 median_p ||r_p||`` (the MAD about 0),
        at least ``1e-3``; fixed for the level's solve (the objective does not move)."""
        t = np.sqrt(self._residual_norms(finest))
        keep = self.pixel_sq > 0
        med = float(np.median(t[keep])) if np.any(keep) else 0.0
        self.s = max(AUTO_SCALE * 1.4826 * med, 1e-3)
        return self.s

    def _rho(self, t2):
        """``(rho(t2), rho'(t2))`` of the penalty, ``t2 = |r|^2`` per pixel."""
        s = self.s
        if self.penalty == "l2":
            return t2, np.ones_like(t2)
        if self.penalty == "cauchy":
            u = t2 / (s * s)
            return s * s * np.log1p(u), 1.0 / (1.0 + u)
        if self.penalty == "charbonnier":
            root = np.sqrt(1.0 + t2 / (s * s))
            return 2.0 * s * s * (root - 1.0), 1.0 / root
        # huber
        t = np.sqrt(t2)
        big = t > s
        rho = np.where(big, 2.0 * s * t - s * s, t2)
        d = np.where(big, s / np.where(big, t, 1.0), 1.0)
        return rho, d

    def cost(self, finest) -> float:
        """``sum_p pixel_scale_p^2 rho(|r_p|^2)`` (the squared norm of the raw term)."""
        rho, _ = self._rho(self._residual_norms(finest))
        return float(np.einsum("p,p->", self.pixel_sq, rho))

    def linearise(self, finest, n_vertices):
        """``(cost, vertex gradient (N, 2), blocks)``, all unscaled, in one pass over the
        pixels; ``blocks()`` gives the finest Gauss-Newton blocks ``(structure, xx, xy, yy)``:
        the 2x2 block entries of ``sum_p w_pa w_pb D_p`` at each vertex pair of the level's
        pattern (IRLS weights included), built only when called.
        """
        qx, qy, inx, iny = self._positions(finest)
        v, gx, gy = self._sample(qx, qy, True)
        r = v - self.source_t  # (C, P)
        rho, drho = self._rho(np.einsum("cp,cp->p", r, r))
        omega = self.pixel_sq * drho  # IRLS weight
        jx = gx * (inx / self.scale[0])  # (C, P): d r / d q (full-res px)
        jy = gy * (iny / self.scale[1])
        bx = omega * np.einsum("cp,cp->p", r, jx)  # half the gradient
        by = omega * np.einsum("cp,cp->p", r, jy)
        rows_t = self.pattern.rows_t
        grad = np.stack([rows_t @ bx, rows_t @ by], axis=1)

        def blocks():
            dxx = omega * np.einsum("cp,cp->p", jx, jx)
            dxy = omega * np.einsum("cp,cp->p", jx, jy)
            dyy = omega * np.einsum("cp,cp->p", jy, jy)
            _, _, sums, structure = self.pattern.pairs()
            out = sums @ np.stack([dxx, dxy, dyy], axis=1)
            return (structure, out[:, 0], out[:, 1], out[:, 2])

        return float(np.einsum("p,p->", self.pixel_sq, rho)), grad, blocks


def _sq(r: np.ndarray) -> float:
    """``sum(r**2)`` without BLAS (whose threads cost more than the sum on a busy machine)."""
    return float(np.sum(r * r))


def _block_structure(a, b, n_vertices):
    """CSR structure of the ``(2N, 2N)`` matrix with a 2x2 block at each vertex pair
    ``(a, b)`` (sorted by ``a`` then ``b``): ``(indptr, indices, positions)``, ``positions``
    ``(4, m)`` the data slots of each pair's ``xx, xy, yx, yy`` entries."""
    count = np.bincount(a, minlength=n_vertices)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    indptr = np.concatenate([[0], np.cumsum(np.repeat(2 * count, 2))])
    j = np.arange(a.size) - start[a]
    base, c = 4 * start[a] + 2 * j, 2 * count[a]
    pos = np.stack([base, base + 1, base + c, base + c + 1])
    indices = np.empty(4 * a.size, np.int64)
    indices[pos[0]] = indices[pos[2]] = 2 * b
    indices[pos[1]] = indices[pos[3]] = 2 * b + 1
    return indptr, indices, pos


def _block_matrix(structure, xx, xy, yy, n_vertices) -> sp.csr_matrix:
    """The ``(2N, 2N)`` matrix with 2x2 blocks ``[[xx, xy], [xy, yy]]`` (see
    :func:`_block_structure`)."""
    indptr, indices, pos = structure
    data = np.empty(indices.size)
    data[pos[0]], data[pos[1]], data[pos[2]], data[pos[3]] = xx, xy, xy, yy
    return sp.csr_matrix((data, indices, indptr), shape=(2 * n_vertices, 2 * n_vertices))


# --- the problem --------------------------------------------------------------------------------

_J90 = np.array([[0.0, -1.0], [1.0, 0.0]])


class _Level:
    """One host least-squares problem (a pyramid level, or a landmark / pose fit) in the
    flattened parameters ``y = (displacement of the free points, log tension, normal)``.

    ``images``: ``[(HostImageTerm, scale)]``; ``observations``: ``[(_Observations, name)]``
    (landmarks, poses: fixed rows of finest vertices against targets); ``scales``:
    ``sqrt(weight / count)`` per term name.
    """

    def __init__(self, setup, images, observations, reg, scales):
        surface = setup.surface
        mesh = surface.mesh
        self.setup = setup
        self.surface = surface
        self.N = surface.n_vertices
        self.n = mesh.n_points
        self.cols = (2 * setup.free[:, None] + np.arange(2)).ravel()
        self.nu = self.cols.size
        self.kt, self.ka = setup.tension_slots.size, setup.normal_slots.size
        self.size = self.nu + self.kt + self.ka
        self.fixed_tags = self.kt == 0 and self.ka == 0
        self.x0 = setup.points0.reshape(-1).copy()
        self.S2 = limit_map2(surface)
        if self.fixed_tags:
            M = point_map(surface, setup.tension0, setup.normal0)
            self.G0 = M[:, self.cols].tocsr()
            self.G0T = self.G0.T.tocsr()
            self.finest0 = M @ self.x0
        else:
            self.G0 = None
            self.finest0 = None
            self._ghosts()
        self.images = images
        self.scales = scales
        # observation terms: r = rows2 @ finest - target (scaled per row); J = rows2 @ G
        self.obs = []
        for ob, name in observations:
            sc = scales[name] * np.repeat(np.sqrt(ob.row_weights), 2)
            R2 = (sp.diags(sc) @ sp.kron(ob.rows, sp.identity(2), format="csr")).tocsr()
            J = None if self.G0 is None else (R2 @ self.G0).tocsr()
            self.obs.append((name, scales[name], R2, sc * ob.target.reshape(-1), J))
        # points-only terms with a constant Jacobian (in all parameters)
        self.linear = []
        H = sp.csr_matrix((self.size, self.size))
        if reg.smoothness > 0:
            L = cached(
                surface,
                "laplacian",
                lambda: laplacian_matrix(mesh.triangles, mesh.n_points, mesh.points),
            )
            L2 = sp.kron(L, sp.identity(2), format="csr")
            sc = scales["smoothness"]
            B = self._pad(sc * L2[:, self.cols])
            c = sc * (L2 @ (self.x0 - mesh.points.reshape(-1)))
            self.linear.append(("smoothness", sc, B, c))
            H = H + (B.T @ B).tocsr()
        self.rigid = None
        if reg.rigidity > 0:
            inv, sqa = cached(
                surface, "rigidity", lambda: rigidity_arrays(mesh.points, mesh.triangles)
            )
            tri = mesh.triangles
            m = tri.shape[0]
            # residual (f, i, j) = sqrt(a_f) (sum_c D_ic inv_cj - R_ij), D_i0 = x1 - x0,
            # D_i1 = x2 - x0; linear in the points once R is held fixed
            coef = np.stack([-(inv[:, 0, :] + inv[:, 1, :]), inv[:, 0, :], inv[:, 1, :]], 1)
            rows, cols, vals = [], [], []
            for i in range(2):
                for jj in range(2):
                    for v in range(3):
                        rows.append(4 * np.arange(m) + 2 * i + jj)
                        cols.append(2 * tri[:, v] + i)
                        vals.append(sqa * coef[:, v, jj])
            Jr = sp.csr_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                shape=(4 * m, 2 * self.n),
            )
            sc = scales["rigidity"]
            Jf = self._pad(sc * Jr[:, self.cols])
            H = H + (Jf.T @ Jf).tocsr()
            self.rigid = (tri, inv, sqa, sc, Jf)
        self.H_const = H
        self.fold = None
        if reg.foldover > 0:
            rest_area = cached(
                surface, "rest_area", lambda: signed_areas(surface.rest, surface.triangles)
            )
            self.fold = (surface.triangles, 1.0 / rest_area, reg.foldover_fraction)
            self._corners = [np.ascontiguousarray(surface.triangles[:, k]) for k in range(3)]

    def names(self) -> list[str]:
        out = [t.name for t, _ in self.images] + [o[0] for o in self.obs]
        out += [t[0] for t in self.linear]
        return (
            out + ["rigidity"] * (self.rigid is not None) + ["foldover"] * (self.fold is not None)
        )

    def _pad(self, B) -> sp.csr_matrix:
        """``B`` over the point columns, zero columns for log tension and normal."""
        if self.size == self.nu:
            return sp.csr_matrix(B)
        return sp.hstack([B, sp.csr_matrix((B.shape[0], self.size - self.nu))], format="csr")

    def _ghosts(self):
        """Each ghost's extended index, owner ``P`` and the parameter columns of its tag."""
        lay = self.surface.layout
        n, nb = self.n, lay.border_p.size
        gi = [n + np.arange(2 * nb), n + 2 * nb + np.arange(lay.spoke_p.size)]
        gp = [np.repeat(lay.border_p, 2), lay.spoke_p]
        slot = [np.repeat(lay.border_slot, 2), lay.interior_slot[lay.spoke_islot]]
        gi, gp, slot = (np.concatenate(a).astype(np.int64) for a in (gi, gp, slot))
        k = len(self.surface.mesh.interpolating)
        col_t = np.full(k, -1)
        col_t[self.setup.tension_slots] = self.nu + np.arange(self.kt)
        col_a = np.full(k, -1)
        col_a[self.setup.normal_slots] = self.nu + self.kt + np.arange(self.ka)
        self.ghost = (gi, gp, col_t[slot], col_a[slot])

    def unpack(self, y):
        x = self.x0.copy()
        x[self.cols] += y[: self.nu]
        t = self.setup.tension0.copy()
        a = self.setup.normal0.copy()
        t[self.setup.tension_slots] = np.exp(y[self.nu : self.nu + self.kt])
        a[self.setup.normal_slots] = y[self.nu + self.kt :]
        return x, t, a

    def pack(self, y: dict) -> np.ndarray:
        parts = [np.asarray(y.get("displacement", np.zeros((0, 2))), np.float64).reshape(-1)]
        parts.append(np.asarray(y.get("log_tension", np.zeros(0)), np.float64))
        parts.append(np.asarray(y.get("normal", np.zeros(0)), np.float64))
        return np.concatenate(parts)

    def as_dict(self, y) -> dict:
        out = {}
        if self.nu:
            out["displacement"] = y[: self.nu].reshape(-1, 2)
        if self.kt:
            out["log_tension"] = y[self.nu : self.nu + self.kt]
        if self.ka:
            out["normal"] = y[self.nu + self.kt :]
        return out

    def pose(self, y, jacobian: bool):
        """``(points (2n,), finest (N, 2), G (2N, size) or None)``: ``G = d finest / d y``."""
        x, t, a = self.unpack(y)
        if self.fixed_tags:
            return x, (self.finest0 + self.G0 @ y).reshape(-1, 2), self.G0
        ext = self.surface.extended_points_numpy(x.reshape(-1, 2), tension=t, normal=a)
        finest = (self.S2 @ ext.reshape(-1)).reshape(-1, 2)
        if not jacobian:
            return x, finest, None
        E = extended_point_map(self.surface, t, a, check=False)
        gi, gp, ct, ca = self.ghost
        arm = ext[gi] - ext[gp]  # ghost - P: R(normal) / tension times a linear part
        rows, cols, vals = [], [], []
        for col, d in ((ct, -arm), (ca, arm @ _J90.T)):  # d/dlog t, d/d normal
            keep = col >= 0
            for c in range(2):
                rows.append(2 * gi[keep] + c)
                cols.append(col[keep])
                vals.append(d[keep, c])
        D = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(E.shape[0], self.size),
        )
        Dext = sp.hstack([E[:, self.cols], D[:, self.nu :]], format="csr")
        return x, finest, (self.S2 @ Dext).tocsr()

    # nonlinear regularisers
    def _rigidity(self, x):
        tri, inv, sqa, _, _ = self.rigid
        p = x.reshape(-1, 2)[tri]
        D = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=-1)
        J = D @ inv
        a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
        cx, sx = a + d, c - b
        n2 = cx * cx + sx * sx
        ok = n2 > np.finfo(np.float64).tiny * 1e6
        inv_n = 1.0 / np.sqrt(np.where(ok, n2, 1.0))
        cos, sin = np.where(ok, cx * inv_n, 1.0), np.where(ok, sx * inv_n, 0.0)
        r = np.stack([a - cos, b + sin, c - sin, d - cos], axis=-1)
        return (r * sqa[:, None]).reshape(-1)

    def _foldover(self, fin, jacobian: bool):
        tri, inv_area, tau = self.fold
        corners = self._corners  # gathers of contiguous columns: 6x faster than fin[tri]
        px, py = np.ascontiguousarray(fin[:, 0]), np.ascontiguousarray(fin[:, 1])
        x0, y0 = px.take(corners[0]), py.take(corners[0])
        ax, ay = px.take(corners[1]) - x0, py.take(corners[1]) - y0
        bx, by = px.take(corners[2]) - x0, py.take(corners[2]) - y0
        area = 0.5 * (ax * by - ay * bx)
        gap = np.maximum(tau - area * inv_area, 0.0)
        r = gap**2 / tau
        if not jacobian:
            return r, None
        act = np.flatnonzero(gap > 0)
        if act.size == 0:
            return r, None
        e1 = np.stack([ax[act], ay[act]], -1)
        e2 = np.stack([bx[act], by[act]], -1)
        t = tri[act]
        dA = np.stack(
            [
                0.5 * np.stack([e1[:, 1] - e2[:, 1], e2[:, 0] - e1[:, 0]], -1),
                0.5 * np.stack([e2[:, 1], -e2[:, 0]], -1),
                0.5 * np.stack([-e1[:, 1], e1[:, 0]], -1),
            ],
            axis=1,
        )  # (K, 3, 2) d area / d vertex
        coef = (-2.0 * gap[act] * inv_area[act] / tau)[:, None, None] * dA
        rows = np.repeat(np.arange(act.size), 6)
        cols = (2 * t[:, :, None] + np.arange(2)).reshape(-1)
        J = sp.csr_matrix((coef.reshape(-1), (rows, cols)), shape=(act.size, 2 * self.N))
        return r, (act, J)

    def evaluate(self, y, with_system: bool):
        """``(cost, norms)`` or ``(cost, norms, H, g)`` at ``y`` (``g`` half the gradient,
        ``H`` the sparse Gauss-Newton matrix)."""
        if with_system:
            cost, norms, g, hessian = self.linearise(y)
            return cost, norms, hessian(), g
        x, fin, _ = self.pose(y, False)
        if not (np.all(np.isfinite(fin)) and np.all(np.isfinite(x))):
            return np.nan, dict.fromkeys(self.names(), np.nan)
        norms, cost = {}, 0.0
        for term, sc in self.images:
            c = term.cost(fin)
            norms[term.name] = np.sqrt(c)
            cost += sc * sc * c
        return cost + self._other_terms(y, x, fin, None, norms, None, None), norms

    def _other_terms(self, y, x, fin, G, norms, g, jacobians) -> float:
        """The cost of every term but the images at ``y`` (``x`` the points, ``fin`` the
        finest positions), their norms into ``norms``; with ``G`` (``d fin / d y``) also their
        half gradient into ``g`` and the Jacobians whose ``J^T J`` is not constant into
        ``jacobians``."""
        cost = 0.0
        for name, sc, R2, target, J in self.obs:
            r = R2 @ fin.reshape(-1) - target
            norms[name] = np.sqrt(_sq(r)) / sc
            cost += _sq(r)
            if G is not None:
                J = (R2 @ G).tocsr() if J is None else J
                jacobians.append(J)
                g += J.T @ r
        for name, sc, B, c in self.linear:
            r = B @ y + c
            norms[name] = np.sqrt(_sq(r)) / sc
            cost += _sq(r)
            if G is not None:
                g += B.T @ r
        if self.rigid is not None:
            sc, Jf = self.rigid[3], self.rigid[4]
            r = self._rigidity(x)
            norms["rigidity"] = np.sqrt(_sq(r))
            cost += sc * sc * _sq(r)
            if G is not None:
                g += Jf.T @ (sc * r)
        if self.fold is not None:
            r, jac = self._foldover(fin, G is not None)
            sc = self.scales["foldover"]
            norms["foldover"] = np.sqrt(_sq(r))
            cost += sc * sc * _sq(r)
            if jac is not None:
                act, J = jac
                Ju = (sc * (J @ G)).tocsr()
                jacobians.append(Ju)
                g += Ju.T @ (sc * r[act])
        return cost

    def linearise(self, y):
        """``(cost, norms, g, hessian)`` at ``y``: ``g`` half the gradient, ``hessian`` the
        sparse Gauss-Newton matrix (:class:`_GaussNewtonMatrix`: ``hessian()`` builds it,
        ``hessian.matvec(v)`` multiplies without building it), built only when asked (its
        sparse products cost more than the pass over the pixels that gives ``g``)."""
        x, fin, G = self.pose(y, True)
        g = np.zeros(self.size)
        if not (np.all(np.isfinite(fin)) and np.all(np.isfinite(x))):
            nan = sp.csr_matrix(([np.nan], ([0], [0])), shape=(self.size,) * 2)
            return np.nan, dict.fromkeys(self.names(), np.nan), g, lambda: nan
        norms, cost = {}, 0.0
        GT = self.G0T if G is self.G0 else G.T.tocsr()
        gv_total = np.zeros((self.N, 2))
        pending = []  # (weight, blocks()) of the image terms
        for term, sc in self.images:
            c, gv, blocks = term.linearise(fin, self.N)
            gv_total += sc * sc * gv
            pending.append((sc * sc, blocks))
            norms[term.name] = np.sqrt(c)
            cost += sc * sc * c
        if pending:
            g += GT @ gv_total.reshape(-1)
        jacobians = []  # of the observation and fold-over terms, for H
        cost += self._other_terms(y, x, fin, G, norms, g, jacobians)

        hessian = _GaussNewtonMatrix(self.H_const, G, GT, pending, jacobians, self.N)
        return cost, norms, g, hessian


class _GaussNewtonMatrix:
    """The Gauss-Newton matrix ``H = H_const + G^T Hn G + sum J^T J`` at one point, built only
    when asked: calling it gives the sparse matrix (two sparse-sparse products), ``matvec(v)``
    its product with a vector (three sparse matrix-vector products, no sparse-sparse one).
    ``Hn`` (the pixels summed into the finest vertex blocks) is assembled once, on first use.
    """

    def __init__(self, H_const, G, GT, pending, jacobians, n_vertices):
        self.H_const, self.G, self.GT = H_const, G, GT
        self.pending, self.jacobians, self.N = pending, jacobians, n_vertices
        self._Hn = None

    def _finest(self):
        if self._Hn is None and self.pending:
            built = [(w, blocks()) for w, blocks in self.pending]
            self._Hn = sum(
                _block_matrix(blk[0], w * blk[1], w * blk[2], w * blk[3], self.N)
                for w, blk in built
            )
        return self._Hn

    def __call__(self) -> sp.csr_matrix:
        H = self.H_const
        Hn = self._finest()
        if Hn is not None:
            H = H + self.GT @ (Hn @ self.G)
        for J in self.jacobians:
            H = H + J.T @ J
        return sp.csr_matrix(H)

    def matvec(self, v: np.ndarray) -> np.ndarray:
        out = self.H_const @ v
        Hn = self._finest()
        if Hn is not None:
            out += self.GT @ (Hn @ (self.G @ v))
        for J in self.jacobians:
            out += J.T @ (J @ v)
        return out


def _damping(H: sp.spmatrix) -> np.ndarray:
    """Marquardt's scaling: ``diag(H)``, at least ``1e-12`` of its largest entry."""
    d = H.diagonal()
    return np.maximum(d, 1e-12 * max(float(d.max(initial=0.0)), 1e-300))


def _factor(H: sp.spmatrix, lam: float):
    """The step of the damped system: ``g -> -(H + lam diag(H))^-1 g`` (Marquardt's scaling;
    a tiny ridge where ``diag(H)`` is 0), factored once.

    ``H`` is sparse (control points couple with their neighbours only): SuperLU factors it in
    a millisecond or two and, unlike LAPACK (dense or banded Cholesky), never starts BLAS
    threads: LAPACK's banded Cholesky of the image fits' reordered systems takes half
    SuperLU's time, but one factorisation in a few takes 50 times longer when the BLAS
    threads wait for a busy core (seen on this 2-core machine even when quiet).
    """
    A = (H + sp.diags(lam * _damping(H))).tocsc()
    try:
        # symmetric positive definite: symmetric mode, minimum degree on A^T + A, no pivoting
        lu = spla.splu(
            A,
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
    except RuntimeError:  # exactly singular
        return lambda g: -spla.lsqr(A, g, atol=1e-12, btol=1e-12)[0]
    return lambda g: -lu.solve(g)


def host_solve(setup, images, observations, reg, scales, *, y0, options: HostOptions):
    """One host solve: ``(y dict, result, steps, norms, cost)`` like
    :func:`diffffd._fit.solve.solve`; ``y0`` the start parameters (a dict as
    :meth:`diffffd._fit.problem._Setup.y0` gives); ``images``, ``observations``, ``scales``
    as :class:`_Level` takes them."""
    TRACES["host"] += 1
    lvl = _Level(setup, images, observations, reg, scales)
    y = lvl.pack(y0)
    if any(t.s is None for t, _ in images):
        fin = lvl.pose(y, False)[1]
        for t, _ in images:
            if t.s is None:
                t.estimate_scale(fin)
    u, result, steps, norms, cost = _iterate(lvl, y, options)
    return lvl.as_dict(u), result, steps, norms, cost


def _decreases(new, cost) -> bool:
    return bool(np.isfinite(new[0]) and new[0] < cost)


def _pcg(apply, g: np.ndarray, step, rtol: float, max_steps: int):
    """``x`` with ``apply(x) ~ -g`` by conjugate gradients preconditioned with ``step`` (``r
    -> -M r``, the factored step of an earlier matrix), started at ``step(g)``; converged
    when the preconditioned residual ``r^T M r`` is below ``rtol^2`` of its value at ``x =
    0``. ``None`` when it is not within ``max_steps`` iterations (or ``apply`` is not
    positive along a search direction)."""
    x = step(g)  # M b, b = -g
    rz0 = -float(g @ x)  # b^T M b
    if not rz0 > 0:
        return x if rz0 == 0 else None
    r = -g - apply(x)
    z = -step(r)
    rz = float(r @ z)
    p = z
    for _ in range(max_steps):
        if rz <= rtol * rtol * rz0:
            return x
        Ap = apply(p)
        pAp = float(p @ Ap)
        if not pAp > 0:
            return None
        alpha = rz / pAp
        x = x + alpha * p
        r = r - alpha * Ap
        z = -step(r)
        rz, rz_old = float(r @ z), rz
        p = z + (rz / rz_old) * p
    return x if rz <= rtol * rtol * rz0 else None


def _damped(matvec, ridge: np.ndarray):
    """``v -> matvec(v) + ridge * v``."""
    return lambda v: matvec(v) + ridge * v


def _iterate(lvl, u, options: HostOptions, reuse=None):
    """Damped Gauss-Newton steps from ``u``; ``(u, result, steps, norms, cost)``.

    ``reuse`` (default: when the level has image terms) keeps the factored Gauss-Newton
    matrix across steps as a preconditioner: each later step solves the damped system of the
    *current* matrix by conjugate gradients preconditioned with the kept factor (matrix-free
    products ``G^T Hn G v``, :class:`_GaussNewtonMatrix`; to ``_CG_RTOL``), so a step costs
    one pass over the pixels (cost and gradient at the trial point, which is the next step's
    gradient when the step is taken) and a few products, not the sparse-sparse products and
    the factorisation of a new matrix. The matrix is rebuilt and refactored only when CG does
    not converge within ``_CG_STEPS`` iterations (the kept factor no longer resembles the
    current matrix) or LM raises its damping after a failed step. Without ``reuse`` every step
    builds and factors a new matrix (landmark and pose fits, where that is cheap).
    """
    method, max_steps, rtol, atol = options.method, options.max_steps, options.rtol, options.atol
    if reuse is None:
        reuse = bool(lvl.images)
    steps = 0
    cost, norms, g, hessian = lvl.linearise(u)
    H = hessian()
    if not (np.isfinite(cost) and np.all(np.isfinite(H.data)) and np.all(np.isfinite(g))):
        return u, HOST_RESULTS.nonfinite, 0, norms, cost
    result = HOST_RESULTS.nonlinear_max_steps_reached
    lam = 1e-3 if method == "lm" else 1e-12
    retries = 0
    step, damp, fresh = _factor(H, lam), _damping(H), True
    while steps < max_steps:
        steps += 1
        du = None
        if not fresh:  # the kept factor preconditions CG on the current matrix
            damped = _damped(hessian.matvec, lam * damp)
            du = _pcg(damped, g, step, _CG_RTOL, _CG_STEPS)
            if du is None:  # no longer a good preconditioner: a new matrix and factor
                H = hessian()
                if not np.all(np.isfinite(H.data)):
                    result = HOST_RESULTS.nonfinite
                    break
                step, damp, fresh = _factor(H, lam), _damping(H), True
        if fresh:
            du = step(g)
        model = H.dot if fresh else hessian.matvec  # the current Gauss-Newton matrix
        t = 1.0
        new = lvl.linearise(u + du) if reuse else None
        if new is None or not _decreases(new, cost):
            # Backtracking: halves of the step until the cost decreases (trials cost a third
            # of a step: positions and samples only).
            t, c_new = (0.5 if reuse else 1.0), np.inf
            for _ in range(_BACKTRACKS + (not reuse)):
                c_new, _ = lvl.evaluate(u + t * du, False)
                if np.isfinite(c_new) and c_new < cost:
                    break
                t *= 0.5
            else:
                t = 0.0
            if t == 0.0:
                # No decrease along the step, even at 1/16 of it. Where the model still
                # promises a real decrease, damp harder (LM: towards steepest descent) and try
                # again; else the Gauss-Newton model (whose central-difference Jacobian is not
                # the exact derivative for images) has reached the accuracy it can give:
                # converged.
                promised = -(2.0 * float(np.sum(g * du)) + float(np.sum(du * model(du))))
                if method == "lm" and retries < 2 and promised > 100.0 * rtol * cost:
                    lam, retries = lam * 10.0, retries + 1
                    if not fresh:
                        H = hessian()
                        damp = _damping(H)
                    step, fresh = _factor(H, lam), True
                    continue
                result = HOST_RESULTS.successful
                break
            new = lvl.linearise(u + t * du)
        retries = 0
        # The model along the step: cost(u + s du) ~ cost + s slope + s^2 curvature.
        slope = 2.0 * float(np.sum(g * du))
        curvature = float(np.sum(du * model(du)))
        decrease = cost - new[0]
        du = t * du
        u = u + du
        cost, norms, g, hessian = new
        if not (np.isfinite(cost) and np.all(np.isfinite(g))):
            result = HOST_RESULTS.nonfinite
            break
        if np.max(np.abs(du), initial=0.0) <= atol or decrease <= rtol * cost:
            result = HOST_RESULTS.successful
            break
        if method == "lm":  # Nielsen's update from the gain ratio of the step taken
            predicted = -(slope + curvature)
            gain = decrease / predicted if predicted > 0 else 0.0
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3) if t == 1.0 else 2.0 / t
        if reuse:
            fresh = False
        else:
            H = hessian()
            if not np.all(np.isfinite(H.data)):
                result = HOST_RESULTS.nonfinite
                break
            step, damp = _factor(H, lam), _damping(H)
    return u, result, steps, norms, cost
