"""Animation frames and output (docs/method.md §Keyframes and animation): diffffd._animate,
diffffd._io.film, `animate` CLI.
"""

import dataclasses
import json
import os
import re
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
import zoo
from PIL import Image

from diffffd import ControlMesh, FileFormatError, KeyframeError, Surface
from diffffd._animate import (
    RenderSettings,
    _render_batch,
    frame_times,
    keyframes_from_scene,
    render_frames,
    use_vmap,
)
from diffffd._cli import main as cli_main
from diffffd._errors import DiffffdError
from diffffd._io.film import (
    MANIFEST,
    FilmOptions,
    ResumeError,
    gif_durations,
    output_kind,
    scene_hash,
    write_animation,
)
from diffffd._keyframes import Keyframes, Pose, PoseBatch
from diffffd._render import render

PTS, TRI = zoo.jittered_grid(4, 4, h=12.0, seed=1)
PTS = PTS + 5.0
MESH = ControlMesh(PTS, TRI, interpolating=[5, 1])
SHAPE = (44, 48)


def _poses(n_frames=7, seed=0, scale=2.0):
    rng = np.random.default_rng(seed)
    keys = [
        Pose(
            PTS + rng.normal(scale=scale, size=PTS.shape),
            time=t,
            tension=rng.uniform(0.6, 1.6, 2),
            normal=rng.uniform(-0.4, 0.4, 2),
        )
        for t in (0.0, 0.5, 1.0)
    ]
    return Keyframes(MESH, keys).sample(np.linspace(0.0, 1.0, n_frames))


@pytest.fixture(scope="module")
def surface():
    return Surface(MESH, levels=2)


@pytest.fixture(scope="module")
def image():
    # Smooth colours: GIF quantization and bilinear sampling behave as on real images.
    y, x = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]] / 40.0
    return np.stack([0.5 + 0.4 * np.sin(3 * x), 0.5 + 0.4 * np.cos(2 * y), 0.3 + 0.5 * x * y], -1)


def _ffmpeg_runs() -> bool:
    try:
        import imageio_ffmpeg

        exe = imageio_ffmpeg.get_ffmpeg_exe()
        return subprocess.run([exe, "-version"], capture_output=True, timeout=30).returncode == 0
    except Exception:  # noqa: BLE001 - any failure means: no usable ffmpeg
        return False


needs_ffmpeg = pytest.mark.skipif(
    not _ffmpeg_runs(), reason="the ffmpeg of imageio-ffmpeg cannot run"
)


# --- frames ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "channels, antialias, background, vmap",
    [
        (3, False, None, False),
        (3, False, None, True),
        (4, True, None, None),
        (1, False, 0.25, None),
        (3, 2, (0.1, 0.2, 0.3), True),
    ],
)
def test_frames_equal_individual_renders(surface, image, channels, antialias, background, vmap):
    img = {1: image[..., 0], 3: image, 4: np.concatenate([image, image[..., :1]], -1)}[channels]
    poses = _poses(5)
    look = RenderSettings(batch_size=2, antialias=antialias, background=background, vmap=vmap)
    frames = dict(render_frames(surface, img, poses, render=look, progress=False))
    assert sorted(frames) == list(range(5))
    for i in range(5):
        positions = surface.evaluate(
            poses.points[i], tension=poses.tension[i], normal=poses.normal[i]
        )
        ref = np.asarray(
            render(surface, positions, img, antialias=antialias, background=background)
        )
        assert frames[i].shape == ref.shape
        np.testing.assert_allclose(frames[i], ref, atol=1e-9)


def test_output_shape_and_indices(surface, image):
    poses = _poses(6)
    kw = dict(render=RenderSettings(shape=(30, 20)), progress=False)
    got = list(render_frames(surface, image, poses, indices=[4, 1], **kw))
    assert [i for i, _ in got] == [4, 1]
    assert got[0][1].shape == (30, 20, 3)
    full = dict(render_frames(surface, image, poses, **kw))
    np.testing.assert_array_equal(got[0][1], full[4])
    np.testing.assert_array_equal(got[1][1], full[1])


@pytest.mark.parametrize("vmap", [False, True])
def test_batches_compile_once(surface, image, vmap):
    # batch_size 2: the programs of test_frames_equal_individual_renders (one compile less).
    kw = dict(render=RenderSettings(batch_size=2, vmap=vmap), progress=False)
    list(render_frames(surface, image, _poses(3), **kw))  # warm
    before = _render_batch._cache_size()
    # 4 batches (the last padded), new poses, a subset: no new compilation.
    list(render_frames(surface, image, _poses(7, seed=3), **kw))
    list(render_frames(surface, image, _poses(5, seed=4), indices=[4, 0], **kw))
    assert _render_batch._cache_size() == before


