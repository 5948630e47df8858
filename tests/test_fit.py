"""Fitting (docs/method.md §Fitting): landmarks, poses, images; residual terms, gradients, failure
paths, CLI.
"""

import importlib
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.sparse as sp
import zoo
from jax.test_util import check_grads
from scipy.ndimage import gaussian_filter, map_coordinates

import diffffd
import diffffd._fit.observations as obsmod
import diffffd._fit.problem as fitmod
import diffffd._fit.sparse as sparsemod
from diffffd import (
    ControlMesh,
    FitError,
    Pyramid,
    Regularisation,
    Surface,
    Unknowns,
    fit_image,
    fit_landmarks,
    fit_pose,
)
from diffffd._fit.residuals import (
    Foldover,
    Landmarks,
    Photometric,
    PoseState,
    Rigidity,
    Smoothness,
    SurfaceArrays,
    extended_point_map,
    finest_positions,
    laplacian_matrix,
    observation_matrix,
    rigidity_arrays,
)
from diffffd._locate import locate_points
from diffffd._warp import PullWarp

# A jittered 6x6 grid (spacing 10) with border (2, 3, 30) and interior (7, 8, 14, 21)
# interpolating vertices, as in test_surface.py.
GRID = zoo.jittered_grid(6, 6, amount=0.15, seed=4)
TAGS = [2, 3, 30, 7, 8, 14, 21]
INTERIOR_TAGS = [7, 8, 14, 21]


@pytest.fixture(scope="module")
def tagged():
    pts, tri = GRID
    return Surface(ControlMesh(pts, tri, interpolating=TAGS), levels=2)


@pytest.fixture(scope="module")
def tagged_turned():
    """Non-zero normals: the ghost map mixes x and y (the coupled linear path)."""
    pts, tri = GRID
    k = len(TAGS)
    mesh = ControlMesh(pts, tri, interpolating=TAGS, normal=np.linspace(-0.3, 0.3, k))
    return Surface(mesh, levels=1)


def _random_pose(surface, seed, scale=1.5):
    rng = np.random.default_rng(seed)
    k = len(surface.mesh.interpolating)
    points = surface.mesh.points + rng.normal(scale=scale, size=surface.mesh.points.shape)
    return points, rng.uniform(0.6, 1.6, k), rng.uniform(-0.4, 0.4, k)


# --- linear maps -------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["tagged", "tagged_turned"])
def test_linear_maps_match_the_surface(which, request):
    s = request.getfixturevalue(which)
    points, tension, normal = _random_pose(s, 1)
    E = extended_point_map(s, tension, normal)
    want = s.extended_points_numpy(points, tension=tension, normal=normal)
    np.testing.assert_allclose((E @ points.ravel()).reshape(-1, 2), want, atol=1e-11)
    arrays = SurfaceArrays.from_surface(s, jnp.float64)
    fin = finest_positions(arrays, jnp.asarray(points), jnp.asarray(tension), jnp.asarray(normal))
    ref = s.evaluate(points, tension=tension, normal=normal)
    np.testing.assert_allclose(np.asarray(fin), np.asarray(ref), atol=1e-11)
    rows = sp.csr_matrix(np.eye(s.n_vertices)[[0, 5, 17]])
    B = observation_matrix(s, rows, E)
    np.testing.assert_allclose((B @ points.ravel()).reshape(-1, 2), np.asarray(ref)[[0, 5, 17]])


def test_affine_precise_laplacian_annihilates_affine_maps():
    pts, tri = zoo.random_delaunay(30, seed=3)
    L = laplacian_matrix(tri, len(pts), pts)
    A = np.array([[1.2, 0.3], [-0.4, 0.9]])
    X = pts @ A.T + [5.0, -2.0]
    # Rounding: the weights come from a small least-squares solve per vertex, so L @ X is zero
    # up to a few thousand eps of ||L|| ||X|| (measured up to ~2e3 over 40 random nets; the
    # BLAS decides the digits). A real bug (weights not affine-precise) is O(1e-2) or more.
    tol = 1e4 * np.finfo(np.float64).eps * abs(L).sum(axis=1).max() * np.abs(X).max()
    np.testing.assert_allclose(L @ X, 0.0, atol=tol)
    assert np.abs(L @ (X + 0.01 * np.sin(X))).max() > 1e3 * tol  # non-affine: far from 0
    U = laplacian_matrix(tri, len(pts))
    np.testing.assert_allclose(U @ np.ones(len(pts)), 0.0, atol=1e-12)
    assert not np.allclose(U @ pts, 0.0)  # the uniform umbrella is not affine-precise


# --- landmarks ---------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["tagged", "tagged_turned"])
def test_landmarks_at_interpolating_vertices_are_hit_exactly(which, request):
    s = request.getfixturevalue(which)
    rng = np.random.default_rng(2)
    src = s.mesh.points[TAGS]
    tgt = src + rng.normal(scale=2.0, size=src.shape)
    r = fit_landmarks(s, src, tgt, smoothness=0.0)
    assert r.success and r.result == optx.RESULTS.successful
    assert r.steps == 1 and r.message.startswith("linear")
    out = np.asarray(s.evaluate(r.points, tension=r.tension, normal=r.normal))
    np.testing.assert_allclose(out[TAGS], tgt, atol=1e-9)
    assert r.residuals["landmarks"] < 1e-9
    # The default (small) smoothness still interpolates to well below a pixel.
    r = fit_landmarks(s, src, tgt)
    assert r.success and r.residuals["landmarks"] < 1e-3
    assert set(r.residuals) == {"landmarks", "smoothness"}


