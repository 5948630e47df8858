"""Fits on puppets (diffffd._puppet_fit, ``diffffd fit --mesh PUPPET.json``): a parent's known
motion recovered from the composited target through its bound child's pixels alone, the whole
puppet from the CLI, and the refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_rig import grid_mesh

from diffffd._cli import main
from diffffd._errors import ImageError, MeshError
from diffffd._io.images import write_image
from diffffd._io.puppetfile import load_puppet, save_puppet
from diffffd._keyframes import Pose
from diffffd._puppet import Part, Puppet
from diffffd._puppet_fit import PuppetFitSettings, fit_puppet
from diffffd._rig import PuppetProgram, render_puppet

S = 40
FLAT = np.array([0.4, 0.5, 0.6])
SHIFT = np.array([1.2, -0.7])


def _blob(size, colour):
    """An opaque picture: FLAT at its border, a smooth blob of ``colour`` in the middle."""
    yy, xx = np.mgrid[:size, :size]
    c = (size - 1) / 2
    w = np.exp(-((xx - c) ** 2 + (yy - c) ** 2) / (2 * (size / 6) ** 2))[..., None]
    rgb = FLAT + w * (np.asarray(colour) - FLAT)
    return np.dstack([rgb, np.ones((size, size))])


@pytest.fixture(scope="module")
def rig():
    """A flat body (no texture to fit by) and a textured patch bound to it, and the target:
    the body moved by SHIFT (the patch follows)."""
    body = Part("body", grid_mesh(4, 4, 35, 35, 4, 4), np.dstack([np.tile(FLAT, (S, S, 1)),
                np.ones((S, S))]))  # fmt: skip
    patch = Part("patch", grid_mesh(13, 13, 26, 26), _blob(16, [0.9, 0.1, 0.3]), offset=(12, 12),
                 parent="body")  # fmt: skip
    puppet = Puppet([body, patch], (S, S), levels=1)
    moved = puppet.replace_part("body", poses=[Pose(body.mesh.points + SHIFT, time=0.0)])
    target = next(iter(render_puppet(moved, [0.0])))[1]
    return puppet, target


def test_a_parent_is_fitted_through_its_childs_pixels(rig):
    puppet, target = rig
    fit = fit_puppet(puppet, target, parts="body", settings=PuppetFitSettings(smoothness=1e-3))
    assert fit.success, fit.message
    d = fit.points["body"] - puppet.parts[0].mesh.points
    # the body's own picture is flat: only the patch, bound to it, tells where it went
    np.testing.assert_allclose(d.mean(0), SHIFT, atol=0.05)
    np.testing.assert_allclose(d, np.broadcast_to(SHIFT, d.shape), atol=0.25)
    assert fit.cost < 1e-3 * fit.cost_start
    # the fitted pose is keyed at the fit's time; the patch has no key of its own
    assert [p.time for p in fit.puppet.parts[0].poses] == [0.0] and not fit.puppet.parts[1].poses
    frame = next(iter(render_puppet(fit.puppet, [0.0])))[1]
    inside = target[..., 3] > 0
    assert np.abs(frame - target)[inside][:, :3].mean() < 2 / 255


def test_the_cli_fits_a_part_of_a_puppet_scene(tmp_path, rig):
    puppet, _ = rig
    # a textured body this time (the same free part as above: one compiled fit for both)
    yy, xx = np.mgrid[:S, :S] / (S - 1)
    body = puppet.parts[0]
    textured = Part("body", body.mesh, np.dstack([xx, yy, 1 - xx, np.ones((S, S))]))
    puppet = Puppet([textured, puppet.parts[1]], (S, S), levels=1)
    moved = puppet.replace_part("body", poses=[Pose(body.mesh.points + SHIFT, time=0.0)])
    write_image(tmp_path / "target.png", next(iter(render_puppet(moved, [0.0])))[1], bits=16)
    save_puppet(tmp_path / "puppet.json", puppet)
    out = tmp_path / "fitted.json"
    argv = [
        "fit",
        "--mesh",
        str(tmp_path / "puppet.json"),
        "--target",
        str(tmp_path / "target.png"),
    ]
    assert main([*argv, "-o", str(out), "--smoothness", "1e-3", "--part", "body"]) == 0
    fitted = load_puppet(out)
    d = fitted.parts[0].poses[0].points - body.mesh.points
    np.testing.assert_allclose(d, np.broadcast_to(SHIFT, d.shape), atol=0.1)
    assert not fitted.parts[1].poses
    report = json.loads(out.read_text())["metadata"]["fit"]
    assert report["success"] and report["parts"] == ["body"]
    assert (tmp_path / "fitted.warped.png").exists() and (tmp_path / "fitted.diff.png").exists()
    # refusals (exit 2, nothing written): --source with a puppet, --part without one
    out.unlink()
    assert main([*argv, "-o", str(out), "--source", str(tmp_path / "target.png")]) == 2
    assert main(["fit", "--mesh", "m.json", "--source", "a.png", "--target", "b.png", "-o",
                 str(out), "--part", "body"]) == 2  # fmt: skip
    assert not out.exists()


def test_bad_puppet_fits_are_refused(rig):
    puppet, target = rig
    program = PuppetProgram.build(puppet)
    with pytest.raises(ImageError, match="canvas is 40 x 40"):
        fit_puppet(puppet, target[:30], program=program)
    with pytest.raises(MeshError, match="no part is called 'tail'"):
        fit_puppet(puppet, target, parts=["tail"], program=program)
    with pytest.raises(ImageError, match="opaque `background`"):
        fit_puppet(puppet, target[..., :3], settings=PuppetFitSettings(background=[0, 0, 0, 0]))