@pytest.mark.parametrize("vmap", [False, True])
def test_frames_do_not_depend_on_position_in_batch(surface, image, vmap):
    poses = _poses(9, seed=5)
    # Batches of 2 (the programs of test_frames_equal_individual_renders): in order, frames
    # 3, 8, 5, 0, 1 sit at positions 1, 0, 1, 0, 1 of their batches; below at 0, 1, 0, 1, 0,
    # every one beside another frame (1 beside the padding).
    kw = dict(render=RenderSettings(batch_size=2, vmap=vmap), progress=False)
    a = dict(render_frames(surface, image, poses, **kw))
    b = dict(render_frames(surface, image, poses, indices=[3, 8, 5, 0, 1], **kw))
    for i, f in b.items():
        np.testing.assert_array_equal(f, a[i])


def test_vmap_default_is_off_on_cpu():
    assert use_vmap() is (jax.default_backend() != "cpu")


def test_bad_frame_inputs(surface, image):
    poses = _poses(3)
    with pytest.raises(KeyframeError, match="PoseBatch"):
        render_frames(surface, image, poses.points)
    bad = PoseBatch(poses.times, poses.points[:, :-1], poses.tension, poses.normal)
    with pytest.raises(KeyframeError, match=r"poses.points.*expected \(3, 16, 2\)"):
        render_frames(surface, image, bad)
    with pytest.raises(DiffffdError, match="batch_size"):
        render_frames(surface, image, poses, render=RenderSettings(batch_size=0))
    with pytest.raises(DiffffdError, match=r"background has 2 values but the image has 3"):
        render_frames(surface, image, poses, render=RenderSettings(background=(0.5, 0.5)))
    with pytest.raises(DiffffdError, match="indices"):
        render_frames(surface, image, poses, indices=[3])
    with pytest.raises(DiffffdError, match="float"):
        render_frames(surface, (image * 255).astype(np.uint8), poses)


def test_progress_bar(surface, image, capsys):
    list(render_frames(surface, image, _poses(3), progress=True))
    assert "render" in capsys.readouterr().err
    list(render_frames(surface, image, _poses(3), progress=False))
    assert capsys.readouterr().err == ""


