"""The editor's selection tools with real mouse and keyboard events in Chromium: box and
lasso multi-select (Shift adds, Ctrl removes), the selection moved (G), rotated (E) and scaled
(S) about its pivot, each ONE undo step; soft selection's weights against an independent
formula; the onion skin of the neighbouring keys; the rest-mode tension/normal handle; and
the regressions: a pinned drag keeps earlier free drags, Points + Enter pins the border."""

from __future__ import annotations

import base64
import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage
from test_editor_browser import CHROMIUM, SIZE, covered_pixels, disk_image, editor_session

import diffffd
from diffffd._editor.document import Document, EditorError, rest_state
from diffffd._editor.protocol import ProtocolError, parse_message
from diffffd._editor.selection import move_selection, soft_weight
from diffffd._editor.server import EditorApp

# --- the document (no browser) ----------------------------------------------------------------


def _grid_document() -> Document:
    g = np.stack(np.meshgrid(np.linspace(4, 60, 6), np.linspace(4, 60, 6)), -1).reshape(-1, 2)
    doc = Document(image=np.zeros((64, 64, 3)), image_path=Path("grid.png"), levels=1)
    doc.commit(rest_state(diffffd.mesh_from_points(g)))
    return doc


def test_a_pinned_drag_keeps_earlier_free_drags():
    doc = _grid_document()
    mesh = doc.state.mesh
    a, b = 14, 21
    doc.drag("start", a, *mesh.points[a], mode="pose")
    doc.drag("end", a, *(mesh.points[a] + [0.0, 5.0]), mode="pose")  # free: a alone moves
    free = np.array(doc.state.points)
    doc.toggle_pin(0)
    doc.toggle_pin(35)
    doc.drag("start", b, *free[b], mode="pose")
    doc.drag("end", b, *(free[b] + [0.5, 0.0]), mode="pose")
    got = doc.state.points
    # a small pinned drag leaves a where the free drag put it (before: back near rest)
    assert np.abs(got[a] - free[a]).max() < 0.5
    # as rigid as possible from the current pose: the Pins solve over the posed mesh
    want = diffffd.Pins(mesh.replace(points=free), [0, 35, b])(
        np.stack([free[0], free[35], free[b] + [0.5, 0.0]]), initial=free
    )
    np.testing.assert_allclose(got, np.asarray(want), atol=1e-9)


def test_a_pinned_drag_from_a_folded_pose_solves_from_rest():
    """A folded pose is no mesh to keep rigid: the solve falls back to the rest shape."""
    doc = _grid_document()
    mesh = doc.state.mesh
    doc.drag("start", 14, *mesh.points[14], mode="pose")
    doc.drag("end", 14, *(mesh.points[14] + [30.0, 0.0]), mode="pose")  # folds the net
    doc.toggle_pin(0)
    doc.toggle_pin(35)
    folded = np.array(doc.state.points)
    target = folded[21] + [1.0, 0.0]
    doc.drag("start", 21, *folded[21], mode="pose")
    doc.drag("end", 21, *target, mode="pose")
    pins = diffffd.Pins(mesh, [0, 35, 21])
    want = pins(np.stack([folded[0], folded[35], target]), initial=folded)
    np.testing.assert_allclose(doc.state.points, np.asarray(want), atol=1e-6)


def test_a_selection_moved_with_pins_is_one_as_rigid_as_possible_step():
    doc = _grid_document()
    mesh = doc.state.mesh
    doc.toggle_pin(0)
    doc.toggle_pin(35)
    n = len(doc.undo_stack)
    idx = [14, 15, 20]
    start = mesh.points[idx]
    move_selection(doc, "start", idx, start, mode="pose")
    move_selection(doc, "move", idx, start + [1.0, 1.0], mode="pose")
    move_selection(doc, "end", idx, start + [2.0, 3.0], mode="pose")
    got = doc.state.points
    want = diffffd.Pins(mesh, [0, 35, *idx])(np.concatenate([mesh.points[[0, 35]], start + [2, 3]]))
    np.testing.assert_allclose(got, np.asarray(want), atol=1e-9)
    assert len(doc.undo_stack) == n + 1
    assert np.abs(got[7] - mesh.points[7]).max() > 0.1  # the free points followed
    # ending where it started is no edit
    move_selection(doc, "start", idx, got[idx], mode="pose")
    move_selection(doc, "end", idx, got[idx], mode="pose")
    assert len(doc.undo_stack) == n + 1
    np.testing.assert_array_equal(doc.state.points, got)


