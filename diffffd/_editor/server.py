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
import dataclasses
import errno
import gc
import io
import itertools
import json
import os
import re
import secrets
import socket
import sys
import threading
import time
from collections import deque
from pathlib import Path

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
    rest_state,
)
from diffffd._editor.netedit import NET_EDITS
from diffffd._editor.paths import Root, check_regular
from diffffd._editor.preview import mesh_preview, preview_message
from diffffd._editor.protocol import (
    MAX_MESSAGE_BYTES,
    ProtocolError,
    delta_frame,
    parse_message,
    pose_frame,
    topology_frame,
)
from diffffd._editor.puppetdoc import PART_OPS, part_edit
from diffffd._editor.selection import move_selection, rest_ghosts

__all__ = [
    "EditorApp",
    "LIMITS",
    "LOOPBACK_HOSTS",
    "ServerLimits",
    "serve",
    "start_in_thread",
    "host_port",
]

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


_HOST = re.compile(
    r"(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<name>[A-Za-z0-9](?:[A-Za-z0-9.\-]*[A-Za-z0-9])?))"
    r"(?::(?P<port>[0-9]{1,5}))?"
)


def host_port(text: str) -> tuple[str, int | None] | None:
    """``(host name, port or None)`` of a ``Host`` value (``[::1]:8000`` -> ``("::1", 8000)``),
    or ``None`` unless it is exactly a host name or address with an optional port."""
    m = _HOST.fullmatch(text)
    if m is None:
        return None
    port = m.group("port")
    return (m.group("v6") or m.group("name")).lower(), None if port is None else int(port)


def working_picture(image: np.ndarray, max_pixels: int | None = None) -> np.ndarray:
    """``image``, or a copy scaled down (area average) to at most ``max_pixels`` (default:
    :attr:`ServerLimits.working_pixels` of :data:`LIMITS`)."""
    cap = LIMITS.working_pixels if max_pixels is None else int(max_pixels)
    h, w = image.shape[:2]
    if h * w <= cap:
        return image
    from PIL import Image

    f = (cap / (h * w)) ** 0.5
    size = (max(1, int(w * f)), max(1, int(h * f)))
    a = np.asarray(image, dtype=np.float32)
    chans = [a] if a.ndim == 2 else [a[:, :, i] for i in range(a.shape[2])]
    small = [np.asarray(Image.fromarray(c, mode="F").resize(size, Image.BOX)) for c in chans]
    return small[0] if a.ndim == 2 else np.stack(small, axis=2)


class _Guard:
    """ASGI middleware: refuse any request whose ``Host`` is not exactly this editor's."""

    def __init__(self, app, editor: EditorApp):
        self.app = app
        self.editor = editor

    async def __call__(self, scope, receive, send):
        if scope["type"] in ("http", "websocket"):
            headers = dict(scope.get("headers") or [])
            if not self.editor.host_ok(headers.get(b"host", b"").decode("latin-1")):
                if scope["type"] == "http":
                    resp = PlainTextResponse("forbidden: Host is not this editor's", 403)
                    await resp(scope, receive, send)
                else:
                    await WebSocket(scope, receive, send).close(code=1008)
                return
        await self.app(scope, receive, send)


@dataclasses.dataclass(frozen=True)
class ServerLimits:
    """The editor server's sizes and deadlines (an :class:`EditorApp` reads :data:`LIMITS`
    when it is made; its ``limits`` attribute may be replaced, e.g. by tests that shrink the
    deadlines).

    Attributes:
        send_deadline_s: seconds one message may wait for a page to read it; a page that
            does not is disconnected.
        inbox_bytes: bytes of received messages one connection may have waiting; past this
            the server reads nothing more from it until they are handled (the socket's own
            flow control then holds the sender back).
        outbox_bytes: bytes queued for one page; a page that lets more pile up is
            disconnected.
        recovery_interval_s: seconds between two writes of the recovery file.
        working_pixels: pixels of the picture the page shows at most: a larger picture is
            sent as a smaller copy (the texture only; the document, the export and the fit
            use the full picture).
        job_poll_s: how often a job run in a worker process looks at its cancel flag.
        worker_mesh_points: auto-meshes of at least this many points run in a worker
            process, which a cancel stops midway (a smaller one runs in a thread, in well
            under a second: a cancel drops its result).
    """

    send_deadline_s: float = 15.0
    inbox_bytes: int = 4 * MAX_MESSAGE_BYTES
    outbox_bytes: int = 64 << 20
    recovery_interval_s: float = 2.0
    working_pixels: int = 2048 * 2048
    job_poll_s: float = 0.05
    worker_mesh_points: int = 1000


#: The limits a new :class:`EditorApp` takes.
LIMITS = ServerLimits()
#: Jobs that run outside the edit lock, on a snapshot (progress, cancel, one undo step).
JOBS = ("export", "fit", "auto_mesh", "open", "mesh_preview")


class _Client:
    """One page's connection: its bounded send queue (an unsent pose frame or document is
    replaced by a newer one), its inbox and the sender task that drains the queue."""

    def __init__(self, ws: WebSocket | None):
        self.ws = ws  # None: a queue alone (tests)
        self.out: deque = deque()  # [kind, data]: kind "doc", "pose" or "other"
        self.out_bytes = 0
        self.wake = asyncio.Event()
        self.inbox: deque = deque()
        self.inbox_bytes = 0
        self.arrived = asyncio.Event()
        self.drained = asyncio.Event()
        self.closed = False
        self.doc_held: dict = {}  # document field -> the source object this page was sent
        self.drag_ended = False  # its drag was ended by another page: wait for a new start

    def take(self):
        """The next message of the inbox (the receiving loop may read again)."""
        data = self.inbox.popleft()
        self.inbox_bytes -= len(data)
        self.drained.set()
        return data


