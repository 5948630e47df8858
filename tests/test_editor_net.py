"""The editor's net tools with constrained edges, with real mouse and keyboard events in
Chromium: Erase (remove triangles by a click or a box), Connect (two vertices), Outline
(Points triangulated inside a drawn concave outline with a hole), the constrained edges that
Add and re-Triangulate keep, a refused removal named in the page, and undo of each. Checked
against the document's mesh recomputed in Python (centroids in the box, edges on the
segment, areas by the shoelace formula)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import zoo
from matplotlib.path import Path as MplPath
from test_editor_browser import CHROMIUM, Editor, disk_image, editor_session

import diffffd
from diffffd._editor.document import Document, rest_state
from diffffd._editor.server import EditorApp

playwright_api = pytest.importorskip("playwright.sync_api")
if CHROMIUM is None:
    pytest.skip("Debian's chromium is not installed", allow_module_level=True)

NX, H, O = 5, 24.0, 16.0  # a 5 x 5 grid of 24 px cells from (16, 16)


@pytest.fixture(scope="module")
def editor(tmp_path_factory):
    folder: Path = tmp_path_factory.mktemp("editor-net")
    path = folder / "disk.png"
    diffffd.write_image(path, disk_image())
    doc = Document(image=diffffd.read_image(path), image_path=path.resolve(), levels=1)
    pts, tri = zoo.grid(NX, NX, H)
    doc.commit(rest_state(diffffd.ControlMesh(pts + O, tri)))
    app = EditorApp(doc, output=folder / "net.scene.json", recovery=folder / "net.rec.json")
    with editor_session(app) as ed:
        ed.page.locator("#overlay").focus()
        ed.page.keyboard.press("r")  # Rest mode: the net tools
        yield ed


def vertex(i: int, j: int) -> int:
    return j * NX + i


def at(i: float, j: float) -> tuple[float, float]:
    return (O + i * H, O + j * H)


def edit(ed: Editor, action):
    before = ed.version()
    action()
    ed.wait_version(before)
    return ed.doc()


def undo(ed: Editor):
    return edit(ed, lambda: ed.page.keyboard.press("Control+z"))


def mesh_of(doc: dict) -> diffffd.ControlMesh:
    m = doc["mesh"]
    return diffffd.ControlMesh(m["points"], m["triangles"], layers=m["layers"])


def edges_of(tri) -> set[tuple[int, int]]:
    return {(min(t[j], t[j - 1]), max(t[j], t[j - 1])) for t in tri for j in range(3)}


def corners(points, triangles) -> list:
    return sorted(tuple(sorted(map(tuple, points[t].tolist()))) for t in triangles)


def shoelace(loop) -> float:
    x, y = np.asarray(loop, float).T
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_erase_by_click_and_by_box_then_undo(editor):
    page = editor.page
    start = editor.doc()
    page.keyboard.press("w")
    # one click in the corner cell (3..4, 0..1)'s upper right triangle (its corner goes too)
    doc = edit(editor, lambda: editor.click(*at(3.7, 0.3)))
    assert len(doc["mesh"]["triangles"]) == len(start["mesh"]["triangles"]) - 1
    # a box over the cells (1..3, 1..3): every triangle whose centroid is inside goes
    box0, box1 = at(1.05, 1.05), at(2.95, 2.95)
    mesh = mesh_of(doc)
    cent = mesh.points[mesh.triangles].mean(axis=1)
    want = np.flatnonzero(((cent > box0) & (cent < box1)).all(axis=1))
    assert len(want) == 8
    doc = edit(editor, lambda: editor.drag(box0, box1))
    out = mesh_of(doc)
    keep = np.setdiff1d(np.arange(mesh.n_triangles), want)
    # the same triangles, compared by their corners (vertex 12, in none now, is gone)
    assert corners(out.points, out.triangles) == corners(mesh.points, mesh.triangles[keep])
    assert len(diffffd.Surface(out, levels=1).boundary_loops) == 2  # the box's hole
    # a removal that would make a bowtie is refused, naming the triangle; nothing changes
    n_err = len(page.evaluate("window.__diffffd.errors"))
    editor.click(*at(0.7, 0.3))  # (0, 1, 6): vertex 6 = (1, 1) would join two fans
    editor.wait_idle()
    page.wait_for_function(f"window.__diffffd.errors.length > {n_err}", timeout=60_000)
    msg = page.evaluate("window.__diffffd.errors.at(-1)")
    assert "bowtie" in msg and "removing triangle" in msg, msg
    assert editor.doc()["mesh"] == doc["mesh"]
    page.wait_for_function("document.getElementById('status').textContent.includes('bowtie')")
    undo(editor)
    assert undo(editor)["mesh"] == start["mesh"]


def test_connect_keeps_the_edge_through_add_and_retriangulate_then_undo(editor):
    page = editor.page
    start = editor.doc()
    a, b = vertex(0, 2), vertex(3, 1)  # (16, 64) to (88, 40): across three diagonals
    page.keyboard.press("j")
    editor.click(*at(0, 2))
    doc = edit(editor, lambda: editor.click(*at(3, 1)))
    mesh = mesh_of(doc)
    assert diffffd.constraint_path(mesh, a, b) is not None
    assert (min(a, b), max(a, b)) in edges_of(mesh.triangles.tolist())
    assert doc["constraints"] == [[min(a, b), max(a, b)]]
    # Add a point right next to the edge: Delaunay flips would take it away; it stays
    page.keyboard.press("a")
    q = (np.array(at(1.5, 1.5)) + [0.0, 0.5]).tolist()  # on the segment's line +0.5 px
    doc = edit(editor, lambda: editor.click(*q))
    assert diffffd.constraint_path(mesh_of(doc), a, b) is not None
    assert diffffd.constraint_path(diffffd.add_points(mesh, [q]), a, b) is None  # (unkept)
    # Points + Enter with no point clicked: re-Delaunay, keeping the constraint
    page.keyboard.press("d")
    doc = edit(editor, lambda: page.keyboard.press("Enter"))
    assert diffffd.constraint_path(mesh_of(doc), a, b) is not None
    assert doc["constraints"] == [[min(a, b), max(a, b)]]
    undo(editor)
    undo(editor)
    doc = undo(editor)
    assert doc["mesh"] == start["mesh"] and doc["constraints"] == []


def test_outline_with_a_hole_triangulates_inside_then_undo(editor):
    page = editor.page
    start = editor.doc()
    outer = [at(0, 0), at(2, 0), at(4, 0), at(4, 2), at(4, 4), at(3, 4)]  # an L ...
    outer += [at(2, 4), at(2, 3), at(2, 2), at(1, 2), at(0, 2), at(0, 1)]  # (concave)
    hole = [at(2.6, 0.6), at(3.4, 0.6), at(3.4, 1.4), at(2.6, 1.4)]
    inner = [at(1, 1), at(3, 3), at(3, 2), at(1, 3)]  # the last is in the L's notch: dropped
    page.keyboard.press("d")
    for q in inner:
        editor.click(*q)
    page.keyboard.press("u")
    for loop in (outer, hole):
        for q in loop:
            editor.click(*q)
        page.keyboard.press("Enter")  # closes the loop
    n_notes = len(page.evaluate("window.__diffffd.notices"))
    doc = edit(editor, lambda: page.keyboard.press("Enter"))
    page.wait_for_function(f"window.__diffffd.notices.length > {n_notes}", timeout=60_000)
    assert "1 clicked points outside it" in page.evaluate("window.__diffffd.notices.at(-1)")
    mesh = mesh_of(doc)
    p = mesh.points
    cent = p[mesh.triangles].mean(axis=1)
    inside = MplPath(outer).contains_points(cent) & ~MplPath(hole).contains_points(cent)
    assert inside.all()
    a = p[mesh.triangles]
    area = 0.5 * (
        (a[:, 1, 0] - a[:, 0, 0]) * (a[:, 2, 1] - a[:, 0, 1])
        - (a[:, 1, 1] - a[:, 0, 1]) * (a[:, 2, 0] - a[:, 0, 0])
    )
    assert (area > 0).all()
    np.testing.assert_allclose(area.sum(), shoelace(outer) - shoelace(hole), rtol=1e-3)
    assert mesh.n_points == len(outer) + len(hole) + 3  # the notch's point is dropped
    assert undo(editor)["mesh"] == start["mesh"]


def test_constraints_are_saved_carried_and_checked_on_load(tmp_path):
    from diffffd._editor.document import state_from_scene
    from diffffd._editor.netedit import NET_EDITS

    pts, tri = zoo.grid(NX, NX, H)
    doc = Document(image=disk_image(), image_path=tmp_path / "disk.png", levels=1)
    doc.commit(rest_state(diffffd.ControlMesh(pts + O, tri)))
    a, b = vertex(0, 2), vertex(3, 1)
    doc.commit(NET_EDITS["connect"](doc.state, {"a": a, "b": b})[0])
    doc.remove_point(vertex(4, 4))  # a corner: indices before it stay, the edge stays
    assert doc.state.constraints == ((min(a, b), max(a, b)),)
    scene = doc.scene()
    assert state_from_scene(scene).constraints == doc.state.constraints
    meta = {"editor": {**scene.metadata["editor"], "constraints": [[0, 24], [a, b], "x"]}}
    bad = dataclasses.replace(scene, metadata=meta)
    assert state_from_scene(bad).constraints == ((min(a, b), max(a, b)),)  # not edges: dropped
    doc.remove_point(a)  # an end gone: the constraint goes
    assert doc.state.constraints == ()


@pytest.mark.parametrize(
    "text, words",
    [
        ('{"op": "remove_triangles", "faces": [1, "2"]}', "`faces[1]` must be an integer"),
        ('{"op": "remove_triangles", "faces": 3}', "list of at most"),
        ('{"op": "connect", "a": 1}', "missing field `b`"),
        (
            '{"op": "triangulate_outline", "points": [], "outline": [[[0, 0], [1]]]}',
            "outline[0][1]",
        ),
    ],
)
def test_net_messages_are_checked(text, words):
    from diffffd._editor.protocol import ProtocolError, parse_message

    with pytest.raises(ProtocolError) as exc:
        parse_message(text)
    assert words in str(exc.value)
    op, _, f = parse_message(
        '{"op": "triangulate_outline", "points": [], "outline": [[[0, 0], [4, 0], [0, 4]]]}'
    )
    assert op == "triangulate_outline" and f["outline"][0].shape == (3, 2)
