"""The editor's live auto-mesh preview and the Fix of a refused tag, in a real browser (real
keyboard and mouse events): changing the threshold previews another outline before Auto-mesh
applies it, and the applied mesh is the one ``diffffd mesh`` writes with the same options; a
refused tag's message gets a Fix button that applies :func:`diffffd.fix_tag` as one undo
step. One browser session for the file."""

from __future__ import annotations

import numpy as np
import pytest
from test_editor_browser import editor_session

import diffffd
from diffffd._cli import main as cli
from diffffd._editor.document import Document
from diffffd._editor.server import EditorApp

SIZE = 128


def rings() -> np.ndarray:
    """A grey picture: a bright core (r 22) in a mid-grey ring (r 44) on a dark ground."""
    yy, xx = np.mgrid[:SIZE, :SIZE]
    r = np.hypot(xx - 63.5, yy - 63.5)
    return np.where(r < 22, 0.9, np.where(r < 44, 0.5, 0.1))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    folder = tmp_path_factory.mktemp("editor-preview")
    path = folder / "rings.png"
    diffffd.write_image(path, rings())
    doc = Document(image=diffffd.read_image(path), image_path=path.resolve(), levels=2)
    app = EditorApp(doc, output=folder / "rings.scene.json", recovery=folder / "rec.json")
    with editor_session(app, ready="window.__diffffd.ready") as ed:
        yield ed, folder, path


def _previews(page) -> int:
    return page.evaluate("window.__diffffd.previews.length")


def _type_threshold(page, text: str, before: int) -> dict:
    page.click("#threshold")
    page.keyboard.press("Control+A")
    page.keyboard.type(text)  # every key a change: the preview waits for the last
    page.wait_for_function(f"window.__diffffd.previews.length > {before}", timeout=60_000)
    page.wait_for_timeout(600)  # a later request, if any, has come back too
    return page.evaluate("window.__diffffd.previews[window.__diffffd.previews.length - 1]")


def _radius(preview: dict) -> float:
    p = np.asarray(preview["points"])
    return float(np.hypot(p[:, 0] - 63.5, p[:, 1] - 63.5).max())


def test_threshold_changes_the_preview_and_apply_equals_diffffd_mesh(setup):
    ed, folder, path = setup
    page = ed.page
    page.fill("#n-points", "40")
    big = _type_threshold(page, "0.3", _previews(page))
    small = _type_threshold(page, "0.7", _previews(page))
    assert ed.app.document.state.mesh is None  # a preview changes nothing
    assert big["outlines"] == 1 and small["outlines"] == 1
    assert abs(_radius(big) - 44) < 2 and abs(_radius(small) - 22) < 2
    before = ed.version()
    page.click("#auto-mesh")  # apply
    ed.wait_version(before)
    mesh = ed.app.document.state.mesh
    out = folder / "cli.mesh.json"
    args = ["mesh", str(path), "-o", str(out), "--points", "40", "--threshold", "0.7"]
    assert cli([*args, "--levels", "2"]) == 0
    want = diffffd.load_mesh(out)
    np.testing.assert_allclose(mesh.points, want.points, atol=1e-9)
    np.testing.assert_array_equal(mesh.triangles, want.triangles)
    assert mesh.interpolating == want.interpolating
    np.testing.assert_allclose(small["points"], want.points, atol=0.01)  # what was previewed
    page.wait_for_function("document.getElementById('preview') !== null", timeout=10_000)
    ed.no_console_errors()


def test_a_refused_tag_gets_a_fix_button_that_is_one_undo_step(setup):
    ed, folder, _ = setup
    page = ed.page
    corners = [[10, 10], [110, 10], [110, 110], [10, 110], [60, 15]]
    mesh = diffffd.ControlMesh(corners, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    diffffd.save_mesh(folder / "cap.mesh.json", mesh)
    before = ed.version()
    page.fill("#file-path", "cap.mesh.json")
    page.click("#open")
    ed.wait_version(before)
    undo = len(ed.app.document.undo_stack)
    page.locator("#overlay").focus()
    page.keyboard.press("t")
    ed.click(60, 15)  # tag vertex 4: refused, its widest angle faces the border edge (0, 1)
    page.wait_for_function("window.__diffffd.fixTag() === 4", timeout=60_000)
    assert "fix_tag(mesh, 4)" in page.text_content("#status")
    assert ed.app.document.state.mesh.interpolating == ()
    before = ed.version()
    page.click("#fix-tag")
    ed.wait_version(before)
    fixed = ed.app.document.state.mesh
    assert fixed.interpolating == (4,)
    assert fixed.triangles.tolist() == diffffd.fix_tag(mesh, 4, levels=2).triangles.tolist()
    assert len(ed.app.document.undo_stack) == undo + 1
    assert page.evaluate("window.__diffffd.fixTag()") == -1  # the button is gone
    before = ed.version()
    page.keyboard.press("Control+z")
    ed.wait_version(before)
    assert ed.app.document.state.mesh.n_triangles == 4
    assert ed.app.document.state.mesh.interpolating == ()
