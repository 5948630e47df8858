"""The ``mesh_preview`` job through the server's socket: it changes nothing, an edit goes
through while it runs (the edit lock is not held), it sends the net Auto-mesh would make, and
a cancel stops it (its result is dropped); ``fix_tag`` is one undoable edit."""

from __future__ import annotations

from test_editor_faults import _recv_json, connect, picture, reply, send, served  # noqa: F401

import diffffd

FIELDS = {"pin_border": True, "whole": "object", "threshold": 0.4, "dark": False}


def test_a_preview_changes_nothing_lets_edits_through_and_cancels(served):  # noqa: F811
    app, _ = served(20)
    d = app.document
    mesh, version = d.state.mesh, d.version
    with connect(app) as ws:
        send(ws, "mesh_preview", 1, n_points=40, **FIELDS)
        assert _recv_json(ws, "ack")["job"] == "mesh_preview"
        send(ws, "toggle_pin", 2, vertex=0)  # an edit while the preview runs
        assert reply(ws, 2)["type"] == "doc"
        shown = _recv_json(ws, "preview", timeout=120)
        assert d.state.mesh is mesh and d.version == version + 1  # only the pin
        want = d.meshed(n_points=40, pin_border=True, whole=False, threshold=0.4)
        assert shown["n_points"] == want.n_points
        assert shown["triangles"] == want.triangles.tolist()
        assert len(shown["outlines"]) == 1  # the disk's outline
        send(ws, "mesh_preview", 3, n_points=3000, **FIELDS)  # seconds of work
        job = _recv_json(ws, "ack")["id"]
        send(ws, "cancel", 4, job="mesh_preview", id=job)
        assert _recv_json(ws, "cancelled", timeout=120)["job"] == "mesh_preview"
        send(ws, "cancel", 5, job="mesh_preview", id=job)  # ended already: nothing to stop
        send(ws, "hello", 6)
        assert reply(ws, 6)["type"] == "doc"  # (no error came for seq 5 before it)
        assert d.state.mesh is mesh


def test_fix_tag_is_one_undoable_edit(served):  # noqa: F811
    app, _ = served(20)
    d = app.document
    corners = [[10, 10], [110, 10], [110, 110], [10, 110], [60, 15]]
    cap = diffffd.ControlMesh(corners, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    d.load_scene(diffffd.Scene(cap))
    with connect(app) as ws:
        send(ws, "toggle_tag", 1, vertex=4)
        refused = reply(ws, 1)
        assert refused["type"] == "error" and "diffffd.fix_tag(mesh, 4)" in refused["message"]
        send(ws, "fix_tag", 2, vertex=4)
        assert reply(ws, 2)["doc"]["mesh"]["interpolating"][0]["vertex"] == 4
        assert d.state.mesh.n_triangles == 3
        send(ws, "undo", 3)
        reply(ws, 3)
        assert d.state.mesh.n_triangles == 4 and d.state.mesh.interpolating == ()
        send(ws, "fix_tag", 4, vertex=9)
        assert "vertex 9" in reply(ws, 4)["message"]
