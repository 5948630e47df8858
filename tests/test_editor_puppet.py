"""The editor on a puppet, in a real browser (one session): ``diffffd edit character.ora``
opens a tiny three-layer OpenRaster file; the parts panel reorders two parts and binds one;
the parent is dragged with real mouse events (the bound child follows); draw-order keys;
save writes a 2.0 scene; the export's frames are ``diffffd animate``'s of the saved scene and
the page's composited canvas is ``diffffd.render_puppet``'s of the same pose."""

from __future__ import annotations

import base64
import io
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import diffffd
from diffffd import Layer, LayeredImage, write_ora

CHROMIUM = shutil.which("chromium")
if CHROMIUM is None:
    pytest.skip(
        "Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True
    )
playwright_api = pytest.importorskip("playwright.sync_api")

from test_editor_browser import ARGS, Editor  # noqa: E402

N = 48


def _disc(n: int, r: float, colour) -> np.ndarray:
    y, x = np.mgrid[:n, :n]
    c = (n - 1) / 2
    img = np.zeros((n, n, 4))
    img[..., :3] = colour
    img[..., 3] = ((x - c) ** 2 + (y - c) ** 2 <= r * r).astype(float)
    return img


def character(folder: Path) -> Path:
    back = np.ones((N, N, 4))
    back[..., :3] = (0.2, 0.3, 0.4)
    layers = [
        Layer("back", back),
        Layer("torso", _disc(28, 12, (0.9, 0.2, 0.1)), offset=(6, 10)),
        Layer("arm", _disc(16, 7, (0.1, 0.8, 0.2)), offset=(24, 18)),
    ]
    return write_ora(folder / "character.ora", LayeredImage((N, N), layers))


def premultiplied(rgba: np.ndarray) -> np.ndarray:
    return rgba[..., :3] * rgba[..., 3:4]


class PuppetEditor(Editor):
    def screen(self, x: float, y: float) -> tuple[float, float]:
        box = self.page.locator("#overlay").bounding_box()
        return (box["x"] + (x + 0.5) / N * box["width"], box["y"] + (y + 0.5) / N * box["height"])

    def send_and_wait(self, action):
        before = self.app.document.version
        action()
        self.page.wait_for_function(f"window.__diffffd.version > {before}", timeout=60_000)

    def composited(self) -> np.ndarray:
        """The page's composited canvas, once it shows the document's current version."""
        v = self.app.document.version
        self.page.wait_for_function(
            f"(window.__diffffd.puppetVersion ?? -1) >= {v}", timeout=180_000
        )
        url = self.page.evaluate("document.getElementById('puppet-frame').toDataURL('image/png')")
        data = base64.b64decode(url.split(",", 1)[1])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"), np.float64) / 255.0


