"""diffffd/_io/gltf.py and diffffd/_commands/export.py: ``diffffd export SCENE -o film.glb``
writes a valid glTF 2.0 file (checked with pygltflib) whose morph targets are the film's
frames, and three.js (npm ``three``, its GLTFLoader, in headless Chromium) plays it: its frames
at chosen times match ``diffffd.render`` of the same times (mean difference <= 2/255)."""

from __future__ import annotations

import base64
import io
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from zoo import textured_disk

import diffffd
from diffffd._cli import main
from diffffd._errors import OutputError
from diffffd._io.gltf import write_gltf

pygltflib = pytest.importorskip("pygltflib")

THREE_VERSION = "0.187.0"
SIZE = 64


@pytest.fixture(scope="module")
def film(tmp_path_factory):
    """``(scene, scene path, .glb path)``: a disk with a pinned border, its centre moved in two
    keys, played at 4 fps over 1.5 s (7 frames), exported by the CLI."""
    folder = tmp_path_factory.mktemp("gltf")
    diffffd.write_image(folder / "disk.png", textured_disk(SIZE))
    assert main(["mesh", str(folder / "disk.png"), "-o", str(folder / "m.json"), "--points", "30", "--levels", "2"]) == 0  # fmt: skip
    mesh = diffffd.load_mesh(folder / "m.json")
    centre = int(np.linalg.norm(mesh.points - mesh.points.mean(axis=0), axis=1).argmin())
    a, b = mesh.points.copy(), mesh.points.copy()
    a[centre] += [7.0, -5.0]
    b[centre] += [-6.0, 6.0]
    scene = diffffd.Scene(
        mesh,
        image=folder / "disk.png",
        levels=2,
        poses=[diffffd.Pose(time=0.0), diffffd.Pose(a, time=0.75), diffffd.Pose(b, time=1.5)],
        playback=diffffd.Playback(fps=4),
    )
    path = diffffd.save_scene(folder / "scene.json", scene)
    glb = folder / "film.glb"
    assert main(["export", str(path), "-o", str(glb)]) == 0
    return diffffd.load_scene(path), path, glb


def _accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc.type]
    dtype = {5126: "<f4", 5125: "<u4"}[acc.componentType]
    start = view.byteOffset + (acc.byteOffset or 0)
    raw = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return raw.reshape(acc.count, width)


def test_the_glb_is_valid_gltf_and_holds_the_films_frames(film):
    scene, _, glb = film
    gltf = pygltflib.GLTF2().load(str(glb))
    blob = gltf.binary_blob()
    assert gltf.asset.version == "2.0"
    assert "KHR_materials_unlit" in gltf.extensionsUsed
    (mesh,) = gltf.meshes
    (prim,) = mesh.primitives  # one layer
    keys = scene.keyframes()
    times = np.arange(7) / 4.0
    assert len(prim.targets) == 7 and mesh.weights == [1.0] + [0.0] * 6
    (anim,) = gltf.animations
    sampler = anim.samplers[0]
    assert sampler.interpolation == "LINEAR" and anim.channels[0].target.path == "weights"
    np.testing.assert_allclose(_accessor(gltf, blob, sampler.input)[:, 0], times)
    np.testing.assert_array_equal(
        _accessor(gltf, blob, sampler.output).reshape(7, 7), np.eye(7, dtype=np.float32)
    )
    # every accessor lies in its view, views in the buffer, POSITION has min/max (the spec)
    for acc in gltf.accessors:
        view = gltf.bufferViews[acc.bufferView]
        width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc.type]
        assert (acc.byteOffset or 0) + 4 * width * acc.count <= view.byteLength
        assert view.byteOffset % 4 == 0
        assert view.byteOffset + view.byteLength <= gltf.buffers[0].byteLength == len(blob)
    base = _accessor(gltf, blob, prim.attributes.POSITION)
    assert gltf.accessors[prim.attributes.POSITION].min is not None
    # frame i = base + target i: the finest limit positions of the keys at t_i (jitted
    # Surface.evaluate, another path than the exporter's host product), y flipped
    surface = diffffd.Surface(scene.mesh, levels=2)
    tri = _accessor(gltf, blob, prim.indices).reshape(-1, 3)
    used = np.unique(np.asarray(surface.triangles))
    np.testing.assert_array_equal(np.sort(used), np.arange(surface.n_vertices))
    np.testing.assert_array_equal(used[tri], np.asarray(surface.triangles))
    uv = _accessor(gltf, blob, prim.attributes.TEXCOORD_0)
    np.testing.assert_allclose(uv * SIZE - 0.5, np.asarray(surface.rest), atol=1e-4)
    for i, t in enumerate(times):
        pose = keys(t)
        want = np.asarray(surface.evaluate(pose.points, tension=pose.tension, normal=pose.normal))
        got = base + _accessor(gltf, blob, prim.targets[i]["POSITION"])
        np.testing.assert_allclose(got[:, 0], want[:, 0], atol=2e-3)
        np.testing.assert_allclose(-got[:, 1], want[:, 1], atol=2e-3)