def test_landmarks_anywhere_and_minimum_norm(tagged):
    s = tagged
    rng = np.random.default_rng(3)
    inside = rng.uniform(15, 35, (6, 2))
    tgt = inside + rng.normal(scale=1.0, size=inside.shape)
    r = fit_landmarks(s, inside, tgt, smoothness=0.0, weights=np.full(6, 2.0))
    loc = locate_points(inside, s.rest, s.triangles)
    fin = np.asarray(s.evaluate(r.points))
    got = np.einsum("pk,pkd->pd", loc.barycentric, fin[s.triangles[loc.triangle]])
    np.testing.assert_allclose(got, tgt, atol=1e-8)
    # Points with no influence on any landmark do not move (minimum-norm displacement).
    assert np.allclose(r.points[[0, 5, 30, 35]], s.mesh.points[[0, 5, 30, 35]])


def test_linear_fit_is_the_least_squares_optimum(tagged):
    s = tagged
    rng = np.random.default_rng(4)
    src = rng.uniform(12, 38, (5, 2))
    tgt = src + rng.normal(scale=2.0, size=src.shape)
    free = np.arange(6, 30)
    r = fit_landmarks(s, src, tgt, smoothness=0.5, free=free)
    assert np.array_equal(r.points[:6], s.mesh.points[:6])  # pinned
    setup = fitmod._Setup(s, Unknowns(points=free))
    obs = obsmod._landmark_observations(s, src, tgt, None, "landmarks")
    problem = obsmod._observation_problem(
        setup, [obs], [1.0], Regularisation(smoothness=0.5), jnp.float64
    )
    y = setup.y0(points=r.points, dtype=jnp.float64)
    grad = jax.grad(fitmod._half_cost)(y, problem)
    assert float(jnp.max(jnp.abs(grad["displacement"]))) < 1e-10


def test_nonlinear_landmark_terms(tagged):
    s = tagged
    rng = np.random.default_rng(5)
    src = s.mesh.points[INTERIOR_TAGS]
    tgt = src + rng.normal(scale=2.0, size=src.shape)
    r = fit_landmarks(s, src, tgt, rigidity=1e-2, foldover=1.0)
    assert r.success, r.message
    assert set(r.residuals) == {"landmarks", "smoothness", "rigidity", "foldover"}
    assert [h["stage"] for h in r.history] == ["linear", "lm"]
    assert r.residuals["landmarks"] < 0.5
    r2 = fit_landmarks(s, src, tgt, rigidity=1e-2, solver="bfgs", max_steps=500)
    assert r2.residuals["landmarks"] < 0.5


def test_landmark_outside_the_surface_raises(tagged):
    src = np.array([[20.0, 20.0], [25.0, 25.0], [-40.0, 10.0]])
    with pytest.raises(FitError, match="landmark 2 "):
        fit_landmarks(tagged, src, src)
    with pytest.raises(ValueError):  # FitError is a ValueError
        fit_landmarks(tagged, src[:2], src)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(source_points=np.zeros((3, 3)), target_points=np.zeros((3, 3))), r"\(P, 2\)"),
        (dict(free=[0, 99]), "outside"),
        (dict(free=[1, 1]), "repeats"),
        (dict(fit_tension=[0]), "not interpolating"),
        (dict(weights=np.ones(5)), "one per landmark"),
        (dict(smoothness=-1.0), "non-negative"),
        (dict(solver="adam", fit_normal=True), "solver"),
        (dict(points0=np.zeros((3, 2))), "points0"),
        (dict(free=[], fit_tension=False), "nothing to fit"),
    ],
)
def test_landmark_input_errors(tagged, kwargs, match):
    src = tagged.mesh.points[[7, 8]]
    args = dict(source_points=src, target_points=src + 1.0) | kwargs
    with pytest.raises(FitError, match=match):
        fit_landmarks(tagged, **args)


# --- poses -------------------------------------------------------------------------------------


def test_pose_with_tension_and_normal_is_recovered(tagged):
    s = tagged
    points, tension, normal = _random_pose(s, 6)
    target = np.asarray(s.evaluate(points, tension=tension, normal=normal))
    r = fit_pose(s, target, fit_tension=True, fit_normal=True)
    assert r.success, r.message
    np.testing.assert_allclose(r.points, points, atol=1e-8)
    np.testing.assert_allclose(r.tension, tension, atol=1e-8)
    np.testing.assert_allclose(r.normal, normal, atol=1e-8)
    assert r.residuals["pose"] < 1e-8
    # The fitted mesh is a valid ControlMesh with the fitted tags.
    m = r.mesh(s.mesh)
    np.testing.assert_allclose(m.tension, r.tension)


def test_pose_positions_only_is_linear_and_exact(tagged):
    s = tagged
    points, _, _ = _random_pose(s, 7)
    target = np.asarray(s.evaluate(points))
    r = fit_pose(s, target)
    assert r.success and r.steps == 1
    np.testing.assert_allclose(r.points, points, atol=1e-9)
    verts = np.arange(0, s.n_vertices, 3)
    r = fit_pose(s, target[verts], vertices=verts, weights=np.ones(verts.size))
    np.testing.assert_allclose(np.asarray(s.evaluate(r.points))[verts], target[verts], atol=1e-8)
    with pytest.raises(FitError, match="outside"):
        fit_pose(s, target[:2], vertices=[0, s.n_vertices])
    with pytest.raises(FitError, match=r"\(2, 2\)"):
        fit_pose(s, target[:3], vertices=[0, 1])


