"""The editor in a real browser (Debian's chromium through Playwright, WebGL2 on SwiftShader),
driven by real mouse and keyboard events: what the canvas shows is compared with
``diffffd.render`` of the document's pose, slits, undo/redo, files, keys and GIF export, and
hostile requests while the page keeps working. No console errors in any test."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence
from scipy import ndimage
from zoo import textured_disk

import diffffd
from diffffd._editor.document import Document
from diffffd._editor.server import EditorApp, start_in_thread

CHROMIUM = shutil.which("chromium")
if CHROMIUM is None and not os.environ.get("CI"):
    pytest.skip(
        "Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True
    )

playwright_api = pytest.importorskip("playwright.sync_api")

ARGS = [
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
SIZE = 128


def disk_image(size: int = SIZE) -> np.ndarray:
    return textured_disk(size)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("editor-browser")


@pytest.fixture(scope="module")
def server(folder):
    path = folder / "disk.png"
    diffffd.write_image(path, disk_image())
    doc = Document(image=diffffd.read_image(path), image_path=path.resolve(), levels=2)
    app = EditorApp(doc, output=folder / "disk.scene.json", recovery=folder / "disk.recovery.json")
    url, stop = start_in_thread(app)
    yield app, url
    stop()


@pytest.fixture(scope="module")
def browser():
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield b
        b.close()


@contextlib.contextmanager
def editor_session(app, *, ready: str = "window.__diffffd.version >= 0"):
    """A browser page on a fresh server of ``app`` (an :class:`Editor`), until the page's
    ``ready`` expression holds; at the end no console errors, and the browser and server
    stop. For modules that need an editor of their own (one browser each)."""
    url, stop = start_in_thread(app)
    try:
        with playwright_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
            ctx = browser.new_context(viewport={"width": 1100, "height": 800}, bypass_csp=True)
            ed = Editor(ctx.new_page(), app)
            ed.page.goto(url)
            ed.page.wait_for_function(f"window.__diffffd && {ready}", timeout=60_000)
            yield ed
            ed.no_console_errors()
            browser.close()
    finally:
        stop()


class Editor:
    """The page with helpers that map image pixels to screen points."""

    def __init__(self, page, app):
        self.page = page
        self.app = app
        self.console: list[str] = []
        page.on("console", lambda m: m.type == "error" and self.console.append(m.text))
        page.on("pageerror", lambda e: self.console.append(str(e)))

    def doc(self) -> dict:
        return self.app.document.to_json()

    def version(self) -> int:
        return self.page.evaluate("window.__diffffd.version")

    def wait_version(self, after: int, timeout: float = 60_000):
        self.page.wait_for_function(f"window.__diffffd.version > {after}", timeout=timeout)

    def wait_idle(self):
        """Until the server has no pending work and the page has drawn its last frame."""
        v = self.app.document.version
        self.page.wait_for_function(f"window.__diffffd.version >= {v}", timeout=60_000)

    def screen(self, x: float, y: float) -> tuple[float, float]:
        box = self.page.locator("#overlay").bounding_box()
        return (
            box["x"] + (x + 0.5) / SIZE * box["width"],
            box["y"] + (y + 0.5) / SIZE * box["height"],
        )

    def auto_mesh(self, n_points: int):
        """Auto-mesh the picture with ``n_points`` points (the Net panel's button)."""
        before = self.version()
        self.page.fill("#n-points", str(n_points))
        self.page.click("#auto-mesh")
        self.wait_version(before)

    def set_key(self, time: float):
        """Key the current pose at ``time`` (the time field, then K)."""
        self.page.fill("#time", f"{time:g}")
        self.page.locator("#overlay").focus()
        before = self.version()
        self.page.keyboard.press("k")
        self.wait_version(before)

    def drag_vertex(self, v: int, dx: float, dy: float, steps: int = 6):
        """Drag control vertex ``v`` of the current pose by ``(dx, dy)`` and wait for it."""
        p = self.doc()["pose"]["points"][v]
        before = self.version()
        self.drag(p, (p[0] + dx, p[1] + dy), steps=steps)
        self.wait_version(before)

    def click(self, x: float, y: float):
        self.page.mouse.click(*self.screen(x, y))

    def drag(self, p, q, steps: int = 6):
        m = self.page.mouse
        m.move(*self.screen(*p))
        m.down()
        for s in range(1, steps + 1):
            t = s / steps
            m.move(*self.screen(p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        m.up()

    def canvas(self) -> np.ndarray:
        url = self.page.evaluate("document.getElementById('gl').toDataURL('image/png')")
        data = base64.b64decode(url.split(",", 1)[1])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.float64) / 255.0

    def shown(self) -> np.ndarray:
        """The canvas once the page has drawn the document's current pose."""
        self.wait_idle()
        self.page.wait_for_timeout(100)
        return self.canvas()

    def no_console_errors(self):
        assert self.console == [], self.console


@pytest.fixture(scope="module")
def editor(server, browser):
    app, url = server
    ctx = browser.new_context(viewport={"width": 1100, "height": 800}, bypass_csp=True)
    page = ctx.new_page()
    ed = Editor(page, app)
    page.goto(url)
    page.wait_for_function("window.__diffffd && window.__diffffd.version >= 0", timeout=60_000)
    yield ed
    ed.no_console_errors()
    ctx.close()


def reference(app) -> tuple[np.ndarray, np.ndarray]:
    """``(diffffd.render of the document's pose, mask of pixels well inside the object)``."""
    doc = app.document
    s = doc.state
    surface = doc.surface()
    pos = surface.evaluate(s.points, tension=s.tension, normal=s.normal)
    out = np.asarray(diffffd.render(surface, pos, doc.image, background=-1.0))
    covered = (out >= 0).all(axis=-1)  # the background (-1) shows where nothing covers
    inside = ndimage.binary_erosion(covered, iterations=2)
    return out, inside


def covered_pixels(positions: np.ndarray, triangles: np.ndarray, shape) -> np.ndarray:
    """Pixel centres inside any of ``triangles`` at ``positions`` (a plain NumPy test)."""
    h, w = shape
    mask = np.zeros((h, w), dtype=bool)
    for t in triangles:
        p = positions[t]
        x0, y0 = np.floor(p.min(axis=0)).astype(int)
        x1, y1 = np.ceil(p.max(axis=0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
        if x1 < x0 or y1 < y0:
            continue
        yy, xx = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        q = np.stack([xx, yy], axis=-1).astype(np.float64)
        sides = []
        for i in range(3):
            a, b = p[i], p[(i + 1) % 3]
            sides.append((b[0] - a[0]) * (q[..., 1] - a[1]) - (b[1] - a[1]) * (q[..., 0] - a[0]))
        sides = np.stack(sides)
        inside = (sides >= 0).all(axis=0) | (sides <= 0).all(axis=0)
        mask[y0 : y1 + 1, x0 : x1 + 1] |= inside
    return mask


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    return 10 * np.log10(1.0 / max(mse, 1e-12))


def interior_vertices(doc: dict) -> list[int]:
    tagged = {t["vertex"] for t in doc["mesh"]["interpolating"]}
    pts = np.array(doc["mesh"]["points"])
    c = pts.mean(axis=0)
    order = np.argsort(((pts - c) ** 2).sum(axis=1))
    return [int(v) for v in order if int(v) not in tagged]


def test_auto_mesh_then_drag_matches_render(editor):
    page = editor.page
    editor.auto_mesh(40)
    doc = editor.doc()
    assert doc["mesh"] is not None and len(doc["mesh"]["points"]) > 20
    # the rest pose reproduces the picture inside the object
    shown = editor.shown()
    want, inside = reference(editor.app)
    assert inside.sum() > 2000
    assert psnr(shown, want, inside) >= 30
    # drag an interior point with the mouse
    v = interior_vertices(doc)[0]
    p = doc["pose"]["points"][v]
    before = editor.version()
    editor.drag(p, (p[0] + 7, p[1] - 5))
    editor.wait_version(before)
    after = editor.doc()["pose"]["points"][v]
    assert abs(after[0] - (p[0] + 7)) < 0.5 and abs(after[1] - (p[1] - 5)) < 0.5
    assert page.evaluate("window.__diffffd.deltas") > 0  # moves went as delta frames
    shown = editor.shown()
    want, inside = reference(editor.app)
    assert psnr(shown, want, inside) >= 30
    assert not np.allclose(shown, editor.canvas() * 0)  # something is drawn
    editor.no_console_errors()


def test_undo_redo_restore_the_exact_document(editor):
    page = editor.page
    snapshots = [json.dumps(editor.doc())]
    order = interior_vertices(editor.doc())
    for i, v in enumerate(order[1:4]):
        p = editor.doc()["pose"]["points"][v]
        before = editor.version()
        editor.drag(p, (p[0] + 3 + i, p[1] + 2))
        editor.wait_version(before)
        snapshots.append(json.dumps(editor.doc()))
    page.locator("#overlay").focus()
    for want in reversed(snapshots[:-1]):
        before = editor.version()
        page.keyboard.press("Control+z")
        editor.wait_version(before)
        assert json.dumps(editor.doc()) == want
    for want in snapshots[1:]:
        before = editor.version()
        page.keyboard.press("Control+Shift+z")
        editor.wait_version(before)
        assert json.dumps(editor.doc()) == want
    shown = editor.shown()
    ref, inside = reference(editor.app)
    assert psnr(shown, ref, inside) >= 30
    editor.no_console_errors()


def test_save_then_open_gives_the_same_json(editor, folder):
    page = editor.page
    target = folder / "saved.json"
    page.fill("#file-path", str(target))
    page.locator("#overlay").focus()
    n = len(page.evaluate("window.__diffffd.notices"))
    page.keyboard.press("Control+s")
    page.wait_for_function(f"window.__diffffd.notices.length > {n}", timeout=30_000)
    saved = editor.doc()
    assert target.exists() and diffffd.load_scene(target).mesh.n_points == len(
        saved["mesh"]["points"]
    )
    # change something, then open the saved file again
    v = interior_vertices(saved)[5]
    p = saved["pose"]["points"][v]
    before = editor.version()
    editor.drag(p, (p[0] - 4, p[1]))
    editor.wait_version(before)
    assert editor.doc() != saved
    before = editor.version()
    page.click("#open")
    editor.wait_version(before)
    assert editor.doc() == saved
    editor.no_console_errors()


def test_tag_tension_and_normal_match_render(editor):
    page = editor.page
    doc = editor.doc()
    v = interior_vertices(doc)[2]
    p = doc["pose"]["points"][v]
    page.locator("#overlay").focus()
    page.keyboard.press("t")
    before = editor.version()
    editor.click(*p)
    editor.wait_version(before)
    doc = editor.doc()
    assert v in [t["vertex"] for t in doc["mesh"]["interpolating"]]
    page.keyboard.press("v")
    editor.click(*p)  # select it (a click is a drag that does not move)
    editor.wait_idle()
    page.wait_for_function("window.__diffffd.handle() !== null", timeout=30_000)
    h = page.evaluate("(() => { const h = window.__diffffd.handle(); return [h.p, h.knob]; })()")
    (px, py), (kx, ky) = h
    # turn the handle by ~30 degrees and stretch it by 1.4 (tension 1/1.4)
    ang = np.arctan2(ky - py, kx - px) + np.pi / 6
    r = 1.4 * np.hypot(kx - px, ky - py)
    before = editor.version()
    editor.drag((kx, ky), (px + r * np.cos(ang), py + r * np.sin(ang)), steps=8)
    editor.wait_version(before)
    j = [t["vertex"] for t in editor.doc()["mesh"]["interpolating"]].index(v)
    pose = editor.doc()["pose"]
    assert abs(pose["normal"][j] - np.pi / 6) < 0.1
    assert abs(pose["tension"][j] - 1 / 1.4) < 0.1
    shown = editor.shown()
    want, inside = reference(editor.app)
    assert psnr(shown, want, inside) >= 30
    # numeric fields
    page.fill("#tension", "1.7")
    page.fill("#normal", "-0.4")
    before = editor.version()
    page.click("#apply-tag")
    editor.wait_version(before)
    pose = editor.doc()["pose"]
    assert pose["tension"][j] == 1.7 and pose["normal"][j] == -0.4
    shown = editor.shown()
    want, inside = reference(editor.app)
    assert psnr(shown, want, inside) >= 30
    editor.no_console_errors()


def _inward_path(doc: dict, length: int = 3) -> list[int]:
    """A border vertex and ``length`` interior vertices walking towards the middle."""
    mesh = doc["mesh"]
    pts = np.array(mesh["points"])
    tri = np.array(mesh["triangles"])
    c = pts.mean(axis=0)
    nbrs: dict[int, set[int]] = {}
    edges: dict[tuple[int, int], int] = {}
    for a, b, d in tri:
        for u, w in ((a, b), (b, d), (d, a)):
            nbrs.setdefault(int(u), set()).add(int(w))
            nbrs.setdefault(int(w), set()).add(int(u))
            key = (min(u, w), max(u, w))
            edges[key] = edges.get(key, 0) + 1
    border = {v for e, k in edges.items() if k == 1 for v in e}
    start = min(border, key=lambda v: pts[v][1])  # the top of the disk
    path = [start]
    for _ in range(length):
        here = path[-1]
        options = [w for w in nbrs[here] if w not in border and w not in path]
        path.append(min(options, key=lambda w: ((pts[w] - c) ** 2).sum()))
    return path


def test_slit_moving_one_side_leaves_the_other_unchanged(editor):
    page = editor.page
    doc = editor.doc()
    page.locator("#overlay").focus()
    page.keyboard.press("r")
    page.keyboard.press("c")
    path = _inward_path(doc)
    n_old = len(doc["mesh"]["points"])
    for v in path:
        editor.click(*doc["mesh"]["points"][v])
    before = editor.version()
    page.keyboard.press("Enter")
    editor.wait_version(before)
    cut = editor.doc()
    assert len(cut["mesh"]["points"]) > n_old  # the slit duplicated its vertices
    page.keyboard.press("p")
    page.keyboard.press("v")
    before_img = editor.shown()
    app = editor.app
    surface = app.document.surface()
    pos0 = np.asarray(app.document.positions())
    # drag the left-side copy of the first interior slit vertex away from the slit
    v = path[1]
    p = cut["pose"]["points"][v]
    q = cut["pose"]["points"][path[2]]
    d = np.array(q) - np.array(p)
    away = np.array([d[1], -d[0]]) / np.hypot(*d) * 5  # left of the walk (y down)
    before = editor.version()
    editor.drag(p, (p[0] + away[0], p[1] + away[1]))
    editor.wait_version(before)
    after_img = editor.shown()
    pos1 = np.asarray(app.document.positions())
    # the right side: control faces using a copy made by the cut
    tri = np.array(cut["mesh"]["triangles"])
    right = np.flatnonzero((tri >= n_old).any(axis=1))
    assert right.size
    finest_right = np.isin(surface.face_parent, right)
    assert np.array_equal(
        pos0[surface.triangles[finest_right]], pos1[surface.triangles[finest_right]]
    )
    mask = covered_pixels(pos0, surface.triangles[finest_right], (SIZE, SIZE))
    mask = ndimage.binary_erosion(mask, iterations=1)
    assert mask.sum() > 30
    np.testing.assert_array_equal(after_img[mask], before_img[mask])
    assert np.abs(after_img - before_img).max() > 0.1  # the left side did move
    want, inside = reference(app)
    assert psnr(after_img, want, inside) >= 30
    editor.no_console_errors()


def test_keys_export_equals_diffffd_animate(editor, folder):
    from diffffd._cli import main

    page = editor.page
    page.locator("#overlay").focus()
    editor.set_key(0)
    v = interior_vertices(editor.doc())[3]
    editor.drag_vertex(v, 6, 6)
    editor.set_key(1)
    editor.drag_vertex(v, 6, -6)
    editor.set_key(2)
    assert [k["time"] for k in editor.doc()["keys"]] == [0.0, 1.0, 2.0]
    # the key just set is selected; make the first key's segment linear, the others cubic
    assert "active" in page.get_attribute("#keys button >> nth=2", "class")
    assert page.is_enabled("#key-method")
    before = editor.version()
    page.click("#keys button >> nth=0")
    editor.wait_version(before)
    assert "active" in page.get_attribute("#keys button >> nth=0", "class")
    assert page.input_value("#key-method") == "cubic"
    before = editor.version()
    page.select_option("#key-method", "linear")
    editor.wait_version(before)
    assert [k["method"] for k in editor.doc()["keys"]] == ["linear", "cubic", "cubic"]
    assert page.text_content("#keys button >> nth=0").endswith("/")
    mixed = editor.app.document.keyframes()
    cubic = diffffd.Keyframes(mixed.mesh, mixed.keys, method="cubic", methods=["cubic"] * 3)
    assert np.abs(mixed(0.5).points - cubic(0.5).points).max() > 0.1  # the choice matters
    # scrub, then export
    page.locator("#scrub").fill("0.5")
    gif = folder / "editor.gif"
    page.fill("#export-path", str(gif))
    page.fill("#fps", "2")
    n = len(page.evaluate("window.__diffffd.done"))
    page.click("#export")
    page.wait_for_function(f"window.__diffffd.done.length > {n}", timeout=120_000)
    assert page.evaluate("document.getElementById('export-progress').value") == 5
    scene = folder / "keys.json"
    page.fill("#file-path", str(scene))
    page.click("#save")
    page.wait_for_function("window.__diffffd.notices.some(m => m.includes('keys.json'))")
    other = folder / "animate.gif"  # the scene's own methods: no --method
    assert main(["animate", str(scene), "-o", str(other), "--fps", "2", "--no-progress"]) == 0
    a = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(gif))]
    b = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(other))]
    assert len(a) == len(b) == 5
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa, fb)
    # play (Space) draws interpolated frames; Space again stops at the shown time
    page.locator("#overlay").focus()
    frames = page.evaluate("window.__diffffd.frames")
    page.keyboard.press(" ")
    page.wait_for_function(f"window.__diffffd.frames > {frames + 3}", timeout=60_000)
    before = editor.version()
    page.keyboard.press(" ")
    editor.wait_version(before)
    t = page.evaluate("window.__diffffd.S.time")
    assert 0 < t < 2
    want = app_pose_at(editor.app, t)
    np.testing.assert_allclose(editor.doc()["pose"]["points"], want, atol=1e-9)
    # a fit to a picture fills its progress bar level by level, then applies the pose
    target = folder / "target.png"
    diffffd.write_image(target, np.roll(disk_image(), (2, 3), axis=(0, 1)))
    page.fill("#fit-target", str(target))
    page.fill("#fit-steps", "6")
    n = len(page.evaluate("window.__diffffd.done"))
    before = editor.version()
    page.click("#fit")
    page.wait_for_function(f"window.__diffffd.done.length > {n}", timeout=120_000)
    editor.wait_version(before)
    bar = page.evaluate("[document.getElementById('fit-progress').value, "
                        "document.getElementById('fit-progress').max]")  # fmt: skip
    assert bar == [3, 3]
    assert page.is_hidden("#fit-cancel")
    before = editor.version()
    page.click("#undo")
    editor.wait_version(before)
    editor.no_console_errors()