def test_export_refuses_another_suffix_before_any_work(film, tmp_path, capsys):
    _, path, _ = film
    assert main(["export", str(path), "-o", str(tmp_path / "film.gltf")]) == 2
    assert ".glb" in capsys.readouterr().err and not (tmp_path / "film.gltf").exists()
    surface = diffffd.Surface(diffffd.load_scene(path).mesh, levels=1)
    with pytest.raises(OutputError, match=r"shape \(T, "):
        write_gltf(tmp_path / "x.glb", surface, np.ones((8, 8)), np.zeros((2, 3, 2)), [0, 1])
    assert not (tmp_path / "x.glb").exists()


# --- three.js in headless Chromium ----------------------------------------------------------


def _three() -> Path:
    """The npm package ``three`` (installed once into a cache folder by npm)."""
    given = os.environ.get("DIFFFFD_THREE_DIR")
    if given:
        return Path(given)
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "diffffd-tests"
    folder = cache / f"three-{THREE_VERSION}" / "node_modules" / "three"
    if (folder / "build" / "three.module.js").exists():
        return folder
    npm = shutil.which("npm")
    if npm is None:
        if os.environ.get("CI"):
            raise RuntimeError("npm is needed for the glTF test (apt-get install npm)")
        pytest.skip("npm is not installed: three.js cannot be fetched")
    prefix = folder.parent.parent
    prefix.mkdir(parents=True, exist_ok=True)
    cmd = [npm, "install", "--no-audit", "--no-fund", "--prefix", str(prefix)]
    subprocess.run([*cmd, f"three@{THREE_VERSION}"], check=True, timeout=300)
    return folder


PAGE = """<!doctype html><html><head><script type="importmap">
{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/examples/jsm/"}}
</script><script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
window.play = async (times) => {
  const gltf = await new GLTFLoader().loadAsync('/film.glb');
  const camera = gltf.cameras[0];
  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(%(w)d, %(h)d);
  renderer.setClearColor(0x000000, 1);
  document.body.appendChild(renderer.domElement);
  const mixer = new THREE.AnimationMixer(gltf.scene);
  const action = mixer.clipAction(gltf.animations[0]);
  action.setLoop(THREE.LoopOnce, 1);  // a film: the last frame holds at its end
  action.clampWhenFinished = true;
  action.play();
  const out = [];
  for (const t of times) {
    mixer.setTime(t);
    renderer.render(gltf.scene, camera);
    out.push(renderer.domElement.toDataURL('image/png'));
  }
  return out;
};
window.ready = true;
</script></head><body style="margin:0"></body></html>"""


def test_three_js_plays_the_glb_as_diffffd_renders_it(film):
    from test_editor_browser import ARGS, CHROMIUM

    playwright_api = pytest.importorskip("playwright.sync_api")
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed")
    three = _three()
    scene, _, glb = film
    image = diffffd.read_image(scene.image)
    files = {"/film.glb": (glb.read_bytes(), "model/gltf-binary")}
    page_html = PAGE % {"w": SIZE, "h": SIZE}
    files["/index.html"] = (page_html.encode(), "text/html")

    def serve(route):
        path = route.request.url.split("http://gltf.test", 1)[1]
        if path.startswith("/three/"):
            p = three / path[len("/three/") :]
            if p.is_file():
                return route.fulfill(body=p.read_bytes(), content_type="text/javascript")
        elif path in files:
            body, kind = files[path]
            return route.fulfill(body=body, content_type=kind)
        return route.fulfill(status=404, body=b"")

    times = [0.0, 0.5, 1.0, 1.5]  # frames 0, 2, 4 and 6 (a key at 0, 1.5; between keys)
    with playwright_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": SIZE, "height": SIZE})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.route("http://gltf.test/**", serve)
            page.goto("http://gltf.test/index.html")
            page.wait_for_function("window.ready === true", timeout=60_000)
            shots = page.evaluate(f"window.play({times})")
        finally:
            browser.close()
    assert errors == []
    surface = diffffd.Surface(scene.mesh, levels=2)
    keys = scene.keyframes()
    wants = []
    for t in times:
        pose = keys(t)
        pos = surface.evaluate(pose.points, tension=pose.tension, normal=pose.normal)
        wants.append(np.asarray(diffffd.render(surface, pos, image))[..., :3])
    for i, shot in enumerate(shots):
        data = base64.b64decode(shot.split(",", 1)[1])
        got = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.float64) / 255
        assert got.shape == wants[i].shape
        err = np.abs(got - wants[i]).mean()
        print(f"three.js against diffffd.render at t = {times[i]:g} s: {err * 255:.3f}/255")
        assert err <= 2 / 255, (times[i], err * 255)
        # ... and it is this frame: every other time's render is further off
        others = [np.abs(got - w).mean() for j, w in enumerate(wants) if j != i]
        assert err < 0.5 * min(others), (times[i], err * 255, [o * 255 for o in others])