# --- failure paths -------------------------------------------------------------------------------


def test_nan_start_is_a_nonfinite_result(tagged):
    s = tagged
    bad = s.mesh.points.copy()
    bad[3] = np.nan
    src = s.mesh.points[[7, 8]]
    r = fit_landmarks(s, src, src + 1.0, points0=bad, free=np.arange(4, 36))
    assert not r.success and r.result == optx.RESULTS.nonfinite
    assert "non-finite" in r.message and "points0" in r.message  # what to check, in words
    target = np.asarray(s.evaluate(s.mesh.points))
    r = fit_pose(s, target, points0=bad, fit_tension=True, fit_normal=True)
    assert not r.success and r.result == optx.RESULTS.nonfinite


def test_unreachable_target_hits_max_steps(tagged):
    s = tagged
    points, tension, normal = _random_pose(s, 8, scale=4.0)
    target = np.asarray(s.evaluate(points, tension=tension, normal=normal))
    r = fit_pose(s, target, fit_tension=True, fit_normal=True, max_steps=2)
    assert not r.success
    assert r.result == optx.RESULTS.nonlinear_max_steps_reached
    assert "maximum number of steps" in r.message


# --- gradients of every residual term -----------------------------------------------------------


def _pose_fn(surface):
    arrays = SurfaceArrays.from_surface(surface, jnp.float64)

    def pose(points, tension, normal):
        return PoseState(points, tension, normal, finest_positions(arrays, points, tension, normal))

    return pose


def test_gradients_of_geometric_terms(tagged):
    s = tagged
    pose = _pose_fn(s)
    points, tension, normal = (jnp.asarray(a) for a in _random_pose(s, 9, scale=0.5))
    rng = np.random.default_rng(9)
    loc = locate_points(rng.uniform(15, 35, (4, 2)), s.rest, s.triangles)
    terms = {
        "landmarks": Landmarks(
            jnp.asarray(s.triangles[loc.triangle]),
            jnp.asarray(loc.barycentric),
            jnp.asarray(rng.uniform(15, 35, (4, 2))),
            jnp.ones(4),
        ),
        "smoothness": Smoothness(
            *(
                jnp.asarray(a)
                for a in (lambda c: (c.row, c.col, c.data))(
                    laplacian_matrix(s.mesh.triangles, s.mesh.n_points, s.mesh.points).tocoo()
                )
            ),
            jnp.asarray(s.mesh.points),
        ),
        "rigidity": Rigidity(
            jnp.asarray(s.mesh.triangles),
            *(jnp.asarray(a) for a in rigidity_arrays(s.mesh.points, s.mesh.triangles)),
        ),
    }
    f = jax.jit(lambda p, t, a: terms["landmarks"](pose(p, t, a)))
    check_grads(f, (points, tension, normal), order=1, modes=["fwd", "rev"], eps=1e-6)
    for name in ("smoothness", "rigidity"):  # functions of the control points only
        f = jax.jit(
            lambda p, term=terms[name]: term(PoseState(p, tension, normal, jnp.zeros((0, 2))))
        )
        check_grads(f, (points,), order=2, modes=["fwd", "rev"], eps=1e-5)


def test_gradient_of_the_foldover_barrier():
    pts, tri = zoo.grid(4, 4)
    s = Surface(ControlMesh(pts, tri), levels=1)
    pose = _pose_fn(s)
    rest_area = (
        np.abs(
            np.linalg.det(
                np.stack(
                    [s.rest[s.triangles[:, i]] - s.rest[s.triangles[:, 0]] for i in (1, 2)], -1
                )
            )
        )
        / 2
    )
    term = Foldover(jnp.asarray(s.triangles), jnp.asarray(1.0 / rest_area), jnp.asarray(0.6))
    # Squash the mesh in x: areas drop to 0.3-0.5 of rest, well inside the active region.
    squash = jnp.asarray(
        pts * [0.4, 1.0] + np.random.default_rng(0).normal(scale=0.2, size=pts.shape)
    )
    r = term(pose(squash, jnp.zeros(0), jnp.zeros(0)))
    assert np.all(np.asarray(r) > 0)
    assert np.all(np.asarray(term(pose(jnp.asarray(pts), jnp.zeros(0), jnp.zeros(0)))) == 0)
    f = jax.jit(lambda p: term(pose(p, jnp.zeros(0), jnp.zeros(0))))
    check_grads(f, (squash,), order=2, eps=1e-5)
    # Through fold-over (negative area) the barrier and its gradient stay finite.
    flipped = jnp.asarray(pts * [-1.0, 1.0])
    g = jax.jit(jax.jacfwd(f))(flipped)
    assert np.all(np.isfinite(np.asarray(g)))


def _smooth_image(shape, seed=0, sigma=2.5):
    rng = np.random.default_rng(seed)
    img = gaussian_filter(rng.random(shape), sigma)
    return (img - img.min()) / (img.max() - img.min())