def test_points_enter_pins_the_border_when_asked():
    t = np.linspace(0, 2 * np.pi, 13)[:-1]
    ring = np.c_[64 + 40 * np.cos(t), 64 + 40 * np.sin(t)]
    inner = np.c_[64 + 18 * np.cos(t[::2] + 0.3), 64 + 18 * np.sin(t[::2] + 0.3)]
    pts = np.concatenate([ring, inner, [[64.0, 64.0]]])
    doc = _grid_document()
    doc.triangulate(pts, pin_border=True)
    border = set(range(12))  # the ring (mesh_from_points keeps the input order)
    np.testing.assert_array_equal(doc.state.mesh.points, pts)
    assert set(doc.state.mesh.interpolating) == border
    doc.triangulate(pts, pin_border=False)
    assert doc.state.mesh.interpolating == ()
    _, _, f = parse_message('{"op": "triangulate", "points": [[0, 0], [1, 0], [0, 1]]}')
    assert f["pin_border"] is False  # (an older page: as before)


def test_move_points_refuses_bad_input_and_touches_nothing():
    doc = _grid_document()
    bad = [
        '{"op": "move_points", "phase": "end", "vertices": [1.5], "points": [[0, 0]], "mode": "pose"}',
        '{"op": "move_points", "phase": "end", "vertices": [-1], "points": [[0, 0]], "mode": "pose"}',
        '{"op": "move_points", "phase": "end", "vertices": [1], "points": [[0]], "mode": "pose"}',
    ]
    for text in bad:
        with pytest.raises(ProtocolError, match="move_points"):
            parse_message(text)
    version, n = doc.version, len(doc.undo_stack)
    with pytest.raises(EditorError, match="one row per listed vertex"):
        move_selection(doc, "end", [1, 2], [[0.0, 0.0]], mode="pose")
    with pytest.raises(EditorError, match="does not exist"):
        move_selection(doc, "end", [99], [[0.0, 0.0]], mode="rest")
    with pytest.raises(EditorError, match="twice"):
        move_selection(doc, "end", [1, 1], [[0.0, 0.0], [1.0, 1.0]], mode="pose")
    assert (doc.version, len(doc.undo_stack)) == (version, n)
    # rest mode: the mesh's points and the pose move together, one step; the fold refused
    p = doc.state.mesh.points
    move_selection(doc, "start", [7, 8], p[[7, 8]], mode="rest")
    move_selection(doc, "end", [7, 8], p[[7, 8]] + [1.0, -2.0], mode="rest")
    np.testing.assert_allclose(doc.state.mesh.points[[7, 8]], p[[7, 8]] + [1.0, -2.0])
    np.testing.assert_allclose(doc.state.points[[7, 8]], p[[7, 8]] + [1.0, -2.0])
    assert len(doc.undo_stack) == n + 1
    with pytest.raises(diffffd.MeshError):
        move_selection(doc, "end", [7], [[60.0, 60.0]], mode="rest")
    assert len(doc.undo_stack) == n + 1


def test_soft_weight_is_the_documented_falloff():
    d = np.array([0.0, 1.0, 5.0, 9.999, 10.0, 30.0])
    np.testing.assert_allclose(soft_weight(d, 10.0), np.maximum(0, 1 - (d / 10) ** 2) ** 2)
    np.testing.assert_array_equal(soft_weight(d, 0.0), [1, 0, 0, 0, 0, 0])


# --- the page -------------------------------------------------------------------------------------

