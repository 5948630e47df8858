"""The editor's server: a Starlette app on uvicorn, one document, many WebSocket clients.

Security (a local server is still a server):

- every request (page, static file, API, WebSocket) needs the per-run secret token, as
  ``?token=`` or the ``HttpOnly; SameSite=Strict`` cookie the page response sets;
- the ``Host`` header must name a loopback host (``127.0.0.1``, ``localhost``, ``::1``) or the
  ``--host`` the user chose: DNS rebinding is refused;
- the WebSocket handshake must carry an ``Origin`` of this very server;
- static files come from a table of the package's ``static/`` folder built at start-up, so no
  request path ever reaches the file system;
- every message is validated (:mod:`diffffd._editor.protocol`); a bad one gets an error reply
  and changes nothing.

The page gets ``doc`` messages (the document JSON) after each change, and binary pose /
topology frames (finest positions: the surface's own limit stencil applied on the host, the
map :meth:`diffffd.Surface.evaluate` applies; see :meth:`Document.positions`).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import io
import json
import secrets
import socket
import sys
import threading
import time
from collections import deque
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, PlainTextResponse, Response
from starlette.routing import Route, WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from diffffd import DiffffdError
from diffffd._editor.document import (
    Document,
    EditorError,
    fit_done,
    playback_changes,
    readable,
)
from diffffd._editor.protocol import (
    MAX_MESSAGE_BYTES,
    ProtocolError,
    delta_frame,
    parse_message,
    pose_frame,
    topology_frame,
)

__all__ = ["EditorApp", "LOOPBACK_HOSTS", "serve", "start_in_thread"]

STATIC = Path(__file__).parent / "static"
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})
COOKIE = "diffffd_token"
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
}


def _static_table() -> dict[str, tuple[bytes, str]]:
    """``relative posix path -> (content, media type)`` of the package's static folder."""
    table = {}
    for p in sorted(STATIC.rglob("*")):
        if p.is_file() and p.suffix in _TYPES:
            table[p.relative_to(STATIC).as_posix()] = (p.read_bytes(), _TYPES[p.suffix])
    return table


class PoseStream:
    """Finest positions of successive poses, recomputing only what changed.

    Called with the document and a state, it gives ``(finest, rows)``: the finest limit
    positions ``(N, 2)`` (float64), bitwise what :meth:`Document.positions` gives, and the
    rows that can differ from the previous call's (``None``: any). When the previous call had
    the same surface, only the finest rows that the changed ghost-extended control points
    reach (their columns of the limit stencil) are recomputed, each as the same row product
    :meth:`Document.positions` makes; when many points changed, everything is.
    """

    def __init__(self):
        self.surface = None
        self.ext: np.ndarray | None = None
        self.finest: np.ndarray | None = None
        self.csc = None

    def __call__(self, document, state) -> tuple[np.ndarray, np.ndarray | None]:
        surf = document.surface(state.mesh)
        ext = surf.extended_points_numpy(state.points, tension=state.tension, normal=state.normal)
        rows = None
        if surf is self.surface and self.ext is not None and self.ext.shape == ext.shape:
            cols = np.flatnonzero((ext != self.ext).any(axis=1))
            if 8 * cols.size < len(ext):
                if self.csc is None:  # the second pose of this surface: index its columns
                    self.csc = document.limit_csr(surf).tocsc()
                ptr, idx = self.csc.indptr, self.csc.indices
                parts = [idx[ptr[c] : ptr[c + 1]] for c in cols]
                rows = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.intp)
                rows = rows.astype(np.intp)
                if 3 * rows.size >= len(self.finest):
                    rows = None
        csr = document.limit_csr(surf)  # the matrix Document.positions applies
        if rows is None:
            finest = np.asarray(csr @ ext, dtype=np.float64)
        else:
            finest = self.finest  # only this object holds it: update in place
            if rows.size:
                finest[rows] = csr[rows] @ ext
        if surf is not self.surface:
            self.surface, self.csc = surf, None
        self.ext, self.finest = ext, finest
        return finest, rows