def test_gradient_of_the_photometric_term(tagged):
    s = tagged
    pose = _pose_fn(s)
    warp = PullWarp.from_surface(s, (50, 50))
    target = jnp.asarray(_smooth_image((50, 50, 1)))
    source = jnp.asarray(np.random.default_rng(1).random((warp.n_pixels, 1)))
    term = Photometric(warp, source, target, jnp.ones(2), jnp.ones(warp.n_pixels))
    # A pose that keeps every pixel strictly inside a bilinear cell and inside its triangle.
    base, tension, normal = _random_pose(s, 10, scale=0.3)
    for shift in np.linspace(0.1, 0.9, 81):
        points = jnp.asarray(base + shift)
        q = np.asarray(term.positions(pose(points, jnp.asarray(tension), jnp.asarray(normal))))
        frac = q - np.floor(q)
        if np.min(np.minimum(frac, 1 - frac)) > 2e-5:
            break
    else:
        pytest.fail("no pose keeps every sample 2e-5 px away from the bilinear cell borders")
    check_grads(
        jax.jit(lambda p, t, a: term(pose(p, t, a))),
        (points, jnp.asarray(tension), jnp.asarray(normal)),
        order=1,
        modes=["fwd", "rev"],
        eps=1e-7,
    )


def test_central_difference_jacobian_is_exact_for_a_linear_image(tagged):
    s = tagged
    pose = _pose_fn(s)
    warp = PullWarp.from_surface(s, (50, 50))
    yy, xx = np.mgrid[0:50, 0:50]
    ramp = (0.01 * xx - 0.004 * yy + 0.3)[:, :, None]
    grad = np.stack(np.gradient(ramp, axis=(1, 0)), -1)
    args = (warp, jnp.zeros((warp.n_pixels, 1)), jnp.asarray(ramp), jnp.ones(2))
    exact = Photometric(*args, jnp.ones(warp.n_pixels))
    central = Photometric(*args, jnp.ones(warp.n_pixels), jnp.asarray(grad))
    points, tension, normal = (jnp.asarray(a) for a in _random_pose(s, 11, scale=0.3))
    inner = np.asarray(
        (warp.rest_positions() > 2).all(axis=1) & (warp.rest_positions() < 47).all(axis=1)
    )
    for term in (exact, central):
        assert np.allclose(
            term(pose(points, tension, normal)), exact(pose(points, tension, normal))
        )
    je = jax.jit(jax.jacfwd(lambda p: exact(pose(p, tension, normal))))(points)
    jc = jax.jit(jax.jacfwd(lambda p: central(pose(p, tension, normal))))(points)
    np.testing.assert_allclose(np.asarray(jc)[inner], np.asarray(je)[inner], atol=1e-12)


def test_gradient_of_the_assembled_objective(tagged):
    """The solver's pytree (displacement, log-tension, normal) differentiates end to end."""
    s = tagged
    points, tension, normal = _random_pose(s, 12, scale=0.5)
    setup = fitmod._Setup(s, Unknowns(tension=True, normal=[7, 14]), points, tension, normal)
    obs = obsmod._landmark_observations(
        s, s.mesh.points[[7, 8, 20]], s.mesh.points[[7, 8, 20]] + 1.0, None, "landmarks"
    )
    reg = Regularisation(smoothness=1e-2, rigidity=1e-2, foldover=1.0, foldover_fraction=0.9)
    problem = obsmod._observation_problem(setup, [obs], [1.0], reg, jnp.float64)
    y = setup.y0(dtype=jnp.float64)
    assert set(y) == {"displacement", "log_tension", "normal"}
    f = jax.jit(lambda y: fitmod._weighted_residuals(y, problem))
    check_grads(f, (y,), order=1, eps=1e-6)


def test_host_system_gradient_matches_autodiff(tagged):
    """The host solver's gradient (diffffd._fit.sparse: sparse J^T r, closed-form ghost
    derivatives in tension and normal, fixed-rotation rigidity, active fold-over triangles)
    equals JAX's gradient of the same objective; its H is J^T J (checked against jacfwd)."""
    s = tagged
    points, tension, normal = _random_pose(s, 13, scale=0.5)
    setup = fitmod._Setup(s, Unknowns(tension=True, normal=[7, 14, 2]), points, tension, normal)
    obs = obsmod._landmark_observations(
        s, s.mesh.points[[7, 8, 20]], s.mesh.points[[7, 8, 20]] + 1.0, np.ones(3), "landmarks"
    )
    reg = Regularisation(smoothness=1e-2, rigidity=1e-2, foldover=1.0, foldover_fraction=0.9)
    problem = obsmod._observation_problem(setup, [obs], [2.0], reg, jnp.float64)
    scales = {k: float(v) for k, v in problem.scales.items()}
    lvl = sparsemod._Level(setup, [], [(obs, "landmarks")], reg, scales)
    y = setup.y0(dtype=jnp.float64)
    y = jax.tree_util.tree_map(lambda v: v + 0.05, y)  # away from the start
    flat = lvl.pack(y)
    cost, norms, H, g = lvl.evaluate(flat, True)
    assert cost == pytest.approx(float(fitmod._report(y, problem)[1]), rel=1e-12)
    assert norms["foldover"] > 0  # the barrier is active
    want = lvl.pack(jax.grad(fitmod._half_cost)(y, problem))
    np.testing.assert_allclose(g, want, rtol=1e-9, atol=1e-12)
    # Without rigidity (its rotation is held fixed in the host Jacobian) H is exactly J^T J.
    reg2 = Regularisation(smoothness=1e-2, foldover=1.0, foldover_fraction=0.9)
    problem2 = obsmod._observation_problem(setup, [obs], [2.0], reg2, jnp.float64)
    lvl2 = sparsemod._Level(
        setup, [], [(obs, "landmarks")], reg2, {k: float(v) for k, v in problem2.scales.items()}
    )
    _, _, H2, _ = lvl2.evaluate(flat, True)

    def residuals(v):
        r = fitmod._weighted_residuals(lvl2.as_dict(v), problem2)
        return jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(r)])

    J = np.asarray(jax.jacfwd(residuals)(jnp.asarray(flat)))
    np.testing.assert_allclose(H2.toarray(), J.T @ J, rtol=1e-8, atol=1e-10)


