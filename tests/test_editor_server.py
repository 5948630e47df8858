"""The editor's server without a browser: message validation, the document and its undo
history, files, the security guards (token, Host, Origin, traversal, malformed and oversized
messages) and the command line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets.sync.client as wsc
from zoo import textured_disk

import diffffd
from diffffd._editor.document import MAX_UNDO, Document, State, rest_state, state_from_scene
from diffffd._editor.protocol import MAX_MESSAGE_BYTES, ProtocolError, parse_message
from diffffd._editor.server import EditorApp, start_in_thread


def disk_image(size: int = 96) -> np.ndarray:
    return textured_disk(size)


@pytest.fixture(scope="module")
def image_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("editor") / "disk.png"
    diffffd.write_image(path, disk_image())
    return path


def make_document(image_file: Path, n_points: int = 30) -> Document:
    doc = Document(image=diffffd.read_image(image_file), image_path=image_file.resolve(), levels=2)
    doc.auto_mesh(n_points=n_points, pin_border=True)
    return doc


# --- messages ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        ('{"op": "explode"}', "unknown op"),
        ('{"op": "drag", "phase": "move", "vertex": 0, "x": 1, "y": 2}', "missing field `mode`"),
        (
            '{"op": "drag", "phase": "move", "vertex": "a", "x": 1, "y": 2, "mode": "pose"}',
            "`vertex`",
        ),
        (
            '{"op": "drag", "phase": "move", "vertex": 0, "x": NaN, "y": 2, "mode": "pose"}',
            "not valid JSON",
        ),
        ('{"op": "drag", "phase": "jump", "vertex": 0, "x": 1, "y": 2, "mode": "pose"}', "`phase`"),
        ('{"op": "undo", "rm": "-rf"}', "unknown fields"),
        ('{"op": "undo", "seq": -1}', "`seq`"),
        ('{"op": "cut", "polyline": [[0, 0], [1]]}', "`polyline[1]`"),
        ('{"op": "auto_mesh", "n_points": true, "pin_border": true}', "`n_points`"),
        (
            '{"op": "set_tag", "vertex": 1, "tension": 0, "normal": 0, "target": "pose"}',
            "`tension`",
        ),
    ],
)
def test_parse_message_refuses_malformed(text, words):
    with pytest.raises(ProtocolError, match=None) as info:
        parse_message(text)
    assert words in str(info.value)


def test_parse_message_refuses_oversized_and_binary():
    with pytest.raises(ProtocolError, match="refused"):
        parse_message('{"op": "undo", "pad": "' + "x" * MAX_MESSAGE_BYTES + '"}')
    with pytest.raises(ProtocolError, match="binary"):
        parse_message(b'{"op": "undo"}')


def test_parse_message_accepts_and_fills_defaults():
    op, seq, f = parse_message('{"op": "save", "seq": 7}')
    assert (op, seq, f) == ("save", 7, {"path": "", "overwrite": False})
    op, _, f = parse_message('{"op": "cut", "polyline": [[0, 1], [2.5, 3]]}')
    np.testing.assert_array_equal(f["polyline"], [[0, 1], [2.5, 3]])


# --- the document -----------------------------------------------------------------------------


def test_undo_redo_restore_exact_documents(image_file):
    doc = make_document(image_file)
    mesh = doc.state.mesh
    interior = [v for v in range(mesh.n_points) if v not in mesh.interpolating]
    snapshots = [json.dumps(doc.to_json())]
    rng = np.random.default_rng(0)
    for i in range(120):  # more than the 100 steps the editor promises
        v = int(interior[i % len(interior)])
        x, y = doc.state.points[v] + rng.normal(scale=0.3, size=2)
        doc.drag("start", v, *doc.state.points[v], mode="pose")
        doc.drag("move", v, x, y, mode="pose")
        doc.drag("end", v, x, y, mode="pose")
        snapshots.append(json.dumps(doc.to_json()))
    assert len(doc.undo_stack) == 121  # auto-mesh + 120 drags
    for want in reversed(snapshots[:-1]):
        assert doc.undo()
        assert json.dumps(doc.to_json()) == want
    for want in snapshots[1:]:
        assert doc.redo()
        assert json.dumps(doc.to_json()) == want
    assert MAX_UNDO >= 100


def test_drag_is_one_undo_step_and_rest_drag_moves_texture(image_file):
    doc = make_document(image_file)
    n0 = len(doc.undo_stack)
    mesh = doc.state.mesh
    v = next(v for v in range(mesh.n_points) if v not in mesh.interpolating)
    p = mesh.points[v]
    for phase, dx in (("start", 0.0), ("move", 0.5), ("move", 1.0), ("end", 1.5)):
        doc.drag(phase, v, p[0] + dx, p[1], mode="rest")
    assert len(doc.undo_stack) == n0 + 1
    assert doc.state.mesh.points[v][0] == p[0] + 1.5
    assert doc.state.points[v][0] == doc.state.mesh.points[v][0]  # unposed stays unposed


def test_topology_edit_carries_pose_and_keys(image_file):
    doc = make_document(image_file)
    mesh = doc.state.mesh
    v = next(v for v in range(mesh.n_points) if v not in mesh.interpolating)
    doc.set_key(0.0)
    pts = np.array(doc.state.points)
    pts[v] += [2.0, -1.0]
    doc.set_pose(pts, doc.state.tension, doc.state.normal)
    doc.set_key(1.0)
    c = mesh.points.mean(axis=0) + 0.37
    doc.add_point(*c)
    new = doc.state.mesh
    assert new.n_points == mesh.n_points + 1
    np.testing.assert_array_equal(doc.state.points[: mesh.n_points], pts)
    assert [k.time for k in doc.state.keys] == [0.0, 1.0]
    np.testing.assert_array_equal(doc.state.keys[1].points[v], pts[v])
    # the new point follows the posed triangle it was inserted into (barycentric)
    assert np.all(np.isfinite(doc.state.points[-1]))


def test_refused_edit_leaves_document_untouched(image_file):
    doc = make_document(image_file)
    before = json.dumps(doc.to_json())
    n = len(doc.undo_stack)
    with pytest.raises(diffffd.MeshError):
        doc.add_point(-500.0, -500.0)  # outside every triangle
    with pytest.raises(diffffd.DiffffdError, match="not interpolating"):
        v = next(v for v in range(doc.state.mesh.n_points) if v not in doc.state.mesh.interpolating)
        doc.tag_drag("start", v, 2.0, 0.0)
    assert json.dumps(doc.to_json()) == before
    assert len(doc.undo_stack) == n


def test_save_then_load_gives_the_same_document(image_file, tmp_path):
    doc = make_document(image_file)
    mesh = doc.state.mesh
    pts = np.array(doc.state.points) + 0.25
    doc.set_pose(pts, doc.state.tension * 1.5, doc.state.normal + 0.1)
    doc.toggle_pin(3)
    doc.set_key(0.0)
    doc.set_method("linear")
    want = doc.to_json()
    doc.save(tmp_path / "s.json")
    assert not doc.dirty
    scene = diffffd.load_scene(tmp_path / "s.json")
    assert scene.mesh.n_points == mesh.n_points
    other = Document(image=doc.image, image_path=doc.image_path, levels=doc.levels, state=State())
    other.load_scene(scene)
    assert other.to_json() == want
    assert state_from_scene(scene).method == "linear"
    assert rest_state(mesh).keys == ()


# --- the live server: security ----------------------------------------------------------------


@pytest.fixture(scope="module")
def live(image_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("editor-out") / "out.json"
    doc = make_document(image_file)
    # the root: every test's own folder lies under the session's base folder
    root = tmp_path_factory.getbasetemp()
    app = EditorApp(doc, output=out, recovery=out.with_suffix(".recovery.json"), root=root)
    url, stop = start_in_thread(app)
    yield app, url
    stop()


def _base(url: str) -> str:
    return url.split("/?")[0]


def _ws_url(app) -> str:
    return f"ws://127.0.0.1:{app.port}/ws?token={app.token}"


def _origin(app) -> str:
    return f"http://127.0.0.1:{app.port}"


def test_http_needs_token_and_loopback_host(live):
    app, url = live
    base = _base(url)
    get = httpx.get  # no cookie jar between requests
    assert get(url).status_code == 200
    assert get(base + "/").status_code == 403
    assert get(base + "/?token=wrong").status_code == 403
    assert get(base + "/api/document").status_code == 403
    assert get(base + "/static/main.js").status_code == 403
    r = get(url, headers={"Host": "evil.example:80"})
    assert r.status_code == 403 and "Host" in r.text
    assert get(url, headers={"Host": f"localhost:{app.port}"}).status_code == 200
    tok = f"?token={app.token}"
    assert get(base + "/static/main.js" + tok).status_code == 200
    assert get(base + "/api/document" + tok).json()["doc"]["mesh"] is not None
    png = get(base + "/api/image" + tok)
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    # the page sets the cookie that the module imports then carry
    page = get(url)
    assert "HttpOnly" in page.headers["set-cookie"]
    assert "script-src 'self'" in page.headers["content-security-policy"]
    with httpx.Client() as c:
        c.get(url)
        assert c.get(base + "/static/main.js").status_code == 200  # by cookie
        assert c.get(base + "/static/main.js", headers={"Host": "evil.example"}).status_code == 403


@pytest.mark.parametrize(
    "path",
    [
        "/static/../server.py",
        "/static/%2e%2e/server.py",
        "/static/..%2fserver.py",
        "/static/%2e%2e/%2e%2e/_cli.py",
        "/static//etc/passwd",
        "/static/index.html%00.js",
    ],
)
def test_static_files_cannot_escape_the_folder(live, path):
    app, url = live
    with httpx.Client() as c:
        raw = httpx.URL(_base(url) + path.split("?")[0], params={"token": app.token})
        r = c.get(raw)
        assert r.status_code in (403, 404)
        assert b"import" not in r.content and b"root:" not in r.content


def test_websocket_needs_token_and_origin(live):
    app, _ = live
    bad = [
        dict(uri=f"ws://127.0.0.1:{app.port}/ws", origin=_origin(app)),
        dict(uri=_ws_url(app).replace(app.token, "nope"), origin=_origin(app)),
        dict(uri=_ws_url(app), origin="http://evil.example"),
        dict(uri=_ws_url(app), origin=f"http://127.0.0.1:{app.port + 1}"),
        dict(uri=_ws_url(app), origin=None),
    ]
    for kw in bad:
        with pytest.raises(Exception):  # noqa: B017 (handshake refused: InvalidStatus)
            with wsc.connect(kw["uri"], origin=kw["origin"], open_timeout=5) as ws:
                ws.recv(timeout=2)
    with pytest.raises(Exception):  # noqa: B017
        with wsc.connect(
            _ws_url(app), origin=_origin(app), additional_headers={"Host": "evil.example"}
        ):
            pass


def _recv_json(ws, kind: str, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(msg, str):
            obj = json.loads(msg)
            if obj.get("type") == kind:
                return obj


def test_malformed_and_oversized_messages_get_errors(live):
    app, url = live
    before = json.dumps(app.document.to_json())
    version = app.document.version
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        for text in [
            "{{{",
            '{"op": "remove_point", "vertex": 99999}',
            '{"op": "drag", "phase": "move", "vertex": 0, "x": 1e308, "y": 0, "mode": "pose"}',
            '{"op": "cut", "polyline": "x"}',
            '{"op": "open", "path": "/etc/passwd"}',
            '{"op": "save", "path": "/tmp/evil.sh"}',
            '{"op": "undo", "pad": "' + "x" * (MAX_MESSAGE_BYTES + 10) + '"}',
        ]:
            ws.send(text)
            err = _recv_json(ws, "error")
            assert err["message"]
        ws.send(b"\x00\x01binary")
        assert "binary" in _recv_json(ws, "error")["message"]
        ws.send('{"op": "hello", "seq": 5}')
        assert _recv_json(ws, "doc")["version"] == version
    # far too big: the connection is closed, the server keeps serving
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        with pytest.raises(Exception):  # noqa: B017 (closed by the server: 1009)
            ws.send("x" * (5 * MAX_MESSAGE_BYTES))
            ws.recv(timeout=10)
    assert json.dumps(app.document.to_json()) == before
    with httpx.Client() as c:
        assert c.get(url).status_code == 200


def test_websocket_drag_returns_a_frame(live):
    app, _ = live
    doc = app.document
    v = next(v for v in range(doc.state.mesh.n_points) if v not in doc.state.mesh.interpolating)
    x, y = (float(c) for c in doc.state.points[v])
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        ws.send(json.dumps({"op": "hello", "seq": 1}))
        _recv_json(ws, "doc")
        for phase, dx in (("start", 0.0), ("move", 1.0), ("end", 1.0)):
            ws.send(
                json.dumps(
                    {
                        "op": "drag",
                        "seq": 2,
                        "phase": phase,
                        "vertex": v,
                        "x": x + dx,
                        "y": y,
                        "mode": "pose",
                    }
                )
            )
        frames, docs = [], []
        while not docs:  # the drag's end publishes the document after its frames
            m = ws.recv(timeout=30)
            if isinstance(m, bytes):
                frames.append(np.frombuffer(m[:32], "<u4"))
            elif json.loads(m)["type"] == "doc":
                docs.append(json.loads(m))
        assert frames[-1][0] == 1 and frames[-1][3] == doc.surface().n_vertices
        assert docs[0]["doc"]["pose"]["points"][v] == [x + 1.0, y]
        ws.send(json.dumps({"op": "undo", "seq": 3}))
        _recv_json(ws, "doc")
    assert doc.state.points[v][0] == x


# --- command line -----------------------------------------------------------------------------


def test_cli_bad_input_exits_2(tmp_path, capsys):
    from diffffd._cli import main

    assert main(["edit", str(tmp_path / "missing.png"), "--no-browser"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.png" in err[0]
    mesh = diffffd.ControlMesh([[0, 0], [10, 0], [0, 10]], [[0, 1, 2]])
    diffffd.save_mesh(tmp_path / "m.json", mesh)
    assert main(["edit", str(tmp_path / "m.json"), "--no-browser"]) == 2
    assert "--image" in capsys.readouterr().err


def _own_stderr(err: str) -> list[str]:
    """stderr's non-blank lines less the interpreter's reports of exceptions it ignores from
    outside diffffd (JAX's garbage-collection callback at shutdown); as in test_bad_input.py."""
    package = os.path.dirname(os.path.abspath(diffffd.__file__)) + os.sep
    lines, kept, i = err.splitlines(), [], 0
    while i < len(lines):
        if not lines[i].startswith("Exception ignored"):
            kept += [lines[i]] if lines[i].strip() else []
            i += 1
            continue
        j = i + 1
        if j < len(lines) and lines[j].startswith("Traceback (most recent call last):"):
            j += 1
            while j < len(lines) and lines[j].startswith(" "):  # frames and their source
                j += 1
        j += 1  # the exception's own line ends the report
        if any(package in ln for ln in lines[i:j]):
            kept += [ln for ln in lines[i:j] if ln.strip()]
        i = j
    return kept


def test_cli_prints_url_first_and_stops_cleanly_on_ctrl_c(image_file, tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "diffffd",
            "edit",
            str(image_file),
            "--no-browser",
            "--port",
            "0",
            "-o",
            str(tmp_path / "o.json"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline().strip()
        assert line.startswith("http://127.0.0.1:") and "token=" in line
        with httpx.Client() as c:
            deadline = time.monotonic() + 60
            while True:
                try:
                    assert c.get(line).status_code == 200
                    break
                except httpx.ConnectError:
                    assert time.monotonic() < deadline
                    time.sleep(0.2)
        # some unsaved work, then Ctrl-C: it waits in the recovery file
        port = int(line.split(":")[2].split("/")[0])
        token = line.split("token=")[1]
        with wsc.connect(
            f"ws://127.0.0.1:{port}/ws?token={token}", origin=f"http://127.0.0.1:{port}"
        ) as ws:
            ws.send(json.dumps({"op": "auto_mesh", "seq": 1, "n_points": 20, "pin_border": True}))
            assert _recv_json(ws, "doc", timeout=120)["doc"]["mesh"] is not None
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert not any("Traceback" in ln for ln in _own_stderr(err)), err
    recovery = tmp_path / "o.recovery.json"
    assert diffffd.load_scene(recovery).mesh.n_points > 8


def test_host_positions_equal_surface_evaluate(image_file):
    doc = make_document(image_file)
    mesh = doc.state.mesh
    rng = np.random.default_rng(1)
    pts = mesh.points + rng.normal(scale=1.0, size=mesh.points.shape)
    k = len(mesh.interpolating)
    doc.set_pose(pts, 0.5 + rng.random(k), rng.normal(scale=0.3, size=k))
    s = doc.state
    want = np.asarray(doc.surface().evaluate(s.points, tension=s.tension, normal=s.normal))
    np.testing.assert_allclose(doc.positions(), want, rtol=0, atol=1e-9)


def test_recovery_file_keeps_unsaved_work(image_file, tmp_path):
    doc = make_document(image_file)
    out = tmp_path / "o.json"
    app = EditorApp(doc, output=out, recovery=out.with_suffix(".recovery.json"))
    app.write_recovery()
    assert app.recovery.exists()  # the auto-mesh is unsaved work
    scene = diffffd.load_scene(app.recovery)
    assert scene.mesh.n_points == doc.state.mesh.n_points
    # the next session offers it; restoring gives the unsaved document back
    fresh = Document(image=doc.image, image_path=doc.image_path, levels=doc.levels)
    nxt = EditorApp(fresh, output=out, recovery=app.recovery, recovery_found=app.recovery)
    assert nxt._doc_message()["recovery"] == app.recovery.name  # as the page shows it
    nxt._open(app.recovery)
    assert fresh.to_json() == doc.to_json()
    doc.save(out)
    app.write_recovery()
    assert not app.recovery.exists()


def test_fit_landmarks_job_gives_a_pose_to_key(live):
    app, _ = live
    doc = app.document
    pts = doc.state.mesh.points
    c = pts.mean(axis=0)
    src = np.array([c, c + [10.0, 0.0], c + [0.0, 10.0]])
    lm = np.concatenate([src, src + [3.0, 1.0]], axis=1).tolist()
    n_undo = len(doc.undo_stack)
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        ws.send(json.dumps({"op": "fit", "seq": 9, "target": "", "landmarks": lm}))
        done = _recv_json(ws, "done", timeout=120)
        assert done["job"] == "fit"
    assert len(doc.undo_stack) == n_undo + 1
    moved = doc.state.points - pts
    assert np.abs(moved).max() > 1.0  # the landmarks pulled the mesh
    doc.undo()


def test_drag_with_pins_is_as_rigid_as_possible(image_file):
    doc = make_document(image_file)
    mesh = doc.state.mesh
    if not hasattr(diffffd, "Pins"):
        pytest.skip("diffffd.Pins is not available")
    pts = mesh.points
    left, right = int(np.argmin(pts[:, 0])), int(np.argmax(pts[:, 0]))
    doc.toggle_pin(left)
    doc.toggle_pin(right)
    free = [v for v in range(mesh.n_points) if v not in (left, right)]
    v = min(free, key=lambda i: float(((pts[i] - pts.mean(axis=0)) ** 2).sum()))
    target = pts[v] + [0.0, 6.0]
    doc.drag("start", v, *pts[v], mode="pose")
    doc.drag("end", v, *target, mode="pose")
    got = doc.state.points
    np.testing.assert_allclose(got[v], target, atol=1e-6)
    np.testing.assert_allclose(got[[left, right]], pts[[left, right]], atol=1e-6)
    others = [i for i in free if i != v]
    assert np.abs(got[others] - pts[others]).max() > 0.5  # the net followed, not one point
    want = np.asarray(
        diffffd.Pins(mesh, [left, right, v])(np.stack([pts[left], pts[right], target]))
    )
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_save_mesh_file_and_open_it(live, tmp_path):
    app, _ = live
    doc = app.document
    target = tmp_path / "net.mesh.json"
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        ws.send(json.dumps({"op": "save", "seq": 1, "path": str(target)}))
        assert "saved" in _recv_json(ws, "notice")["message"]
        _recv_json(ws, "doc")
        mesh = diffffd.load_mesh(target)
        np.testing.assert_array_equal(mesh.points, doc.state.mesh.points)
        before = len(doc.undo_stack)
        ws.send(json.dumps({"op": "open", "seq": 2, "path": str(target)}))
        _recv_json(ws, "doc")
        assert len(doc.undo_stack) == before + 1
        np.testing.assert_array_equal(doc.state.points, mesh.points)  # a mesh opens at rest
        ws.send(json.dumps({"op": "undo", "seq": 3}))
        _recv_json(ws, "doc")


def _apply_frame(finest, data: bytes):
    h = np.frombuffer(data[:32], "<u4")
    if h[0] == 1:
        return np.frombuffer(data[32 : 32 + 8 * h[3]], "<f4").reshape(-1, 2).copy()
    assert h[0] == 3 and finest is not None and len(finest) == h[7]
    m = h[3]
    idx = np.frombuffer(data[32 : 32 + 4 * m], "<u4")
    val = np.frombuffer(data[32 + 4 * m : 32 + 12 * m], "<f4").reshape(-1, 2)
    out = finest.copy()
    out[idx] = val
    return out


def test_delta_frames_rebuild_the_exact_positions(live):
    app, _ = live
    doc = app.document
    mesh = doc.state.mesh
    v = next(v for v in range(mesh.n_points) if v not in mesh.interpolating)
    x, y = (float(c) for c in doc.state.points[v])
    kinds = []
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        ws.send(json.dumps({"op": "hello", "seq": 1}))
        finest = None
        while finest is None:
            m = ws.recv(timeout=30)
            if isinstance(m, bytes) and m[0] == 1:
                finest = _apply_frame(None, m)
        # the second move repeats the first: nothing moved, an empty delta
        for i, phase in ((0, "start"), (1, "move"), (2, "move"), (2, "move"), (3, "end")):
            ws.send(
                json.dumps(
                    {
                        "op": "drag",
                        "seq": 10 + len(kinds),
                        "phase": phase,
                        "vertex": v,
                        "x": x + 0.5 * i,
                        "y": y - 0.25 * i,
                        "mode": "pose",
                    }
                )
            )
            while True:
                m = ws.recv(timeout=30)
                assert isinstance(m, bytes) or json.loads(m)["type"] != "error", m
                if isinstance(m, bytes):
                    kinds.append(int(m[0]))
                    finest = _apply_frame(finest, m)
                    break
            want = np.asarray(doc.positions(), dtype=np.float32)
            np.testing.assert_array_equal(finest, want)
        ws.send(json.dumps({"op": "undo", "seq": 20}))
        _recv_json(ws, "doc")
    assert kinds[3] == 3  # the repeated move went as a delta


# --- the interpolation of each key ------------------------------------------------------------


def _three_keys(doc: Document) -> None:
    """Keys at 0, 1 and 2 s, each a different pose (an interior vertex moved)."""
    mesh = doc.state.mesh
    v = next(v for v in range(mesh.n_points) if v not in mesh.interpolating)
    for t, d in ((0.0, (0.0, 0.0)), (1.0, (4.0, -2.0)), (2.0, (1.0, 3.0))):
        pts = np.array(mesh.points)
        pts[v] += d
        doc.set_pose(pts, doc.state.tension, doc.state.normal)
        doc.set_key(t)


def test_key_methods_are_per_key_undoable_and_saved_with_each_pose(image_file, tmp_path):
    doc = make_document(image_file)
    _three_keys(doc)
    assert [k.method for k in doc.state.keys] == ["cubic"] * 3
    before = doc.to_json()
    doc.set_key_method(0.0, "linear")
    assert [k["method"] for k in doc.to_json()["keys"]] == ["linear", "cubic", "cubic"]
    doc.undo()
    assert doc.to_json() == before
    doc.redo()
    # re-keying a time keeps that key's method; a new key takes the document's method
    doc.set_key(0.0)
    doc.set_key(3.0)
    assert [k.method for k in doc.state.keys] == ["linear", "cubic", "cubic", "cubic"]
    with pytest.raises(diffffd.DiffffdError, match=r"there is no key at time 0\.5"):
        doc.set_key_method(0.5, "linear")
    with pytest.raises(diffffd.DiffffdError, match="must be one of cubic, linear"):
        doc.set_key_method(1.0, "spline")
    kf = doc.keyframes()
    assert kf.methods == ("linear", "cubic", "cubic", "cubic")
    # what `diffffd animate` plays of the saved scene is what the editor plays
    doc.save(tmp_path / "s.json")
    scene = diffffd.load_scene(tmp_path / "s.json")
    assert [p.method for p in scene.poses] == ["linear", "cubic", "cubic", "cubic"]
    played = diffffd.keyframes_from_scene(scene)  # no method given: the poses' own
    t = np.linspace(0.0, 3.0, 13)
    np.testing.assert_array_equal(played.sample(t).points, kf.sample(t).points)
    cubic = diffffd.keyframes_from_scene(scene, method="cubic")
    assert np.abs(cubic.sample([0.5]).points - played.sample([0.5]).points).max() == 0.0
    other = Document(image=doc.image, image_path=doc.image_path, levels=doc.levels)
    other.load_scene(scene)
    assert other.to_json() == doc.to_json()
    # "all keys" sets every key and the method of new keys
    doc.set_method("linear")
    assert [k.method for k in doc.state.keys] == ["linear"] * 4
    doc.set_key(4.0)
    assert doc.state.keys[-1].method == "linear"


def test_an_older_editors_scene_loads_with_its_one_method(image_file, tmp_path):
    doc = make_document(image_file)
    _three_keys(doc)
    doc.set_method("linear")
    doc.save(tmp_path / "s.json")
    raw = json.loads((tmp_path / "s.json").read_text())
    raw["version"] = "1.1"
    for p in raw["poses"]:
        del p["method"]  # what an editor with one method per scene wrote
    (tmp_path / "old.json").write_text(json.dumps(raw))
    scene = diffffd.load_scene(tmp_path / "old.json")
    assert [p.method for p in scene.poses] == [None] * 3
    state = state_from_scene(scene)
    assert [k.method for k in state.keys] == ["linear"] * 3 and state.method == "linear"


def test_set_key_method_through_the_protocol(live):
    app, _ = live
    doc = app.document
    assert parse_message('{"op": "set_key_method", "time": 1, "method": "linear"}')[2] == {
        "time": 1.0,
        "method": "linear",
    }
    for bad in (
        '{"op": "set_key_method", "time": 1, "method": "quadratic"}',
        '{"op": "set_key_method", "time": -1, "method": "linear"}',
        '{"op": "set_key_method", "method": "linear"}',
    ):
        with pytest.raises(ProtocolError, match="set_key_method"):
            parse_message(bad)
    n_undo = len(doc.undo_stack)
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        for i, t in enumerate((0.0, 1.0, 2.0)):
            ws.send(json.dumps({"op": "set_key", "seq": 40 + i, "time": t}))
            _recv_json(ws, "doc")
        ws.send(json.dumps({"op": "set_key_method", "seq": 50, "time": 1.0, "method": "linear"}))
        msg = _recv_json(ws, "doc")
        keys = msg["doc"]["keys"]
        assert [(k["time"], k["method"]) for k in keys] == [
            (0.0, "cubic"),
            (1.0, "linear"),
            (2.0, "cubic"),
        ]
        assert doc.keyframes().methods == ("cubic", "linear", "cubic")
        ws.send(json.dumps({"op": "set_key_method", "seq": 51, "time": 1.5, "method": "linear"}))
        err = _recv_json(ws, "error")
        assert err["seq"] == 51 and "no key at time 1.5" in err["message"]
        for i in range(4):
            ws.send(json.dumps({"op": "undo", "seq": 60 + i}))
            _recv_json(ws, "doc")
    assert len(doc.undo_stack) == n_undo and doc.state.keys == ()


# --- fit progress -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def target_file(image_file):
    path = image_file.with_name("target.png")
    diffffd.write_image(path, np.roll(disk_image(), (2, 3), axis=(0, 1)))
    return path


def test_image_fit_streams_progress_per_pyramid_level(live, target_file):
    app, _ = live
    doc = app.document
    version, pts = doc.version, np.array(doc.state.points)
    msgs = []
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        ws.send(json.dumps({"op": "fit", "seq": 70, "target": str(target_file), "max_steps": 8}))
        deadline = time.monotonic() + 300
        while not msgs or msgs[-1]["type"] != "done":
            m = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(m, str):
                obj = json.loads(m)
                assert obj["type"] != "error", obj
                if obj["type"] in ("ack", "progress", "doc", "done"):
                    msgs.append(obj)
    assert {k: msgs[0][k] for k in ("type", "seq", "job")} == {
        "type": "ack",
        "seq": 70,
        "job": "fit",
    }
    progress = [m for m in msgs if m["type"] == "progress"]
    assert all(m["job"] == "fit" and m["seq"] == 70 and m["total"] == 3 for m in progress)
    done = [m["done"] for m in progress]
    assert done == sorted(done) and done[0] == 0 and done[-1] == 3  # monotone, to the end
    starts = [m["message"] for m in progress if m["message"].endswith(": solving")]
    assert [s.split(" (")[0] for s in starts] == [f"level {i} of 3" for i in (1, 2, 3)]
    assert "level 3 of 3" in progress[-1]["message"]  # the finest level's report
    # the result: the pose is published, then `done`; nothing after the last progress
    kinds = [m["type"] for m in msgs]
    last = max(i for i, k in enumerate(kinds) if k == "progress")
    assert kinds[last + 1 :] == ["doc", "done"]
    assert doc.version > version
    moved = np.abs(doc.state.points - pts).max()
    assert moved > 0.5  # the fit moved the net towards the shifted target
    doc.undo()


def test_a_cancelled_fit_changes_nothing(live, target_file):
    app, _ = live
    doc = app.document
    before = json.dumps(doc.to_json())
    version = doc.version
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        ws.send(json.dumps({"op": "cancel", "seq": 79, "job": "fit"}))
        assert "no fit running" in _recv_json(ws, "error")["message"]
        ws.send(json.dumps({"op": "fit", "seq": 80, "target": str(target_file)}))
        ws.send(json.dumps({"op": "cancel", "seq": 81, "job": "fit"}))
        end = _recv_json(ws, "cancelled", timeout=300)
        assert end == {"type": "cancelled", "job": "fit", "seq": 80, "message": "fit cancelled"}
    assert doc.version == version and json.dumps(doc.to_json()) == before
    assert app.jobs == {}


def test_fit_image_progress_function_sees_every_level_and_can_stop_it(target_file, image_file):
    source = diffffd.read_image(image_file)
    target = diffffd.read_image(target_file)
    surface = make_document(image_file).surface()
    calls = []
    r = diffffd.fit_image(surface, source, target, max_steps=4, progress=lambda *a: calls.append(a))
    assert [c[:2] for c in calls] == [(0, 3), (1, 3), (1, 3), (2, 3), (2, 3), (3, 3)]
    assert calls[-1][2] == r.message

    class Stop(Exception):
        pass

    def stop(done, total, message):
        calls.append(done)
        if done == 1:
            raise Stop

    calls.clear()
    with pytest.raises(Stop):
        diffffd.fit_image(surface, source, target, max_steps=4, progress=stop)
    assert calls == [0, 1]


def test_a_cancelled_export_stops_and_says_so(live, tmp_path):
    app, _ = live
    doc = app.document
    n_undo = len(doc.undo_stack)
    doc.set_key(0.0)
    doc.set_key(1.0)
    out = tmp_path / "film/"
    with wsc.connect(_ws_url(app), origin=_origin(app), max_size=None) as ws:
        ws.send(json.dumps({"op": "export", "seq": 90, "path": str(out), "fps": 60}))
        ws.send(json.dumps({"op": "cancel", "seq": 91, "job": "export"}))
        end = _recv_json(ws, "cancelled", timeout=300)
        assert end["job"] == "export" and end["seq"] == 90
    assert len(list(out.glob("frame_*.png"))) < 61  # stopped before the end
    assert app.jobs == {}
    doc.undo()
    doc.undo()
    assert len(doc.undo_stack) == n_undo
