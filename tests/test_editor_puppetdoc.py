"""The puppet document of the editor without a browser (:mod:`diffffd._editor.puppetdoc`):
opening layered files, the part ops as undo steps, refusals that leave the document as it
was, the page's part messages, and a puppet scene saved, reopened and recovered."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import diffffd
from diffffd import Layer, LayeredImage, write_ora
from diffffd._editor.cli import open_document
from diffffd._editor.document import EditorError
from diffffd._editor.protocol import ProtocolError, parse_message
from diffffd._editor.puppetdoc import PuppetDocument, part_edit


def _square(n: int, colour) -> np.ndarray:
    img = np.zeros((n, n, 4))
    img[2:-2, 2:-2, :3] = colour
    img[2:-2, 2:-2, 3] = 1.0
    return img


@pytest.fixture(scope="module")
def ora(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("puppetdoc")
    layers = [
        Layer("back", _square(24, (0.2, 0.3, 0.4))),
        Layer("torso", _square(14, (0.9, 0.2, 0.1)), offset=(3, 4)),
        Layer("arm", _square(10, (0.1, 0.8, 0.2)), offset=(12, 10)),
    ]
    return write_ora(folder / "c.ora", LayeredImage((24, 24), layers))


def part(doc, name: str):
    return doc.puppet.parts[doc.puppet.index(name)]


def names(doc) -> list[str]:
    return [p["name"] for p in doc.parts_json()["parts"]]


def test_layered_file_opens_as_the_puppet_diffffd_makes(ora):
    from diffffd._commands.puppet import open_puppet

    doc, out = open_document(str(ora), levels=2)
    assert isinstance(doc, PuppetDocument) and out == ora.with_name("c.scene.json")
    want = open_puppet(ora, levels=2)
    assert doc.puppet.names == want.names == ("back", "torso", "arm")
    for a, b in zip(doc.puppet.parts, want.parts, strict=True):
        np.testing.assert_array_equal(a.mesh.points, b.mesh.points)
    # the picture shown is the active part's, placed on the canvas
    arm = want.parts[2]
    assert doc.state.active == "arm" and doc.image.shape == (24, 24, 4)
    np.testing.assert_array_equal(doc.image[10:20, 12:22], arm.image)
    assert doc.image[:10].max() == 0


def test_part_ops_are_undo_steps_and_refusals_change_nothing(ora):
    doc, _ = open_document(str(ora), levels=2)
    part_edit(doc, "part_move", {"name": "arm", "step": -1})
    part_edit(doc, "part_set", {"name": "arm", "visible": False, "parent": "torso", "clip": None})
    part_edit(doc, "part_set", {"name": "torso", "clip": "back"})
    part_edit(doc, "part_set", {"name": "torso", "clip": ""})  # "": no clip
    assert part(doc, "torso").clip is None and doc.undo() and part(doc, "torso").clip == "back"
    part_edit(doc, "part_select", {"name": "torso"})
    assert names(doc) == ["back", "arm", "torso"] and doc.state.active == "torso"
    arm = doc.puppet.parts[doc.puppet.index("arm")]
    assert (arm.parent, arm.visible) == ("torso", False)
    version = doc.version
    for op, f, words in [
        ("part_select", {"name": "leg"}, "no part 'leg'"),
        ("part_set", {"name": "torso", "parent": "arm"}, "torso"),  # a cycle
        ("part_move", {"name": "back", "step": -1}, "bottom"),
        ("delete_order_key", {"time": 3.0}, "no order key"),
    ]:
        with pytest.raises(EditorError, match=words):
            part_edit(doc, op, f)
    assert doc.version == version
    assert doc.undo() and doc.state.active == "arm" and doc.image[12, 14, 3] == 1
    assert doc.undo() and part(doc, "torso").clip is None
    assert doc.undo() and doc.puppet.parts[doc.puppet.index("arm")].parent is None
    assert doc.undo() and names(doc) == ["back", "torso", "arm"]
    assert doc.redo() and doc.redo() and doc.redo() and doc.redo()
    assert doc.state.active == "torso" and part(doc, "torso").clip == "back"


def test_order_keys_at_the_time_shown(ora):
    doc, _ = open_document(str(ora), levels=2)
    part_edit(doc, "order_key", {})
    doc.set_key(1.0)  # the time shown: 1 s
    part_edit(doc, "part_move", {"name": "arm", "step": -1})  # keyed at 1 s
    keys = doc.parts_json()["order_keys"]
    assert keys == [
        {"time": 0.0, "order": ["back", "torso", "arm"]},
        {"time": 1.0, "order": ["back", "arm", "torso"]},
    ]
    assert [p.name for p in doc.puppet.parts] == ["back", "torso", "arm"]  # the base order
    part_edit(doc, "delete_order_key", {"time": 1.0})
    assert len(doc.puppet.order_keys) == 1


def test_part_messages_are_checked():
    op, _, f = parse_message('{"op": "part_set", "seq": 1, "name": "arm", "visible": true}')
    assert (op, f["parent"], f["clip"], f["visible"]) == ("part_set", None, None, True)
    with pytest.raises(ProtocolError, match="step"):
        parse_message('{"op": "part_move", "seq": 1, "name": "arm", "step": 1.5}')


def test_one_picture_document_refuses_part_ops(tmp_path):
    path = tmp_path / "p.png"
    diffffd.write_image(path, np.ones((8, 8, 3)))
    doc, _ = open_document(str(path))
    with pytest.raises(EditorError, match="not a puppet"):
        part_edit(doc, "part_select", {"name": "a"})


def test_saved_puppet_reopens_and_recovers(ora, tmp_path):
    from diffffd._editor.server import EditorApp

    doc, _ = open_document(str(ora), levels=2)
    part_edit(doc, "part_set", {"name": "arm", "parent": "torso"})
    pts = np.asarray(doc.state.points) + 0.5
    doc.set_pose(pts, doc.state.tension, doc.state.normal)
    doc.set_key(0.5)
    out = doc.save(tmp_path / "p.json")
    again, output = open_document(str(out))
    assert output == out and again.levels == 2
    assert again.puppet.parts[2].parent == "torso"
    np.testing.assert_allclose(again.puppet.parts[2].poses[0].points, pts)
    # unsaved work goes to the recovery file as a 2.0 scene, and comes back from it
    part_edit(again, "part_move", {"name": "arm", "step": -1})
    app = EditorApp(again, output=out, recovery=tmp_path / "p.recovery.json")
    app.write_recovery()
    fresh, _ = open_document(str(out))
    fresh_app = EditorApp(fresh, output=out)
    fresh_app._open(tmp_path / "p.recovery.json")
    assert names(fresh) == ["back", "arm", "torso"]
    with pytest.raises(EditorError, match="not a puppet scene"):
        fresh_app._load(ora)


def test_new_mesh_of_the_active_part_keeps_the_puppet(ora, tmp_path):
    doc, _ = open_document(str(ora), levels=2)
    part_edit(doc, "part_select", {"name": "torso"})
    doc.auto_mesh(n_points=12, pin_border=False)  # a fresh state of the new mesh
    assert doc.state.active == "torso" and doc.puppet.names == ("back", "torso", "arm")
    mesh = doc.puppet.parts[1].mesh
    assert mesh is doc.state.mesh
    rest = doc.positions()  # the new mesh's rest surface lies on the torso's own pixels
    torso = doc.puppet.parts[1]
    x, y = np.round(rest.mean(axis=0)).astype(int)
    assert torso.image[y - torso.offset[1], x - torso.offset[0], 3] == 1
    saved = diffffd.load_puppet(doc.save(tmp_path / "m.json"))
    np.testing.assert_array_equal(saved.parts[1].mesh.points, mesh.points)