def app_pose_at(app, t: float) -> np.ndarray:
    return np.asarray(app.document.keyframes()(t).points)


def _flippable_edge(doc: dict):
    mesh = diffffd.ControlMesh(
        doc["mesh"]["points"], doc["mesh"]["triangles"], layers=doc["mesh"]["layers"]
    )
    tri = mesh.triangles
    count: dict[tuple[int, int], int] = {}
    for t in tri:
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            key = (int(min(a, b)), int(max(a, b)))
            count[key] = count.get(key, 0) + 1
    for e, k in sorted(count.items()):
        if k == 2:
            try:
                return e, diffffd.flip_edge(mesh, e)
            except diffffd.MeshError:
                continue
    raise AssertionError("no flippable edge")


def test_net_tools_add_remove_flip_layer_points(editor):
    page = editor.page
    page.locator("#overlay").focus()
    page.keyboard.press("r")
    doc = editor.doc()
    pts = np.array(doc["mesh"]["points"])
    tri = np.array(doc["mesh"]["triangles"])
    n = len(pts)
    # add a point at the centroid of the largest triangle, then remove it again
    e1, e2 = pts[tri[:, 1]] - pts[tri[:, 0]], pts[tri[:, 2]] - pts[tri[:, 0]]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    c = pts[tri[int(np.argmax(area))]].mean(axis=0)
    page.keyboard.press("a")
    before = editor.version()
    editor.click(*c)
    editor.wait_version(before)
    doc = editor.doc()
    assert len(doc["mesh"]["points"]) == n + 1
    np.testing.assert_allclose(doc["mesh"]["points"][n], c, atol=0.5)
    assert len(doc["pose"]["points"]) == n + 1
    page.keyboard.press("x")
    before = editor.version()
    editor.click(*doc["mesh"]["points"][n])
    editor.wait_version(before)
    assert len(editor.doc()["mesh"]["points"]) == n
    # flip an edge by clicking its middle
    (a, b), want = _flippable_edge(editor.doc())
    mid = (np.array(editor.doc()["mesh"]["points"][a]) + editor.doc()["mesh"]["points"][b]) / 2
    page.keyboard.press("f")
    before = editor.version()
    editor.click(*mid)
    editor.wait_version(before)
    assert editor.doc()["mesh"]["triangles"] == want.triangles.tolist()
    # move the clicked part to layer 2
    page.keyboard.press("l")
    page.fill("#layer", "2")
    page.locator("#overlay").focus()
    t0 = np.array(editor.doc()["mesh"]["points"])[editor.doc()["mesh"]["triangles"][0]].mean(axis=0)
    before = editor.version()
    editor.click(*t0)
    editor.wait_version(before)
    assert 2 in editor.doc()["mesh"]["layers"]
    # click points and triangulate (Delaunay), then undo back to the net
    kept = editor.doc()
    page.keyboard.press("d")
    for q in [(30, 30), (100, 30), (100, 100), (30, 100), (64, 60)]:
        editor.click(*q)
    before = editor.version()
    page.keyboard.press("Enter")
    editor.wait_version(before)
    made = editor.doc()["mesh"]
    assert len(made["points"]) == 5 and len(made["triangles"]) == 4
    before = editor.version()
    page.keyboard.press("Control+z")
    editor.wait_version(before)
    assert editor.doc() == kept
    page.keyboard.press("p")
    page.keyboard.press("v")
    editor.no_console_errors()