def test_host_image_gradient_matches_autodiff(image_pair, image_surface):
    src, tgt = image_pair
    s = image_surface
    warp = PullWarp.from_surface(s, (H, W))
    grad = np.stack(np.gradient(tgt, axis=(1, 0)), -1)[:, :, None, :]
    pix = np.asarray(warp.pixels)
    src_vals = src.reshape(-1, 1)[pix]
    pw = np.linspace(0.5, 1.0, pix.size)
    setup = fitmod._Setup(s, Unknowns())
    for penalty in ("l2", "charbonnier", "huber", "cauchy"):
        for gradient in (grad, None):
            term = Photometric(
                warp,
                jnp.asarray(src_vals),
                jnp.asarray(tgt[:, :, None]),
                jnp.ones(2),
                jnp.asarray(pw),
                None if gradient is None else jnp.asarray(gradient),
                None,
                penalty,
                jnp.asarray(0.02),
            )
            arrays = SurfaceArrays.from_surface(s, jnp.float64)
            problem = fitmod._Problem(
                setup.pose_map(jnp.float64),
                arrays,
                {"photometric": term},
                {"photometric": jnp.asarray(0.3)},
            )
            host = sparsemod.HostImageTerm(
                "photometric",
                sparsemod.PixelPattern(warp.vertices, warp.weights, s.n_vertices),
                src_vals,
                tgt[:, :, None],
                np.ones(2),
                pw,
                gradient,
                sparsemod.Penalty(penalty, 0.02),
            )
            lvl = sparsemod._Level(setup, [(host, 0.3)], [], Regularisation(smoothness=0), {})
            y = {"displacement": jnp.asarray(np.random.default_rng(3).normal(0, 0.7, (36, 2)))}
            cost, _, _, g = lvl.evaluate(lvl.pack(y), True)
            assert cost == pytest.approx(float(fitmod._report(y, problem)[1]), rel=1e-10)
            want = lvl.pack(jax.grad(fitmod._half_cost)(y, problem))
            np.testing.assert_allclose(g, want, rtol=1e-7, atol=1e-12)


# --- images ------------------------------------------------------------------------------------

H = W = 48


def _warp_field(p):
    x, y = p[..., 0], p[..., 1]
    return np.stack([1.2 * np.sin(2 * np.pi * y / 60), 0.9 * np.cos(2 * np.pi * x / 70)], -1)


@pytest.fixture(scope="module")
def image_pair():
    """Source, target = source pulled through phi^-1 (phi(p) = p + d(p)), and phi on pixels."""
    src = _smooth_image((H, W), seed=3)
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    p = np.stack([xx, yy], -1)
    q = p.copy()
    for _ in range(60):  # q = phi^-1(p): q + d(q) = p
        q = p - _warp_field(q)
    tgt = map_coordinates(src, [q[..., 1], q[..., 0]], order=3, mode="nearest")
    return src, tgt


@pytest.fixture(scope="module")
def image_surface():
    pts, tri = zoo.grid(6, 6, h=11.0)
    return Surface(ControlMesh(pts - 4.0, tri), levels=1)


def _pixel_error(surface, result, shape):
    warp = PullWarp.from_surface(surface, shape)
    fin = surface.evaluate(result.points, tension=result.tension, normal=result.normal)
    pos = np.asarray(warp.positions(fin))
    rest = np.asarray(warp.rest_positions())
    err = np.linalg.norm(pos - (rest + _warp_field(rest)), axis=1)
    inner = (rest > 4).all(axis=1) & (rest < shape[0] - 5).all(axis=1)
    return err[inner].mean()


@pytest.fixture(scope="module")
def lm_fit(image_pair, image_surface):
    src, tgt = image_pair
    return fit_image(image_surface, src, tgt, levels=2, progress=False, max_steps=50)


def test_image_pair_is_registered_to_subpixel_accuracy(lm_fit, image_surface):
    r = lm_fit
    assert r.success, r.message
    assert _pixel_error(image_surface, r, (H, W)) < 0.15
    assert len(r.history) == 2 and r.steps == r.history[-1]["steps"]  # per level, not summed
    assert r.steps_per_level == tuple(h["steps"] for h in r.history)
    assert all(0 < n <= 50 for n in r.steps_per_level)
    assert {"photometric", "smoothness", "foldover"} <= set(r.residuals)