@dataclasses.dataclass(eq=False)
class _Job:
    """A running background job: its name, id (in ``ack``/``progress``; ``cancel`` may name
    it), the page that started it and its cancel flag."""

    name: str
    id: int
    owner: _Client
    seq: int
    cancel: threading.Event = dataclasses.field(default_factory=threading.Event)


class EditorApp:
    """The ASGI application of one editor session.

    Args:
        document: the document edited.
        token: the secret (default: a fresh ``secrets.token_urlsafe(24)``).
        output: where ``save`` writes by default (a scene file).
        recovery: this run's recovery file (unsaved work is written there every few seconds).
        recovery_found: earlier runs' recovery files (a path or a list, newest first), offered
            to the page until restored or discarded.
        allowed_hosts: host names accepted in ``Host``/``Origin`` (loopback names by default).
        root: the folder the page's paths are confined to (default: the output's folder;
            see :mod:`diffffd._editor.paths`).
    """

    def __init__(
        self,
        document: Document,
        *,
        token: str | None = None,
        output: Path,
        recovery: Path | None = None,
        recovery_found=None,
        allowed_hosts=LOOPBACK_HOSTS,
        root: Path | None = None,
    ):
        self.document = document
        self.token = token or secrets.token_urlsafe(24)
        self.root = Root(Path(output).parent if root is None else root, own=[output])
        self.output = Path(os.path.realpath(output))
        self.recovery = recovery
        if isinstance(recovery_found, (str, os.PathLike)):
            recovery_found = [recovery_found]
        self.recovery_found: list[Path] = [Path(p) for p in recovery_found or ()]
        self.allowed = frozenset(h.lower() for h in allowed_hosts)
        self.port: int | None = None
        self.server_state = None  # uvicorn's (set by serve): to drop a stalled connection
        self.server = None  # the uvicorn server (set by serve)
        self.static = _static_table()
        self.limits = LIMITS
        working = working_picture(document.image, self.limits.working_pixels)
        self.working_size = (int(working.shape[1]), int(working.shape[0]))
        self.image_png = png_bytes(working)
        self.clients: set[_Client] = set()
        self.lock = asyncio.Lock()
        self.topology = 0
        self._sent_surface = None
        self._last_finest: np.ndarray | None = None
        self._stream = PoseStream()
        self._part_cache: dict = {}
        self._recovery_version: int | None = None
        self._wrote_recovery = False
        self.jobs: dict[str, _Job] = {}  # running background jobs by name
        self._job_ids = itertools.count(1)
        self.loop: asyncio.AbstractEventLoop | None = None
        routes = [
            Route("/", self.page),
            Route("/static/{path:path}", self.static_file),
            Route("/api/document", self.api_document),
            Route("/api/image", self.api_image),
            Route("/api/frame", self.api_frame),
            WebSocketRoute("/ws", self.websocket),
        ]
        self.starlette = Starlette(routes=routes, lifespan=self.lifespan)
        self.app = _Guard(self.starlette, self)

    async def __call__(self, scope, receive, send):
        await self.app(scope, receive, send)

    @property
    def cookie(self) -> str:
        """The token cookie's name: one per port, so editors on one host keep their own."""
        return f"{COOKIE}_{self.port or 0}"

    # -- lifecycle --------------------------------------------------------------------------
    @contextlib.asynccontextmanager
    async def lifespan(self, app):
        self.loop = asyncio.get_running_loop()
        task = asyncio.create_task(self._recovery_loop())
        try:
            yield
        finally:
            self.cancel_jobs()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            self.write_recovery()

    def cancel_jobs(self) -> None:
        """Ask every running job to stop (thread-safe; a job stops at its next progress)."""
        for job in list(self.jobs.values()):
            job.cancel.set()

    def request_shutdown(self) -> None:
        """The first Ctrl-C: stop the jobs and keep the unsaved work now."""
        self.cancel_jobs()
        try:
            self.write_recovery()
        except Exception as exc:  # the shutdown goes on; say why
            print(f"diffffd edit: warning: recovery file not written: {exc}", file=sys.stderr)

    async def _recovery_loop(self):
        while True:
            await asyncio.sleep(self.limits.recovery_interval_s)
            try:
                await asyncio.to_thread(self.write_recovery)
            except Exception as exc:  # keep serving; say why once per failure
                print(f"diffffd edit: warning: recovery file not written: {exc}", file=sys.stderr)

    def write_recovery(self) -> None:
        """Keep unsaved work in this run's recovery file; remove it once everything is saved.
        (Earlier runs' files are never written here: they wait until restored or discarded.)
        The version is read before the state it names is written, so an edit made during the
        write is written the next time."""
        doc = self.document
        if self.recovery is None:
            return
        version = doc.version
        state = doc.settled()
        if version == doc.saved_version:
            if self._wrote_recovery:
                self.recovery.unlink(missing_ok=True)
                self._wrote_recovery = False
            self._recovery_version = version
            return
        if version == self._recovery_version or state.mesh is None:
            return
        from diffffd._io.meshfile import save_scene

        if hasattr(doc, "parts_json"):  # a puppet: a 2.0 scene
            from diffffd._io.puppetfile import save_puppet as save_scene
        save_scene(self.recovery, doc.scene(state))
        self._recovery_version = version
        self._wrote_recovery = True

    # -- HTTP -------------------------------------------------------------------------------
    def host_ok(self, text: str) -> bool:
        """Is ``text`` (a ``Host`` value, or an origin's host) exactly an allowed name with this
        server's port (or no port where the port is 80)?"""
        hp = host_port(text)
        if hp is None or hp[0] not in self.allowed:
            return False
        if self.port is None:
            return True
        return hp[1] == self.port or (hp[1] is None and self.port == 80)

    def _authorized(self, request) -> bool:
        given = request.query_params.get("token") or request.cookies.get(self.cookie) or ""
        return secrets.compare_digest(given.encode(), self.token.encode())

    def _headers(self, request) -> dict[str, str]:
        host = request.headers.get("host", "")  # exactly a host and port (see _Guard)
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
        resp.set_cookie(self.cookie, self.token, httponly=True, samesite="strict", path="/")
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
        headers = self._headers(request)
        if self.document.image is not getattr(self, "_png_of", self.document.image):
            working = working_picture(self.document.image, self.limits.working_pixels)
            self.image_png = png_bytes(working)  # a puppet's active part changed
        self._png_of = self.document.image
        h, w = self.document.image.shape[:2]
        headers["X-Diffffd-Size"] = f"{w} {h}"  # the picture's own size (the PNG may be smaller)
        return Response(self.image_png, media_type="image/png", headers=headers)

    async def api_frame(self, request: Request):
        """A puppet's composited canvas (PNG, straight RGBA) at the time shown, the active
        part in its current pose (a drag's too: bound parts follow it): the frame
        :func:`diffffd.render_puppet` makes."""
        if not self._authorized(request):
            return PlainTextResponse("forbidden", 403)
        d = self.document
        if not hasattr(d, "frame"):
            return PlainTextResponse("this document is not a puppet", 404)
        async with self.lock:
            state, version = d.state, d.version
        frame = await asyncio.to_thread(d.frame, state)
        headers = self._headers(request)
        headers["X-Diffffd-Version"] = str(version)
        return Response(png_bytes(frame), media_type="image/png", headers=headers)

    # -- WebSocket --------------------------------------------------------------------------
    def _origin_ok(self, origin: str | None) -> bool:
        m = re.fullmatch(r"http://([^/?#@\s]+)", origin or "")
        return m is not None and self.host_ok(m.group(1))

    async def websocket(self, ws: WebSocket):
        given = ws.query_params.get("token") or ws.cookies.get(self.cookie) or ""
        if not secrets.compare_digest(given.encode(), self.token.encode()):
            await ws.close(code=1008)
            return
        if not self._origin_ok(ws.headers.get("origin")):
            await ws.close(code=1008)
            return
        await ws.accept()
        c = _Client(ws)
        self.clients.add(c)
        sender = asyncio.create_task(self._sender(c))
        worker = asyncio.create_task(self._work(c))
        try:
            while not c.closed:
                while c.inbox_bytes > self.limits.inbox_bytes:  # backpressure: read when handled
                    c.drained.clear()
                    await c.drained.wait()
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                data = msg.get("text")
                if data is None:
                    data = msg.get("bytes") or b""
                c.inbox.append(data)
                c.inbox_bytes += len(data)
                c.arrived.set()
        except WebSocketDisconnect:
            pass
        finally:
            c.closed = True
            self.clients.discard(c)
            for task in (worker, sender):
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            if self.document.drag_owner is c:  # its drag ends with it
                async with self.lock:
                    self.document.cancel_drag()
                    self._publish_soon(0)

    def _end_drag(self, by: _Client | None, why: str) -> None:
        """End the drag in progress (its point goes back) before an edit by ``by`` (``None``:
        a job's result); the page that was dragging, if another one, is told ``why``."""
        owner = self.document.drag_owner
        if not self.document.dragging:
            return
        self.document.cancel_drag()
        if isinstance(owner, _Client) and owner is not by:
            owner.drag_ended = True  # its moves still on the way are dropped
            msg = {
                "type": "notice",
                "seq": 0,
                "drag": "ended",
                "message": f"your drag was stopped and the point put back: {why}; drag again.",
            }
            self._enqueue(owner, "other", _dumps(msg))

    async def _work(self, c: _Client):
        """Handle one client's messages in order; runs of drag moves collapse to the last."""
        while True:
            await c.arrived.wait()
            c.arrived.clear()
            while c.inbox:
                data = c.take()
                try:
                    op, seq, fields = parse_message(data)
                    while (
                        c.inbox
                        and op in ("drag", "tag_drag", "scrub", "move_points")
                        and (op == "scrub" or fields["phase"] == "move")
                    ):
                        try:
                            op2, seq2, fields2 = parse_message(c.inbox[0])
                        except ProtocolError:
                            break
                        same = op2 == op and (op == "scrub" or fields2["phase"] == "move")
                        if not same:
                            break
                        c.take()
                        seq, fields = seq2, fields2
                    await self.handle(c, op, seq, fields)
                except (DiffffdError, OSError) as exc:
                    seq = _seq_of(data)
                    msg = {"type": "error", "seq": seq, "message": self._readable(exc)}
                    await self._send_json(c, msg)
                except Exception as exc:  # a bug must not take the server down
                    seq = _seq_of(data)
                    msg = (
                        f"internal error ({type(exc).__name__}: {exc}); the document is unchanged."
                    )
                    await self._send_json(c, {"type": "error", "seq": seq, "message": msg})

    # -- sending: queues, never an await on the network under the lock -------------------------
    def _enqueue(self, c: _Client, kind: str, data, full=None) -> None:
        """Queue ``data`` for ``c``. A queued document or pose frame not yet sent is replaced
        by a newer one: a pose delta then goes in full (``full()``), a partial document takes
        the parts of the one it replaces."""
        if c.closed:
            return
        if kind in ("doc", "pose"):
            old = [e for e in c.out if e[0] == kind]
            if old and kind == "pose" and full is not None:
                data = full()
            at = c.out.index(old[-1]) if old else -1
            if kind == "pose" and at >= 0 and all(e[0] == "doc" for e in list(c.out)[at + 1 :]):
                # in its place (before the documents queued after it): nothing it needs follows
                c.out_bytes += len(data) - len(old[-1][1])
                old[-1][1] = data
                c.wake.set()
                return
            for e in old:
                c.out.remove(e)
                c.out_bytes -= len(e[1])
            if old and kind == "doc":
                new = json.loads(data)
                if new.get("partial"):
                    prev = json.loads(old[-1][1])
                    new["doc"] = {**prev["doc"], **new["doc"]}
                    new["partial"] = bool(prev.get("partial"))
                    data = _dumps(new)
        c.out.append([kind, data])
        c.out_bytes += len(data)
        if c.out_bytes > self.limits.outbox_bytes:
            self._drop(c, f"it left more than {self.limits.outbox_bytes >> 20} MiB unread")
            return
        c.wake.set()

    def _doc_parts(self) -> dict:
        """``{field: (source, JSON)}`` of the document JSON's top-level fields; a field's
        source is the state's own object (mesh, keys tuple, pose arrays), so an unchanged
        field is recognised by identity and its JSON is made once."""
        d = self.document
        s = d.state
        sources = {
            "image": str(d.image_path),
            "levels": d.levels,
            "method": s.method,
            "time": s.time,
            "playback": (s.playback, s.keys),  # its frame count follows the keys
            "mesh": s.mesh,
            "pose": (s.points, s.tension, s.normal),
            "keys": s.keys,
            "pins": s.pins,
            "constraints": s.constraints,
        }
        stale = [
            name
            for name, src in sources.items()
            if name not in self._part_cache or not _same(self._part_cache[name][0], src)
        ]
        if stale:  # the keys (the bulk of a long film) are written only when they changed
            whole = "keys" in stale or "playback" in stale
            doc = d.to_json(s if whole else dataclasses.replace(s, keys=()))
            for name in stale:
                self._part_cache[name] = (sources[name], doc[name])
        return {name: self._part_cache[name] for name in sources}

    def _doc_for(self, c: _Client, parts: dict, seq: int) -> str:
        """The ``doc`` message for ``c``: the fields it does not hold yet (``partial``), or
        all of them."""
        held = c.doc_held
        changed = {
            k: v for k, (src, v) in parts.items() if k not in held or not _same(held[k], src)
        }
        c.doc_held = {k: src for k, (src, _) in parts.items()}
        partial = len(changed) < len(parts)
        msg = {**self._doc_message(doc=False), "seq": seq, "doc": changed, "partial": partial}
        return _dumps(msg)

    async def _sender(self, c: _Client) -> None:
        """Send ``c``'s queue in order; a page that reads nothing for the limits'
        ``send_deadline_s`` seconds is disconnected (the others never wait for it)."""
        while not c.closed:
            if not c.out:
                c.wake.clear()
                await c.wake.wait()
                continue
            kind, data = c.out.popleft()
            c.out_bytes -= len(data)
            send = c.ws.send_text(data) if isinstance(data, str) else c.ws.send_bytes(data)
            deadline = self.limits.send_deadline_s
            try:
                await asyncio.wait_for(send, deadline)
            except TimeoutError:
                self._drop(c, f"it read nothing for {deadline:g} s")
                return
            except Exception:  # the connection is gone
                c.closed = True
                return

    def _drop(self, c: _Client, why: str) -> None:
        """Disconnect a page that does not read (its socket is aborted, not closed politely:
        a polite close would wait for it too)."""
        c.closed = True
        c.out.clear()
        c.out_bytes = 0
        self.clients.discard(c)
        print(f"diffffd edit: closed a page's connection: {why}.", file=sys.stderr)
        for conn in list(getattr(self.server_state, "connections", ()) or ()):
            scope = getattr(conn, "scope", None)
            if scope is c.ws.scope or (
                isinstance(scope, dict) and scope.get("client") == c.ws.scope.get("client")
            ):
                transport = getattr(conn, "transport", None)
                if transport is not None:
                    transport.abort()
                return

    async def _send_json(self, c: _Client, obj) -> None:
        self._enqueue(c, "doc" if obj.get("type") == "doc" else "other", _dumps(obj))

    def _broadcast_now(self, obj) -> None:
        text = _dumps(obj)
        kind = "doc" if obj.get("type") == "doc" else "other"
        for c in list(self.clients):
            self._enqueue(c, kind, text)

    async def _broadcast_json(self, obj) -> None:
        self._broadcast_now(obj)

    async def _broadcast_bytes(self, data: bytes) -> None:
        for c in list(self.clients):
            self._enqueue(c, "other", data)

    def _doc_message(self, *, doc: bool = True) -> dict:
        """The ``doc`` message in full (``doc=False``: without its ``doc`` field)."""
        d = self.document
        msg = {
            "type": "doc",
            "version": d.version,
            "undo": len(d.undo_stack),
            "redo": len(d.redo_stack),
            "dirty": d.dirty,
            "output": self.root.show(self.output),
            "root": str(self.root.folder),
            "recovery": self.root.show(self.recovery_found[0]) if self.recovery_found else None,
            "size": [int(d.image.shape[1]), int(d.image.shape[0])],
            "jobs": dict.fromkeys(self.jobs, "running"),
            "job_ids": {name: job.id for name, job in self.jobs.items()},
        }
        if hasattr(d, "parts_json"):  # a puppet: its parts panel, and which picture is shown
            msg["parts"] = d.parts_json()
            msg["picture"] = d.state.active
        if doc:
            msg["doc"] = d.to_json()
        return msg

    def _frames(self, seq: int, state=None, *, hello: bool = False) -> tuple[list[bytes], bool]:
        """``(frames, for everybody)`` of a state: the topology when its surface changed (for
        every client), or for a new client (``hello``); then the pose, as a delta against
        the last pose every client has when few finest vertices moved, else in full (a delta
        leaves in ``self._pose_full`` how to make it in full, for a page that missed one)."""
        d = self.document
        s = d.state if state is None else state
        self._pose_full = None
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
                topology, points = self.topology, s.points
                self._pose_full = lambda: pose_frame(seq, topology, finest, points, ghosts, bases)
        if frame is None:
            frame = pose_frame(seq, self.topology, finest, s.points, ghosts, bases)
        out.append(frame)
        # a new client's full frame is not what the others hold: the next pose goes in full
        self._last_finest = None if (hello and not everybody) else finest
        return out, everybody

    def _publish_now(self, seq: int, *, doc: bool = True, state=None, ws=None) -> None:
        """Queue the document (``doc``) and the frames of a state for every client, or for
        the new client ``ws`` only (a topology change still goes to everybody). Nothing here
        waits for the network: each client's sender drains its own queue."""
        frames, everybody = self._frames(seq, state, hello=ws is not None)
        full = self._pose_full
        targets = list(self.clients) if ws is None else [ws]
        if doc:  # seq: the edit it follows; only the fields a page does not hold yet
            parts = self._doc_parts()
            for c in targets:
                self._enqueue(c, "doc", self._doc_for(c, parts, seq))
        for i, f in enumerate(frames):
            pose = i == len(frames) - 1
            for c in list(self.clients) if everybody else targets:
                self._enqueue(c, "pose" if pose else "other", f, full if pose else None)

    async def _publish(self, seq: int, *, doc: bool = True, state=None, ws=None):
        self._publish_now(seq, doc=doc, state=state, ws=ws)

    def _publish_soon(self, seq: int) -> None:
        with contextlib.suppress(DiffffdError):
            self._publish_now(seq)

    async def handle(self, ws: _Client, op: str, seq: int, f: dict) -> None:
        d = self.document
        if op == "hello":
            async with self.lock:
                await self._publish(seq, ws=ws)
            return
        if op in JOBS:
            await self._start_job(ws, op, seq, f)
            return
        if op == "cancel":
            await self._cancel(ws, seq, f)
            return
        if op == "save":
            await self._save(ws, seq, f)
            return
        if op in ("recover", "discard_recovery"):
            await self._recovery_choice(ws, op, seq)
            return
        if op == "rest_ghosts":
            async with self.lock:
                await self._send_json(ws, rest_ghosts(d))
            return
        if op in ("drag", "tag_drag", "move_points") and ws.drag_ended:
            if f["phase"] != "start":
                return  # the rest of a drag another page's edit ended (the page was told)
            ws.drag_ended = False
        async with self.lock:
            if op == "drag":
                d.drag(f["phase"], f["vertex"], f["x"], f["y"], mode=f["mode"], owner=ws)
                if f["mode"] == "rest" and f["phase"] != "end":
                    return
                await self._publish(seq, doc=f["phase"] == "end")
                return
            if op == "move_points":
                fp = f["phase"]
                move_selection(d, fp, f["vertices"], f["points"], mode=f["mode"], owner=ws)
                if f["mode"] == "rest" and fp != "end":
                    return
                await self._publish(seq, doc=fp == "end")
                return
            if op == "tag_drag":
                d.tag_drag(f["phase"], f["vertex"], f["tension"], f["normal"], owner=ws)
                await self._publish(seq, doc=f["phase"] == "end")
                return
            if op == "scrub":
                state = await asyncio.to_thread(d.pose_at, f["time"])
                await self._publish(seq, doc=False, state=state)
                return
            self._end_drag(ws, "another window changed the document")
            if op == "undo":
                d.undo()
            elif op == "redo":
                d.redo()
            else:
                await asyncio.to_thread(self._edit, op, f)
            await self._publish(seq)
            note, self.net_note = getattr(self, "net_note", None), None
            if note:  # what a net edit left out (an outline's points outside it, ...)
                await self._send_json(ws, {"type": "notice", "seq": seq, "message": note})

    def _edit(self, op: str, f: dict) -> None:
        d = self.document
        if op == "triangulate":
            d.triangulate(f["points"], pin_border=f["pin_border"])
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
        elif op in NET_EDITS:  # remove_triangles, connect, retriangulate, triangulate_outline
            state, note = NET_EDITS[op](d.state, f)
            d.commit(state)
            self.net_note = note
        elif op == "fix_tag":
            d.fix_tag(f["vertex"])
        elif op in PART_OPS:  # a puppet's parts panel (diffffd._editor.puppetdoc)
            part_edit(d, op, f)
        else:  # pragma: no cover (OPS and this switch disagree)
            raise EditorError(f"op {op!r} is not handled.")

    # -- files (read and written outside the lock) ----------------------------------------------
    def _load(self, path: Path):
        """The scene (or mesh) of ``path``, checked against the document's picture (no lock
        held: the document is not touched)."""
        from diffffd._io.meshfile import load_scene_or_mesh

        if hasattr(self.document, "parts_json"):  # a puppet: its 2.0 scenes (a recovery file)
            from diffffd._io.puppetfile import is_puppet_file, load_puppet

            if not is_puppet_file(check_regular(path)):
                raise EditorError(
                    f"{self.root.show(path)} is not a puppet scene (format 2.0); this editor "
                    "edits a puppet: start `diffffd edit FILE` for a one-picture scene."
                )
            return load_puppet(path)
        if path.suffix.lower() != ".json":
            raise EditorError(f"open a .json mesh or scene file; got {self.root.show(path)!r}.")
        scene = load_scene_or_mesh(check_regular(path))
        if (
            scene.image is not None
            and Path(scene.image).resolve() != self.document.image_path.resolve()
        ):
            raise EditorError(
                f"{self.root.show(path)} deforms another picture ({Path(scene.image).name}); "
                f"start `diffffd edit {path}` for it."
            )
        return scene

    def _open(self, path: Path) -> None:
        """Load ``path`` into the document (one undo step; no path confinement: the
        server's own files, e.g. a recovery file)."""
        self.document.load_scene(self._load(Path(path)))

    async def _confirm(self, c: _Client, seq: int, op: str, f: dict, message: str) -> None:
        """Ask the page to confirm (it sends the same message with ``overwrite: true``)."""
        fields = {k: v for k, v in f.items() if isinstance(v, (str, int, float, bool))}
        fields["overwrite"] = True
        await self._send_json(
            c, {"type": "confirm", "seq": seq, "op": op, "fields": fields, "message": message}
        )

    async def _save(self, c: _Client, seq: int, f: dict) -> None:
        d = self.document
        text = f["path"] or str(self.output)
        if Path(text).suffix.lower() != ".json":
            raise EditorError(f"save to a .json scene file; got {text!r}.")
        path, ask = await asyncio.to_thread(
            self.root.for_writing, text, what="scene", overwrite=f["overwrite"]
        )
        shown = self.root.show(path)
        if ask:
            msg = f"{shown} exists and was not written by this editor; overwrite it?"
            await self._confirm(c, seq, "save", f, msg)
            return
        mesh_only = path.name.lower().endswith(".mesh.json")  # the rest mesh alone
        async with self.lock:  # a snapshot; the file is written after the lock is let go
            if d.state.mesh is None:
                raise EditorError("there is no mesh to save yet; make one first.")
            version = d.version
            what = d.settled().mesh if mesh_only else d.scene(d.settled())
        await asyncio.to_thread(self._write, path, what, mesh_only)
        self.root.written.add(path)
        async with self.lock:
            if not mesh_only:
                d.saved_version = max(d.saved_version, version)
                self.output = path
            await self._send_json(c, {"type": "notice", "seq": seq, "message": f"saved {shown}"})
            await self._publish(seq)

    def _write(self, path: Path, what, mesh_only: bool) -> None:
        from diffffd._io.meshfile import save_mesh, save_scene

        if not mesh_only and hasattr(self.document, "parts_json"):  # a puppet: scene 2.0
            from diffffd._io.puppetfile import save_puppet as save_scene
        elif not mesh_only and not os.path.isfile(self.document.image_path):
            raise EditorError(
                f"the picture {self.document.image_path} was moved or deleted, and the scene "
                "names it: put it back before saving (the unsaved work stays in the recovery "
                "file meanwhile)."
            )
        try:
            (save_mesh if mesh_only else save_scene)(path, what)
        except PermissionError:
            raise EditorError(
                f"cannot save {self.root.show(path)}: the folder {self.root.show(path.parent)} "
                "is read-only for this editor; save into another folder under "
                f"{self.root.folder}."
            ) from None
        except OSError as exc:
            raise EditorError(f"cannot save {self.root.show(path)}: {exc.strerror}.") from None

    async def _recovery_choice(self, c: _Client, op: str, seq: int) -> None:
        """``recover``: load the earlier run's file offered (one undo step), write this run's
        recovery, then remove the old file; ``discard_recovery``: remove it unread."""
        if not self.recovery_found:
            raise EditorError("there is no recovery file to restore or discard.")
        path = self.recovery_found[0]
        if op == "recover":
            scene = await asyncio.to_thread(self._load, path)
            async with self.lock:
                self._end_drag(c, "another window restored the unsaved work")
                self.document.load_scene(scene)
            await asyncio.to_thread(self.write_recovery)  # kept here before the old one goes
        await asyncio.to_thread(path.unlink, missing_ok=True)
        self.recovery_found.remove(path)
        word = "restored" if op == "recover" else "discarded"
        async with self.lock:
            await self._send_json(
                c, {"type": "notice", "seq": seq, "message": f"{word} {self.root.show(path)}"}
            )
            await self._publish(seq)

    # -- background jobs (export, fit, auto-mesh, open) -------------------------------------
    async def _cancel(self, c: _Client, seq: int, f: dict) -> None:
        job = self.jobs.get(f["job"])
        if job is None and f["job"] == "mesh_preview":
            return  # the preview ended before its cancel came: nothing to stop
        if job is None:
            raise EditorError(f"there is no {f['job']} running to cancel.")
        if f["id"] and f["id"] != job.id:
            raise EditorError(
                f"job {f['id']} is not running; the {job.name} running is job {job.id}."
            )
        if not f["id"] and job.owner is not c:
            raise EditorError(
                f"the {job.name} running was started in another window; cancel it there "
                f"(or name it: job {job.id})."
            )
        job.cancel.set()
        await self._send_json(c, {"type": "ack", "seq": seq, "job": job.name, "id": job.id})

    async def _start_job(self, ws: _Client, op: str, seq: int, f: dict) -> None:
        running = self.jobs.get(op)
        if running is not None:
            raise EditorError(f"an {op} is already running (job {running.id}).")
        job = _Job(op, next(self._job_ids), ws, seq)
        self.jobs[op] = job  # checked and registered with no await between
        try:
            plan = await asyncio.to_thread(self._plan_job, op, f)
            if isinstance(plan, str):  # an overwrite to confirm
                await self._confirm(ws, seq, op, f, plan)
                self.jobs.pop(op, None)
                return
        except BaseException:
            self.jobs.pop(op, None)
            raise
        state = self.document.settled()  # the snapshot the job works on
        loop = asyncio.get_running_loop()

        def progress(done: int, total: int, message: str = "") -> None:
            # (from the job's thread) queued in order, before the job's result; a cancel
            # request stops the job here
            if job.cancel.is_set():
                raise _Cancelled(op)
            msg = {
                "type": "progress",
                "job": op,
                "id": job.id,
                "seq": seq,
                "done": done,
                "total": total,
                "message": message,
            }
            with contextlib.suppress(RuntimeError):  # a closed loop: the job goes on
                loop.call_soon_threadsafe(self._broadcast_now, msg)

        await self._send_json(ws, {"type": "ack", "seq": seq, "job": op, "id": job.id})
        asyncio.ensure_future(self._run_job(job, state, f, plan, progress))

    async def _run_job(self, job: _Job, state, f: dict, plan, progress) -> None:
        op, seq = job.name, job.seq
        try:
            work = {
                "export": self._export,
                "fit": self._fit,
                "auto_mesh": self._auto_mesh,
                "open": self._open_job,
                "mesh_preview": lambda state, f, plan, progress: mesh_preview(self.document, f),
            }[op]
            if op == "auto_mesh":  # in a worker process: a cancel stops it midway
                result = await asyncio.to_thread(work, state, f, plan, progress, job.cancel)
            else:
                result = await asyncio.to_thread(work, state, f, plan, progress)
            if job.cancel.is_set():
                raise _Cancelled(op)
            if op == "mesh_preview":  # to the page that asked; the document is not changed
                await self._send_json(job.owner, preview_message(result, seq))
                return
            if op == "export":
                message = result
            else:
                async with self.lock:
                    message = self._apply(op, state, result)
                    await self._publish(seq)
            done = {"type": "done", "job": op, "seq": seq, "message": message}
            if op == "fit":  # its success and FitWarnings, in plain words
                done = fit_done(result, seq)
            await self._broadcast_json(done)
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
                    "message": f"{op} failed: {self._readable(exc)}",
                }  # fmt: skip
            )
        finally:
            if self.jobs.get(op) is job:
                del self.jobs[op]

    def _readable(self, exc: BaseException) -> str:
        """:func:`~diffffd._editor.document.readable` with a file named as the page shows it
        (relative to the root; only its name when it lies outside the root)."""
        return readable(exc, show=self._show_name)

    def _show_name(self, name) -> str:
        p = Path(os.fsdecode(name))
        if not p.is_absolute():
            return p.as_posix()
        try:
            return p.relative_to(self.root.folder).as_posix()
        except ValueError:
            return p.name

    def _plan_job(self, op: str, f: dict):
        """Check a job's paths and limits before it starts (a thread: stat may block): the
        paths it uses, or a question (str) to confirm."""
        if op in ("auto_mesh", "mesh_preview") and f["n_points"] > MAX_AUTO_MESH_POINTS:
            raise EditorError(
                f"auto-mesh makes at most {MAX_AUTO_MESH_POINTS} control points in the editor "
                f"(asked for {f['n_points']}): a denser net makes every drag slow. Mesh with "
                "`diffffd mesh IMAGE -o MESH.json --points N` and open that file instead."
            )
        if op == "open":
            return self.root.for_reading(f["path"], what="mesh or scene")
        if op == "fit":
            return self.root.for_reading(f["target"], what="picture") if f["target"] else None
        if op == "export":
            if Path(str(f["path"]).strip()).suffix.lower() == ".glb":  # glTF: one file
                out, ask = self.root.for_writing(f["path"], what="export", overwrite=f["overwrite"])
                frames, new = None, False
            else:
                from diffffd._io.film import output_kind

                kind = output_kind(f["path"])
                out, frames, new, ask = self.root.check_export(
                    f["path"], kind=kind, overwrite=f["overwrite"]
                )
            if ask:
                return (
                    f"{self.root.show(out)} exists and was not written by this editor; replace it?"
                )
            return out, frames, new
        return None

    def _apply(self, op: str, state, result) -> str:
        """Apply a finished job's result to the document as one undoable edit (the lock held)."""
        d = self.document
        self._end_drag(None, f"the {op.replace('_', '-')} finished and changed the document")
        if op == "fit":
            if d.state.mesh is not state.mesh:
                raise EditorError("the mesh changed while the fit ran; its result was dropped.")
            d.set_pose(result.points, result.tension, result.normal)
            return "fit applied as the pose"
        if op == "auto_mesh":
            d.commit(rest_state(result, method=d.state.method, playback=d.state.playback))
            return f"auto-mesh made {result.n_points} control points"
        d.load_scene(result)  # open
        return "opened"

    def _auto_mesh(self, state, f: dict, plan, progress, cancel: threading.Event):
        """Mesh as ``diffffd mesh`` does, in a thread, or (a large cut-out with the default
        outline) in a worker process, stopped as soon as the job is cancelled."""
        from diffffd._commands.mesh import meshes_whole

        d = self.document
        progress(0, 1, f"meshing about {f['n_points']} points")
        whole = {"auto": None, "whole": True, "object": False}[f["whole"]]
        default_outline = f["threshold"] is None and not f["dark"]
        large = f["n_points"] >= self.limits.worker_mesh_points
        if large and default_outline and not meshes_whole(d.image, whole, f["pin_border"]):
            mesh = d.auto_mesh_stoppable(
                n_points=f["n_points"],
                pin_border=f["pin_border"],
                cancel=cancel,
                poll_s=self.limits.job_poll_s,
            )
            if mesh is None:
                raise _Cancelled("auto_mesh")
        else:
            mesh = d.meshed(
                n_points=f["n_points"],
                pin_border=f["pin_border"],
                whole=whole,
                threshold=f["threshold"],
                dark=f["dark"],
            )
        d.surface(mesh)  # built here, outside the lock
        progress(1, 1, "meshed")
        return mesh

    def _open_job(self, state, f: dict, plan, progress):
        progress(0, 1, f"reading {self.root.show(plan)}")
        scene = self._load(plan)
        if not hasattr(scene, "mesh"):  # a puppet
            return scene
        self.document.surface(scene.mesh)
        return scene

    def _export(self, state, f: dict, plan, progress) -> str:
        """Write the keyed film by the job ``diffffd animate`` runs (the command layer's
        :func:`~diffffd._commands.film.write_scene_animation`): the document's scene, played by
        its playback (at the fps asked for, if any: the film keeps its length); a ``.glb``
        path bakes the glTF film (``diffffd export``). A cancelled or failed export removes the
        frames it wrote (and the frames folder it made)."""
        from diffffd._commands.film import keys_past_film, playback_with, write_scene_animation
        from diffffd._scene import playback_times

        out, frames, new = plan
        if hasattr(self.document, "parts_json"):  # a puppet: diffffd animate's film writer
            return self._export_puppet(state, f, plan, progress)
        scene = self.document.scene(state)  # with the document's playback
        playback = playback_with(scene, **({} if f["fps"] is None else {"fps": f["fps"]}))
        keys = self.document.keyframes(state)  # refuses a scene without keys before any work
        total = len(playback_times(keys, playback))
        progress(0, total, "rendering")
        if frames is None:  # a glTF film (diffffd export), written atomically
            from diffffd._commands.export import write_scene_gltf

            done = write_scene_gltf(
                out,
                scene,
                image=self.document.image,
                playback=playback,
                on_frame=lambda i: progress(i + 1, total, "baking"),
            )
            self.root.written.add(out)
            shown = self.root.show(done.path)
            return f"wrote {shown}: {done.n_frames} frames at {playback.fps:g} fps (glTF)"
        try:
            result = write_scene_animation(
                out,
                scene,
                image=self.document.image,
                playback=playback,
                progress=False,
                on_frame=lambda i: progress(i + 1, total, "rendering"),
            )
        except BaseException:
            _remove_frames(frames, remove_folder=new)
            raise
        self.root.written.add(out)
        note = keys_past_film(keys, playback)
        said = (
            f"wrote {self.root.show(result.path)}: {result.n_frames} frames at {playback.fps:g} fps"
        )
        return said + (f"; note: {note}" if note else "")

    def _export_puppet(self, state, f: dict, plan, progress) -> str:
        """A puppet's film, by the job ``diffffd animate`` runs on its saved scene 2.0
        (:func:`~diffffd._commands.puppet.write_puppet_animation`)."""
        from diffffd._commands.puppet import write_puppet_animation
        from diffffd._puppet import puppet_times
        from diffffd._scene import Playback

        out, frames, new = plan
        if frames is None:
            raise EditorError("a puppet exports as a film (.gif, .mp4, frames/); not as glTF.")
        puppet = self.document.scene(state)
        pb = puppet.playback or Playback()
        if f["fps"] is not None:
            pb = dataclasses.replace(pb, fps=f["fps"])
        total = len(puppet_times(puppet, pb))
        progress(0, total, "rendering")
        try:
            result = write_puppet_animation(
                out,
                puppet,
                playback=pb,
                progress=False,
                on_frame=lambda i: progress(i + 1, total, "rendering"),
            )
        except BaseException:
            _remove_frames(frames, remove_folder=new)
            raise
        self.root.written.add(out)
        return f"wrote {self.root.show(result.path)}: {result.n_frames} frames at {pb.fps:g} fps"

    def _fit(self, state, f: dict, plan, progress):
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
            str(plan) if plan is not None else None,
            landmarks=landmarks,
            settings=FitSettings(max_steps=f["max_steps"]),
            progress=progress,  # per pyramid level; raises when cancelled
            pinned={p: state.points[p] for p in state.pins},  # pins hold (constraints)
        )
        if not f["target"]:
            progress(1, 1, res.message)
        return res


