"""diffffd/_fit/checks.py: a fit that did not achieve what it claims says so -- a folded
result, an error that hardly fell, pictures of other sizes, a mesh made for another picture
-- with a FitWarning, ``success=False`` and the reason in its message; an honest fit gets
none of them. The CLI prints the warnings and exits 1; the editor's Fit sends them and holds
its pins fixed."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from skimage import color, data, transform

import diffffd
from diffffd._cli import main
from diffffd._fit.checks import photometric_error

SHAPE = (48, 64)


@pytest.fixture(scope="module")
def pictures():
    cat = transform.resize(color.rgb2gray(data.chelsea()), SHAPE, anti_aliasing=True)
    cup = transform.resize(color.rgb2gray(data.coffee()), SHAPE, anti_aliasing=True)
    return cat, cup


@pytest.fixture(scope="module")
def surface():
    mesh, _ = diffffd.mesh_from_image(np.ones(SHAPE), n_points=30)
    return diffffd.Surface(mesh, levels=2)


def _fit(surface, source, target, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kw.setdefault("max_steps", 30)
        result = diffffd.fit_image(surface, source, target, progress=False, **kw)
    fit_warnings = [str(w.message) for w in caught if issubclass(w.category, diffffd.FitWarning)]
    return result, fit_warnings


def test_an_honest_fit_has_no_warning(surface, pictures):
    cat, _ = pictures
    shifted = np.roll(cat, 2, axis=1)
    result, caught = _fit(surface, cat, shifted)
    assert result.success and result.warnings == () and caught == []


def test_unrelated_pictures_fold_and_fail(surface, pictures):
    cat, cup = pictures
    result, caught = _fit(surface, cat, cup)
    assert not result.success
    assert "not to be trusted" in result.message
    assert any("folds the surface" in w for w in result.warnings)
    assert caught == list(result.warnings)  # each issued once as a FitWarning
    assert result.report()["success"] is False


def test_pictures_of_other_sizes_warn_and_fail(surface, pictures):
    cat, _ = pictures
    bigger = transform.resize(cat, (60, 80))
    result, caught = _fit(surface, cat, bigger)
    assert not result.success
    assert any("64x48 px but the target 80x60 px" in w for w in caught)


def test_a_mesh_made_for_another_size_warns_and_fails(pictures):
    cat, _ = pictures
    big, _ = diffffd.mesh_from_image(np.ones((96, 128)), n_points=30)  # for a 128x96 picture
    result, caught = _fit(diffffd.Surface(big, levels=2), cat, np.roll(cat, 1, axis=0))
    assert not result.success
    assert any("whole 128x96 px picture) on a 64x48 px source" in w for w in caught)


def test_an_error_that_hardly_falls_fails(surface, pictures):
    # three free points, stiff: nothing folds, and the error cannot fall
    cat, cup = pictures
    m = surface.mesh
    free = np.linalg.norm(m.points - m.points.mean(axis=0), axis=1).argsort()[:3]
    result, caught = _fit(surface, cat, cup, free=free, smoothness=1.0)
    assert not result.success and len(caught) == 1
    assert "the photometric error barely improved" in caught[0]
    assert "not to be trusted: the photometric error" in result.message


def test_photometric_error_at_rest_is_the_plain_mean_difference(surface, pictures):
    """At the rest pose every object pixel is compared with the same target pixel: the mean
    absolute difference over the pixels the rest surface covers (here: all of them)."""
    from diffffd._fit import image as image_fit
    from diffffd._fit.options import Unknowns
    from diffffd._fit.problem import _Setup

    cat, cup = pictures
    images = image_fit._images(cat[..., None], cup[..., None], (None, None, None), 1)
    setup = _Setup(surface, Unknowns())
    rows = image_fit._level_rows(surface, 0, images)
    fit = image_fit._settings(diffffd.ImageTerm(cat, cup), [], diffffd.Regularisation(), diffffd.SolverOptions(), 0.05)  # fmt: skip
    level = image_fit._level_data(setup, 0, rows, images, fit)
    m = surface.mesh
    got, on_target = photometric_error(level, m.points, m.tension, m.normal)
    assert rows.n_pixels == cat.size and on_target == 1.0
    assert got == pytest.approx(np.abs(cat - cup).mean(), rel=1e-9)
    # shifted 10 px right, the pixels off the target leave the mean
    shifted = m.points + [10.0, 0.0]
    got, on_target = photometric_error(level, shifted, m.tension, m.normal)
    kept = cat[:, : SHAPE[1] - 10]
    assert on_target == pytest.approx(kept.size / cat.size, abs=1.5 / SHAPE[1])
    assert got == pytest.approx(np.abs(kept - cup[:, 10:]).mean(), abs=0.02)


def test_the_cli_prints_the_warnings_and_exits_1(tmp_path, pictures, capsys):
    cat, cup = pictures
    diffffd.write_image(tmp_path / "cat.png", cat)
    diffffd.write_image(tmp_path / "cup.png", cup)
    assert main(["mesh", str(tmp_path / "cat.png"), "-o", str(tmp_path / "m.json"), "--points", "30", "--levels", "2"]) == 0  # fmt: skip
    out = tmp_path / "fitted.json"
    args = ["fit", "--mesh", str(tmp_path / "m.json"), "--source", str(tmp_path / "cat.png")]
    args += ["--target", str(tmp_path / "cup.png"), "-o", str(out), "--no-progress"]
    capsys.readouterr()
    assert main([*args, "--max-steps", "30"]) == 1
    said = capsys.readouterr()
    assert "warning: the fitted pose folds" in said.out
    assert "the fit did not succeed" in said.err
    report = json.loads(out.read_text())["metadata"]["fit"]
    assert report["success"] is False and report["warnings"]