@pytest.mark.parametrize("solver", ["gn", "bfgs"])
def test_other_solvers_register_too(solver, image_pair, image_surface):
    src, tgt = image_pair
    r = fit_image(image_surface, src, tgt, levels=1, solver=solver, max_steps=200, progress=False)
    assert _pixel_error(image_surface, r, (H, W)) < 0.3


@pytest.mark.parametrize("kwargs", [{}, {"linear_solver": "cg"}])
def test_colour_pairs_register_on_both_paths(kwargs, image_pair, image_surface):
    """RGB images on the host path and on the compiled path (whose gradient images have 2 C
    channels, sampled one derivative at a time)."""
    src, tgt = image_pair
    rgb = [np.stack([a, 0.5 * a, 1.0 - a], -1) for a in (src, tgt)]
    r = fit_image(image_surface, *rgb, levels=1, max_steps=200, progress=False, **kwargs)
    assert _pixel_error(image_surface, r, (H, W)) < 0.3


def test_image_fit_compiles_once_per_level(image_pair, image_surface, lm_fit, monkeypatch):
    import diffffd._fit.compiled as compiledmod  # the compiled problem (JAX)

    calls = []
    inner = compiledmod._weighted_residuals

    def counting(y, problem):
        calls.append(1)
        return inner(y, problem)

    src, tgt = (a[:40, :40] for a in image_pair)  # shapes no other test compiles
    monkeypatch.setattr(compiledmod, "_weighted_residuals", counting)
    # The compiled matrix-free path (linear_solver="cg"): traced once per shapes.
    fit_image(image_surface, src, tgt, levels=1, linear_solver="cg", progress=False)
    traced = len(calls)
    assert traced > 0
    fit_image(image_surface, src * 0.9 + 0.05, tgt, levels=1, linear_solver="cg", progress=False)
    assert len(calls) == traced  # same shapes: no retrace
    # The default host path (sparse normal equations) traces nothing at all.
    before = sparsemod.TRACES["host"]
    r = fit_image(image_surface, src * 0.8 + 0.1, tgt, levels=2, progress=False)
    assert r.success and len(calls) == traced
    assert sparsemod.TRACES["host"] - before == 2  # one host solve per level


def _host_image_level(image_pair, surface, penalty="cauchy", scale=0.02):
    src, tgt = image_pair
    warp = PullWarp.from_surface(surface, (H, W))
    pix = np.asarray(warp.pixels)
    # the exact bilinear derivative (gradient None): a consistent model, one minimiser
    term = sparsemod.HostImageTerm(
        "photometric", sparsemod.PixelPattern(warp.vertices, warp.weights, surface.n_vertices),
        src.reshape(-1, 1)[pix], tgt[:, :, None], np.ones(2), np.ones(pix.size), None,
        sparsemod.Penalty(penalty, scale),
    )  # fmt: skip
    setup = fitmod._Setup(surface, Unknowns())
    reg = Regularisation(smoothness=1e-4)
    scales = {"photometric": float(np.sqrt(1.0 / pix.size)), "smoothness": 1e-2}
    return sparsemod._Level(setup, [(term, scales["photometric"])], [], reg, scales)


@pytest.mark.parametrize("penalty", ["l2", "cauchy"])
def test_kept_gauss_newton_matrix_reaches_the_same_minimum(penalty, image_pair, image_surface,
                                                           monkeypatch):  # fmt: skip
    """Image levels keep the factored Gauss-Newton matrix across steps while it models the
    cost well (docs/method.md §Solvers): fewer factorisations than steps, and the same
    minimiser as a new matrix every step (the gradient is always exact)."""
    factored = []
    inner = sparsemod._factor
    monkeypatch.setattr(sparsemod, "_factor", lambda H, lam: factored.append(1) or inner(H, lam))
    out = {}
    options = sparsemod.HostOptions("lm", max_steps=200, rtol=1e-10, atol=1e-7)
    for reuse in (True, False):
        lvl = _host_image_level(image_pair, image_surface, penalty)
        factored.clear()
        u0 = np.zeros(lvl.size)
        c0 = lvl.evaluate(u0, False)[0]
        u, result, steps, _, cost = sparsemod._iterate(lvl, u0, options, reuse=reuse)
        assert result == optx.RESULTS.successful and cost < 0.5 * c0
        out[reuse] = (u, cost, steps, len(factored))
    (u1, c1, steps1, f1), (u2, c2, _, f2) = out[True], out[False]
    assert f1 < steps1 and f1 < f2  # the matrix was kept for some steps
    assert c1 == pytest.approx(c2, rel=1e-6)
    np.testing.assert_allclose(u1, u2, atol=1e-3)  # px