playwright_api = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def editor(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed")
    folder = tmp_path_factory.mktemp("editor-select")
    path = folder / "disk.png"
    diffffd.write_image(path, disk_image())
    doc = Document(image=diffffd.read_image(path), image_path=path.resolve(), levels=2)
    app = EditorApp(doc, output=folder / "disk.scene.json", recovery=folder / "disk.rec.json")
    with editor_session(app) as ed:
        ed.auto_mesh(30)
        yield ed


def _box(ed, p, q, modifier: str | None = None):
    """Drag a selection box from image point ``p`` to ``q`` (Drag tool, empty canvas)."""
    if modifier:
        ed.page.keyboard.down(modifier)
    ed.drag(p, q, steps=4)
    if modifier:
        ed.page.keyboard.up(modifier)


def _selected(ed) -> set[int]:
    return set(ed.page.evaluate("[...window.__diffffd.S.sel]"))


def _in_box(points, p, q) -> set[int]:
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    return {int(i) for i in np.flatnonzero(((points >= lo) & (points <= hi)).all(axis=1))}


def _transform(ed, key: str, at, to=None, typed: str | None = None):
    """Press ``key`` (G/E/S) with the pointer at image ``at``; move it to ``to`` and click,
    or type ``typed`` and press Enter; wait for the edit."""
    page = ed.page
    page.mouse.move(*ed.screen(*at))
    before = ed.app.document.version
    page.keyboard.press(key)
    page.wait_for_function("window.__diffffd.S.xform !== null")
    if typed is not None:
        page.keyboard.type(typed)
        page.keyboard.press("Enter")
    else:
        for s in range(1, 5):
            t = s / 4
            page.mouse.move(*ed.screen(at[0] + t * (to[0] - at[0]), at[1] + t * (to[1] - at[1])))
        page.mouse.click(*ed.screen(*to))
    page.wait_for_function("window.__diffffd.S.xform === null")
    ed.page.wait_for_function(f"window.__diffffd.version > {before}", timeout=60_000)
    ed.wait_idle()


def _undo(ed):
    before = ed.version()
    ed.page.keyboard.press("Control+z")
    ed.wait_version(before)
    ed.wait_idle()


def test_box_select_move_rotate_scale_each_one_undo_step(editor):
    page, doc = editor.page, editor.app.document
    editor.wait_idle()
    page.locator("#overlay").focus()
    page.keyboard.press("v")
    p0 = np.array(doc.state.points)
    corner, far = (1.0, 1.0), (70.0, 66.0)  # (no vertex near the corner: a box)
    _box(editor, corner, far)
    sel = _in_box(p0, corner, far)
    assert len(sel) >= 4 and _selected(editor) == sel
    # Shift adds, Ctrl removes (boxes around single points)
    extra = min(set(range(len(p0))) - sel, key=lambda i: p0[i, 0] + p0[i, 1])
    e = p0[extra]
    _box(editor, e - 2.0, e + 2.0, "Shift")
    assert _selected(editor) == sel | {extra}
    _box(editor, e - 2.0, e + 2.0, "Control")
    assert _selected(editor) == sel
    idx = sorted(sel)
    n = len(doc.undo_stack)
    # G: the selection moves with the pointer; the others stay (no pins)
    _transform(editor, "g", (80, 90), (86, 94))
    p1 = np.array(doc.state.points)
    d = p1[idx[0]] - p0[idx[0]]
    np.testing.assert_allclose(d, [6, 4], atol=0.5)
    want = p0.copy()
    want[idx] += d
    np.testing.assert_allclose(p1, want, atol=1e-9)
    assert len(doc.undo_stack) == n + 1
    # E, 90 typed: about the centroid, x' = c + R(90 deg)(x - c) (y down: (dx, dy) -> (-dy, dx))
    _transform(editor, "e", (80, 90), typed="90")
    p2 = np.array(doc.state.points)
    c = p1[idx].mean(axis=0)
    want = p1.copy()
    want[idx] = c + (p1[idx] - c) @ np.array([[0.0, 1.0], [-1.0, 0.0]])
    np.testing.assert_allclose(p2, want, atol=1e-9)
    # S with the mouse: twice as far from the pivot is a factor 2 (to the pointer's pixel)
    _transform(editor, "s", c + [10.0, 0.0], c + [20.0, 0.0])
    p3 = np.array(doc.state.points)
    k = np.sum((p3[idx] - c) * (p2[idx] - c)) / np.sum((p2[idx] - c) ** 2)
    assert abs(k - 2.0) < 0.1
    want = p2.copy()
    want[idx] = c + k * (p2[idx] - c)
    np.testing.assert_allclose(p3, want, atol=1e-9)
    assert len(doc.undo_stack) == n + 3
    # the pivot cross dragged elsewhere, then E 180: a half turn about the new pivot
    c2 = p3[idx].mean(axis=0)
    editor.drag(c2, c2 + [6.0, -4.0], steps=3)
    q = np.array(page.evaluate("window.__diffffd.S.pivot"))
    np.testing.assert_allclose(q, c2 + [6.0, -4.0], atol=0.5)
    _transform(editor, "e", (80, 90), typed="180")
    want = p3.copy()
    want[idx] = 2 * q - p3[idx]
    np.testing.assert_allclose(doc.state.points, want, atol=1e-9)
    _undo(editor)
    # Esc cancels a transform: nothing changes, no step
    page.mouse.move(*editor.screen(80, 90))
    page.keyboard.press("g")
    page.mouse.move(*editor.screen(90, 99))
    page.wait_for_function("window.__diffffd.tools.inflight === null")  # (the move drawn)
    assert np.abs(doc.state.points - p3).max() > 1.0  # (shown moved while it goes on)
    page.keyboard.press("Escape")
    page.wait_for_function("window.__diffffd.S.xform === null")
    editor.wait_idle()
    np.testing.assert_array_equal(doc.state.points, p3)
    assert len(doc.undo_stack) == n + 3
    # undo takes each transform back, one at a time
    for want in (p2, p1, p0):
        _undo(editor)
        np.testing.assert_array_equal(doc.state.points, want)


def test_lasso_then_soft_selection_weights(editor):
    page, doc = editor.page, editor.app.document
    editor.wait_idle()
    p0 = np.array(doc.state.points)
    c = p0.mean(axis=0)
    v = int(np.argmin(((p0 - c) ** 2).sum(axis=1)))
    # Q: a lasso (a small square drawn around v) selects v alone
    page.locator("#overlay").focus()
    page.keyboard.press("q")
    loop = [p0[v] + o for o in ([-3, -3], [3, -3], [3, 3], [-3, 3], [-3, -2.5])]
    m = page.mouse
    m.move(*editor.screen(*loop[0]))
    m.down()
    for q in loop[1:]:
        m.move(*editor.screen(*q))
    m.up()
    assert _selected(editor) == {v}
    page.keyboard.press("v")
    # O turns soft selection on; the radius typed in its field, then the wheel shrinks it
    page.keyboard.press("o")
    assert page.is_checked("#soft")
    page.fill("#soft-radius", "33")
    page.keyboard.press("Tab")
    page.mouse.move(*editor.screen(*p0[v]))
    page.mouse.wheel(0, 100)
    r = page.evaluate("window.__diffffd.S.softRadius")
    assert r == pytest.approx(30.0)
    # the radius on screen: a (dashed) circle about the pivot, here v
    on = _overlay(editor)
    page.keyboard.press("o")
    off = _overlay(editor)
    page.keyboard.press("o")
    drawn = (np.abs(on - off) > 0).any(axis=-1)
    scale = drawn.shape[1] / SIZE
    yy, xx = np.nonzero(drawn)
    dist = np.hypot(xx - (p0[v, 0] + 0.5) * scale, yy - (p0[v, 1] + 0.5) * scale)
    ring = np.abs(dist - r * scale) < 3
    assert ring.sum() > np.pi * r * scale * 0.5  # (half of it dashed away)
    assert (ring | (dist < 10)).all()  # else only the selection's mark and pivot cross
    n = len(doc.undo_stack)
    _transform(editor, "g", p0[v] + [2, 2], p0[v] + [7, 5])
    p1 = np.array(doc.state.points)
    d = p1[v] - p0[v]
    np.testing.assert_allclose(d, [5, 3], atol=0.5)
    dist = np.linalg.norm(p0 - p0[v], axis=1)
    w = np.where(dist < r, (1 - (dist / r) ** 2) ** 2, 0.0)  # the README's falloff
    np.testing.assert_allclose(p1, p0 + w[:, None] * d, atol=1e-9)
    assert ((w > 0.05) & (w < 0.95)).sum() >= 3  # (points between: a real falloff)
    assert len(doc.undo_stack) == n + 1
    _undo(editor)
    np.testing.assert_array_equal(doc.state.points, p0)
    page.keyboard.press("o")
    assert not page.is_checked("#soft")


def _overlay(ed) -> np.ndarray:
    ed.page.evaluate("new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")
    url = ed.page.evaluate("document.getElementById('overlay').toDataURL('image/png')")
    data = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"), dtype=np.float64)


def test_onion_skin_draws_only_where_the_neighbouring_keys_are(editor):
    page, doc = editor.page, editor.app.document
    editor.wait_idle()
    page.locator("#overlay").focus()
    page.keyboard.press("Escape")  # (no selection marks)
    mesh = doc.state.mesh
    c = mesh.points.mean(axis=0)
    v = int(np.argmin(((mesh.points - c) ** 2).sum(axis=1)))
    editor.set_key(0)
    editor.drag_vertex(v, 0, 8)
    editor.set_key(2)
    editor.drag_vertex(v, 8, -16)
    editor.set_key(1)  # the key shown: its neighbours are 0 and 2
    keys = {k.time: np.array(k.points) for k in doc.state.keys}
    page.wait_for_function("window.__diffffd.S.time === 1")
    editor.wait_idle()
    off = _overlay(editor)
    page.click("#ov-onion")
    page.locator("#overlay").focus()
    on = _overlay(editor)
    changed = (np.abs(on - off) > 0).any(axis=-1)
    h, w = changed.shape
    scale = w / SIZE
    where = np.zeros((h, w), dtype=bool)
    for t in (0.0, 2.0):
        where |= covered_pixels((keys[t] + 0.5) * scale, mesh.triangles, (h, w))
    near = ndimage.binary_dilation(where, iterations=3)  # (edges: line width, antialiasing)
    assert changed.sum() > 0.2 * where.sum()
    assert not (changed & ~near).any()
    page.click("#ov-onion")
    page.locator("#overlay").focus()
    np.testing.assert_array_equal(_overlay(editor), off)
    # Alt+G: back to the rest pose (one step; the keys stay), Ctrl+Z: the pose again
    posed, n = np.array(doc.state.points), len(doc.undo_stack)
    before = editor.version()
    page.keyboard.press("Alt+g")
    editor.wait_version(before)
    np.testing.assert_array_equal(doc.state.points, mesh.points)
    assert len(doc.undo_stack) == n + 1 and len(doc.state.keys) == 3
    _undo(editor)
    np.testing.assert_array_equal(doc.state.points, posed)


def test_rest_mode_handle_sets_the_rest_tension_and_normal(editor):
    page, doc = editor.page, editor.app.document
    editor.wait_idle()
    page.locator("#overlay").focus()
    page.keyboard.press("r")
    mesh = doc.state.mesh
    v = int(mesh.interpolating[0]) if mesh.interpolating else None
    if v is None:  # tag one (T) in rest mode
        c = mesh.points.mean(axis=0)
        v = int(np.argmin(((mesh.points - c) ** 2).sum(axis=1)))
        page.keyboard.press("t")
        before = editor.version()
        editor.click(*mesh.points[v])
        editor.wait_version(before)
    page.keyboard.press("v")
    editor.click(*doc.state.mesh.points[v])  # select it (a click: no edit)
    page.wait_for_function(f"window.__diffffd.S.selected === {v}")
    page.wait_for_function("window.__diffffd.handle() !== null")
    h = page.evaluate("window.__diffffd.handle()")
    j = doc.state.mesh.interpolating.index(v)
    pose_t = np.array(doc.state.tension)
    n = len(doc.undo_stack)
    knob = np.array(h["knob"])
    p = np.array(h["p"])
    drop = p + 0.8 * (knob - p) @ np.array([[0.96, 0.28], [-0.28, 0.96]])  # turn, shorten
    before = editor.version()
    editor.drag(knob, drop, steps=4)
    editor.wait_version(before)
    editor.wait_idle()
    d = (drop - p) / h["hs"]
    b = np.array(h["b"])
    want_t = np.linalg.norm(b) / np.linalg.norm(d)
    want_n = np.arctan2(b[0] * d[1] - b[1] * d[0], b @ d)
    new = doc.state.mesh
    assert new.tension[j] == pytest.approx(want_t, rel=0.05)
    assert new.normal[j] == pytest.approx(want_n, abs=0.05)
    assert len(doc.undo_stack) == n + 1
    np.testing.assert_array_equal(doc.state.tension, pose_t)  # the pose's stays
    _undo(editor)
    # a box and G in rest mode move the net (texture coordinates) and the pose alike
    rest, posed = doc.state.mesh.points.copy(), np.array(doc.state.points)
    _box(editor, (1.0, 1.0), (60.0, 60.0))
    idx = sorted(_in_box(rest, (1.0, 1.0), (60.0, 60.0)))
    assert idx and _selected(editor) == set(idx)
    _transform(editor, "g", (70, 70), (72, 73))
    d = doc.state.mesh.points[idx[0]] - rest[idx[0]]
    np.testing.assert_allclose(d, [2, 3], atol=0.5)
    want = rest.copy()
    want[idx] += d
    np.testing.assert_allclose(doc.state.mesh.points, want, atol=1e-9)
    want = posed.copy()
    want[idx] += d
    np.testing.assert_allclose(doc.state.points, want, atol=1e-9)
    assert len(doc.undo_stack) == n + 1
    _undo(editor)
    page.keyboard.press("Escape")
    page.keyboard.press("p")


def test_points_enter_in_the_page_pins_the_border(editor):
    page, doc = editor.page, editor.app.document
    editor.wait_idle()
    page.locator("#overlay").focus()
    page.keyboard.press("r")
    page.keyboard.press("d")
    assert page.is_checked("#pin-border")
    t = np.linspace(0, 2 * np.pi, 11)[:-1]
    ring = np.c_[64 + 45 * np.cos(t), 64 + 45 * np.sin(t)]
    for q in [*ring, (64.0, 64.0), (70.0, 50.0)]:
        editor.click(*q)
    before = editor.version()
    page.keyboard.press("Enter")
    editor.wait_version(before)
    mesh = doc.state.mesh
    assert mesh.n_points == 12
    assert set(mesh.interpolating) == set(range(10))  # the ring: every border vertex
    _undo(editor)
    page.keyboard.press("p")
