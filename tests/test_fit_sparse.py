"""The host solver's linear algebra (diffffd/_fit/sparse.py; docs/method.md §Solvers): the
pixel-pair sums, the matrix-free Gauss-Newton product and the preconditioned CG step."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import zoo
from scipy.ndimage import gaussian_filter

import diffffd._fit.problem as fitmod
import diffffd._fit.sparse as sparsemod
from diffffd import ControlMesh, Regularisation, Surface, Unknowns
from diffffd._warp import PullWarp


def _spd(n, seed):
    """A sparse symmetric positive definite matrix: a path Laplacian plus a random diagonal."""
    rng = np.random.default_rng(seed)
    L = sp.diags([-np.ones(n - 1), 2.0 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    return sp.csr_matrix(L + sp.diags(rng.uniform(0.1, 1.0, n)))


def test_pcg_with_an_earlier_factor_solves_the_current_system():
    """The kept factor of one matrix preconditions CG on another: the answer is the direct
    solve's, to the tolerance asked."""
    A_old, A_new = _spd(60, 0), _spd(60, 1) * 1.3
    g = np.random.default_rng(2).normal(size=60)
    step = sparsemod._factor(A_old, 0.0)
    x = sparsemod._pcg(lambda v: A_new @ v, g, step, 1e-10, 100)
    np.testing.assert_allclose(x, spla.spsolve(A_new.tocsc(), -g), rtol=1e-7, atol=1e-9)
    assert sparsemod._pcg(lambda v: A_new @ v, g, step, 1e-10, 1) is None  # not in 1 step
    same = sparsemod._factor(A_new, 0.0)  # the factor of the matrix itself: no iteration
    np.testing.assert_allclose(sparsemod._pcg(lambda v: A_new @ v, g, same, 1e-6, 0), same(g))


def test_pixel_pair_sums_match_a_loop():
    """``PixelPattern.pairs()``: ``sums @ d`` adds ``w_k w_l d_p`` of every pixel into the
    pair of its vertices ``(V_k, V_l)``."""
    rng = np.random.default_rng(0)
    n, p = 9, 40
    V = np.stack([rng.choice(n, 3, replace=False) for _ in range(p)])
    W = rng.dirichlet([1.0, 1.0, 1.0], p)
    a, b, sums, _ = sparsemod.PixelPattern(V, W, n).pairs()
    d = rng.normal(size=p)
    dense = np.zeros((n, n))
    for q in range(p):
        for k in range(3):
            for m in range(3):
                dense[V[q, k], V[q, m]] += W[q, k] * W[q, m] * d[q]
    np.testing.assert_allclose(sums @ d, dense[a, b], atol=1e-12)
    assert np.count_nonzero(dense) == a.size


@pytest.fixture(scope="module")
def level():
    """A host image level (Cauchy penalty, smoothness, fold-over barrier) on a small grid."""
    rng = np.random.default_rng(3)
    src = gaussian_filter(rng.random((40, 40)), 2.5)
    tgt = np.roll(src, 1, axis=1)
    pts, tri = zoo.grid(5, 5, h=10.0)
    surface = Surface(ControlMesh(pts - 3.0, tri), levels=1)
    warp = PullWarp.from_surface(surface, (40, 40))
    pix = np.asarray(warp.pixels)
    term = sparsemod.HostImageTerm(
        "photometric", sparsemod.PixelPattern(warp.vertices, warp.weights, surface.n_vertices),
        src.reshape(-1, 1)[pix], tgt[:, :, None], np.ones(2), np.ones(pix.size), None,
        sparsemod.Penalty("cauchy", 0.05),
    )  # fmt: skip
    setup = fitmod._Setup(surface, Unknowns())
    reg = Regularisation(smoothness=1e-3, foldover=1e-3)
    scales = {"photometric": float(np.sqrt(1.0 / pix.size)), "smoothness": 1e-2, "foldover": 1.0}
    return sparsemod._Level(setup, [(term, scales["photometric"])], [], reg, scales)


def test_gauss_newton_product_is_the_matrix_product(level):
    """``hessian.matvec(v)`` (matrix-free, ``G^T Hn G v``) equals ``hessian() @ v``, also where
    the fold-over barrier is active."""
    rng = np.random.default_rng(4)
    for scale in (0.3, 6.0):  # 6 px: some finest triangles fold, the barrier is active
        y = rng.normal(scale=scale, size=level.size)
        _, _, _, hessian = level.linearise(y)
        H = hessian()
        assert bool(hessian.jacobians) == (scale > 1)  # the barrier's Jacobian
        v = rng.normal(size=level.size)
        np.testing.assert_allclose(hessian.matvec(v), H @ v, rtol=1e-10, atol=1e-12)