def test_auto_surface_levels_coarsen_with_the_pyramid(image_pair, monkeypatch):
    """``Pyramid.surface_levels="auto"`` (default): pyramid level l uses subdivision level
    max(L - l, 0) on the host solve, the surface itself on the compiled one (one padded
    program) and where a coarser rest surface folds; the coarser surfaces are built once."""
    imagemod = importlib.import_module("diffffd._fit.image")
    pts, tri = zoo.grid(6, 6, h=11.0)
    s = Surface(ControlMesh(pts - 4.0, tri), levels=2)
    got = imagemod._level_surfaces(s, Pyramid(levels=4), host=True)
    assert [x.levels for x in got] == [2, 1, 0, 0] and got[0] is s
    assert got[1] is imagemod._level_surfaces(s, Pyramid(levels=2), host=True)[1]  # cached
    assert all(x is s for x in imagemod._level_surfaces(s, Pyramid(levels=3), host=False))
    assert all(x is s for x in imagemod._level_surfaces(s, Pyramid(surface_levels=None), host=True))
    tuple_levels = imagemod._level_surfaces(s, Pyramid(levels=2, surface_levels=(2, 1)), True)
    assert [x.levels for x in tuple_levels] == [1, 2]
    with pytest.raises(FitError, match="surface_levels"):
        Pyramid(surface_levels="coarse")
    real = imagemod._relevel
    monkeypatch.setattr(  # a level-0 rest surface that folds
        imagemod,
        "_relevel",
        lambda surf, lv: SimpleNamespace(levels=0, rest_folds=[3]) if lv == 0 else real(surf, lv),
    )
    assert [x.levels for x in imagemod._level_surfaces(s, Pyramid(levels=3), host=True)] == [
        2,
        1,
        2,
    ]
    monkeypatch.undo()
    # The fit on coarser surfaces is as accurate as on the surface itself.
    src, tgt = image_pair
    kw = dict(levels=2, max_steps=50, progress=False)
    auto = fit_image(s, src, tgt, **kw)
    same = fit_image(s, src, tgt, surface_levels=None, **kw)
    assert auto.success and same.success
    assert _pixel_error(s, auto, (H, W)) < 0.15 and _pixel_error(s, same, (H, W)) < 0.15


def test_cached_pixel_rows_follow_the_image_shape(image_pair, image_surface):
    """The pull-warp rows and their sparse pattern are cached per surface and image shape:
    a fit of other shapes after a fit of these locates its own pixels."""
    src, tgt = image_pair
    kw = dict(levels=1, max_steps=60, progress=False)
    full = fit_image(image_surface, src, tgt, **kw)
    with pytest.warns(diffffd.FitWarning, match="off the image"):  # the crop is smaller
        crop = fit_image(image_surface, src[:36, :40], tgt[:36, :40], **kw)
    again = fit_image(image_surface, src, tgt, **kw)
    assert full.success and not crop.success  # most of the mesh off the crop: not trusted
    assert "not to be trusted" in crop.message
    np.testing.assert_array_equal(again.points, full.points)
    assert _pixel_error(image_surface, full, (H, W)) < 0.3
    for r, shape in ((full, (H, W)), (crop, (36, 40))):
        assert (
            r.history[-1]["pixels"]
            == np.asarray(PullWarp.from_surface(image_surface, shape).pixels).size
        )


def test_image_fit_with_tension_and_normal_on_the_host(image_pair):
    """Tension and normal unknowns in an image fit: the host solver differentiates the ghosts
    in closed form; more unknowns give no higher cost than positions only."""
    src, tgt = image_pair
    pts, tri = zoo.grid(6, 6, h=11.0)
    s = Surface(ControlMesh(pts - 4.0, tri, interpolating=[14, 15, 20, 21]), levels=1)
    before = sparsemod.TRACES["host"]
    kw = dict(levels=1, max_steps=50, progress=False)
    base = fit_image(s, src, tgt, **kw)
    r = fit_image(s, src, tgt, fit_tension=True, fit_normal=True, **kw)
    assert sparsemod.TRACES["host"] - before == 2
    assert base.success and r.success, r.message
    assert r.cost <= base.cost * (1 + 1e-9)
    assert not np.allclose(r.tension, 1.0) and not np.allclose(r.normal, 0.0)
    assert _pixel_error(s, r, (H, W)) < 0.2


def test_default_fits_compile_nothing(image_pair, image_surface, tagged, lm_fit):
    """The host solvers ("lm"/"gn") trace and compile no JAX program: image fits of new
    shapes, landmark fits with tension, normal, rigidity and fold-over free or on."""
    import jax.monitoring

    compiles = []

    def listener(name, duration, **kwargs):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        src, tgt = (a[:37, :43] for a in image_pair)  # shapes no other test uses
        r = fit_image(image_surface, src, tgt, levels=2, progress=False)
        src_lm = tagged.mesh.points[INTERIOR_TAGS]
        r2 = fit_landmarks(
            tagged, src_lm, src_lm + 0.7, fit_tension=True, fit_normal=True, rigidity=1e-2,
            foldover=1.0,
        )  # fmt: skip
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert r.success and r2.success, (r.message, r2.message)
    assert compiles == []


def test_image_fit_failures(image_pair, image_surface):
    src, tgt = image_pair
    r = fit_image(image_surface, src, tgt, levels=1, max_steps=1, progress=False)
    assert not r.success and r.result == optx.RESULTS.nonlinear_max_steps_reached
    bad = image_surface.mesh.points.copy()
    bad[0] = np.nan
    r = fit_image(image_surface, src, tgt, levels=1, points0=bad, progress=False)  # as the CLI
    assert not r.success and r.result == optx.RESULTS.nonfinite
    with pytest.raises(FitError, match="channels"):
        fit_image(image_surface, src, np.stack([tgt] * 3, -1), progress=False)
    with pytest.raises(FitError, match="NaN"):
        fit_image(image_surface, src * np.nan, tgt, progress=False)
    with pytest.raises(FitError, match="too small"):
        fit_image(image_surface, src[:6, :6], tgt[:6, :6], levels=3, progress=False)
    with pytest.raises(FitError, match="image_gradient"):
        fit_image(image_surface, src, tgt, image_gradient="sobel", progress=False)


