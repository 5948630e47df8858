"""Fit options as objects, the general fit, reports in plain words, compilation counts
(docs/method.md §Fitting)."""

import warnings

import numpy as np
import optimistix as optx
import pytest
import zoo
from scipy.ndimage import gaussian_filter

import diffffd._fit.solve as solvemod
from diffffd import (
    ControlMesh,
    FitError,
    FitWarning,
    ImageTerm,
    LandmarkTerm,
    PoseTerm,
    Pyramid,
    Regularisation,
    SolverOptions,
    Surface,
    Unknowns,
    fit,
    fit_image,
    fit_landmarks,
    fit_pose,
)

TAGS = [7, 8, 14, 21]


@pytest.fixture(scope="module")
def surface():
    pts, tri = zoo.jittered_grid(6, 6, amount=0.15, seed=4)
    return Surface(ControlMesh(pts, tri, interpolating=TAGS), levels=1)


def _image(shape, seed):
    img = gaussian_filter(np.random.default_rng(seed).random(shape), 2.5)
    return (img - img.min()) / (img.max() - img.min())


@pytest.fixture(scope="module")
def image_surface():
    pts, tri = zoo.grid(5, 5, h=10.0)
    return Surface(ControlMesh(pts - 4.0, tri), levels=1)


def test_general_fit_is_what_the_wrappers_call(surface):
    rng = np.random.default_rng(0)
    src = rng.uniform(12, 38, (6, 2))
    tgt = src + rng.normal(scale=1.5, size=src.shape)
    a = fit_landmarks(surface, src, tgt, smoothness=1e-3, free=np.arange(6, 30))
    b = fit(
        surface,
        [LandmarkTerm(src, tgt)],
        unknowns=Unknowns(points=np.arange(6, 30)),
        regularisation=Regularisation(smoothness=1e-3),
    )
    np.testing.assert_array_equal(a.points, b.points)
    assert a.message == b.message and b.surface is surface
    # Two terms at once: landmarks and a pose of some finest vertices.
    verts = np.array([0, 5, 30, 35])
    pose = np.asarray(surface.evaluate(surface.mesh.points))[verts] + 0.5
    c = fit(surface, [LandmarkTerm(src, tgt), PoseTerm(pose, verts, weight=2.0)])
    assert c.success and {"landmarks", "pose", "smoothness"} == set(c.residuals)


def test_an_optimistix_solver_instance_is_used_as_given(surface):
    rng = np.random.default_rng(1)
    k = len(TAGS)
    points = surface.mesh.points + rng.normal(scale=1.0, size=surface.mesh.points.shape)
    tension, normal = rng.uniform(0.7, 1.4, k), rng.uniform(-0.3, 0.3, k)
    target = np.asarray(surface.evaluate(points, tension=tension, normal=normal))
    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
    r = fit_pose(surface, target, unknowns=Unknowns(tension=True, normal=True), solver=solver)
    assert r.success, r.message
    assert r.history[-1]["stage"] == "LevenbergMarquardt"
    np.testing.assert_allclose(r.tension, tension, atol=1e-7)
    np.testing.assert_allclose(r.normal, normal, atol=1e-7)


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda: Regularisation(smoothness=-1.0), FitError, "non-negative"),
        (lambda: Regularisation(foldover_fraction=1.5), FitError, r"\(0, 1\]"),
        (lambda: Regularisation(rigidity_model="springs"), FitError, "rigidity_model"),
        (lambda: Pyramid(levels=0), FitError, "levels"),
        (lambda: Pyramid(levels=2, surface_levels=(1,)), FitError, "one subdivision level"),
        (lambda: SolverOptions(method="adam"), FitError, "solver"),
        (lambda: SolverOptions(max_steps=0), FitError, "max_steps"),
        (lambda: SolverOptions(linear_solver="lu"), FitError, "linear_solver"),
    ],
)
def test_option_objects_check_their_fields(make, error, match):
    with pytest.raises(error, match=match):
        make()