def test_frame_times():
    np.testing.assert_allclose(frame_times(1.0, 4), [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(frame_times(0.0, 24, start=2.0), [2.0])
    assert len(frame_times(2.0, 24)) == 49
    with pytest.raises(KeyframeError, match="fps"):
        frame_times(1.0, 0)
    with pytest.raises(KeyframeError, match="duration"):
        frame_times(-1.0, 24)


# --- sharding ----------------------------------------------------------------------------------

_SHARDED = textwrap.dedent(
    """
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0"
    import jax
    jax.config.update("jax_enable_x64", True)
    assert jax.device_count() == 2, jax.devices()
    sys.path.insert(0, sys.argv[1])
    import numpy as np
    import test_animate as t
    from diffffd import Surface
    from diffffd._animate import RenderSettings, render_frames
    surface = Surface(t.MESH, levels=2)
    y, x = np.mgrid[0 : t.SHAPE[0], 0 : t.SHAPE[1]] / 40.0
    image = np.stack([0.5 + 0.4 * np.sin(3 * x), 0.5 + 0.4 * np.cos(2 * y), 0.3 + 0.5 * x * y], -1)
    out = []
    for vmap in (False, True):
        kw = dict(render=RenderSettings(batch_size=3, vmap=vmap), progress=False)
        frames = dict(render_frames(surface, image, t._poses(7), **kw))
        out.append(np.stack([frames[i] for i in range(7)]))
    np.save(sys.argv[2], np.stack(out))
    """
)


def test_sharded_frames_equal_single_device(surface, image, tmp_path):
    out = tmp_path / "sharded.npy"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", _SHARDED, str(Path(__file__).parent), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    sharded = np.load(out)
    for k, vmap in enumerate((False, True)):  # batches of 2: programs compiled above
        kw = dict(render=RenderSettings(batch_size=2, vmap=vmap), progress=False)
        single = dict(render_frames(surface, image, _poses(7), **kw))
        for i in range(7):
            np.testing.assert_allclose(sharded[k, i], single[i], atol=1e-9)


# --- output ------------------------------------------------------------------------------------


def test_output_kind(tmp_path):
    assert output_kind("a.gif") == "gif" and output_kind("a.GIF") == "gif"
    assert output_kind("a.mp4") == "mp4"
    assert output_kind("frames/") == "png" and output_kind("frames") == "png"
    assert output_kind(tmp_path) == "png"
    with pytest.raises(FileFormatError, match=r"\.gif or \.mp4"):
        output_kind("a.avi")


def test_gif_durations_add_up():
    d = gif_durations(48, 24.0)
    assert sum(d) == 2000 and set(d) <= {40, 50}
    assert gif_durations(3, 10.0) == [100, 100, 100]


def _gif_blocks(data: bytes):
    """(global table size, [local table flags]) of a GIF file."""
    assert data[:6] == b"GIF89a"
    gct = 2 ** ((data[10] & 7) + 1) if data[10] & 0x80 else 0
    pos, local = 13 + 3 * gct, []
    while data[pos] != 0x3B:
        if data[pos] == 0x21:
            pos += 2
        else:
            assert data[pos] == 0x2C
            flags = data[pos + 9]
            local.append(bool(flags & 0x80))
            pos += 10 + (3 * 2 ** ((flags & 7) + 1) if flags & 0x80 else 0) + 1
        while data[pos]:
            pos += data[pos] + 1
        pos += 1
    return gct, local


def test_gif(surface, image, tmp_path):
    poses = _poses(6)
    out = tmp_path / "a.gif"
    film = FilmOptions(fps=12.0, keep_frames=True, dither=False)
    res = write_animation(out, surface, image, poses, film=film, progress=False)
    assert res.kind == "gif" and res.n_frames == 6 and res.rendered == 6
    with Image.open(out) as im:
        assert im.n_frames == 6
        assert im.info["loop"] == 0
        pal = np.asarray(im.getpalette()[:768]).reshape(-1, 3)  # the global colour table
        durations = []
        for i in range(6):
            im.seek(i)
            durations.append(im.info["duration"])
            got = np.asarray(im.convert("RGB")).astype(int)
            png = np.asarray(Image.open(res.frames_dir / f"frame_{i:05d}.png")).astype(int)
            # No dithering: each pixel is its nearest colour of the one global palette.
            d2 = ((png[:, :, None, :] - pal[None, None]) ** 2).sum(-1)
            best = d2.min(-1)
            np.testing.assert_array_equal(((got - png) ** 2).sum(-1), best)
    assert durations == gif_durations(6, 12.0)
    gct, local = _gif_blocks(out.read_bytes())
    assert gct == 256 and len(local) == 6 and not any(local)  # one global palette
    assert oct(out.stat().st_mode & 0o777) != "0o600"  # not mkstemp's private mode


def test_gif_with_alpha_is_transparent_outside(surface, image, tmp_path):
    rgba = np.concatenate([image, np.ones_like(image[..., :1])], -1)
    out = tmp_path / "a.gif"
    look = RenderSettings(shape=(60, 60))
    write_animation(out, surface, rgba, _poses(3), render=look, progress=False)
    with Image.open(out) as im:
        assert im.info.get("transparency") == 255
        a = np.asarray(im.convert("RGBA"))
        assert a[59, 59, 3] == 0 and a[25, 25, 3] == 255


@needs_ffmpeg
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # imageio's reader starts ffmpeg
def test_mp4(surface, image, tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "a.mp4"
    res = write_animation(
        out, surface, image, _poses(5), render=RenderSettings(shape=(33, 45), background=1.0),
        film=FilmOptions(fps=10), progress=False,
    )  # fmt: skip
    assert res.frames_dir is None and not (tmp_path / "a.mp4.frames").exists()
    assert res.padded == (34, 46)  # said in the result (the CLI prints it)
    with imageio.get_reader(out, format="FFMPEG") as reader:
        frames = np.stack(list(reader.iter_data()))
        meta = reader.get_meta_data()
    assert frames.shape == (5, 34, 46, 3)  # padded to even sizes
    # ... with the background (white here), not a copy of the last row / column.
    assert frames[:, 33, 10:35].mean() > 200 and frames[:, 5:28, 45].mean() > 200
    assert frames[:, 32, 10:35].mean() < 200  # the last row is the object: edge repeat differs
    assert meta["fps"] == pytest.approx(10.0)
    assert "yuv420p" in meta.get("pix_fmt", "yuv420p")
    assert [p.name for p in tmp_path.iterdir()] == ["a.mp4"]


def test_png_folder(surface, image, tmp_path):
    poses = _poses(4)
    out = tmp_path / "frames"
    res = write_animation(str(out) + "/", surface, image, poses, progress=False)
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"frame_{i:05d}.png" for i in range(4)] + [MANIFEST]
    frames = dict(render_frames(surface, image, poses, progress=False))
    for i in range(4):
        png = np.asarray(Image.open(out / f"frame_{i:05d}.png"))
        np.testing.assert_array_equal(png, np.round(frames[i] * 255).astype(np.uint8))
    man = json.loads((out / MANIFEST).read_text())
    assert man["format"] == "diffffd-frames" and man["n_frames"] == 4
    assert man["scene_hash"] == res.scene_hash and len(man["frames"]) == 4


class _Stop(Exception):
    pass


def _stop_after(k):
    seen = []

    def on_frame(i):
        seen.append(i)
        if len(seen) == k:
            raise _Stop

    return on_frame


@pytest.mark.parametrize("suffix", [".gif", pytest.param(".mp4", marks=needs_ffmpeg), "/"])
def test_resume_gives_identical_bytes(surface, image, tmp_path, suffix):
    poses = _poses(11, seed=7)
    film = FilmOptions(fps=8.0, keep_frames=True)
    kw = dict(render=RenderSettings(batch_size=4), progress=False)
    ref = tmp_path / "ref"
    ref.mkdir()
    write_animation(str(ref / "out") + suffix, surface, image, poses, film=film, **kw)

    run = tmp_path / "run"
    run.mkdir()
    out = str(run / "out") + suffix
    with pytest.raises(_Stop):
        write_animation(out, surface, image, poses, film=film, on_frame=_stop_after(5), **kw)
    if suffix != "/":
        assert not Path(out).exists()  # nothing half-written
    frames_dir = Path(out + ".frames") if suffix != "/" else Path(out)
    man = json.loads((frames_dir / MANIFEST).read_text())
    assert len(man["frames"]) == 5
    assert not [p for p in run.rglob(".*")]  # no temporary files left

    resume = dataclasses.replace(film, resume=True)
    res = write_animation(out, surface, image, poses, film=resume, **kw)
    assert (res.rendered, res.reused) == (6, 5)
    ref_frames = ref / ("out" + suffix + ".frames" if suffix != "/" else "out")
    for i in range(11):
        name = f"frame_{i:05d}.png"
        assert (frames_dir / name).read_bytes() == (ref_frames / name).read_bytes(), name
    if suffix != "/":
        assert Path(out).read_bytes() == (ref / ("out" + suffix)).read_bytes()


def test_the_manifest_is_not_rewritten_after_every_frame(surface, image, tmp_path, monkeypatch):
    # Rewriting it after each frame made long films quadratic; it is written when the render
    # starts, at most every _MANIFEST_EVERY_S, and when the render ends.
    import diffffd._io.film as film_module

    saves = []
    original = film_module._Manifest.save
    monkeypatch.setattr(film_module, "_MANIFEST_EVERY_S", 3600.0)
    monkeypatch.setattr(
        film_module._Manifest, "save", lambda m: (saves.append(len(m.frames)), original(m))
    )
    out = tmp_path / "frames"
    write_animation(str(out) + "/", surface, image, _poses(7), progress=False)
    assert saves == [0, 7]
    assert len(json.loads((out / MANIFEST).read_text())["frames"]) == 7


def test_resume_rerenders_damaged_frames_and_refuses_other_scenes(surface, image, tmp_path):
    poses = _poses(5)
    out = tmp_path / "frames"
    write_animation(out, surface, image, poses, progress=False)
    good = (out / "frame_00002.png").read_bytes()
    (out / "frame_00002.png").write_bytes(b"garbage")
    (out / "frame_00003.png").unlink()
    resume = dict(film=FilmOptions(resume=True), progress=False)
    res = write_animation(out, surface, image, poses, **resume)
    assert (res.rendered, res.reused) == (2, 3)
    assert (out / "frame_00002.png").read_bytes() == good

    with pytest.raises(ResumeError, match="different scene"):
        write_animation(out, surface, image * 0.5, poses, **resume)
    with pytest.raises(ResumeError):
        write_animation(out, surface, image, _poses(5, seed=9), **resume)
    # Without resume the folder is simply rewritten.
    res = write_animation(out, surface, image, _poses(3, seed=9), progress=False)
    assert res.rendered == 3
    assert sorted(p.name for p in out.iterdir())[:-1] == [f"frame_{i:05d}.png" for i in range(3)]

    (out / MANIFEST).write_text("{not json")
    with pytest.raises(FileFormatError, match="manifest"):
        write_animation(out, surface, image, poses, **resume)


def test_failed_render_leaves_existing_output_untouched(surface, image, tmp_path):
    out = tmp_path / "a.gif"
    out.write_bytes(b"old")
    with pytest.raises(_Stop):
        write_animation(out, surface, image, _poses(4), on_frame=_stop_after(2), progress=False)
    assert out.read_bytes() == b"old"


def test_bad_output_arguments(surface, image, tmp_path):
    poses = _poses(2)
    with pytest.raises(FileFormatError, match="animation format"):
        write_animation(tmp_path / "a.png", surface, image, poses, progress=False)
    with pytest.raises(FileFormatError, match="does not exist"):
        write_animation(tmp_path / "no" / "a.gif", surface, image, poses, progress=False)
    with pytest.raises(DiffffdError, match="fps"):
        write_animation(tmp_path / "a.gif", surface, image, poses, film=FilmOptions(fps=0))
    with pytest.raises(KeyframeError):
        write_animation(tmp_path / "a.gif", surface, image, poses.points, progress=False)
    assert list(tmp_path.iterdir()) == []


# --- settings objects and their deprecated keywords ----------------------------------------------


def test_render_settings_normalise_their_fields(surface, image):
    assert RenderSettings(antialias=False).antialias == 1
    assert RenderSettings(antialias=True).antialias == 3
    assert RenderSettings(antialias=5).antialias == 5
    assert RenderSettings(shape=(30, 20, 3)).shape == (30, 20, 3)
    s = RenderSettings(background=0)
    assert s.background == 0.0 and isinstance(s.background, float)
    assert RenderSettings(background=[0.1, 0.2, 0.3]).background == (0.1, 0.2, 0.3)
    assert RenderSettings(background="source").background == "source"
    backdrop = RenderSettings(background=image).background
    assert backdrop is not image and not backdrop.flags.writeable
    np.testing.assert_array_equal(backdrop, image)
    # Equal settings compare and hash equal, a backdrop image by value.
    assert RenderSettings(background=image) == RenderSettings(background=image.copy())
    assert hash(RenderSettings(background=image)) == hash(RenderSettings(background=image.copy()))
    assert RenderSettings(background=image) != RenderSettings(background=image * 0.5)
    assert RenderSettings(antialias=True) == RenderSettings(antialias=3) != RenderSettings()
    # One channel value stands for every channel.
    poses = _poses(1)
    kw = dict(progress=False)
    one = dict(render_frames(surface, image, poses, render=RenderSettings(background=(0.5,)), **kw))
    every = dict(render_frames(surface, image, poses, render=RenderSettings(background=0.5), **kw))
    np.testing.assert_array_equal(one[0], every[0])


@pytest.mark.parametrize(
    "field, value, error, message",
    [
        ("shape", (0, 5), "ImageError", "positive height and width"),
        ("shape", (5,), "ImageError", r"`shape` must be \(H, W\)"),
        ("background", "white", "DiffffdError", "`background` 'white' is not understood"),
        ("background", 1.5, "DiffffdError", r"`background` has values outside \[0, 1\]"),
        ("background", [0.0] * 5, "DiffffdError", "`background` .* is not understood"),
        ("antialias", 0, "DiffffdError", r"`antialias` must be False, True or .* \[1, 16\]"),
        ("antialias", 17, "DiffffdError", "`antialias`"),
        ("batch_size", 0, "DiffffdError", "`batch_size` must be at least 1"),
    ],
)
def test_render_settings_refuse_bad_values(field, value, error, message):
    import diffffd._errors as errors

    with pytest.raises(getattr(errors, error), match=message):
        RenderSettings(**{field: value})


def test_film_options_validate():
    assert FilmOptions(fps=10).fps == 10.0 and isinstance(FilmOptions(fps=10).fps, float)
    for kw, message in [
        (dict(fps=0), "`fps` must be positive"),
        (dict(fps=float("nan")), "`fps` must be positive and finite"),
        (dict(crf=52), r"`crf` must be an integer in \[0, 51\]"),
        (dict(png_compression=10), r"`png_compression` must be an integer in \[0, 9\]"),
    ]:
        with pytest.raises(DiffffdError, match=message):
            FilmOptions(**kw)


def test_source_background_is_the_image(surface, image):
    poses = _poses(3)
    kw = dict(progress=False)
    source = dict(
        render_frames(surface, image, poses, render=RenderSettings(background="source"), **kw)
    )
    given = dict(
        render_frames(surface, image, poses, render=RenderSettings(background=image), **kw)
    )
    for i in range(3):
        np.testing.assert_array_equal(source[i], given[i])
    assert np.abs(source[0] - dict(render_frames(surface, image, poses, **kw))[0]).max() > 0.1
    assert scene_hash(surface, image, poses, RenderSettings(background="source")) == scene_hash(
        surface, image, poses, RenderSettings(background=image)
    )


def test_scene_hash_follows_every_render_field(surface, image):
    poses = _poses(3)
    base = scene_hash(surface, image, poses, RenderSettings())
    assert scene_hash(surface, image, poses, RenderSettings(shape=SHAPE)) == base  # the image's
    assert scene_hash(surface, image, poses, RenderSettings(vmap=use_vmap())) == base
    assert scene_hash(surface, image, poses, RenderSettings(antialias=False)) == base
    changed = [
        RenderSettings(shape=(40, 48)),
        RenderSettings(background=0.5),
        RenderSettings(background=(0.5, 0.5, 0.4)),
        RenderSettings(background="source"),
        RenderSettings(antialias=2),
        RenderSettings(batch_size=3),
        RenderSettings(vmap=not use_vmap()),
    ]
    digests = {scene_hash(surface, image, poses, r) for r in changed}
    digests.add(scene_hash(surface, image, poses, RenderSettings(), png_compression=2))
    assert len(digests) == len(changed) + 1 and base not in digests


def test_render_frames_old_keywords_warn_and_give_the_same_frames(surface, image):
    poses = _poses(3)
    look = RenderSettings(shape=(40, 40), background=0.25, antialias=2, batch_size=2)
    new = dict(render_frames(surface, image, poses, render=look, progress=False))
    with pytest.warns(DeprecationWarning, match=r"pass render=RenderSettings\(shape=\.\.\."):
        frames = render_frames(
            surface, image, poses, shape=(40, 40), background=0.25, antialias=2, batch_size=2,
            progress=False,
        )  # fmt: skip
    old = dict(frames)
    for i in range(3):
        np.testing.assert_array_equal(old[i], new[i])


def test_write_animation_and_scene_hash_old_keywords_warn_and_do_the_same(surface, image, tmp_path):
    poses = _poses(3)
    new = write_animation(
        tmp_path / "new.gif", surface, image, poses,
        render=RenderSettings(shape=(40, 40), background=1.0),
        film=FilmOptions(fps=5, keep_frames=True), progress=False,
    )  # fmt: skip
    with pytest.warns(DeprecationWarning) as seen:
        old = write_animation(
            tmp_path / "old.gif", surface, image, poses, shape=(40, 40), background=1.0, fps=5,
            keep_frames=True, progress=False,
        )  # fmt: skip
    messages = sorted(str(w.message) for w in seen if w.category is DeprecationWarning)
    assert any("pass film=FilmOptions(fps=..., keep_frames=...)" in m for m in messages)
    assert any("pass render=RenderSettings(shape=..., background=...)" in m for m in messages)
    assert old.scene_hash == new.scene_hash and old.frames_dir is not None
    assert old.path.read_bytes() == new.path.read_bytes()

    with pytest.warns(DeprecationWarning, match=r"scene_hash\(shape=\.\.\., antialias=\.\.\.\)"):
        digest = scene_hash(surface, image, poses, shape=SHAPE, antialias=2)
    assert digest == scene_hash(surface, image, poses, RenderSettings(shape=SHAPE, antialias=2))


def _pixels(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba()).copy()


def test_overlay_style_and_the_old_drawing_keywords(surface, image):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from diffffd._plot import OverlayStyle, draw_mesh_overlay, mesh_overlay_figure

    style = OverlayStyle(show_ghosts=False, show_indices=True, mesh_color="k", linewidth=1.5)
    pose = dict(points=_poses(1).points[0])
    new = mesh_overlay_figure(MESH, image=image, surface=surface, dpi=40, style=style, **pose)
    with pytest.warns(DeprecationWarning, match=r"pass style=OverlayStyle\(show_ghosts=\.\.\."):
        old = mesh_overlay_figure(
            MESH, image=image, surface=surface, dpi=40, show_ghosts=False, show_indices=True,
            mesh_color="k", linewidth=1.5, **pose,
        )  # fmt: skip
    np.testing.assert_array_equal(_pixels(old), _pixels(new))
    assert np.abs(_pixels(new).astype(int) - _pixels(mesh_overlay_figure(
        MESH, image=image, surface=surface, dpi=40, **pose))).max() > 0  # fmt: skip

    figs, drawn = [], []
    for kw in (dict(style=style), dict(show_ghosts=False, show_indices=True, mesh_color="k",
                                       linewidth=1.5)):  # fmt: skip
        fig = Figure(figsize=(3, 3), dpi=40)
        FigureCanvasAgg(fig)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            drawn.append(draw_mesh_overlay(fig.add_subplot(), MESH, surface=surface, **kw))
        assert [w.category for w in seen] == ([] if "style" in kw else [DeprecationWarning])
        figs.append(_pixels(fig))
    assert sorted(drawn[0]) == sorted(drawn[1]) and "ghosts" not in drawn[0]
    np.testing.assert_array_equal(figs[0], figs[1])

    with pytest.raises(DiffffdError, match="`linewidth` must be a positive number"):
        OverlayStyle(linewidth=0)
    with pytest.raises(DiffffdError, match="`ghost_color` must be a matplotlib colour"):
        OverlayStyle(ghost_color="not a colour")


# --- scenes and the CLI ------------------------------------------------------------------------


def _scene(tmp_path, poses, *, image=True):
    from diffffd._io.images import write_image
    from diffffd._io.meshfile import Scene, save_scene
    from diffffd._keyframes import Pose

    y, x = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]] / 40.0
    write_image(
        tmp_path / "img.png", np.stack([np.sin(3 * x) ** 2, np.cos(2 * y) ** 2, x * y / 2], -1)
    )
    scene = Scene(
        mesh=MESH,
        image=tmp_path / "img.png" if image else None,
        levels=2,
        poses=tuple(Pose(**p) for p in poses),
    )
    save_scene(tmp_path / "scene.json", scene)
    return tmp_path / "scene.json", scene