def test_hostile_requests_are_refused_while_the_page_works(editor):
    import httpx
    import websockets.sync.client as wsc

    app = editor.app
    base = f"http://127.0.0.1:{app.port}"
    with httpx.Client() as c:
        assert c.get(base + "/").status_code == 403
        assert c.get(base + "/?token=x").status_code == 403
        assert (
            c.get(f"{base}/?token={app.token}", headers={"Host": "rebind.example"}).status_code
            == 403
        )
        assert c.get(f"{base}/static/%2e%2e/server.py?token={app.token}").status_code == 404
    ws_url = f"ws://127.0.0.1:{app.port}/ws?token={app.token}"
    with pytest.raises(Exception):  # noqa: B017
        with wsc.connect(ws_url, origin="http://evil.example", open_timeout=5):
            pass
    before = json.dumps(editor.doc())
    with wsc.connect(ws_url, origin=base, max_size=None) as ws:
        for text in [
            "nope",
            '{"op": "flip_edge", "a": 0, "b": 0}',
            "{" * 100000,
            '{"op": "undo", "pad": "' + "x" * (1 << 21) + '"}',
        ]:
            ws.send(text)
            while True:
                m = ws.recv(timeout=30)
                if isinstance(m, str) and json.loads(m)["type"] == "error":
                    break
    assert json.dumps(editor.doc()) == before
    # the page still works: a drag is drawn and matches the renderer
    editor.drag_vertex(interior_vertices(editor.doc())[4], -3, 4)
    shown = editor.shown()
    want, inside = reference(app)
    assert psnr(shown, want, inside) >= 30
    editor.no_console_errors()