def test_keywords_override_fields_and_unknown_keywords_are_named(surface):
    src = surface.mesh.points[TAGS]
    r = fit_landmarks(
        surface, src, src + 1.0, regularisation=Regularisation(smoothness=1.0), smoothness=0.0
    )
    assert r.residuals["landmarks"] < 1e-8  # smoothness=0 won: exact interpolation
    with pytest.raises(TypeError, match="smoothnes'.*smoothness"):
        fit_landmarks(surface, src, src, smoothnes=0.0)
    with pytest.raises(TypeError, match="levels"):  # no pyramid for landmarks... but named
        fit(surface, [LandmarkTerm(src, src)], bogus=1)
    with pytest.raises(FitError, match="LandmarkTerm, PoseTerm or ImageTerm"):
        fit(surface, [(src, src)])
    with pytest.raises(FitError, match="empty"):
        fit(surface, [])


def test_steps_are_counted_per_level_and_failures_say_what_to_change(image_surface):
    src = _image((40, 40), 1)
    tgt = np.roll(src, 2, axis=1)
    r = fit_image(image_surface, src, tgt, levels=2, max_steps=2, pad=True, progress=False)
    assert len(r.steps_per_level) == 2 and all(s <= 2 for s in r.steps_per_level)
    assert r.steps == r.steps_per_level[-1]
    assert not r.success and r.result == optx.RESULTS.nonlinear_max_steps_reached
    assert r.message.startswith("level 2 of 2 (40x40 px)")
    assert "max_steps=2" in r.message and "Raise `max_steps`" in r.message
    rep = r.report()
    assert rep["steps_per_level"] == list(r.steps_per_level) and rep["success"] is False
    assert "steps per level: " in r.summary()


def test_padded_levels_share_one_compiled_solve(image_surface):
    src, tgt = _image((32, 32), 2), _image((32, 32), 3)
    kw = dict(levels=2, max_steps=3, linear_solver="cg", progress=False)  # the compiled path
    before = solvemod.TRACES["solve"]
    fit_image(image_surface, src, tgt, pad=True, **kw)
    assert solvemod.TRACES["solve"] - before == 1  # one program for both levels
    fit_image(image_surface, tgt, src, pad=True, **kw)
    assert solvemod.TRACES["solve"] - before == 1  # new images, same shapes: no retrace
    fit_image(image_surface, src, tgt, pad=False, **kw)
    assert solvemod.TRACES["solve"] - before == 3  # unpadded: one program per level
    fit_image(image_surface, src, tgt, levels=2, max_steps=3, progress=False)
    assert solvemod.TRACES["solve"] - before == 3  # the default host path compiles nothing


def test_image_step_limits_default_per_path(image_surface, monkeypatch):
    """Image fits allow 100 steps per level on the host (most steps keep their factored
    matrix and cost one pass over the pixels) and 30 on the compiled path."""
    import diffffd._fit.image as imagemod

    src, tgt = _image((32, 32), 5), _image((32, 32), 6)
    seen = []
    host = imagemod.host_solve
    monkeypatch.setattr(
        imagemod, "host_solve", lambda *a, **k: seen.append(k["options"].max_steps) or host(*a, **k)
    )
    fit_image(image_surface, src, tgt, levels=2, progress=False)
    fit_image(image_surface, src, tgt, levels=1, max_steps=7, progress=False)
    assert seen == [100, 100, 7]
    import diffffd._fit.solve as solvemod  # the compiled levels import it when they run

    compiled = solvemod.solve
    monkeypatch.setattr(
        solvemod, "solve", lambda opt, y, p, steps: seen.append(steps) or compiled(opt, y, p, steps)
    )
    fit_image(image_surface, src, tgt, levels=1, linear_solver="cg", progress=False)
    assert seen == [100, 100, 7, 30]


def test_a_mesh_off_the_image_is_warned_about(image_surface):
    src = _image((32, 32), 4)
    off = image_surface.mesh.points + [25.0, 25.0]  # most of the rest surface is off the image
    s = Surface(image_surface.mesh.replace(points=off), levels=1)
    with pytest.warns(FitWarning, match="off the image"):
        r = fit_image(s, src, src, levels=1, max_steps=2, pad=True, progress=False)
    assert r.warnings and "pixel coordinates" in r.warnings[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)  # a mesh over the image: no warning
        fit_image(image_surface, src, src, levels=1, max_steps=2, pad=True, progress=False)
    with pytest.raises(FitError, match="one ImageTerm"):
        fit(image_surface, [ImageTerm(src, src), ImageTerm(src, src)])
