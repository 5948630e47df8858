"""The editor's server under faults, slow pages and careless paths (issue 23): one test (or
table) per finding -- a page that stops reading, a flood while a slow edit runs, a FIFO, a
crash and a restart, two pages at once, paths outside the root, signals to the process."""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets.sync.client as wsc
from test_editor_server import _recv_json, disk_image, make_document

import diffffd
from diffffd._commands import mesh as mesh_commands
from diffffd._editor import document as document_module
from diffffd._editor.document import Document, EditorError
from diffffd._editor.paths import Root, recovery_files
from diffffd._editor.protocol import MAX_MESSAGE_BYTES
from diffffd._editor.server import EditorApp, _server, host_port, start_in_thread


@pytest.fixture(scope="module")
def picture(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("faults-picture") / "disk.png"
    diffffd.write_image(path, disk_image())
    return path


@pytest.fixture
def served(picture, tmp_path):
    """Start editors on a fresh document, rooted at ``tmp_path`` (each stopped at the end)."""
    stops = []

    def start(n_points: int = 30, *, levels: int = 2, **kw):
        doc = Document(image=diffffd.read_image(picture), image_path=picture, levels=levels)
        doc.auto_mesh(n_points=n_points, pin_border=True)
        kw.setdefault("root", tmp_path)
        app = EditorApp(doc, output=tmp_path / "out.json", **kw)
        url, stop = start_in_thread(app)
        stops.append(stop)
        return app, url

    yield start
    for stop in stops:
        stop()


@pytest.fixture(scope="module")
def shared(picture, tmp_path_factory):
    """One editor for the tests that only knock at its door."""
    doc = make_document(picture)
    app = EditorApp(doc, output=tmp_path_factory.mktemp("faults-shared") / "o.json")
    url, stop = start_in_thread(app)
    yield app, url
    stop()


@pytest.fixture
def film(monkeypatch):
    """Exports without the renderer (its JAX compile alone takes ~20 s): the frames folder,
    its manifest and one small file per frame written as the film writer lays them out, with
    the writer's ``on_frame`` call after each; ``film.written`` counts the frames. (The real
    export through the editor: tests/test_editor_server.py and tests/test_editor_browser.py.)"""
    import diffffd._commands.film as film_module
    from diffffd._io.film import AnimationResult

    def write(out, scene, *, image, playback, progress, on_frame):
        times = np.arange(0.0, max(p.time for p in scene.poses) + 1e-9, 1.0 / playback.fps)
        out = Path(out)
        out.mkdir(exist_ok=True)
        for old in out.glob("frame_*.png"):
            old.unlink()
        (out / "manifest.json").write_text('{"format": "diffffd-frames", "version": "1.0"}')
        for i in range(len(times)):
            (out / f"frame_{i:05d}.png").write_bytes(b"frame")
            write.written += 1
            on_frame(i)
            time.sleep(0.002)  # a frame takes a while: a long film runs until cancelled
        return AnimationResult(
            path=out,
            kind="png",
            n_frames=len(times),
            rendered=len(times),
            reused=0,
            frames_dir=out,
            scene_hash="",
            padded=None,
        )

    write.written = 0
    monkeypatch.setattr(film_module, "write_scene_animation", write)
    return write


def shrink(app, **limits) -> None:
    """Shrink ``app``'s deadlines and sizes (:class:`ServerLimits`) for one test."""
    app.limits = dataclasses.replace(app.limits, **limits)


def answer(ws, seq: int, types=("ack", "error"), timeout: float = 120.0) -> dict:
    """The first message of one of ``types`` answering ``seq``."""
    deadline = time.monotonic() + timeout
    while True:
        m = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(m, str):
            obj = json.loads(m)
            if obj.get("seq") == seq and obj["type"] in types:
                return obj


def connect(app):
    return wsc.connect(
        f"ws://127.0.0.1:{app.port}/ws?token={app.token}",
        origin=f"http://127.0.0.1:{app.port}",
        max_size=None,
        max_queue=None,  # a page that does not read every message still closes at once
        open_timeout=30,
    )


def send(ws, op: str, seq: int = 1, **fields) -> None:
    ws.send(json.dumps({"op": op, "seq": seq, **fields}))


def reply(ws, seq: int, timeout: float = 60.0) -> dict:
    """The first ``error``, ``notice``, ``confirm`` or ``doc`` answering ``seq``."""
    deadline = time.monotonic() + timeout
    while True:
        m = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(m, str):
            obj = json.loads(m)
            if obj.get("seq") == seq and obj["type"] in ("error", "notice", "confirm", "doc"):
                return obj


class RawSocket:
    """A WebSocket client written by hand: it can stop reading, and send without blocking."""

    def __init__(self, app, *, rcvbuf: int | None = None):
        s = socket.socket()
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.connect(("127.0.0.1", app.port))
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall(
            (
                f"GET /ws?token={app.token} HTTP/1.1\r\nHost: 127.0.0.1:{app.port}\r\n"
                "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                f"Origin: http://127.0.0.1:{app.port}\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:  # byte by byte: nothing of the frames after it
            head += s.recv(1)
        assert b" 101 " in head.split(b"\r\n")[0], head
        self.sock = s

    @staticmethod
    def frame(text: str) -> bytes:
        body = text.encode()
        n = len(body)
        if n < 126:
            head = bytes([0x81, 0x80 | n])
        elif n < 65536:
            head = bytes([0x81, 0x80 | 126]) + n.to_bytes(2, "big")
        else:
            head = bytes([0x81, 0x80 | 127]) + n.to_bytes(8, "big")
        return head + b"\0\0\0\0" + body  # a zero mask: the payload as it is

    def send(self, op: str, **fields) -> None:
        self.sock.sendall(self.frame(json.dumps({"op": op, "seq": 1, **fields})))

    def close(self):
        self.sock.close()


# --- 2. one stalled page freezes nobody --------------------------------------------------------


def test_a_page_that_stops_reading_freezes_nobody_and_is_dropped(served):
    app, url = served(200, levels=3)  # big topology frames (128 kB): the stalled socket fills
    app.document.auto_mesh(n_points=190, pin_border=True)  # undo/redo: two meshes in turn
    shrink(app, send_deadline_s=1.0)
    stalled = RawSocket(app, rcvbuf=4096)
    stalled.send("hello")  # and never reads again
    try:
        with connect(app) as ws:
            send(ws, "hello", 1)
            _recv_json(ws, "doc")
            for i in range(400):  # up to 50 MB of topology frames to the stalled page
                send(ws, "undo" if i % 2 == 0 else "redo", 10 + i)
                assert reply(ws, 10 + i, timeout=60)["type"] == "doc"  # never frozen
                if len(app.clients) == 1:
                    break  # the stalled page is disconnected
            assert len(app.clients) == 1, "the stalled page is still connected"
            for j in range(4):  # and the others go on
                send(ws, "undo" if (i + j) % 2 else "redo", 500 + j)
                assert reply(ws, 500 + j, timeout=60)["type"] == "doc"
            get = httpx.get(url.replace("/?", "/api/document?"), timeout=60)
            assert get.status_code == 200
    finally:
        stalled.close()


def test_superseded_pose_frames_are_dropped_and_a_delta_goes_in_full(picture, tmp_path):
    """The send queue itself: a newer pose replaces an unsent one (a delta then goes in full)."""
    doc = make_document(picture)
    app = EditorApp(doc, output=tmp_path / "o.json")
    from diffffd._editor.server import _Client

    c = _Client(ws=None)
    app._enqueue(c, "pose", b"full-1")
    app._enqueue(c, "other", b"topology")
    app._enqueue(c, "pose", b"delta-2", lambda: b"full-2")
    doc1, doc2 = (json.dumps({"type": "doc", "partial": False, "doc": {"v": i}}) for i in (1, 2))
    app._enqueue(c, "doc", doc1)
    app._enqueue(c, "pose", b"full-3")  # only a document after it: replaced in its place
    app._enqueue(c, "doc", doc2)
    assert [e[1] for e in c.out] == [b"topology", b"full-3", doc2]
    assert c.out_bytes == len(b"topology") + len(b"full-3") + len(doc2)


# --- 3. a bounded inbox; slow operations outside the lock -------------------------------------


def test_the_inbox_is_bounded_while_an_edit_is_slow(served, monkeypatch):
    app, _ = served()
    entered, release = threading.Event(), threading.Event()
    edit = app._edit

    def slow_edit(op, f):
        entered.set()
        release.wait(120)
        return edit(op, f)

    monkeypatch.setattr(app, "_edit", slow_edit)
    raw = RawSocket(app)
    try:
        c = app.document.state.mesh.points.mean(axis=0)
        raw.send("add_point", x=float(c[0]) + 0.3, y=float(c[1]) + 0.2)
        assert entered.wait(60)
        big = RawSocket.frame(json.dumps({"op": "undo", "pad": "x" * (MAX_MESSAGE_BYTES - 100)}))
        raw.sock.setblocking(False)
        sent, cap = 0, 64 * MAX_MESSAGE_BYTES
        pending = memoryview(b"")
        while sent < cap:
            if not pending:
                pending = memoryview(big)
            try:
                n = raw.sock.send(pending)
            except BlockingIOError:
                if not select.select([], [raw.sock], [], 0.5)[1]:
                    break  # the server reads no more: held back
                continue
            sent += n
            pending = pending[n:]
        assert sent < cap // 2, f"the server read {sent >> 20} MiB while an edit was running"
    finally:
        release.set()
        raw.close()


def test_auto_mesh_runs_outside_the_lock_and_is_one_undo_step(served, monkeypatch):
    app, _ = served()
    doc = app.document
    entered, release = threading.Event(), threading.Event()
    real = mesh_commands.auto_mesh  # the policy diffffd mesh and the editor share

    def slow_mesh(*a, **kw):
        entered.set()
        release.wait(120)
        return real(*a, **kw)

    monkeypatch.setattr(mesh_commands, "auto_mesh", slow_mesh)
    n_undo = len(doc.undo_stack)
    with connect(app) as a, connect(app) as b:
        send(a, "auto_mesh", 5, n_points=24, pin_border=False)
        assert entered.wait(60)
        send(b, "set_key", 6, time=0.0)  # another page edits meanwhile
        assert reply(b, 6)["type"] == "doc"
        release.set()
        done = _recv_json(a, "done", timeout=120)
        assert done["job"] == "auto_mesh"
    assert len(doc.undo_stack) == n_undo + 2  # the key, then the new mesh: one step each
    doc.undo()
    assert len(doc.state.keys) == 1


def test_a_cancelled_auto_mesh_changes_nothing(served, monkeypatch):
    app, _ = served()
    doc = app.document
    before = json.dumps(doc.to_json())
    entered, release = threading.Event(), threading.Event()
    real = mesh_commands.auto_mesh  # the policy diffffd mesh and the editor share

    def slow_mesh(*a, **kw):
        entered.set()
        release.wait(120)
        return real(*a, **kw)

    monkeypatch.setattr(mesh_commands, "auto_mesh", slow_mesh)
    with connect(app) as ws:
        send(ws, "auto_mesh", 5, n_points=24, pin_border=False)
        assert entered.wait(60)
        send(ws, "cancel", 6, job="auto_mesh")
        release.set()
        assert _recv_json(ws, "cancelled", timeout=120)["job"] == "auto_mesh"
    assert json.dumps(doc.to_json()) == before and app.jobs == {}


def test_a_cancel_stops_a_large_auto_mesh_midway(served):
    """A large auto-mesh runs in a worker process; a cancel stops that process (before, it
    ran to its end in a thread and only its result was dropped)."""
    app, _ = served()
    shrink(app, worker_mesh_points=20)  # (by default: 1000 points and more)
    doc = app.document
    before = json.dumps(doc.to_json())
    document_module.last_worker.clear()
    with connect(app) as ws:
        send(ws, "auto_mesh", 5, n_points=5000, pin_border=True)  # ~3 s of work, or more
        deadline = time.monotonic() + 120
        while not (document_module.last_worker and document_module.last_worker[0].is_alive()):
            assert time.monotonic() < deadline, "no worker process meshes"
            time.sleep(0.01)
        proc = document_module.last_worker[0]
        send(ws, "cancel", 6, job="auto_mesh")
        assert _recv_json(ws, "cancelled", timeout=120)["job"] == "auto_mesh"
        proc.join(30)
        assert proc.exitcode == -signal.SIGTERM  # stopped midway, not finished (0)
        send(ws, "auto_mesh", 7, n_points=24, pin_border=True)  # a worker's mesh applies
        assert "auto-mesh made" in _recv_json(ws, "done", timeout=120)["message"]
        assert document_module.last_worker[0] is not proc
    assert app.jobs == {}
    doc.undo()
    assert json.dumps(doc.to_json()) == before


# --- 4. no blocking reads: FIFOs and other non-regular files are refused -----------------------


def test_a_fifo_is_refused_and_blocks_nobody(served, tmp_path):
    app, _ = served()
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    os.mkfifo(tmp_path / "pipe.png")
    try:
        with connect(app) as a, connect(app) as b:
            send(a, "open", 1, path="pipe.json")
            err = _recv_json(a, "error", timeout=60)
            assert "not a regular file" in err["message"]
            send(a, "fit", 2, target="pipe.png")
            assert "not a regular file" in reply(a, 2)["message"]
            send(b, "hello", 3)
            assert reply(b, 3, timeout=60)["type"] == "doc"
    finally:
        for name in ("pipe.json", "pipe.png"):  # release a reader an old server may have left
            try:
                os.close(os.open(tmp_path / name, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass


# --- 1. recovery: kill -9, then restart ---------------------------------------------------------


def _spawn(picture: Path, out: Path, *extra: str):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(Path(__file__).parents[1]))
    cmd = [sys.executable, "-m", "diffffd", "edit", str(picture), "--no-browser", "-o", str(out)]
    proc = subprocess.Popen(
        [*cmd, *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    line = proc.stdout.readline().strip()
    assert line.startswith("http://127.0.0.1:"), proc.stderr.read() if proc.poll() else line
    port = int(line.split(":")[2].split("/")[0])
    token = line.split("token=")[1]
    return proc, wsc.connect(
        f"ws://127.0.0.1:{port}/ws?token={token}",
        origin=f"http://127.0.0.1:{port}",
        max_size=None,
        open_timeout=60,
        legacy=True,  # closed by the test itself
    )


def _poses(path: Path) -> list:
    return [(p.time, np.asarray(p.points).tolist()) for p in diffffd.load_scene(path).poses]


def _edit_args(picture: Path, out: Path):
    from diffffd._cli import _build_parser

    return _build_parser().parse_args(["edit", str(picture), "--no-browser", "-o", str(out)])


def test_kill_9_then_restart_keeps_the_crashed_work_until_restored(picture, tmp_path):
    from diffffd._editor.cli import build_app

    out = tmp_path / "o.json"
    proc, ws = _spawn(picture, out)
    try:
        send(ws, "auto_mesh", 1, n_points=20, pin_border=True)
        _recv_json(ws, "done", timeout=180)
        for i, t in enumerate((0.0, 1.0)):
            send(ws, "set_key", 2 + i, time=t)
            assert reply(ws, 2 + i)["type"] == "doc"
        recovery = tmp_path / "o.recovery.json"
        deadline = time.monotonic() + 60
        while True:  # the 2 s recovery loop writes the two keys
            try:
                if len(diffffd.load_scene(recovery).poses) == 2:
                    break
            except (OSError, ValueError):
                pass
            assert time.monotonic() < deadline
            time.sleep(0.2)
        ws.close()
    finally:
        proc.kill()  # kill -9: no shutdown of any kind
        proc.communicate(timeout=60)
    crashed = _poses(recovery)
    # the next run (the CLI's own set-up): the crashed work is moved aside and offered
    app = build_app(_edit_args(picture, out))
    assert not app.recovery.exists() and len(app.recovery_found) == 1
    aside = app.recovery_found[0]
    assert aside.name.startswith("o.recovery-") and _poses(aside) == crashed
    url, stop = start_in_thread(app)
    try:
        with connect(app) as ws:
            send(ws, "auto_mesh", 1, n_points=12, pin_border=True)  # the new run's own work
            _recv_json(ws, "done", timeout=120)
            app.write_recovery()
            assert app.recovery.exists() and _poses(aside) == crashed
            send(ws, "recover", 2)
            assert "restored" in reply(ws, 2)["message"]
        assert [k.time for k in app.document.state.keys] == [0.0, 1.0]
        assert not aside.exists()  # restored: kept in this run's file now
        assert _poses(app.recovery) == crashed
    finally:
        stop()


def test_recovery_files_move_aside_and_discard(picture, tmp_path, served):
    out = tmp_path / "out.json"
    (tmp_path / "out.recovery.json").write_text("first")
    own, found = recovery_files(out)
    assert own == tmp_path / "out.recovery.json" and not own.exists()
    (tmp_path / "out.recovery.json").write_text("second")
    own, found = recovery_files(out)  # a second crash: both kept, the newest first
    assert sorted(p.read_text() for p in found) == ["first", "second"]
    assert len({p.name for p in found}) == 2
    app, _ = served(recovery=own, recovery_found=found)
    with connect(app) as ws:
        send(ws, "discard_recovery", 1)
        assert "discarded" in reply(ws, 1)["message"]
        assert reply(ws, 1)["recovery"] is not None  # the other one is still offered
    assert [p.exists() for p in found] == [False, True]


# --- 9. the recovery version is read before the write ------------------------------------------


def test_an_edit_during_a_recovery_write_is_written_next_time(picture, tmp_path, monkeypatch):
    import diffffd._io.meshfile as meshfile

    doc = make_document(picture)
    app = EditorApp(doc, output=tmp_path / "o.json", recovery=tmp_path / "o.recovery.json")
    real = meshfile.save_scene
    calls = []

    def save_and_edit(path, scene):
        out = real(path, scene)
        if not calls:
            doc.set_key(7.0)  # an edit lands while the file is written
        calls.append(path)
        return out

    monkeypatch.setattr(meshfile, "save_scene", save_and_edit)
    app.write_recovery()
    app.write_recovery()
    assert len(calls) == 2
    assert [p.time for p in diffffd.load_scene(app.recovery).poses] == [7.0]


# --- 5. signals ---------------------------------------------------------------------------------


def test_ctrl_c_stops_a_long_export_saves_recovery_and_cleans_up(picture, tmp_path, film):
    """The first Ctrl-C (uvicorn's signal handler calls ``handle_exit``) while an export of
    hours runs: the export stops, its frames go, the unsaved keys are in the recovery file
    and the server is down (before: every frame was rendered first)."""
    doc = make_document(picture)
    app = EditorApp(doc, output=tmp_path / "o.json", recovery=tmp_path / "o.recovery.json")
    url, stop = start_in_thread(app)
    try:
        with connect(app) as ws:
            for i, t in enumerate((0.0, 400.0)):
                send(ws, "set_key", 2 + i, time=t)
                reply(ws, 2 + i)
            send(ws, "export", 5, path="film", fps=240)  # 96 001 frames: hours of work
            while _recv_json(ws, "progress", timeout=120)["done"] < 1:
                pass
            app.server.handle_exit(signal.SIGINT, None)
            deadline = time.monotonic() + 60
            while not app.server.should_exit or app.jobs:
                assert time.monotonic() < deadline, "the export still runs"
                time.sleep(0.02)
    finally:
        stop()
    assert film.written < 96001
    assert not (tmp_path / "film").exists()  # the cancelled export's frames are gone
    assert [p.time for p in diffffd.load_scene(tmp_path / "o.recovery.json").poses] == [0, 400]


def test_the_second_interrupt_exits_at_once(picture, tmp_path, monkeypatch):
    doc = make_document(picture)
    app = EditorApp(doc, output=tmp_path / "o.json", recovery=tmp_path / "o.recovery.json")
    server = _server(app)
    from diffffd._editor.server import _Client, _Job

    job = _Job("export", 1, owner=_Client(None), seq=1)
    app.jobs["export"] = job
    exits = []
    monkeypatch.setattr(os, "_exit", lambda code: exits.append(code))
    server.handle_exit(signal.SIGINT, None)
    assert server.should_exit and job.cancel.is_set() and not exits
    assert app.recovery.exists()  # the unsaved auto-mesh, kept at the first Ctrl-C
    server.handle_exit(signal.SIGINT, None)
    assert exits == [130]


# --- 6. paths stay inside the root --------------------------------------------------------------


@pytest.fixture
def rooted(tmp_path):
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    (root / "sub" / "mine.json").write_text("{}")
    (tmp_path / "outside.json").write_text('{"secret": 42}')
    (root / "link.json").symlink_to(tmp_path / "outside.json")
    (root / ".hidden").mkdir()
    return Root(root, own=[root / "scene.json"]), tmp_path


@pytest.mark.parametrize(
    ("path", "words"),
    [
        ("../outside.json", "outside the editor's folder"),
        ("../missing.json", "outside the editor's folder"),
        ("/etc/passwd", "outside the editor's folder"),
        ("sub/../../outside.json", "outside the editor's folder"),
        ("link.json", "outside the editor's folder"),  # a link that points out
        (".env.json", "hidden file"),
        (".hidden/x.json", "hidden file"),
        ("~/x.json", "outside the editor's folder"),
        ("", "give a"),
    ],
)
def test_paths_outside_the_root_or_hidden_are_refused(rooted, path, words):
    root, _ = rooted
    for check in (
        lambda: root.for_reading(path, what="scene"),
        lambda: root.for_writing(path, what="scene", overwrite=True),
        lambda: root.check_export(path, kind="png", overwrite=True),
    ):
        with pytest.raises(EditorError, match=words) as info:
            check()
        assert "secret" not in str(info.value) and "no such file" not in str(info.value)


def test_outside_the_root_existing_and_missing_files_read_the_same(rooted):
    root, _ = rooted
    messages = []
    for path in ("/etc/passwd", "/etc/no-such-file-here"):
        with pytest.raises(EditorError) as info:
            root.for_reading(path, what="picture")
        messages.append(str(info.value).replace(path, "P"))
    assert messages[0] == messages[1]


def test_relative_paths_are_the_roots_and_overwrites_ask(rooted, monkeypatch, tmp_path):
    root, _ = rooted
    monkeypatch.chdir(tmp_path)  # not the root: relative paths must not land here
    assert root.for_writing("new.json", what="scene", overwrite=False) == (
        root.folder / "new.json",
        False,
    )
    assert root.for_writing("sub/mine.json", what="scene", overwrite=False)[1]  # not ours: ask
    assert not root.for_writing("sub/mine.json", what="scene", overwrite=True)[1]
    assert not root.for_writing("scene.json", what="scene", overwrite=False)[1]  # the editor's
    with pytest.raises(EditorError, match="does not exist"):
        root.for_writing("nowhere/x.json", what="scene", overwrite=False)


def test_export_only_into_a_new_or_a_frames_folder(rooted):
    root, _ = rooted
    other = root.folder / "photos"
    other.mkdir()
    (other / "manifest.json").write_text('{"app": "someone else"}')
    with pytest.raises(EditorError, match="not a diffffd frames folder"):
        root.check_export("photos", kind="png", overwrite=True)
    ours = root.folder / "film"
    ours.mkdir()
    (ours / "manifest.json").write_text('{"format": "diffffd-frames", "version": "1.0"}')
    assert root.check_export("film", kind="png", overwrite=False)[2:] == (False, False)
    out, frames, new, ask = root.check_export("clip.gif", kind="gif", overwrite=False)
    assert frames == root.folder / "clip.gif.frames" and new and not ask
    (root.folder / "clip.gif").write_bytes(b"GIF89a")
    assert root.check_export("clip.gif", kind="gif", overwrite=False)[3]  # not ours: ask


def test_save_asks_before_replacing_a_file_the_editor_did_not_write(served, tmp_path):
    app, _ = served()
    (tmp_path / "settings.json").write_text('{"theme": "dark"}')
    with connect(app) as ws:
        send(ws, "save", 1, path="settings.json")
        ask = reply(ws, 1)
        assert ask["type"] == "confirm" and ask["op"] == "save" and ask["fields"]["overwrite"]
        assert (tmp_path / "settings.json").read_text() == '{"theme": "dark"}'
        send(ws, "save", 2, **ask["fields"])  # the page confirmed
        assert "saved settings.json" in reply(ws, 2)["message"]
        send(ws, "save", 3, path="settings.json")  # the editor's own file now: no question
        assert reply(ws, 3)["type"] == "notice"
        send(ws, "save", 4, path="../escape.json")
        assert "outside the editor's folder" in reply(ws, 4)["message"]
        send(ws, "fit", 5, target="/etc/shadow")
        err = reply(ws, 5)["message"]
        assert "outside the editor's folder" in err and "not an image" not in err
    assert diffffd.load_scene(tmp_path / "settings.json").mesh is not None
    assert not (tmp_path.parent / "escape.json").exists()


def test_export_refuses_a_foreign_folder_and_leaves_it_alone(served, tmp_path, film):
    app, _ = served()
    app.document.set_key(0.0)
    app.document.set_key(0.5)
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "manifest.json").write_text('{"app": "someone else"}')
    (photos / "frame_00000.png").write_bytes(b"not ours")
    with connect(app) as ws:
        send(ws, "export", 1, path="photos", fps=4)
        assert "not a diffffd frames folder" in reply(ws, 1)["message"]
        send(ws, "export", 2, path="film", fps=4)
        assert "wrote film" in _recv_json(ws, "done", timeout=300)["message"]
        send(ws, "export", 3, path="film", fps=4)  # its own frames folder: replaced
        assert _recv_json(ws, "done", timeout=300)["job"] == "export"
    assert (photos / "manifest.json").read_text() == '{"app": "someone else"}'
    assert (photos / "frame_00000.png").read_bytes() == b"not ours"
    assert len(list((tmp_path / "film").glob("frame_*.png"))) == 3


# --- 7. drags per page; 8. jobs: atomic check, cancel by its owner -----------------------------


def _drag(ws, seq, phase, v, x, y):
    send(ws, "drag", seq, phase=phase, vertex=v, x=x, y=y, mode="pose")


def test_two_pages_dragging_do_not_corrupt_each_other(served):
    app, _ = served()
    doc = app.document
    mesh = doc.state.mesh
    free = [v for v in range(mesh.n_points) if v not in mesh.interpolating]
    v1, v2 = free[0], free[-1]
    p1, p2 = (tuple(float(c) for c in doc.state.points[v]) for v in (v1, v2))
    start = np.array(doc.state.points)
    n_undo = len(doc.undo_stack)
    with connect(app) as a, connect(app) as b:
        _drag(a, 1, "start", v1, *p1)
        _drag(a, 2, "move", v1, p1[0] + 2, p1[1])
        send(a, "hello", 3)  # a round trip: a's drag is under way
        reply(a, 3)
        _drag(b, 4, "start", v2, *p2)
        assert "another window is dragging" in reply(b, 4)["message"]
        _drag(a, 5, "end", v1, p1[0] + 2, p1[1])
        reply(a, 5)
        _drag(b, 6, "start", v2, *p2)
        _drag(b, 7, "end", v2, p2[0], p2[1] + 3)
        reply(b, 7)
    got = doc.state.points
    assert tuple(got[v1]) == (p1[0] + 2, p1[1]) and tuple(got[v2]) == (p2[0], p2[1] + 3)
    assert len(doc.undo_stack) == n_undo + 2
    doc.undo()
    assert tuple(doc.state.points[v2]) == p2 and tuple(doc.state.points[v1]) == (p1[0] + 2, p1[1])
    doc.undo()
    np.testing.assert_array_equal(doc.state.points, start)


def test_a_page_whose_drag_another_page_ends_is_told(served):
    app, _ = served()
    doc = app.document
    mesh = doc.state.mesh
    v = next(v for v in range(mesh.n_points) if v not in mesh.interpolating)
    p = tuple(float(c) for c in doc.state.points[v])
    with connect(app) as a, connect(app) as b:
        _drag(a, 1, "start", v, *p)
        _drag(a, 2, "move", v, p[0] + 2, p[1])
        send(a, "hello", 3)  # a round trip: a's drag is under way
        reply(a, 3)
        send(b, "set_key", 4, time=0.0)  # b's edit ends a's drag
        assert reply(b, 4)["type"] == "doc"
        told = reply(a, 0)
        assert told["type"] == "notice" and told["drag"] == "ended"
        assert "your drag was stopped" in told["message"] and "another window" in told["message"]
        assert tuple(doc.state.points[v]) == p  # put back
        _drag(a, 5, "move", v, p[0] + 4, p[1])  # a's moves still on the way: dropped
        _drag(a, 6, "end", v, p[0] + 4, p[1])
        send(a, "hello", 7)
        reply(a, 7)
        assert not doc.dragging and tuple(doc.state.points[v]) == p
        _drag(b, 8, "start", v, *p)  # nobody holds a drag: b may drag now
        _drag(b, 9, "end", v, p[0], p[1] + 1)
        assert reply(b, 9)["type"] == "doc"
    assert tuple(doc.state.points[v]) == (p[0], p[1] + 1)


def test_one_export_at_a_time_and_only_its_page_cancels_it(served, monkeypatch, film):
    app, _ = served()
    app.document.set_key(0.0)
    app.document.set_key(400.0)  # a long film: it runs until it is cancelled
    entered, release = threading.Event(), threading.Event()
    edit = app._edit

    def slow_edit(op, f):
        entered.set()
        release.wait(120)
        return edit(op, f)

    monkeypatch.setattr(app, "_edit", slow_edit)
    with connect(app) as a, connect(app) as b, connect(app) as c:
        send(c, "toggle_pin", 1, vertex=0)  # holds the edit lock for a while
        assert entered.wait(60)
        send(a, "export", 2, path="film-a", fps=240)
        send(b, "export", 3, path="film-b", fps=240)
        try:  # answered while the edit lock is held: the check does not wait for it
            answers = [answer(a, 2, timeout=60), answer(b, 3, timeout=60)]
        finally:
            release.set()
        kinds = sorted(m["type"] for m in answers)
        assert kinds == ["ack", "error"], answers
        owner, other = (a, b) if answers[0]["type"] == "ack" else (b, a)
        assert "already running" in next(m for m in answers if m["type"] == "error")["message"]
        send(other, "cancel", 9, job="export")
        assert "started in another window" in reply(other, 9)["message"]
        assert app.jobs["export"].cancel.is_set() is False
        send(owner, "cancel", 10, job="export")
        assert _recv_json(owner, "cancelled", timeout=300)["job"] == "export"
    assert app.jobs == {}


# --- 10. a cookie per port; 11. exact Host and Origin, CLI messages ------------------------------


def test_two_editors_on_one_host_keep_their_cookies(served):
    app1, url1 = served()
    app2, url2 = served()
    with httpx.Client() as c:
        assert c.get(url1).status_code == 200
        assert c.get(url2).status_code == 200
        for url in (url1, url2):
            assert c.get(url.split("/?")[0] + "/static/main.js").status_code == 200


@pytest.mark.parametrize(
    ("host", "ok"),
    [
        ("127.0.0.1:{port}", True),
        ("localhost:{port}", True),
        ("LOCALHOST:{port}", True),
        ("[::1]:{port}", True),
        ("evil@127.0.0.1:{port}", False),
        ("127.0.0.1:{port}/evil", False),
        ("localhost:1; script-src *", False),
        ("127.0.0.1:{other}", False),
        ("127.0.0.1", False),
        ("127.0.0.1.evil.example:{port}", False),
        ("", False),
    ],
)
def test_host_must_be_exactly_this_editor(shared, host, ok):
    app, url = shared
    value = host.format(port=app.port, other=app.port + 1)
    r = httpx.get(url, headers={"Host": value})
    assert (r.status_code == 200) == ok, (value, r.status_code)
    if ok:
        assert "script-src *" not in r.headers["content-security-policy"]


def test_origin_must_be_exactly_this_editor(picture, tmp_path):
    app = EditorApp(make_document(picture), output=tmp_path / "o.json")
    app.port = 8123
    good = ["http://127.0.0.1:8123", "http://localhost:8123"]
    bad = [
        "http://evil.example@127.0.0.1:8123",
        "http://127.0.0.1:8123/x",
        "https://127.0.0.1:8123",
        "http://127.0.0.1:8124",
        "http://127.0.0.1",
        "http://127.0.0.1:8123 ",
        "null",
    ]
    assert [app._origin_ok(o) for o in good] == [True] * len(good)
    assert [app._origin_ok(o) for o in bad] == [False] * len(bad)
    assert host_port("[::1]:80") == ("::1", 80) and host_port("a b") is None


def test_cli_port_out_of_range_and_in_use_are_said_plainly(picture, tmp_path, capsys):
    from diffffd._cli import main

    with pytest.raises(SystemExit) as info:
        main(["edit", str(picture), "--no-browser", "--port", "70000"])
    assert info.value.code == 2
    assert "must be in [0, 65535]" in capsys.readouterr().err
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        port = busy.getsockname()[1]
        out = str(tmp_path / "o.json")
        assert main(["edit", str(picture), "--no-browser", "--port", str(port), "-o", out]) == 2
        err = capsys.readouterr().err
        assert f"port {port}" in err and "already in use" in err and "--port" in err
        assert "Errno" not in err
    finally:
        busy.close()


def test_save_says_read_only_folder_and_deleted_picture_in_its_own_words(
    served, tmp_path, monkeypatch
):
    import diffffd._io.meshfile as meshfile

    app, _ = served()

    def refuse(path, scene):
        raise PermissionError(13, "Permission denied", str(Path(path).parent / ".tmp-x.json"))

    monkeypatch.setattr(meshfile, "save_scene", refuse)
    with connect(app) as ws:
        send(ws, "save", 1, path="s.json")
        err = reply(ws, 1)["message"]
        assert "read-only" in err and ".tmp" not in err
        monkeypatch.undo()
        picture = tmp_path / "gone.png"
        diffffd.write_image(picture, disk_image())
        app.document.image_path = picture
        picture.unlink()
        send(ws, "save", 2, path="s.json")
        err = reply(ws, 2)["message"]
        assert "moved or deleted" in err and not (tmp_path / "s.json").exists()


# --- 12. size sense ------------------------------------------------------------------------------


def test_limits_say_what_to_do(served, monkeypatch, picture, capsys):
    app, _ = served()
    with connect(app) as ws:
        send(ws, "auto_mesh", 1, n_points=20000, pin_border=True)
        err = reply(ws, 1)["message"]
        assert "at most" in err and "diffffd mesh" in err
    monkeypatch.setattr(document_module, "MAX_KEYS", 2)
    doc = app.document
    doc.set_key(0.0)
    doc.set_key(1.0)
    doc.set_key(1.0)  # replacing a key is fine
    with pytest.raises(EditorError, match="at most 2 keys"):
        doc.set_key(2.0)
    from diffffd._editor import cli

    monkeypatch.setattr(cli, "LARGE_PICTURE_PIXELS", 100)
    cli.open_document(str(picture))
    assert "warning" in capsys.readouterr().err


def test_documents_go_as_deltas_and_merge_back_to_the_document(served):
    app, _ = served()
    doc = app.document
    mesh = doc.state.mesh
    v = next(v for v in range(mesh.n_points) if v not in mesh.interpolating)
    x, y = (float(c) for c in doc.state.points[v])
    for t in (0.0, 1.0, 2.0):
        doc.set_key(t)
    with connect(app) as ws:
        send(ws, "hello", 1)
        held = reply(ws, 1)
        assert not held["partial"] and held["doc"] == doc.to_json()
        held = held["doc"]
        _drag(ws, 2, "start", v, x, y)
        _drag(ws, 3, "end", v, x + 1.5, y)
        m = reply(ws, 3)
        assert m["partial"] and set(m["doc"]) == {"pose"}  # the mesh and keys are held
        held = {**held, **m["doc"]}
        assert held == doc.to_json()
        send(ws, "set_key", 4, time=3.0)
        m = reply(ws, 4)
        # the keys, and what follows them: the film's frame count, the time keyed
        assert set(m["doc"]) == {"keys", "playback", "time"}
        assert {**held, **m["doc"]} == doc.to_json()


def test_an_unsent_partial_document_merges_into_the_next(picture, tmp_path):
    from diffffd._editor.server import _Client

    app = EditorApp(make_document(picture), output=tmp_path / "o.json")
    c = _Client(None)
    app._enqueue(c, "doc", json.dumps({"type": "doc", "partial": True, "doc": {"a": 1, "b": 1}}))
    app._enqueue(c, "doc", json.dumps({"type": "doc", "partial": True, "doc": {"b": 2}}))
    assert [json.loads(e[1]) for e in c.out] == [
        {"type": "doc", "partial": True, "doc": {"a": 1, "b": 2}}
    ]


def test_a_large_picture_goes_to_the_page_as_a_smaller_copy(picture, tmp_path, monkeypatch):
    import io

    from PIL import Image

    from diffffd._editor import server

    monkeypatch.setattr(server, "LIMITS", server.ServerLimits(working_pixels=40 * 40))
    doc = make_document(picture)
    full = np.array(doc.image)
    app = EditorApp(doc, output=tmp_path / "o.json")
    url, stop = start_in_thread(app)
    try:
        r = httpx.get(url.replace("/?", "/api/image?"))
        shown = Image.open(io.BytesIO(r.content))
        assert shown.size[0] * shown.size[1] <= 40 * 40 and shown.size[0] >= 39
        assert r.headers["x-diffffd-size"] == f"{full.shape[1]} {full.shape[0]}"
        np.testing.assert_array_equal(doc.image, full)  # export and fit: the full picture
        mean = np.asarray(shown, dtype=np.float64).mean() / 255
        assert abs(mean - full.mean()) < 0.02  # an area average of the same picture
    finally:
        stop()


def test_a_picture_over_the_pixel_cap_names_the_cli_option(picture, capsys):
    from diffffd._cli import main

    assert main(["edit", str(picture), "--no-browser", "--max-pixels", "100"]) == 2
    err = capsys.readouterr().err
    assert "pass --max-pixels N" in err and "max_pixels=" in err


def test_a_gltf_export_runs_as_a_job_inside_the_root_with_the_films_playback(served, tmp_path):
    """i22's ``.glb`` export and playback go through the export job and the root's checks."""
    import pygltflib

    app, _ = served(12)
    app.document.set_key(0.0)
    app.document.set_key(0.5)
    (tmp_path / "theirs.glb").write_bytes(b"glTF not ours")
    with connect(app) as ws:
        send(ws, "set_playback", 1, fps=6.0)  # an ordinary, undoable edit
        assert reply(ws, 1)["doc"]["playback"]["fps"] == 6.0
        send(ws, "export", 2, path="film.glb")
        done = _recv_json(ws, "done", timeout=300)
        assert done["job"] == "export" and "wrote film.glb: 4 frames at 6 fps" in done["message"]
        assert str(tmp_path) not in done["message"]
        send(ws, "export", 3, path="film.glb")  # the editor's own file: no question
        assert _recv_json(ws, "done", timeout=300)["job"] == "export"
        send(ws, "export", 4, path="theirs.glb")
        ask = reply(ws, 4)
        assert ask["type"] == "confirm" and ask["op"] == "export"
        send(ws, "export", 5, path="../away.glb")
        assert "outside the editor's folder" in reply(ws, 5)["message"]
        send(ws, "undo", 6)
        assert reply(ws, 6)["doc"]["playback"]["fps"] == 12.0
    gltf = pygltflib.GLTF2().load(str(tmp_path / "film.glb"))
    assert len(gltf.animations) == 1
    assert (tmp_path / "theirs.glb").read_bytes() == b"glTF not ours"
    assert not (tmp_path.parent / "away.glb").exists()


def test_os_errors_read_in_words_and_name_no_folder_outside_the_root(picture, tmp_path):
    app = EditorApp(make_document(picture), output=tmp_path / "o.json", root=tmp_path)
    outside = FileNotFoundError(2, "No such file or directory", "/elsewhere/secret/a.json")
    said = app._readable(outside)
    assert said.startswith("a.json: there is no such file") and "secret" not in said
    inside = PermissionError(13, "Permission denied", str(tmp_path / "sub" / "b.json"))
    assert app._readable(inside).startswith("sub/b.json: permission denied")