#: Control points auto-mesh makes at most in the editor (more: ``diffffd mesh``).
MAX_AUTO_MESH_POINTS = 5000


def _same(a, b) -> bool:
    """Same source of a document field: the same objects (arrays, meshes, key tuples), or
    equal plain values."""
    if isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b):
        return all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a is b or (_plain(a) and _plain(b) and a == b)


def _plain(v) -> bool:
    return isinstance(v, (str, int, float, type(None)))


def _dumps(obj) -> str:
    return json.dumps(obj, allow_nan=False)


def _remove_frames(folder: Path, *, remove_folder: bool) -> None:
    """Remove an export's frame PNGs and manifest from ``folder`` (and the folder, if the
    export made it and nothing else is left)."""
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if p.is_file() and (re.fullmatch(r"frame_\d+\.png", p.name) or p.name == "manifest.json"):
            p.unlink(missing_ok=True)
    if remove_folder:
        with contextlib.suppress(OSError):
            folder.rmdir()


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
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise DiffffdError(
                f"port {port} on {host} is already in use (another program, or another "
                "diffffd edit); choose another with --port N, or --port 0 for a free one."
            ) from None
        if exc.errno == errno.EACCES:
            raise DiffffdError(
                f"port {port} needs administrator rights; choose one above 1023 with --port N."
            ) from None
        raise DiffffdError(f"cannot serve on {host}:{port}: {exc.strerror}.") from None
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


