"""Pointer-event -> redrawn-frame latency of ``diffffd edit`` in headless Chromium.

Two scenes on scikit-image's 512² astronaut: the demo's face mesh (level 3), and a jittered
grid of about 1 000 control points (level 3). For each, a control point near the middle is
dragged along a circle with real mouse events at about 60 Hz; the page records, per pose
frame it draws, the time from the pointer event (``event.timeStamp``) to the end of the WebGL
draw (``drawn``) and to the next animation frame after it (``presented``). Moves that arrive
while a frame is in flight are coalesced (the newest wins), as in the editor.

Where the time goes (``stages_ms``, printed): the event waiting for the page to take and send
it, the round trip to the server and back, the page's stages (parse, apply the delta, upload,
WebGL draw calls, overlay), and in a second, synced run of the same drag (each frame waits
for a one-pixel read back) the GPU process's work on the frame. Page-only peers: a full
redraw of the same frame every animation frame (WebGL alone and with the overlay), and one
full WebGL draw waited for; a drag redraws only the pixels it can change (see ``gl.js``).

Peers in the same run: the server's host evaluation (the limit stencil as a sparse product)
against the jitted ``Surface.evaluate`` on the same pose, and what a move of the drag costs
the server's pose stream (only the rows the point reaches). Writes config.json and metrics.json
under experiments/results/bench_editor/; ``--screenshot PATH`` also saves the editor page of
the demo scene (the README's picture).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import jittered_grid_mesh, machine, results_dir, write_json  # noqa: E402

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


def scenes(levels: int):
    import diffffd
    from diffffd._demo import astronaut_face_rig, astronaut_image

    image = astronaut_image()
    demo = astronaut_face_rig().mesh
    pts, tri = jittered_grid_mesh(1000, size=511.0, seed=0)
    grid = diffffd.ControlMesh(pts, tri)
    return image, {"demo": demo, "grid1000": grid}


def _timeit(fn, repeat: int) -> float:
    fn()
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


def run_scene(name, mesh, image, image_path, *, levels, moves, hz, browser, screenshot=None):
    import diffffd
    from diffffd._editor.document import Document, rest_state

    doc = Document(image=image, image_path=image_path, levels=levels, state=rest_state(mesh))
    t0 = time.perf_counter()
    surface = doc.surface()
    build_s = time.perf_counter() - t0
    out = results_dir("bench_editor")
    # the editor as a user runs it: `diffffd edit SCENE --no-browser` in its own process
    scene = out / f"{name}.scene.json"
    doc.save(scene)
    recovery = out / f"{name}.edited.recovery.json"
    recovery.unlink(missing_ok=True)  # the bench's drags are unsaved work: no stale offers
    for aside in out.glob(f"{name}.edited.recovery-*.json"):  # nor earlier runs' moved aside
        aside.unlink()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "diffffd",
            "edit",
            str(scene),
            "--no-browser",
            "--port",
            "0",
            "-o",
            str(out / f"{name}.edited.json"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    url = proc.stdout.readline().strip()

    def stop():
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)

    ctx = browser.new_context(viewport={"width": 1100, "height": 760}, bypass_csp=True)
    page = ctx.new_page()
    errors = []
    page.on("console", lambda m: m.type == "error" and errors.append(m.text))
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url + "&zoom=1")  # one CSS pixel per image pixel
    page.wait_for_function("window.__diffffd && window.__diffffd.frames > 0", timeout=120_000)
    page.wait_for_timeout(1000)
    idle_frame_ms = page.evaluate(
        """() => new Promise((done) => { let n = 0; const t0 = performance.now();
           const f = () => { n += 1; if (performance.now() - t0 < 1000) requestAnimationFrame(f);
           else done((performance.now() - t0) / n); }; requestAnimationFrame(f); })"""
    )
    box = page.locator("#overlay").bounding_box()
    h, w = image.shape[:2]

    def screen(x, y):
        return box["x"] + (x + 0.5) / w * box["width"], box["y"] + (y + 0.5) / h * box["height"]

    pts = mesh.points
    centre = pts.mean(axis=0)
    free = [v for v in range(mesh.n_points) if v not in mesh.interpolating]
    v = min(free, key=lambda i: float(((pts[i] - centre) ** 2).sum()))
    p = pts[v]
    radius = 6.0

    def drag(n):
        page.mouse.move(*screen(*p))
        page.mouse.down()
        period = 1.0 / hz
        nxt = time.perf_counter()
        for i in range(1, n + 1):
            a = 2 * np.pi * i / n  # a full circle: the point ends where it started
            page.mouse.move(*screen(p[0] + radius * np.sin(a), p[1] + radius * (1 - np.cos(a))))
            nxt += period
            time.sleep(max(0.0, nxt - time.perf_counter()))
        page.mouse.up()
        page.wait_for_timeout(300)

    drag(20)  # warm-up (first frames, JIT of nothing: the host evaluation does not compile)
    page.evaluate("window.__diffffd.tools.latencies.length = 0; window.__diffffd.stages.length = 0")
    drag(moves)
    lat = page.evaluate("window.__diffffd.tools.latencies")
    stages = page.evaluate("window.__diffffd.stages")
    # the same drag again, each frame waiting for the GPU after its draw calls (a one-pixel
    # read back): what the GPU process spends on a frame, which the timed run does not wait for
    page.evaluate("window.__diffffd.syncDraw = true; window.__diffffd.stages.length = 0")
    drag(moves // 2)
    synced = page.evaluate("window.__diffffd.stages")
    page.evaluate("window.__diffffd.syncDraw = false")
    # the page alone: redraw every pixel of the same frame (WebGL, with and without the
    # overlay) every animation frame; and one full WebGL draw waited for
    local_frame_ms, local_gl_frame_ms = (
        page.evaluate(
            """(o) => new Promise((done) => { const h = window.__diffffd; let n = 0;
               const t0 = performance.now(); const f = () => { n += 1; h.redrawForBench(o);
               if (performance.now() - t0 < 2000) requestAnimationFrame(f);
               else done((performance.now() - t0) / n); }; requestAnimationFrame(f); })""",
            o,
        )
        for o in (True, False)
    )
    full_draw_gpu_ms = page.evaluate(
        """() => { const h = window.__diffffd, t = [];
           for (let i = 0; i < 15; i++) { const t0 = performance.now();
             h.redrawForBench(false); h.drawer.sync(); t.push(performance.now() - t0); }
           t.sort((a, b) => a - b); return t[t.length >> 1]; }"""
    )

    def pct(values):
        v = np.asarray(values, dtype=np.float64)
        return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))}

    # where a frame's time goes: the pointer event waiting for the page to take it and send
    # it (behind the frame in flight and the page's own frames), the round trip to the server
    # and back, then the page's stages (the GPU's work only in the synced run)
    breakdown = {
        "event_to_sent": pct([x["sent"] for x in lat]),
        "sent_to_arrived": pct([x["arrived"] - x["sent"] for x in lat]),
        **{k: pct([x[k] for x in stages]) for k in ("parse", "apply", "upload", "gl", "overlay")},
        "gpu_wait_synced_run": pct([x["sync"] for x in synced]),
        "triangles_drawn": pct([x["triangles"] for x in stages]),
        "partial_redraw_share": float(np.mean([x["partial"] for x in stages])),
    }
    drawn = np.array([x["drawn"] for x in lat])
    presented = np.array([x["presented"] for x in lat])
    arrived = np.array([x["arrived"] for x in lat])

    # peers on the server side, same pose: host sparse product vs jitted Surface.evaluate
    s = doc.state
    host = _timeit(lambda: doc.positions(s), 50)
    ghosts = _timeit(lambda: doc.ghosts(s), 50)
    jitted = _timeit(
        lambda: np.asarray(surface.evaluate(s.points, tension=s.tension, normal=s.normal)), 50
    )
    # what the server computes per move of the drag: the pose stream recomputes only the
    # finest rows the moved point reaches (bitwise the full product)
    from diffffd._editor.server import PoseStream

    stream = PoseStream()
    doc.drag("start", v, *p, mode="pose")
    stream(doc, doc.state)
    per_move = []
    for i in range(1, 51):
        a = 2 * np.pi * i / 50
        doc.drag("move", v, p[0] + radius * np.sin(a), p[1] + radius * (1 - np.cos(a)), mode="pose")
        t0 = time.perf_counter()
        stream(doc, doc.state)
        per_move.append(time.perf_counter() - t0)
    doc.cancel_drag()
    stream_move = float(np.median(per_move[1:]))  # the first builds the column index
    # a mesh edit (insert a point: new topology, new Surface), to its first positions
    tri = doc.state.mesh.triangles
    q = doc.state.mesh.points[tri[len(tri) // 2]].mean(axis=0)
    t0 = time.perf_counter()
    doc.add_point(*q)
    doc.positions()
    edit_s = time.perf_counter() - t0
    doc.undo()
    if screenshot:
        # a posed face over its own picture, an interpolating vertex selected (its handle
        # shows), on a fresh page at the editor's own zoom
        ctx.close()
        ctx = browser.new_context(viewport={"width": 1280, "height": 900}, bypass_csp=True)
        page = ctx.new_page()
        page.goto(url)
        page.wait_for_function("window.__diffffd && window.__diffffd.frames > 0", timeout=120_000)
        box = page.locator("#overlay").bounding_box()
        page.check("#ov-backdrop")
        page.mouse.move(*screen(*p))
        page.mouse.down()
        for k in range(1, 11):
            page.mouse.move(*screen(p[0] + 0.8 * k, p[1] + 1.4 * k))
        page.mouse.up()
        page.wait_for_timeout(500)
        tagged = list(mesh.interpolating)
        if tagged:
            q = doc.state.points[tagged[len(tagged) // 3]]
            page.mouse.click(*screen(*q))
            page.wait_for_timeout(500)
        Path(screenshot).parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(screenshot))
    ctx.close()
    stop()
    recovery.unlink(missing_ok=True)
    del diffffd
    return {
        "control_points": mesh.n_points,
        "finest_vertices": surface.n_vertices,
        "finest_triangles": int(surface.triangles.shape[0]),
        "levels": levels,
        "image": [h, w],
        "moves": moves,
        "frames_drawn": int(len(lat)),
        "event_to_drawn_ms": {
            "p50": float(np.percentile(drawn, 50)),
            "p95": float(np.percentile(drawn, 95)),
        },
        "event_to_presented_ms": {
            "p50": float(np.percentile(presented, 50)),
            "p95": float(np.percentile(presented, 95)),
        },
        "event_to_frame_arrived_ms": {
            "p50": float(np.percentile(arrived, 50)),
            "p95": float(np.percentile(arrived, 95)),
        },
        "server_host_positions_ms": 1e3 * host,
        "server_ghosts_ms": 1e3 * ghosts,
        "server_drag_move_positions_ms": 1e3 * stream_move,
        "peer_jitted_surface_evaluate_ms": 1e3 * jitted,
        "ratio_jitted_over_host": jitted / host,
        "surface_build_s": build_s,
        "add_point_to_first_positions_s": edit_s,
        "console_errors": errors,
        "load_average_1min_after": os.getloadavg()[0],
        "idle_animation_frame_interval_ms": idle_frame_ms,
        "page_only_redraw_frame_interval_ms": local_frame_ms,
        "page_only_webgl_redraw_frame_interval_ms": local_gl_frame_ms,
        "full_webgl_draw_waited_ms": full_draw_gpu_ms,
        "stages_ms": breakdown,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=240, help="pointer moves per scene (240)")
    ap.add_argument("--hz", type=float, default=60.0, help="pointer event rate (60)")
    ap.add_argument("--levels", type=int, default=3)
    ap.add_argument("--scenes", nargs="+", default=["demo", "grid1000"])
    ap.add_argument("--screenshot", default=None, help="save the demo scene's editor page here")
    args = ap.parse_args(argv)

    from playwright.sync_api import sync_playwright

    import diffffd

    chromium = shutil.which("chromium")
    if chromium is None:
        print("bench_editor: chromium is not installed (apt-get install chromium)")
        return 2
    out = results_dir("bench_editor")
    image, meshes = scenes(args.levels)
    image_path = out / "astronaut.png"
    diffffd.write_image(image_path, image)
    config = {**vars(args), "machine": machine(), "browser": "chromium (SwiftShader WebGL2)"}
    write_json(out / "config.json", config)
    metrics = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=ARGS, headless=True)
        for name in args.scenes:
            shot = args.screenshot if name == "demo" else None
            metrics[name] = run_scene(
                name,
                meshes[name],
                image,
                image_path.resolve(),
                levels=args.levels,
                moves=args.moves,
                hz=args.hz,
                browser=browser,
                screenshot=shot,
            )
        browser.close()
    write_json(out / "metrics.json", metrics)
    print(
        f"{'scene':10s} {'points':>7s} {'finest tri':>10s} {'frames':>6s} {'drawn p50/p95 ms':>17s} "
        f"{'presented p50/p95 ms':>21s} {'host eval ms':>12s} {'jit eval ms':>11s} "
        f"{'per move ms':>11s}"
    )
    for name, m in metrics.items():
        d, pr = m["event_to_drawn_ms"], m["event_to_presented_ms"]
        print(
            f"{name:10s} {m['control_points']:7d} {m['finest_triangles']:10d} {m['frames_drawn']:6d} "
            f"{d['p50']:8.1f}/{d['p95']:<8.1f} {pr['p50']:10.1f}/{pr['p95']:<10.1f} "
            f"{m['server_host_positions_ms']:12.2f} {m['peer_jitted_surface_evaluate_ms']:11.2f} "
            f"{m['server_drag_move_positions_ms']:11.2f}"
        )
    print("per-frame stages, p50/p95 ms (the GPU wait from a second, synced run):")
    for name, m in metrics.items():
        b = m["stages_ms"]
        cells = " ".join(
            f"{k}={v['p50']:.1f}/{v['p95']:.1f}"
            for k, v in b.items()
            if isinstance(v, dict) and k != "triangles_drawn"
        )
        print(
            f"  {name}: {cells} triangles={b['triangles_drawn']['p50']:.0f} "
            f"partial={100 * b['partial_redraw_share']:.0f}%; full redraw: WebGL "
            f"{m['full_webgl_draw_waited_ms']:.1f} ms waited, every frame "
            f"{m['page_only_webgl_redraw_frame_interval_ms']:.1f} ms "
            f"(+overlay {m['page_only_redraw_frame_interval_ms']:.1f} ms)"
        )
    print(f"wrote {out / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
