"""The editor's keyboard and undo history, with real mouse and keyboard events in Chromium:
shortcuts work after touching any control but not while a text field has focus (Escape
leaves it); only edits enter the undo history (selecting, clicking a key, scrubbing do not);
labelled undo/redo counts; Rest pose; a reopened scene shows the pose at the time it shows;
readable errors; and ``diffffd edit``'s bad paths refused before JAX loads."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_editor_browser import CHROMIUM, SIZE, disk_image, editor_session, interior_vertices

import diffffd
from diffffd._cli import main
from diffffd._editor.document import Document, state_from_scene
from diffffd._editor.server import EditorApp

playwright_api = pytest.importorskip("playwright.sync_api")
if CHROMIUM is None:
    pytest.skip("Debian's chromium is not installed", allow_module_level=True)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("editor-keys")


@pytest.fixture(scope="module")
def editor(folder):
    path = folder / "disk.png"
    diffffd.write_image(path, disk_image())
    doc = Document(image=diffffd.read_image(path), image_path=path.resolve(), levels=2)
    app = EditorApp(doc, output=folder / "disk.scene.json", recovery=folder / "disk.rec.json")
    with editor_session(app) as ed:
        ed.auto_mesh(30)
        yield ed


def _keys(ed) -> list[float]:
    return [k["time"] for k in ed.doc()["keys"]]


def test_shortcuts_work_after_touching_controls_but_not_in_text_fields(editor):
    page = editor.page
    # touch the slider with the mouse, then K keys the pose (the time field says 0)
    box = page.locator("#scrub").bounding_box()
    page.mouse.click(box["x"] + 2, box["y"] + box["height"] / 2)
    assert page.evaluate("document.activeElement.id") == "scrub"
    before = editor.version()
    page.keyboard.press("k")
    editor.wait_version(before)
    assert _keys(editor) == [0.0]
    # letters typed into a text field stay there ...
    page.fill("#export-path", "")  # (focuses it)
    page.keyboard.type("film.gifk")
    assert page.input_value("#export-path") == "film.gifk"
    assert _keys(editor) == [0.0]
    # ... until Escape leaves it: then K is a shortcut again
    page.click("#time")
    page.keyboard.press("Control+a")
    page.keyboard.type("1")
    page.keyboard.press("Escape")
    assert page.evaluate("document.activeElement.id") != "time"
    before = editor.version()
    page.keyboard.press("k")
    editor.wait_version(before)
    assert _keys(editor) == [0.0, 1.0]
    # a checkbox clicked: Space still plays (and does not toggle the checkbox)
    page.click("#ov-ghosts")
    ghosts = page.is_checked("#ov-ghosts")
    page.keyboard.press(" ")
    page.wait_for_function("document.getElementById('play').textContent === 'Stop'")
    page.keyboard.press(" ")
    page.wait_for_function("document.getElementById('play').textContent === 'Play'")
    assert page.is_checked("#ov-ghosts") == ghosts
    editor.wait_idle()


def _until(condition, timeout: float = 30.0) -> None:
    """Wait until ``condition()`` holds (or ``timeout`` s pass; the assertion after says)."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)


def test_only_edits_enter_the_undo_history(editor):
    page = editor.page
    doc = editor.app.document
    editor.wait_idle()
    v, w = interior_vertices(editor.doc())[:2]
    # a pin is an edit
    page.click("[data-tool=pin]")
    n = len(doc.undo_stack)
    p = editor.doc()["pose"]["points"][w]
    before = editor.version()
    editor.click(*p)
    editor.wait_version(before)
    assert len(doc.undo_stack) == n + 1 and doc.state.pins == (w,)
    assert page.text_content("#undo") == f"Undo ({n + 1})"
    n += 1
    # selecting a vertex (a click, no move; with a pin, the drag solver runs) is not
    page.click("[data-tool=drag]")
    q = editor.doc()["pose"]["points"][v]
    editor.click(*q)
    page.wait_for_function(f"window.__diffffd.S.selected === {v}")
    editor.wait_idle()
    assert len(doc.undo_stack) == n
    # clicking a key chip, and scrubbing, are not
    page.click("#keys button >> nth=1")
    # (wait for the time itself: a version bump of the selection before may land first)
    _until(lambda: doc.state.time == 1.0)
    editor.wait_idle()
    assert doc.state.time == 1.0 and len(doc.undo_stack) == n
    page.locator("#scrub").fill("0.5")
    page.wait_for_function("Math.abs(window.__diffffd.S.time - 0.5) < 1e-9")
    editor.wait_idle()
    assert len(doc.undo_stack) == n
    assert page.text_content("#undo") == f"Undo ({n})"
    assert page.text_content("#redo").startswith("Redo (")
    # a drag is an edit; Rest pose is one more; Ctrl+Z takes it back
    editor.drag_vertex(v, 5, 3)
    _until(lambda: len(doc.undo_stack) == n + 1)  # (the drag's end lands after its moves)
    assert len(doc.undo_stack) == n + 1
    dragged = np.array(doc.state.points)
    before = editor.version()
    page.click("#rest-pose")
    editor.wait_version(before)
    np.testing.assert_array_equal(doc.state.points, doc.state.mesh.points)
    assert len(doc.undo_stack) == n + 2
    page.locator("#overlay").focus()
    before = editor.version()
    page.keyboard.press("Control+z")
    editor.wait_version(before)
    np.testing.assert_array_equal(doc.state.points, dragged)