def _hostname(host_header: str) -> str | None:
    """The host name of a ``Host`` header value (``[::1]:8000`` -> ``::1``), or ``None``."""
    try:
        parts = urlsplit("//" + host_header)
        return parts.hostname
    except ValueError:
        return None


def png_bytes(image: np.ndarray) -> bytes:
    """8-bit PNG of a float image in [0, 1] (the page's texture)."""
    from PIL import Image

    a = np.asarray(image, dtype=np.float64)
    u8 = np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
    if u8.ndim == 3 and u8.shape[2] == 1:
        u8 = u8[:, :, 0]
    mode = {2: "L", 3: {2: "LA", 3: "RGB", 4: "RGBA"}}
    m = mode[2] if u8.ndim == 2 else mode[3][u8.shape[2]]
    buf = io.BytesIO()
    Image.fromarray(u8, mode=m).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class _Guard:
    """ASGI middleware: refuse any request whose ``Host`` is not an allowed name."""

    def __init__(self, app, allowed: frozenset[str]):
        self.app = app
        self.allowed = allowed

    async def __call__(self, scope, receive, send):
        if scope["type"] in ("http", "websocket"):
            headers = dict(scope.get("headers") or [])
            name = _hostname(headers.get(b"host", b"").decode("latin-1"))
            if name is None or name.lower() not in self.allowed:
                if scope["type"] == "http":
                    resp = PlainTextResponse("forbidden: Host is not this editor's", 403)
                    await resp(scope, receive, send)
                else:
                    await WebSocket(scope, receive, send).close(code=1008)
                return
        await self.app(scope, receive, send)