def test_silhouette_and_landmark_terms(image_surface):
    """A disc moved by (2, -1) px: the alpha term and two landmarks pull the mesh along."""
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    disc = lambda cx, cy: 1.0 / (1.0 + np.exp((np.hypot(xx - cx, yy - cy) - 12.0) / 1.2))  # noqa: E731
    sa, ta = disc(24.0, 24.0), disc(26.0, 23.0)
    lm = (np.array([[24.0, 24.0], [30.0, 20.0]]), np.array([[26.0, 23.0], [32.0, 19.0]]))
    r = fit_image(
        image_surface,
        sa,
        ta,
        levels=1,
        photometric=0.0,
        source_alpha=sa,
        target_alpha=ta,
        landmarks=lm,
        max_steps=50,
        progress=False,
    )
    assert {"mask", "landmarks"} <= set(r.residuals)
    fin = np.asarray(image_surface.evaluate(r.points))
    loc = locate_points(lm[0], image_surface.rest, image_surface.triangles)
    got = np.einsum("pk,pkd->pd", loc.barycentric, fin[image_surface.triangles[loc.triangle]])
    np.testing.assert_allclose(got, lm[1], atol=0.5)


def test_public_api_exports():
    for name in ("fit_landmarks", "fit_pose", "fit_image", "FitResult"):
        assert name in diffffd.__all__ and hasattr(diffffd, name)


# --- CLI ---------------------------------------------------------------------------------------


def test_cli_fit(tmp_path, image_pair, image_surface, capsys):
    from diffffd._cli import main
    from diffffd._io.images import read_image, write_image
    from diffffd._io.meshfile import load_scene, save_mesh

    src, tgt = image_pair
    save_mesh(tmp_path / "mesh.json", image_surface.mesh)
    write_image(tmp_path / "a.png", src)
    write_image(tmp_path / "b.png", tgt)
    (tmp_path / "pairs.csv").write_text("sx,sy,tx,ty\n20,20,20.5,20.2\n")
    base = [
        "fit",
        "--mesh",
        str(tmp_path / "mesh.json"),
        "--source",
        str(tmp_path / "a.png"),
        "--target",
        str(tmp_path / "b.png"),
        "--subdiv",
        "1",
        "--levels",
        "1",
        "--no-progress",
    ]
    out = tmp_path / "fitted.json"
    # Output paths are checked before the solve: nothing is fitted or written.
    assert main([*base, "-o", str(tmp_path / "missing" / "x.json")]) == 2
    assert main([*base, "--field", str(tmp_path / "f.txt"), "-o", str(out)]) == 2
    assert "--field" in capsys.readouterr().err
    assert not out.exists()
    assert main([*base, "--field", str(tmp_path / "f.npz"), "-o", str(out)]) == 0
    with np.load(tmp_path / "f.npz") as z:
        assert z["target_to_source"].shape == (H, W, 2) and z["source_valid"].any()
    scene = load_scene(out)
    assert scene.metadata["fit"]["steps_per_level"] == [scene.metadata["fit"]["steps"]]
    assert len(scene.poses) == 2 and scene.metadata["fit"]["success"] is True
    assert not np.allclose(scene.poses[1].points, image_surface.mesh.points)
    assert read_image(tmp_path / "fitted.warped.png").shape[:2] == (H, W)
    diff = read_image(tmp_path / "fitted.diff.png")  # grey pictures: (H, W)
    warped, target = read_image(tmp_path / "fitted.warped.png"), read_image(tmp_path / "b.png")
    assert diff.shape == target.shape == (H, W) and warped.shape[:2] == (H, W)
    grey = warped if warped.ndim == 2 else warped[..., 0]
    want = np.clip(4 * np.abs(grey - target), 0, 1)  # amplified x4, clipped (documented gain)
    np.testing.assert_allclose(diff, want, atol=4.5 / 255)
    # The redescending penalty with its scale from the residuals.
    robust = tmp_path / "robust.json"
    args = ["--penalty", "cauchy", "--penalty-scale", "auto", "-o", str(robust)]
    assert main([*base, *args]) == 0
    assert load_scene(robust).metadata["fit"]["success"] is True
    with pytest.raises(SystemExit) as bad_scale:  # argparse: usage error, exit 2
        main([*base, "--penalty-scale", "sometimes", "-o", str(robust)])
    assert bad_scale.value.code == 2
    # The solver not succeeding: exit code 1, files still written.
    assert main([*base, "--max-steps", "1", "-o", str(tmp_path / "short.json")]) == 1
    assert (tmp_path / "short.json").exists()
    # Landmark pairs are read (header allowed); bad input: exit code 2.
    from diffffd._commands.fit import read_landmark_pairs

    a, b = read_landmark_pairs(str(tmp_path / "pairs.csv"))
    np.testing.assert_allclose(np.concatenate([a, b], 1), [[20, 20, 20.5, 20.2]])
    (tmp_path / "bad.csv").write_text("1,2,3\n")
    assert main([*base, "--landmarks", str(tmp_path / "bad.csv"), "-o", str(out)]) == 2
    assert main([*base[:4], str(tmp_path / "missing.png"), *base[5:], "-o", str(out)]) == 2
    assert "error" in capsys.readouterr().err