def test_a_drag_another_window_ends_is_told_on_the_page(editor):
    """The page drags (mouse down, moves); another window edits: the page says so in the
    editor's words, forgets its drag (the mouse-up moves nothing) and the point is back."""
    import websockets.sync.client as wsc

    app, page = editor.app, editor.page
    doc = editor.doc()
    v = interior_vertices(doc)[3]
    p = doc["pose"]["points"][v]
    n_undo = len(app.document.undo_stack)
    m = page.mouse
    m.move(*editor.screen(*p))
    m.down()
    for s in range(1, 5):
        m.move(*editor.screen(p[0] + s, p[1]))
    page.wait_for_function("window.__diffffd.S.drag && window.__diffffd.S.drag.moved")
    deadline = time.monotonic() + 60
    while not (app.document.dragging and app.document.state.points[v][0] != p[0]):
        assert time.monotonic() < deadline, "the page's drag did not reach the server"
        time.sleep(0.02)
    base = f"http://127.0.0.1:{app.port}"
    with wsc.connect(f"ws://127.0.0.1:{app.port}/ws?token={app.token}", origin=base) as ws:
        ws.send(json.dumps({"op": "toggle_pin", "seq": 1, "vertex": v}))
        page.wait_for_function(
            "window.__diffffd.notices.some((t) => t.includes('your drag was stopped'))"
        )
    assert "another window" in page.locator("#status").text_content()
    assert page.evaluate("window.__diffffd.S.drag") is None
    m.move(*editor.screen(p[0] + 8, p[1]))
    m.up()
    editor.wait_idle()
    page.wait_for_timeout(200)
    assert editor.doc()["pose"]["points"][v] == p  # put back, and the late moves dropped
    assert not app.document.dragging and len(app.document.undo_stack) == n_undo + 1  # the pin
    app.document.undo()  # (the pin: the module's page goes on as it was)