class EditorApp:
    """The ASGI application of one editor session.

    Args:
        document: the document edited.
        token: the secret (default: a fresh ``secrets.token_urlsafe(24)``).
        output: where ``save`` writes by default (a scene file).
        recovery: the recovery file (unsaved work is written there every few seconds).
        recovery_found: a recovery file from an earlier session, offered to the page.
        allowed_hosts: host names accepted in ``Host``/``Origin`` (loopback names by default).
    """

    def __init__(
        self,
        document: Document,
        *,
        token: str | None = None,
        output: Path,
        recovery: Path | None = None,
        recovery_found: Path | None = None,
        allowed_hosts=LOOPBACK_HOSTS,
    ):
        self.document = document
        self.token = token or secrets.token_urlsafe(24)
        self.output = Path(output)
        self.recovery = recovery
        self.recovery_found = recovery_found
        self.allowed = frozenset(h.lower() for h in allowed_hosts)
        self.port: int | None = None
        self.static = _static_table()
        self.image_png = png_bytes(document.image)
        self.clients: set[WebSocket] = set()
        self.lock = asyncio.Lock()
        self.topology = 0
        self._sent_surface = None
        self._last_finest: np.ndarray | None = None
        self._stream = PoseStream()
        self._recovery_version: int | None = None
        self._wrote_recovery = False
        self.jobs: dict[str, threading.Event] = {}  # running background jobs: cancel flags
        self.loop: asyncio.AbstractEventLoop | None = None
        routes = [
            Route("/", self.page),
            Route("/static/{path:path}", self.static_file),
            Route("/api/document", self.api_document),
            Route("/api/image", self.api_image),
            WebSocketRoute("/ws", self.websocket),
        ]
        self.starlette = Starlette(routes=routes, lifespan=self.lifespan)
        self.app = _Guard(self.starlette, self.allowed)

    async def __call__(self, scope, receive, send):
        await self.app(scope, receive, send)

    # -- lifecycle --------------------------------------------------------------------------
    @contextlib.asynccontextmanager
    async def lifespan(self, app):
        self.loop = asyncio.get_running_loop()
        task = asyncio.create_task(self._recovery_loop())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            self.write_recovery()

    async def _recovery_loop(self):
        while True:
            await asyncio.sleep(2.0)
            try:
                await asyncio.to_thread(self.write_recovery)
            except Exception as exc:  # keep serving; say why once per failure
                print(f"diffffd edit: warning: recovery file not written: {exc}", file=sys.stderr)

    def write_recovery(self) -> None:
        """Keep unsaved work in the recovery file; remove the file this session wrote once
        everything is saved (an earlier session's file stays until it is restored or
        overwritten)."""
        doc = self.document
        if self.recovery is None:
            return
        if not doc.dirty:
            if self._wrote_recovery:
                self.recovery.unlink(missing_ok=True)
                self._wrote_recovery = False
            self._recovery_version = doc.version
            return
        if doc.version == self._recovery_version or doc.state.mesh is None:
            return
        from diffffd._io.meshfile import save_scene

        save_scene(self.recovery, doc.scene())
        self._recovery_version = doc.version
        self._wrote_recovery = True

    # -- HTTP -------------------------------------------------------------------------------
    def _authorized(self, request) -> bool:
        given = request.query_params.get("token") or request.cookies.get(COOKIE) or ""
        return secrets.compare_digest(given.encode(), self.token.encode())

    def _headers(self, request) -> dict[str, str]:
        host = request.headers.get("host", "")
        return {
            "Content-Security-Policy": (
                f"default-src 'self'; img-src 'self' data: blob:; connect-src 'self' ws://{host}; "
                "style-src 'self'; script-src 'self'; object-src 'none'; base-uri 'none'; "
                "frame-ancestors 'none'"
            ),
            "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer",
            "Cache-Control": "no-store",
            "X-Frame-Options": "DENY",
        }

    async def page(self, request: Request):
        if not self._authorized(request):
            return PlainTextResponse("forbidden: open the URL with its token", 403)
        body, media = self.static["index.html"]
        resp = Response(body, media_type=media, headers=self._headers(request))
        resp.set_cookie(COOKIE, self.token, httponly=True, samesite="strict", path="/")
        return resp

    async def static_file(self, request: Request):
        if not self._authorized(request):
            return PlainTextResponse("forbidden", 403)
        hit = self.static.get(request.path_params["path"])
        if hit is None:
            return PlainTextResponse("not found", 404)
        return Response(hit[0], media_type=hit[1], headers=self._headers(request))

    async def api_document(self, request: Request):
        if not self._authorized(request):
            return PlainTextResponse("forbidden", 403)
        async with self.lock:
            body = self._doc_message()
        return JSONResponse(body, headers=self._headers(request))

    async def api_image(self, request: Request):
        if not self._authorized(request):
            return PlainTextResponse("forbidden", 403)
        return Response(self.image_png, media_type="image/png", headers=self._headers(request))

    # -- WebSocket --------------------------------------------------------------------------
    def _origin_ok(self, origin: str | None) -> bool:
        if not origin:
            return False
        try:
            parts = urlsplit(origin)
            port = parts.port
        except ValueError:
            return False
        return (
            parts.scheme == "http"
            and (parts.hostname or "").lower() in self.allowed
            and port == self.port
        )

    async def websocket(self, ws: WebSocket):
        given = ws.query_params.get("token") or ws.cookies.get(COOKIE) or ""
        if not secrets.compare_digest(given.encode(), self.token.encode()):
            await ws.close(code=1008)
            return
        if not self._origin_ok(ws.headers.get("origin")):
            await ws.close(code=1008)
            return
        await ws.accept()
        self.clients.add(ws)
        inbox: deque = deque()
        wake = asyncio.Event()
        worker = asyncio.create_task(self._work(ws, inbox, wake))
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                data = msg.get("text")
                if data is None:
                    data = msg.get("bytes") or b""
                inbox.append(data)
                wake.set()
        except WebSocketDisconnect:
            pass
        finally:
            self.clients.discard(ws)
            worker.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await worker

    async def _work(self, ws: WebSocket, inbox: deque, wake: asyncio.Event):
        """Handle one client's messages in order; runs of drag moves collapse to the last."""
        while True:
            await wake.wait()
            wake.clear()
            while inbox:
                data = inbox.popleft()
                try:
                    op, seq, fields = parse_message(data)
                    while (
                        inbox
                        and op in ("drag", "tag_drag", "scrub")
                        and (op == "scrub" or fields["phase"] == "move")
                    ):
                        try:
                            op2, seq2, fields2 = parse_message(inbox[0])
                        except ProtocolError:
                            break
                        same = op2 == op and (op == "scrub" or fields2["phase"] == "move")
                        if not same:
                            break
                        inbox.popleft()
                        seq, fields = seq2, fields2
                    await self.handle(ws, op, seq, fields)
                except (DiffffdError, OSError) as exc:
                    seq = _seq_of(data)
                    msg = {"type": "error", "seq": seq, "message": readable(exc)}
                    await self._send_json(ws, msg)
                except Exception as exc:  # a bug must not take the server down
                    seq = _seq_of(data)
                    msg = (
                        f"internal error ({type(exc).__name__}: {exc}); the document is unchanged."
                    )
                    await self._send_json(ws, {"type": "error", "seq": seq, "message": msg})

    async def _send_json(self, ws: WebSocket, obj) -> None:
        with contextlib.suppress(Exception):
            await ws.send_text(json.dumps(obj, allow_nan=False))

    async def _broadcast_json(self, obj) -> None:
        text = json.dumps(obj, allow_nan=False)
        for c in list(self.clients):
            with contextlib.suppress(Exception):
                await c.send_text(text)

    async def _broadcast_bytes(self, data: bytes) -> None:
        for c in list(self.clients):
            with contextlib.suppress(Exception):
                await c.send_bytes(data)

    def _doc_message(self) -> dict:
        d = self.document
        return {
            "type": "doc",
            "version": d.version,
            "undo": len(d.undo_stack),
            "redo": len(d.redo_stack),
            "dirty": d.dirty,
            "output": str(self.output),
            "recovery": str(self.recovery_found) if self.recovery_found else None,
            "size": [int(d.image.shape[1]), int(d.image.shape[0])],
            "jobs": dict.fromkeys(self.jobs, "running"),
            "doc": d.to_json(),
        }

    def _frames(self, seq: int, state=None, *, hello: bool = False) -> tuple[list[bytes], bool]:
        """``(frames, for everybody)`` of a state: the topology when its surface changed (for
        every client), or for a new client (``hello``); then the pose, as a delta against
        the last pose every client has when few finest vertices moved, else in full."""
        d = self.document
        s = d.state if state is None else state
        if s.mesh is None:
            return [], False
        surface = d.surface(s.mesh)
        out = []
        everybody = False
        if surface is not self._sent_surface:
            self.topology += 1
            self._sent_surface = surface
            self._last_finest = None
            everybody = True
            out.append(topology_frame(seq, self.topology, surface))
        elif hello:
            out.append(topology_frame(seq, self.topology, surface))
        finest, rows = self._stream(d, s)  # rows: the only ones that can have changed
        finest = np.asarray(finest, dtype="<f4")
        ghosts, bases = d.ghosts(s, ghosts=self._stream.ext[len(s.points) :])  # computed above
        prev = None if hello else self._last_finest
        frame = None
        if prev is not None and prev.shape == finest.shape:
            if rows is None:
                moved = np.flatnonzero((prev != finest).any(axis=1))
            else:
                moved = rows[(prev[rows] != finest[rows]).any(axis=1)]
            if 3 * moved.size < len(finest):
                frame = delta_frame(
                    seq, self.topology, moved, finest[moved], s.points, ghosts, bases, len(finest)
                )
        if frame is None:
            frame = pose_frame(seq, self.topology, finest, s.points, ghosts, bases)
        out.append(frame)
        # a new client's full frame is not what the others hold: the next pose goes in full
        self._last_finest = None if (hello and not everybody) else finest
        return out, everybody

    async def _publish(self, seq: int, *, doc: bool = True, state=None, ws=None):
        """Send the document (``doc``) and the frames of a state to every client, or to the
        new client ``ws`` only (a topology change still goes to everybody)."""
        frames, everybody = self._frames(seq, state, hello=ws is not None)
        if doc:
            msg = self._doc_message()
            if ws is None:
                await self._broadcast_json(msg)
            else:
                await self._send_json(ws, msg)
        for f in frames:
            if ws is None or everybody:
                await self._broadcast_bytes(f)
            else:
                with contextlib.suppress(Exception):
                    await ws.send_bytes(f)

    async def handle(self, ws: WebSocket, op: str, seq: int, f: dict) -> None:
        d = self.document
        if op == "hello":
            async with self.lock:
                await self._publish(seq, ws=ws)
            return
        if op in ("export", "fit"):
            await self._start_job(ws, op, seq, f)
            return
        if op == "cancel":
            flag = self.jobs.get(f["job"])
            if flag is None:
                raise EditorError(f"there is no {f['job']} running to cancel.")
            flag.set()
            await self._send_json(ws, {"type": "ack", "seq": seq, "job": f["job"]})
            return
        async with self.lock:
            if op == "drag":
                d.drag(f["phase"], f["vertex"], f["x"], f["y"], mode=f["mode"])
                if f["mode"] == "rest" and f["phase"] != "end":
                    return
                await self._publish(seq, doc=f["phase"] == "end")
                return
            if op == "tag_drag":
                d.tag_drag(f["phase"], f["vertex"], f["tension"], f["normal"])
                await self._publish(seq, doc=f["phase"] == "end")
                return
            if op == "scrub":
                state = await asyncio.to_thread(d.pose_at, f["time"])
                await self._publish(seq, doc=False, state=state)
                return
            d.cancel_drag()
            if op == "undo":
                d.undo()
            elif op == "redo":
                d.redo()
            elif op == "save":
                path = Path(f["path"]) if f["path"] else self.output
                if path.suffix.lower() != ".json":
                    raise EditorError(f"save to a .json scene file; got {str(path)!r}.")
                if path.name.lower().endswith(".mesh.json"):  # the rest mesh alone
                    from diffffd._io.meshfile import save_mesh

                    if d.state.mesh is None:
                        raise EditorError("there is no mesh to save yet; make one first.")
                    written = await asyncio.to_thread(save_mesh, path, d.state.mesh)
                else:
                    written = await asyncio.to_thread(d.save, path)
                    self.output = path
                await self._send_json(
                    ws, {"type": "notice", "seq": seq, "message": f"saved {written}"}
                )
            elif op == "open":
                await asyncio.to_thread(self._open, Path(f["path"]))
            elif op == "recover":
                if self.recovery_found is None:
                    raise EditorError("there is no recovery file to restore.")
                await asyncio.to_thread(self._open, self.recovery_found)
                self.recovery_found = None
            else:
                await asyncio.to_thread(self._edit, op, f)
            await self._publish(seq)

    def _edit(self, op: str, f: dict) -> None:
        d = self.document
        if op == "auto_mesh":
            whole = {"auto": None, "whole": True, "object": False}[f["whole"]]
            d.auto_mesh(
                n_points=f["n_points"],
                pin_border=f["pin_border"],
                whole=whole,
                threshold=f["threshold"],
                dark=f["dark"],
            )
        elif op == "triangulate":
            d.triangulate(f["points"])
        elif op == "add_point":
            d.add_point(f["x"], f["y"])
        elif op == "remove_point":
            d.remove_point(f["vertex"])
        elif op == "flip_edge":
            d.flip(f["a"], f["b"])
        elif op == "cut":
            if len(f["polyline"]) < 2:
                raise EditorError("a cut needs a polyline of at least 2 points.")
            d.cut(f["polyline"])
        elif op == "set_layer":
            d.set_layer(f["face"], f["layer"], part=f["part"])
        elif op == "toggle_tag":
            d.toggle_tag(f["vertex"])
        elif op == "set_tag":
            d.set_tag(f["vertex"], tension=f["tension"], normal=f["normal"], target=f["target"])
        elif op == "toggle_pin":
            d.toggle_pin(f["vertex"])
        elif op == "set_key":
            d.set_key(f["time"])
        elif op == "delete_key":
            d.delete_key(f["time"])
        elif op == "set_method":
            d.set_method(f["method"])
        elif op == "set_key_method":
            d.set_key_method(f["time"], f["method"])
        elif op == "go_to":
            d.go_to(f["time"])
        elif op == "set_playback":
            d.set_playback(**playback_changes(f))
        elif op == "rest_pose":
            d.rest_pose()
        else:  # pragma: no cover (OPS and this switch disagree)
            raise EditorError(f"op {op!r} is not handled.")

    def _open(self, path: Path) -> None:
        from diffffd._io.meshfile import load_scene_or_mesh

        if path.suffix.lower() != ".json":
            raise EditorError(f"open a .json mesh or scene file; got {str(path)!r}.")
        scene = load_scene_or_mesh(path)
        if (
            scene.image is not None
            and Path(scene.image).resolve() != self.document.image_path.resolve()
        ):
            raise EditorError(
                f"{path} deforms another image ({scene.image}); start `diffffd edit {path}` for it."
            )
        self.document.load_scene(scene)

    # -- background jobs (export, fit) --------------------------------------------------------
    async def _start_job(self, ws: WebSocket, op: str, seq: int, f: dict) -> None:
        if op in self.jobs:
            raise EditorError(f"an {op} is already running.")
        async with self.lock:
            self.document.cancel_drag()
            state = self.document.state
        loop = asyncio.get_running_loop()
        cancel = threading.Event()

        def progress(done: int, total: int, message: str = "") -> None:
            # (from the job's thread) sent in order, before the job's result; a cancel
            # request stops the job here
            if cancel.is_set():
                raise _Cancelled(op)
            msg = {
                "type": "progress",
                "job": op,
                "seq": seq,
                "done": done,
                "total": total,
                "message": message,
            }
            with contextlib.suppress(Exception):  # a closing server: the job goes on
                asyncio.run_coroutine_threadsafe(self._broadcast_json(msg), loop).result(10)

        self.jobs[op] = cancel

        async def run():
            try:
                if op == "export":
                    result = await asyncio.to_thread(self._export, state, f, progress)
                    msg = {"type": "done", "job": op, "seq": seq, "message": result}
                    await self._broadcast_json(msg)
                else:
                    result = await asyncio.to_thread(self._fit, state, f, progress)
                    async with self.lock:
                        self.document.set_pose(result.points, result.tension, result.normal)
                        await self._publish(seq)
                    await self._broadcast_json(fit_done(result, seq))
            except _Cancelled:
                await self._broadcast_json(
                    {"type": "cancelled", "job": op, "seq": seq, "message": f"{op} cancelled"}
                )
            except Exception as exc:
                await self._broadcast_json(
                    {
                        "type": "error",
                        "job": op,
                        "seq": seq,
                        "message": f"{op} failed: {readable(exc)}",
                    }  # fmt: skip
                )
            finally:
                self.jobs.pop(op, None)

        asyncio.ensure_future(run())
        await self._send_json(ws, {"type": "ack", "seq": seq, "job": op})

    def _export(self, state, f: dict, progress) -> str:
        """Write the keyed film by the job ``diffffd animate`` runs (the command layer's
        :func:`~diffffd._commands.film.write_scene_animation`): the document's scene, played by
        its playback (at the fps asked for, if any: the film keeps its length)."""
        from diffffd._commands.film import keys_past_film, playback_with, write_scene_animation
        from diffffd._scene import playback_times

        scene = self.document.scene(state)  # with the document's playback
        playback = playback_with(scene, **({} if f["fps"] is None else {"fps": f["fps"]}))
        keys = self.document.keyframes(state)  # refuses a scene without keys before any work
        total = len(playback_times(keys, playback))
        progress(0, total, "rendering")
        if Path(f["path"]).suffix.lower() == ".glb":  # a glTF film (diffffd export)
            from diffffd._commands.export import write_scene_gltf

            done = write_scene_gltf(
                Path(f["path"]),
                scene,
                image=self.document.image,
                playback=playback,
                on_frame=lambda i: progress(i + 1, total, "baking"),
            )
            return f"wrote {done.path}: {done.n_frames} frames at {playback.fps:g} fps (glTF)"
        result = write_scene_animation(
            Path(f["path"]),
            scene,
            image=self.document.image,
            playback=playback,
            progress=False,
            on_frame=lambda i: progress(i + 1, total, "rendering"),
        )
        note = keys_past_film(keys, playback)
        said = f"wrote {result.path}: {result.n_frames} frames at {playback.fps:g} fps"
        return said + (f"; note: {note}" if note else "")

    def _fit(self, state, f: dict, progress):
        """Fit by the job ``diffffd fit`` runs (:func:`~diffffd._commands.fit.fit_scene`,
        the same settings and colour/alpha policy)."""
        from diffffd._commands.fit import FitSettings, fit_scene

        lm = f["landmarks"]
        landmarks = (lm[:, :2], lm[:, 2:]) if len(lm) else None
        if not f["target"]:
            progress(0, 1, "fitting the landmarks")
        res = fit_scene(
            self.document.scene(state),
            self.document.image,
            f["target"] or None,
            landmarks=landmarks,
            settings=FitSettings(max_steps=f["max_steps"]),
            progress=progress,  # per pyramid level; raises when cancelled
            pinned={p: state.points[p] for p in state.pins},  # pins hold (constraints)
        )
        if not f["target"]:
            progress(1, 1, res.message)
        return res