def test_keyframes_from_scene(tmp_path):
    rng = np.random.default_rng(0)
    p1 = PTS + rng.normal(size=PTS.shape)
    _, scene = _scene(tmp_path, [dict(time=0.0), dict(time=2.0, points=p1, normal=[0.1, 0.2])])
    kf = keyframes_from_scene(scene, method="linear")
    np.testing.assert_allclose(kf.times, [0.0, 2.0])
    mid = kf(1.0)
    np.testing.assert_allclose(mid.points, (PTS + p1) / 2)
    np.testing.assert_allclose(mid.normal, [0.05, 0.1])

    _, untimed = _scene(tmp_path, [dict(), dict(points=p1)])
    with pytest.raises(KeyframeError, match="no times"):
        keyframes_from_scene(untimed)
    np.testing.assert_allclose(keyframes_from_scene(untimed, spacing=0.5).times, [0.0, 0.5])
    _, mixed = _scene(tmp_path, [dict(time=0.0), dict(points=p1)])
    with pytest.raises(KeyframeError, match=r"poses\[1\] has no time"):
        keyframes_from_scene(mixed)
    _, backwards = _scene(tmp_path, [dict(time=1.0), dict(time=0.5)])
    with pytest.raises(KeyframeError, match=r"poses\[1\] at time 0.5 comes before poses\[0\]"):
        keyframes_from_scene(backwards)
    _, empty = _scene(tmp_path, [])
    with pytest.raises(KeyframeError, match="no poses"):
        keyframes_from_scene(empty)