def test_puppet_editor_in_the_browser(tmp_path):
    from diffffd._cli import main
    from diffffd._editor.cli import open_document
    from diffffd._editor.server import EditorApp, start_in_thread

    ora = character(tmp_path)
    doc, output = open_document(str(ora))
    assert output == tmp_path / "character.scene.json"
    app = EditorApp(doc, output=output, recovery=tmp_path / "character.recovery.json")
    url, stop = start_in_thread(app)
    try:
        with playwright_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
            ctx = browser.new_context(viewport={"width": 1100, "height": 800}, bypass_csp=True)
            page = ctx.new_page()
            ed = PuppetEditor(page, app)
            page.goto(url + "&zoom=4")
            page.wait_for_function("document.querySelectorAll('#part-list li').length === 3")
            d = app.document
            names = lambda: [q["name"] for q in d.parts_json()["parts"]]  # noqa: E731
            assert names() == ["back", "torso", "arm"] and d.state.active == "arm"
            # reorder: the arm one step down (under the torso)
            ed.send_and_wait(lambda: page.click("li[data-part=arm] .part-down"))
            assert names() == ["back", "arm", "torso"]
            # bind the arm to the torso (one undo step: undo, redo)
            ed.send_and_wait(lambda: page.select_option("li[data-part=arm] .part-parent", "torso"))
            assert d.parts_json()["parts"][1]["parent"] == "torso"
            ed.send_and_wait(lambda: page.click("#undo"))
            assert d.parts_json()["parts"][1]["parent"] is None
            ed.send_and_wait(lambda: page.click("#redo"))
            assert d.parts_json()["parts"][1]["parent"] == "torso"
            # the torso active; a key at 0 (rest) and an order key at 0
            ed.send_and_wait(lambda: page.click("li[data-part=torso] .part-name"))
            assert d.state.active == "torso"
            page.click("#mode-pose")
            ed.set_key(0)
            ed.send_and_wait(lambda: page.click("#order-key"))
            # drag the torso's control point nearest the arm by 5 px (real mouse events)
            ed.page.fill("#time", "1")
            pts = np.asarray(d.state.points)
            v = int(np.argmin(np.hypot(pts[:, 0] - 29, pts[:, 1] - 25)))
            ed.composited()  # the composite is current; while the mouse drags, it follows
            page.wait_for_function("!window.__diffffd.parts.busy")
            n0 = page.evaluate("window.__diffffd.puppetFrames")
            before = d.version
            m = page.mouse
            m.move(*ed.screen(*pts[v]))
            m.down()
            for k in range(1, 7):
                m.move(*ed.screen(pts[v][0] + 5 * k / 6, pts[v][1]))
            page.wait_for_function(f"window.__diffffd.puppetFrames > {n0}", timeout=120_000)
            assert d.dragging
            m.up()
            page.wait_for_function(f"window.__diffffd.version > {before}", timeout=60_000)
            moved = np.asarray(d.state.points)
            assert abs(moved[v, 0] - pts[v, 0] - 5) < 0.5
            ed.set_key(1)
            # an order key at 1: the arm over the torso again (there are order keys: keyed)
            ed.send_and_wait(lambda: page.click("li[data-part=arm] .part-up"))
            keys = d.parts_json()["order_keys"]
            assert keys == [
                {"time": 0.0, "order": ["back", "arm", "torso"]},
                {"time": 1.0, "order": ["back", "torso", "arm"]},
            ]
            page.wait_for_function(
                "document.querySelectorAll('#order-keys .order-key').length == 2"
            )
            # and on the timeline, among the pose keys
            chips = page.eval_on_selector_all("#keys button", "bs => bs.map(b => b.textContent)")
            assert chips == ["0 ~", "\u21c5 0", "1", "\u21c5 1"]
            # the page's composite is render_puppet's of the same pose; the arm follows
            shown = ed.composited()
            puppet = d.puppet
            pb = puppet.playback or diffffd.Playback()
            settings = diffffd.RenderSettings(antialias=pb.antialias)
            want = dict(diffffd.render_puppet(puppet, [1.0], render=settings))[0]
            assert np.abs(premultiplied(shown) - premultiplied(want)).mean() <= 2 / 255
            free = puppet.replace_part("arm", parent=None)
            unbound = dict(diffffd.render_puppet(free, [1.0], render=settings))[0]
            assert np.abs(premultiplied(unbound) - premultiplied(want)).max() > 0.3
            # save: a 2.0 scene that loads back as what was edited
            page.fill("#file-path", "")
            page.click("#save")
            page.wait_for_function("window.__diffffd.notices.some(m => m.includes('saved'))")
            saved = diffffd.load_puppet(output)
            assert saved.names == ("back", "arm", "torso")
            assert [q.parent for q in saved.parts] == [None, "torso", None]
            assert [k.time for k in saved.order_keys] == [0.0, 1.0]
            assert np.allclose(saved.parts[2].poses[1].points, moved)
            # export: the frames diffffd animate makes of the saved scene
            film = tmp_path / "editor_frames"
            page.fill("#export-path", str(film) + "/")
            page.fill("#fps", "4")
            n = len(page.evaluate("window.__diffffd.done"))
            page.click("#export")
            page.wait_for_function(f"window.__diffffd.done.length > {n}", timeout=300_000)
            ed.no_console_errors()
            browser.close()
    finally:
        stop()
    ref = tmp_path / "animate_frames"
    assert main(["animate", str(output), "-o", str(ref) + "/", "--fps", "4", "--no-progress"]) == 0
    a = sorted(film.glob("*.png"))
    b = sorted(ref.glob("*.png"))
    assert len(a) == len(b) == 5
    for fa, fb in zip(a, b, strict=True):
        ia = np.asarray(Image.open(fa).convert("RGBA"), np.float64) / 255
        ib = np.asarray(Image.open(fb).convert("RGBA"), np.float64) / 255
        assert np.abs(ia - ib).mean() <= 2 / 255
    # just before and after the order key at 1 s the frames differ (the arm over the torso)
    before = dict(diffffd.render_puppet(saved, [0.999], render=settings))[0]
    after = dict(diffffd.render_puppet(saved, [1.0], render=settings))[0]
    assert np.abs(before - after).max() > 0.1