class _Cancelled(Exception):
    """A background job stopped by a ``cancel`` message."""


def _seq_of(data) -> int:
    try:
        seq = json.loads(data).get("seq", 0)
        return seq if isinstance(seq, int) and not isinstance(seq, bool) else 0
    except Exception:
        return 0


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(64)
    sock.setblocking(False)
    return sock


def _url(host: str, port: int, token: str) -> str:
    h = f"[{host}]" if ":" in host else host
    return f"http://{h}:{port}/?token={token}"


def _config(app):
    import uvicorn

    return uvicorn.Config(
        app,
        log_level="warning",
        ws_max_size=4 * MAX_MESSAGE_BYTES,
        lifespan="on",
        ws="websockets-sansio",
        ws_per_message_deflate=False,  # deflating ~0.5 MB of float32 per frame costs ~50 ms
        access_log=False,
    )


def serve(app: EditorApp, *, host: str = "127.0.0.1", port: int = 0, open_browser: bool = True):
    """Serve ``app`` until Ctrl-C; prints the URL (with the token) as the first stdout line."""
    import uvicorn

    sock = _bind(host, port)
    app.port = sock.getsockname()[1]
    shown = socket.gethostname() if host in ("0.0.0.0", "::") else host
    url = _url(shown, app.port, app.token)
    print(url, flush=True)
    if open_browser:
        import webbrowser

        threading.Timer(0.3, webbrowser.open, (url,)).start()
    server = uvicorn.Server(_config(app))
    # The first interior tag would import SciPy's optimiser (95 ms): import it now. What is
    # alive then (modules, JAX's caches, the document) stays alive: keep it out of the garbage
    # collector's full passes, which otherwise stall an edit now and then (a gen-2 collection
    # took 66 ms in an edit of a 100-point mesh).
    import scipy.optimize  # noqa: F401

    gc.freeze()
    with contextlib.suppress(KeyboardInterrupt):
        server.run(sockets=[sock])
    return url


def start_in_thread(app: EditorApp, *, host: str = "127.0.0.1", port: int = 0):
    """Serve ``app`` from a background thread (tests, benchmarks): returns ``(url, stop)``."""
    import uvicorn

    sock = _bind(host, port)
    app.port = sock.getsockname()[1]
    server = uvicorn.Server(_config(app))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)

    def stop():
        server.should_exit = True
        thread.join(timeout=10)

    return _url(host, app.port, app.token), stop