def test_cli_animate(tmp_path, capsys):
    rng = np.random.default_rng(1)
    poses = [dict(time=t, points=PTS + rng.normal(scale=2, size=PTS.shape)) for t in (0, 0.5, 1)]
    scene, _ = _scene(tmp_path, poses)
    out = tmp_path / "a.gif"
    rc = cli_main(["animate", str(scene), "-o", str(out), "--fps", "6", "--no-progress"])
    assert rc == 0
    assert "7 frames at 6 fps (7 rendered, 0 reused)" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.n_frames == 7
    rc = cli_main(
        ["animate", str(scene), "-o", str(tmp_path / "f/"), "--fps", "6", "--duration", "0.5",
         "--antialias", "3", "--batch-size", "2", "--no-progress"]
    )  # fmt: skip
    assert rc == 0 and len(list((tmp_path / "f").glob("frame_*.png"))) == 4
    rc = cli_main(["animate", str(scene), "-o", str(tmp_path / "f/"), "--fps", "6",
                   "--duration", "0.5", "--antialias", "3", "--batch-size", "2", "--resume",
                   "--no-progress"])  # fmt: skip
    assert rc == 0 and "(0 rendered, 4 reused)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(version="2.0"), "version 2.0 is not supported"),
        (lambda d: d["poses"][1].update(time=-1.0), r"poses\[1\] at time -1 comes before"),
        (lambda d: d["poses"][0].update(points=[[0, 0]]), r"\$\.poses\[0\]\.points: expected 16"),
        (lambda d: d.update(image=None), "names no image"),
        (lambda d: d.update(poses=[]), "no poses"),
    ],
)
def test_cli_animate_bad_scene(tmp_path, capsys, edit, message):
    scene, _ = _scene(tmp_path, [dict(time=0.0), dict(time=1.0)])
    doc = json.loads(scene.read_text())
    edit(doc)
    scene.write_text(json.dumps(doc))
    rc = cli_main(["animate", str(scene), "-o", str(tmp_path / "a.gif"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("diffffd animate: error:")
    assert re.search(message, err), err
    assert not (tmp_path / "a.gif").exists()


def test_cli_animate_not_json(tmp_path, capsys):
    bad = tmp_path / "scene.json"
    bad.write_text("{ nope")
    assert cli_main(["animate", str(bad), "-o", str(tmp_path / "a.gif")]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_write_scene_animation_follows_the_playback_and_its_overrides(tmp_path):
    import dataclasses

    from diffffd import Playback, read_image
    from diffffd._commands.film import playback_with, write_scene_animation

    rng = np.random.default_rng(3)
    poses = [dict(time=t, points=PTS + rng.normal(scale=2, size=PTS.shape)) for t in (0, 1)]
    _, scene = _scene(tmp_path, poses)
    scene = dataclasses.replace(
        scene, playback=Playback(fps=5.0, frames=3, background=(1.0, 1.0, 1.0))
    )
    res = write_scene_animation(tmp_path / "f/", scene, progress=False)
    assert res.n_frames == 3
    first = read_image(tmp_path / "f" / "frame_00000.png")
    assert np.all(first[0, 0] == 1.0)  # the playback's white background
    # An override replaces one field; a duration replaces the recorded frame count.
    playback = playback_with(scene, duration=1.0, fps=2.0, background=None)
    res = write_scene_animation(tmp_path / "g/", scene, playback=playback, progress=False)
    assert res.n_frames == 3  # floor(1 s * 2 fps) + 1
    assert np.all(read_image(tmp_path / "g" / "frame_00000.png")[0, 0] == 0.0)


def test_keyframes_from_scene_take_each_poses_method(tmp_path):
    rng = np.random.default_rng(5)
    poses = [
        dict(time=t, points=PTS + rng.normal(scale=2, size=PTS.shape), method=m)
        for t, m in ((0.0, "linear"), (0.5, None), (1.0, "cubic"), (2.0, None))
    ]
    path, scene = _scene(tmp_path, poses)
    assert keyframes_from_scene(scene).methods == ("linear", "cubic", "cubic", "cubic")
    by_default = keyframes_from_scene(scene, method="linear")  # for the poses without one
    assert by_default.methods == ("linear", "linear", "cubic", "linear")
    from diffffd import load_scene

    assert keyframes_from_scene(load_scene(path), method="linear").methods == by_default.methods


def test_cli_animate_plays_each_poses_method(tmp_path):
    from diffffd import read_image
    from diffffd._io.film import write_animation

    rng = np.random.default_rng(6)
    poses = [
        dict(time=t, points=PTS + rng.normal(scale=3, size=PTS.shape), method=m)
        for t, m in ((0.0, "linear"), (0.5, "cubic"), (1.0, "cubic"))
    ]
    path, scene = _scene(tmp_path, poses)
    assert cli_main(["animate", str(path), "-o", str(tmp_path / "f/"), "--fps", "4",
                     "--no-progress"]) == 0  # fmt: skip
    keys = Keyframes(scene.mesh, [Pose(time=p["time"], points=p["points"]) for p in poses],
                     methods=["linear", "cubic", "cubic"])  # fmt: skip
    times = frame_times(1.0, 4)
    image = read_image(scene.image)
    write_animation(
        tmp_path / "g/", Surface(scene.mesh, levels=2), image, keys.sample(times),
        film=FilmOptions(fps=4), progress=False,
    )  # fmt: skip
    for i in range(len(times)):
        a = read_image(tmp_path / "f" / f"frame_{i:05d}.png")
        b = read_image(tmp_path / "g" / f"frame_{i:05d}.png")
        np.testing.assert_array_equal(a, b)
    cubic = Keyframes(scene.mesh, keys.keys, methods=["cubic"] * 3)
    assert np.abs(cubic(0.25).points - keys(0.25).points).max() > 0.1  # the methods matter


def test_gif_ordered_dither_bands_less_and_keeps_still_frames_still(tmp_path):
    from scipy.ndimage import gaussian_filter

    from diffffd._io.film import _write_gif

    yy, xx = np.mgrid[:128, :128] / 127.0  # smooth gradients: what 256 colours band
    still = np.stack([0.2 + 0.5 * yy, 0.4 + 0.3 * xx, 0.9 - 0.4 * yy], -1)
    files = []
    for i in range(3):
        frame = still.copy()
        frame[:8, 8 * i : 8 * i + 8] = [1.0, 0.0, 0.0]  # a small moving part
        files.append(tmp_path / f"f{i}.png")
        Image.fromarray(np.rint(frame * 255).astype(np.uint8)).save(files[-1])
    rgb = [np.asarray(Image.open(f), np.float64) for f in files]

    def gif(dither):
        out = tmp_path / f"{dither}.gif"
        _write_gif(out, files, 12.0, dither=dither, progress=False)
        with Image.open(out) as im:
            got = []
            for i in range(3):
                im.seek(i)
                got.append(np.asarray(im.convert("RGB"), np.float64))
        return got

    def banding(frames):  # what the eye sees: the error of the blurred frames
        blur = (1.5, 1.5, 0)
        return np.mean([np.abs(gaussian_filter(a, blur) - gaussian_filter(b, blur)).mean()
                        for a, b in zip(frames, rgb, strict=True)])  # fmt: skip

    ordered, nearest = gif("ordered"), gif(False)
    assert banding(ordered) < 0.85 * banding(nearest), (banding(ordered), banding(nearest))
    for a, b in zip(ordered[:-1], ordered[1:], strict=True):  # the still part stays still
        np.testing.assert_array_equal(a[16:], b[16:])
    assert FilmOptions().dither == "ordered" and FilmOptions(dither=True).dither is True
    with pytest.raises(DiffffdError, match="`dither` must be 'ordered', True or False"):
        FilmOptions(dither="fs")


def test_the_film_program_has_no_python_callbacks():
    """A film's compiled batch (evaluate + render) calls nothing back in Python: a callback
    (a traced ``equinox.error_if`` check) gives the program a new persistent-cache key in
    every process, so every ``diffffd animate`` would compile it again."""
    from diffffd._animate import FrameProgram, _Plan, _render_batch

    pts = np.array([[1.0, 1.0], [14.0, 1.0], [14.0, 14.0], [1.0, 14.0], [7.5, 7.5]])
    mesh = ControlMesh(pts, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    program = FrameProgram.build(Surface(mesh, levels=1), shape=(16, 16))
    batch = (np.stack([pts, pts + 1]), np.ones((2, 0)), np.zeros((2, 0)))
    text = _render_batch.lower(
        program, np.zeros((16, 16, 3)), *batch, np.zeros(3), plan=_Plan(1, False)
    ).as_text()
    assert "render" in text.lower() or "scatter" in text  # (the program is there)
    assert "callback" not in text.lower()
