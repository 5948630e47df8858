"""The editor page's partial redraws (only the pixels a drag can change) in a real browser:
after many drags the canvas is exactly what a full redraw of the same pose gives, with and
without the source picture behind, and matches ``diffffd.render``; a lost WebGL context
(WEBGL_lose_context) is restored and the same pose drawn again in full."""

from __future__ import annotations

import numpy as np
import test_editor_browser as tb
from test_editor_browser import interior_vertices, psnr, reference

# the browser module's fixtures (one server, browser and page for this module)
browser, editor, folder, server = tb.browser, tb.editor, tb.folder, tb.server


def drag_some(editor, vertices, *, dx: float, dy: float):
    for i, v in enumerate(vertices):
        editor.drag_vertex(v, dx if i % 2 == 0 else -dx, dy, steps=6)


def full_redraw(page):
    page.evaluate("window.__diffffd.redrawForBench(false)")


# chunks of triangles whose kept bounding box does not hold their triangles (the partial
# redraw tests a chunk's box first: a stale box would leave triangles out)
STALE_CHUNKS = """() => { const d = window.__diffffd.drawer, P = d.P, T = d.T, B = d.chunkBox;
  const n = 3 * d.chunkSize; let bad = 0;
  for (let c = 0; 4 * c < B.length; c++)
    for (let i = n * c; i < Math.min(T.length, n * (c + 1)); i++) {
      const x = P[2 * T[i]], y = P[2 * T[i] + 1];
      if (x < B[4 * c] || x > B[4 * c + 2] || y < B[4 * c + 1] || y > B[4 * c + 3]) { bad++; break; }
    }
  return bad; }"""


def test_partial_redraws_equal_a_full_redraw(editor):
    page = editor.page
    editor.auto_mesh(60)
    stats = page.evaluate("({...window.__diffffd.drawer.stats})")
    vertices = interior_vertices(editor.doc())[:5]
    drag_some(editor, vertices, dx=5, dy=3)
    drag_some(editor, vertices[:2], dx=12, dy=-9)
    shown = editor.shown()
    assert page.evaluate(STALE_CHUNKS) == 0
    after = page.evaluate("({...window.__diffffd.drawer.stats})")
    assert after["partial"] >= stats["partial"] + 3 * len(vertices)  # the moves were partial
    full_redraw(page)
    np.testing.assert_array_equal(shown, editor.canvas())
    want, inside = reference(editor.app)
    assert psnr(shown, want, inside) >= 30
    # with the source picture behind (drawn first in each redrawn box)
    page.check("#ov-backdrop")
    drag_some(editor, vertices[:4], dx=-4, dy=-2)
    assert page.evaluate(STALE_CHUNKS) == 0
    shown = editor.shown()
    full_redraw(page)
    np.testing.assert_array_equal(shown, editor.canvas())
    page.uncheck("#ov-backdrop")
    editor.wait_idle()
    # undo the drags: the picture comes back exactly
    page.focus("#overlay")  # the keys go to the page, not the checkbox
    for _ in range(len(vertices) + 6):
        before = editor.version()
        page.keyboard.press("Control+z")
        editor.wait_version(before)
    shown = editor.shown()
    full_redraw(page)
    np.testing.assert_array_equal(shown, editor.canvas())
    editor.no_console_errors()


# the page's WebGL context and its WEBGL_lose_context extension (asked for while the context
# lives: a lost context gives no extensions)
LOSE = """(what) => { const gl = document.getElementById('gl').getContext('webgl2');
  window.__lose = window.__lose || gl.getExtension('WEBGL_lose_context');
  if (what === 'lose') window.__lose.loseContext(); else window.__lose.restoreContext(); }"""


def lose_context(editor):
    page = editor.page
    page.evaluate(LOSE, "lose")
    page.wait_for_function("window.__diffffd.drawer.lost", timeout=60_000)
    assert "context lost" in page.text_content("#status")


def restore_context(editor):
    page = editor.page
    restores = page.evaluate("window.__diffffd.drawer.restores")
    page.evaluate(LOSE, "restore")
    page.wait_for_function(f"window.__diffffd.drawer.restores > {restores}", timeout=60_000)
    assert "context lost" not in page.text_content("#status")


def test_a_lost_webgl_context_is_restored_and_drawn_again(editor):
    page = editor.page
    if editor.doc()["mesh"] is None:
        editor.auto_mesh(60)
    vertices = interior_vertices(editor.doc())[:4]
    drag_some(editor, vertices[:2], dx=6, dy=-4)  # a posed mesh
    before = editor.shown()
    lose_context(editor)
    full_redraw(page)  # draws while lost make no GL calls (and throw nothing)
    restore_context(editor)
    np.testing.assert_array_equal(before, editor.shown())  # the same picture, in full
    # drawing works after the restore: a drag changes the canvas, as a full redraw would
    drag_some(editor, vertices[2:3], dx=8, dy=5)
    moved = editor.shown()
    assert np.abs(moved - before).max() > 0.1
    full_redraw(page)
    np.testing.assert_array_equal(moved, editor.canvas())
    # a drag while the context is lost: the pose it leaves is the one drawn on restore
    lose_context(editor)
    drag_some(editor, vertices[3:4], dx=-7, dy=6)
    editor.wait_idle()
    assert "context lost" in page.text_content("#status")  # the doc's update keeps it
    restore_context(editor)
    shown = editor.shown()
    assert np.abs(shown - moved).max() > 0.1
    want, inside = reference(editor.app)
    assert psnr(shown, want, inside) >= 30
    full_redraw(page)
    np.testing.assert_array_equal(shown, editor.canvas())
    editor.no_console_errors()