def _server(app: EditorApp):
    """A uvicorn server whose signals follow the editor: the first Ctrl-C (or SIGTERM) stops
    the jobs, keeps the unsaved work in the recovery file and shuts down; the second exits at
    once."""
    import uvicorn

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame):
            if self.should_exit:
                print("diffffd edit: stopped at once (second interrupt).", file=sys.stderr)
                os._exit(130)
            super().handle_exit(sig, frame)
            app.request_shutdown()

    server = Server(_config(app))
    app.server_state = server.server_state
    app.server = server
    return server


def serve(app: EditorApp, *, host: str = "127.0.0.1", port: int = 0, open_browser: bool = True):
    """Serve ``app`` until Ctrl-C; prints the URL (with the token) as the first stdout line."""

    sock = _bind(host, port)
    app.port = sock.getsockname()[1]
    shown = socket.gethostname() if host in ("0.0.0.0", "::") else host
    url = _url(shown, app.port, app.token)
    print(url, flush=True)
    if open_browser:
        import webbrowser

        threading.Timer(0.3, webbrowser.open, (url,)).start()
    server = _server(app)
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

    sock = _bind(host, port)
    app.port = sock.getsockname()[1]
    server = _server(app)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)

    def stop():
        server.should_exit = True
        thread.join(timeout=10)

    return _url(host, app.port, app.token), stop