def test_a_reopened_scene_shows_the_pose_at_the_time_shown(editor, folder):
    page = editor.page
    doc = editor.app.document
    editor.wait_idle()
    v = interior_vertices(editor.doc())[3]
    editor.drag_vertex(v, -6, 0)
    editor.set_key(1)  # the key at 1 moves v
    before = editor.version()
    page.click("#keys button >> nth=1")  # show t = 1
    editor.wait_version(before)
    saved = folder / "timed.json"
    page.fill("#file-path", str(saved))
    page.click("#save")
    page.wait_for_function("window.__diffffd.notices.some(m => m.includes('timed.json'))")
    keyed = np.array(doc.state.points)
    # elsewhere in time, then open the file again: t = 1 and its pose are shown
    before = editor.version()
    page.click("#keys button >> nth=0")
    editor.wait_version(before)
    assert page.input_value("#time") == "0"
    before = editor.version()
    page.click("#open")
    editor.wait_version(before)
    page.wait_for_function("document.getElementById('time').value === '1'")
    assert float(page.input_value("#scrub")) == 1.0
    np.testing.assert_array_equal(doc.state.points, keyed)
    np.testing.assert_allclose(doc.state.points, doc.keyframes()(1.0).points)


def test_an_older_scene_opens_at_its_first_key():
    """A scene saved by an older editor names no time: it opens at its first key, posed."""
    mesh = diffffd.ControlMesh([[0, 0], [9, 0], [0, 9], [9, 9]], [[0, 1, 3], [0, 3, 2]])
    moved = mesh.points + 1.0
    scene = diffffd.Scene(
        mesh,
        poses=[diffffd.Pose(moved, time=0.5), diffffd.Pose(time=2.0)],
        metadata={
            "editor": {"pose": {"points": (mesh.points + 3).tolist(), "tension": [], "normal": []}}
        },  # fmt: skip
    )
    state = state_from_scene(scene)
    assert state.time == 0.5
    np.testing.assert_allclose(state.points, moved)


def test_errors_in_the_page_are_readable(editor):
    page = editor.page
    editor.wait_idle()
    n = len(page.evaluate("window.__diffffd.errors"))
    page.fill("#file-path", "nope.json")
    page.click("#open")
    page.wait_for_function(f"window.__diffffd.errors.length > {n}")
    said = page.text_content("#status")
    assert "nope.json: no such file" in said and "Errno" not in said  # the root's words
    editor.console.clear()  # (the refused request is not a page error)


def test_edit_refuses_bad_paths_before_jax_loads(tmp_path):
    diffffd.write_image(tmp_path / "p.png", np.zeros((SIZE, SIZE)))
    code = (
        "import sys\n"
        "from diffffd._cli import main\n"
        "a = main(['edit', sys.argv[1], '--no-browser'])\n"
        "b = main(['edit', sys.argv[2], '-o', 'out.txt', '--no-browser'])\n"
        "print(a, b, 'jax' in sys.modules)\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "nope.png"), str(tmp_path / "p.png")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.stdout.split() == ["2", "2", "False"], run.stderr
    assert "nope.png: there is no such file" in run.stderr
    assert "-o out.txt: the editor saves a scene, a .json file" in run.stderr
    assert main(["edit", str(tmp_path / "p.png"), "-o", str(tmp_path / "x.png")]) == 2