def test_a_large_picture_is_drawn_from_its_smaller_working_copy(browser, folder):
    """A picture above the working size goes to the page as a smaller copy (here 64 x 64 of
    128 x 128: a cap of 64^2 pixels instead of 4 MP, so the test stays small); the page still
    works in the picture's own pixels and draws that copy where the renderer puts the
    picture (the renderer given the copy scaled back up, pixel centres to pixel centres)."""
    from scipy.ndimage import zoom

    from diffffd._editor import server as server_module

    path = folder / "large.png"
    diffffd.write_image(path, disk_image())
    doc = Document(image=diffffd.read_image(path), image_path=path.resolve(), levels=2)
    doc.auto_mesh(n_points=40, pin_border=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(server_module, "LIMITS", server_module.ServerLimits(working_pixels=64 * 64))
        app = EditorApp(doc, output=folder / "large.scene.json")
    assert app.working_size == (64, 64)
    url, stop = start_in_thread(app)
    ctx = browser.new_context(viewport={"width": 1100, "height": 800}, bypass_csp=True)
    try:
        ed = Editor(ctx.new_page(), app)
        ed.page.goto(url)
        ed.page.wait_for_function(
            "window.__diffffd && window.__diffffd.version >= 0", timeout=60_000
        )
        small = server_module.working_picture(doc.image, 64 * 64)
        shown = ed.shown()
        assert shown.shape[:2] == (SIZE, SIZE)  # the picture's own size, not the copy's
        s = doc.state
        surface = doc.surface()
        pos = surface.evaluate(s.points, tension=s.tension, normal=s.normal)
        up = zoom(np.asarray(small, np.float64), (2, 2, 1), order=1, grid_mode=True, mode="nearest")
        up = up.astype(doc.image.dtype)  # (the renderer compiled for the picture's dtype)
        want = np.asarray(diffffd.render(surface, pos, up, background=-1.0))
        inside = ndimage.binary_erosion((want >= 0).all(axis=-1), iterations=2)
        assert inside.sum() > 2000
        assert psnr(shown, want, inside) >= 30
        ed.drag_vertex(interior_vertices(ed.doc())[0], 6, -4)  # moves in the picture's pixels
        shown = ed.shown()
        pos = surface.evaluate(doc.state.points, tension=s.tension, normal=s.normal)
        want = np.asarray(diffffd.render(surface, pos, up, background=-1.0))
        inside = ndimage.binary_erosion((want >= 0).all(axis=-1), iterations=2)
        assert psnr(shown, want, inside) >= 30
        ed.no_console_errors()
    finally:
        ctx.close()
        stop()
