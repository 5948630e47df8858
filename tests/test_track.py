"""diffffd.track, its keys, film reading and ``diffffd track`` (small films, host solves only)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import diffffd
from diffffd._cli import main
from diffffd._commands import track as track_cmd
from diffffd._errors import FitError, ImageError
from diffffd._io.frames import read_film
from diffffd._track.core import TrackSettings, frame_order

N = 48
CENTRE = np.array([23.5, 23.5])
# The test films swing 2.5 px within 7 frames, faster than the default smoothing assumes.
FAST = TrackSettings(levels=1, smoothing=0.25)


def _texture(x, y):
    return 0.5 + 0.22 * np.sin(x / 3.1) * np.cos(y / 4.3) + 0.15 * np.sin((x + y) / 5.7)


def _motion(t: int, frames: int):
    """``(A, d)``: reference point x is at ``CENTRE + A (x - CENTRE) + d`` in frame t."""
    u = t / (frames - 1)
    a = 0.04 * np.sin(np.pi * u)
    A = np.array([[1.0 + a, 0.3 * a], [-0.3 * a, 1.0 - 0.5 * a]])
    d = np.array([2.5 * np.sin(np.pi * u), 1.5 * u])
    return A, d


def truth(t: int, frames: int, xy: np.ndarray) -> np.ndarray:
    A, d = _motion(t, frames)
    return CENTRE + (xy - CENTRE) @ A.T + d


def make_film(frames: int = 7, occluder: bool = False) -> np.ndarray:
    yy, xx = np.mgrid[0:N, 0:N].astype(np.float64)
    out = []
    for t in range(frames):
        A, d = _motion(t, frames)
        q = np.stack([xx.ravel(), yy.ravel()], 1) - CENTRE - d
        src = q @ np.linalg.inv(A).T + CENTRE
        f = _texture(src[:, 0], src[:, 1]).reshape(N, N)
        if occluder and 0 < t < frames - 1:  # a flat disc crossing the picture, in front
            cx = 8 + (N - 16) * t / (frames - 1)
            f = np.where((xx - cx) ** 2 + (yy - 22) ** 2 < 6.5**2, 0.95, f)
        out.append(f)
    return np.clip(np.stack(out), 0, 1)


@pytest.fixture(scope="module")
def surface():
    g = np.linspace(3.0, 44.0, 4)
    xs, ys = np.meshgrid(g, g)
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    from scipy.spatial import Delaunay

    mesh = diffffd.ControlMesh(pts, Delaunay(pts).simplices)
    return diffffd.Surface(mesh, levels=1)


def _inner_pixels(surface):
    from diffffd._warp import pixel_rows

    pix, verts, w = pixel_rows(np.asarray(surface.rest), surface.triangles, (N, N))
    xy = np.stack([pix % N, pix // N], 1).astype(np.float64)
    keep = np.all((xy > 10) & (xy < N - 11), axis=1)  # away from the border, whose fit is loose
    return xy[keep], verts[keep], w[keep]


def _errors(result, surface, frames):
    xy, verts, w = _inner_pixels(surface)
    out = []
    for t in range(frames):
        fin = result.limit(result.points[t], result.tension[t], result.normal[t])
        q = np.einsum("pk,pkd->pd", w, fin[verts])
        out.append(np.linalg.norm(q - truth(t, frames, xy), axis=1).mean())
    return np.array(out)


@pytest.fixture(scope="module")
def tracked(surface):
    film = make_film()
    return diffffd.track(surface, film, settings=FAST, fps=12, progress=False), film


def test_tracked_poses_match_the_known_motion(tracked, surface):
    result, film = tracked
    assert result.success, result.message
    assert result.points.shape == (7, surface.mesh.n_points, 2)
    assert result.tension.shape == result.normal.shape == (7, 0)
    err = _errors(result, surface, 7)
    assert err[0] < 1e-9  # the reference is the rest pose
    np.testing.assert_array_equal(result.points[0], surface.mesh.points)
    assert err.max() < 0.1, err
    assert result.confidence.min() > 0.9 and np.all(np.isfinite(result.residual))


def test_reference_in_the_middle_tracks_both_ways(surface):
    film = make_film()
    assert frame_order(7, 3) == [(4, 1), (5, 1), (6, 1), (2, -1), (1, -1), (0, -1)]
    # The mesh's rest pose must lie on the reference frame: move it there first.
    A, d = _motion(3, 7)
    rest = CENTRE + (np.asarray(surface.mesh.points) - CENTRE) @ A.T + d
    mesh = diffffd.ControlMesh(rest, surface.mesh.triangles)
    s3 = diffffd.Surface(mesh, levels=1)
    result = diffffd.track(s3, film, reference=3, settings=FAST, progress=False)
    assert result.success
    xy = np.asarray(s3.rest)
    inner = np.all((xy > 12) & (xy < N - 13), axis=1)
    for t in (0, 6):  # back to the reference's coordinates, then on to frame t
        fin = result.limit(result.points[t], result.tension[t], result.normal[t])[inner]
        x0 = CENTRE + np.linalg.solve(A, (xy[inner] - CENTRE - d).T).T
        assert np.abs(fin - truth(t, 7, x0)).max() < 0.25


def test_the_gain_follows_a_slow_brightness_drift(surface):
    # Contrast lost 1.2 % a frame, less than gain_refit: the gain measured at each fitted pose
    # is kept and the next frames' prediction follows the drift (before, it stayed at the
    # first frame's value until the lag passed gain_refit).
    g = 1.0 - 0.012 * np.arange(7)
    film = make_film() * g[:, None, None] + 0.03 * (1 - g)[:, None, None]
    result = diffffd.track(surface, film, settings=FAST, progress=False)
    assert result.success, result.message
    for v in (0.3, 0.7):  # a reference intensity, seen in frame t, mapped back by the gain
        seen = g * v + 0.03 * (1 - g)
        back = result.gain[:, 0, 0] * seen + result.gain[:, 0, 1]
        assert np.abs(back - v).max() < 6e-3, back  # 0.0098 at 0.3 before
    assert _errors(result, surface, 7).max() < 0.1


def test_an_occluder_crossing_does_not_break_the_track(surface):
    # A disc covering a fifth of the inner mesh crosses it (and a little noise, 0.01).
    film = make_film(occluder=True)
    film = np.clip(film + np.random.default_rng(1).normal(0, 0.01, film.shape), 0, 1)
    result = diffffd.track(surface, film, settings=FAST, progress=False)
    err = _errors(result, surface, 7)
    assert result.success, result.message
    assert err.max() < 0.5, err  # the occluded parts held near their course
    assert err[-1] < 0.15, err  # and the clear frame after it tracked as before
    l2 = dataclasses.replace(FAST, penalty="l2", penalty_scale=0.05)
    plain = diffffd.track(
        surface, film, settings=dataclasses.replace(l2, occluders=False), progress=False
    )
    assert err.max() < 0.5 * _errors(plain, surface, 7).max()  # the occluder drags an L2 fit
    masked = diffffd.track(surface, film, settings=l2, progress=False)
    assert _errors(masked, surface, 7).max() < 0.5 * _errors(plain, surface, 7).max()


def test_the_occluder_mask_covers_the_disc_where_the_texture_matches_it_too(surface):
    """At the true pose the mask holds the whole disc, also where the texture under it
    happens to match the disc's brightness (the hull), and little else."""
    from diffffd._track.core import _Warp

    film = make_film()
    ref = film[0][:, :, None].astype(np.float64)
    warp = _Warp(surface, ref, FAST)
    yy, xx = np.mgrid[0:N, 0:N]
    disc = (xx - 24) ** 2 + (yy - 22) ** 2 < 8.0**2
    notch = disc & (xx > 24) & (np.abs(yy - 22) < 3)  # where the texture matches the disc
    frame = np.where(disc & ~notch, 0.95, film[0])
    fin = np.asarray(surface.evaluate(np.asarray(surface.mesh.points)), np.float64)
    unit = np.array([[1.0, 0.0]])
    hidden = warp.occluder_mask(frame[:, :, None], fin, unit)
    assert hidden is not None
    at = warp.pixels
    assert hidden[(disc & ~notch).reshape(-1)[at]].mean() > 0.95
    assert hidden[notch.reshape(-1)[at]].mean() > 0.9  # the hull fills the notch
    near = ((xx - 24) ** 2 + (yy - 22) ** 2 < 12.0**2).reshape(-1)[at]
    assert not hidden[~near].any()  # grown a few px, no further
    assert (
        warp.occluder_mask(
            film[0][:, :, None].astype(np.float64),
            np.asarray(fin, np.float64),
            np.array([[1.0, 0.0]]),
        )
        is None
    )


# The worst pixel of a frame reported fine: 2.2 px with the hold at the defaults (2.1 with
# the fits' smoothness 1e-4 of earlier sessions), 7.6 px without it (3.6 at smoothness 1e-4).
TRUSTED_PX = 2.5


def _flat_film(frames: int = 9) -> np.ndarray:
    """The test motion on a picture whose right part is nearly flat (a faint ramp, like a
    sky), a disc of little contrast crossing that part."""
    yy, xx = np.mgrid[0:N, 0:N].astype(np.float64)
    out = []
    for t in range(frames):
        A, d = _motion(t, frames)
        q = np.stack([xx.ravel(), yy.ravel()], 1) - CENTRE - d
        src = q @ np.linalg.inv(A).T + CENTRE
        f = np.where(src[:, 0] < 22, _texture(src[:, 0], src[:, 1]), 0.6 + 0.002 * src[:, 1])
        f = f.reshape(N, N)
        if 0 < t < frames - 1:
            cx = 26 + 14 * t / (frames - 1)
            f = np.where((xx - cx) ** 2 + (yy - 24) ** 2 < 6**2, 0.66, f)
        out.append(f)
    return np.clip(np.stack(out), 0, 1)


def test_a_flat_region_dragged_by_an_occluder_is_held_or_reported():
    # Nothing in a flat region holds the mesh: a faint disc crossing it drags it (3.1 px at
    # worst, every frame "ok", before the hold). Its control points must follow the textured
    # ones (TrackSettings.hold), or the frames must be reported.
    g = np.linspace(3.0, 44.0, 5)
    pts = np.stack([a.ravel() for a in np.meshgrid(g, g)], 1)
    from scipy.spatial import Delaunay

    s = diffffd.Surface(diffffd.ControlMesh(pts, Delaunay(pts).simplices), levels=1)
    film = _flat_film()
    xy, verts, w = _inner_pixels(s)

    def worst(result):
        out = []
        for t in range(9):
            fin = result.limit(result.points[t], result.tension[t], result.normal[t])
            q = np.einsum("pk,pkd->pd", w, fin[verts])
            out.append(np.linalg.norm(q - truth(t, 9, xy), axis=1).max())
        return np.array(out)

    result = diffffd.track(s, film, settings=FAST, progress=False)
    err, trusted = worst(result), result.frame_success
    assert trusted[[0, 8]].all()  # the frames without the disc are tracked
    assert err[trusted].max() < TRUSTED_PX, (err, trusted)
    assert any("untextured" in m for m in result.messages)  # the drag is said
    loose = diffffd.track(s, film, settings=dataclasses.replace(FAST, hold=False), progress=False)
    assert worst(loose).max() > 1.5 * err.max()  # without the hold it drifts (the old miss)


def test_a_frame_that_fails_is_reported_and_the_track_recovers(surface):
    film = make_film()
    film[3] = np.random.default_rng(0).random((N, N))  # one frame of pure noise
    result = diffffd.track(surface, film, settings=FAST, progress=False)
    assert not result.success and result.failed == (3,)
    reason = result.messages[3]  # too few pixels match, or the fit itself is not trusted
    assert ("confidence" in reason or "fit failed" in reason) and "failed" in result.message
    err = _errors(result, surface, 7)
    assert err[[1, 2, 4, 5, 6]].max() < 0.15, err  # the frames after it are tracked again


def test_key_reduction_holds_its_tolerance_against_the_full_track(tracked, surface):
    result, _ = tracked
    for method, tol in (("cubic", 0.1), ("linear", 0.4)):
        scene = result.scene(keys="auto", tolerance=tol, method=method)
        assert 2 <= len(scene.poses) < result.n_frames
        assert scene.playback.fps == 12 and scene.playback.frames == 7
        # Independently: play the scene as `diffffd animate` does, evaluate with JAX.
        from diffffd._scene import playback_times

        keys = scene.keyframes()
        poses = keys.sample(playback_times(keys, scene.playback))
        assert len(poses) == result.n_frames
        worst = 0.0
        for t in range(result.n_frames):
            played = np.asarray(surface.evaluate(poses.points[t]))
            tracked_t = np.asarray(surface.evaluate(result.points[t]))
            worst = max(worst, float(np.linalg.norm(played - tracked_t, axis=1).max()))
        assert worst <= tol + 1e-9
        assert scene.metadata["track"]["max_key_error"] <= tol
    every = result.scene(keys="all")
    assert len(every.poses) == result.n_frames
    loose = result.scene(keys="auto", tolerance=100.0)
    assert len(loose.poses) == 2  # first and last


def _write_film_files(tmp_path, film8: np.ndarray):
    """The same 8-bit grey frames as a folder of PNGs, an animated GIF and a lossless video."""
    import imageio_ffmpeg
    from PIL import Image

    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(film8):  # numbered out of lexical order on purpose
        Image.fromarray(f).save(folder / f"f{i * 5}.png")
    gif = tmp_path / "film.gif"
    ims = [Image.fromarray(f) for f in film8]
    ims[0].save(gif, save_all=True, append_images=ims[1:], duration=100, loop=0)
    video = tmp_path / "film.mkv"
    w = imageio_ffmpeg.write_frames(
        str(video), (N, N), fps=10, codec="ffv1", pix_fmt_in="rgb24", pix_fmt_out="bgr0",
        macro_block_size=1,
    )  # fmt: skip
    w.send(None)
    for f in film8:
        w.send(np.ascontiguousarray(np.repeat(f[:, :, None], 3, axis=2)))
    w.close()
    return folder, gif, video


def test_video_gif_and_folder_give_the_same_frames(tmp_path):
    film8 = (make_film(5) * 255).round().astype(np.uint8)
    folder, gif, video = _write_film_files(tmp_path, film8)
    want = film8.astype(np.float32)[..., None] / 255
    a, b, c = read_film(folder), read_film(gif), read_film(video)
    assert a.frames.shape == b.frames.shape == (5, N, N, 1) == c.frames.shape
    np.testing.assert_array_equal(a.frames, want)
    np.testing.assert_array_equal(b.frames, want)
    np.testing.assert_array_equal(c.frames, want)
    assert a.fps is None and b.fps == pytest.approx(10.0) and c.fps == pytest.approx(10.0)
    assert a.names[:3] == ("f0.png", "f5.png", "f10.png")


def test_bad_frames_raise_clear_errors(surface, tmp_path):
    film = make_film(3)
    with pytest.raises(ImageError, match="at least 2 frames"):
        diffffd.track(surface, film[:1], progress=False)
    with pytest.raises(ImageError, match="frame 1 has shape"):
        diffffd.track(surface, [film[0], film[1][:40]], progress=False)
    with pytest.raises(ImageError, match="dtype uint8"):
        diffffd.track(surface, (film * 255).astype(np.uint8), progress=False)
    with pytest.raises(FitError, match="reference"):
        diffffd.track(surface, film, reference=3, progress=False)
    with pytest.raises(FitError, match="min_confidence"):
        TrackSettings(min_confidence=2)
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(ImageError, match="broken.mp4"):
        read_film(bad)
    folder = tmp_path / "sizes"
    folder.mkdir()
    diffffd.write_image(folder / "a1.png", film[0])
    diffffd.write_image(folder / "a2.png", film[1][:40])
    with pytest.raises(ImageError, match="a2.png is 48x40"):
        read_film(folder)


@pytest.mark.parametrize(
    "case, message",
    [("one", "at least 2 frames"), ("sizes", "same size"), ("garbage", "cannot decode")],
)
def test_cli_refuses_bad_films_and_writes_nothing(tmp_path, capsys, case, message):
    film = make_film(3)
    if case == "one":
        path = tmp_path / "one"
        path.mkdir()
        diffffd.write_image(path / "f1.png", film[0])
    elif case == "sizes":
        path = tmp_path / "sizes"
        path.mkdir()
        diffffd.write_image(path / "f1.png", film[0])
        diffffd.write_image(path / "f2.png", film[1][:, :40])
    else:
        path = tmp_path / "garbage.mp4"
        path.write_bytes(b"\x00" * 64)
    out = tmp_path / "out" / "scene.json"
    out.parent.mkdir()
    assert main(["track", str(path), "-o", str(out), "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert list(out.parent.iterdir()) == []


def _film_folder(tmp_path, film):
    folder = tmp_path / "film"
    folder.mkdir()
    for i, f in enumerate(film):
        diffffd.write_image(folder / f"frame_{i:03d}.png", f)
    return folder


def test_resume_gives_the_same_scene_as_a_straight_run(tmp_path, surface, monkeypatch, capsys):
    folder = _film_folder(tmp_path, make_film())
    mesh = tmp_path / "mesh.json"
    diffffd.save_mesh(mesh, surface.mesh)
    args = ["track", str(folder), "--mesh", str(mesh), "--levels", "1", "--no-progress"]
    straight = tmp_path / "straight.json"
    assert main([*args, "-o", str(straight)]) == 0
    resumed = tmp_path / "resumed.json"
    save = track_cmd._save_checkpoint
    calls = []

    def interrupt_after_three(path, partial, digest):
        save(path, partial, digest)
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(track_cmd, "_save_checkpoint", interrupt_after_three)
    assert main([*args, "-o", str(resumed)]) == 130
    err = capsys.readouterr().err
    assert "--resume" in err and "resumed.json.track.npz" in err
    assert not resumed.exists() and (tmp_path / "resumed.json.track.npz").exists()
    monkeypatch.setattr(track_cmd, "_save_checkpoint", save)
    frames_done = []
    real_track = track_cmd.track_frames

    def counting(*a, **k):
        inner = k["on_frame"]
        k["on_frame"] = lambda t, p: (frames_done.append(t), inner(t, p))
        return real_track(*a, **k)

    monkeypatch.setattr(track_cmd, "track_frames", counting)
    assert main([*args, "-o", str(resumed), "--resume"]) == 0
    assert len(frames_done) == 3  # 6 frames after the reference: 3 done before, 3 now
    a, b = json.loads(straight.read_text()), json.loads(resumed.read_text())
    b["image"] = a["image"] = None  # each names its own reference picture
    assert a == b
    assert not (tmp_path / "resumed.json.track.npz").exists()


def test_track_cli_makes_a_mesh_and_the_scene_animates(tmp_path, capsys):
    # A textured disc on black: `diffffd mesh`'s outline finds it on the reference frame.
    film = make_film(6)
    yy, xx = np.mgrid[0:N, 0:N]
    film = film * (((xx - 23.5) ** 2 + (yy - 23.5) ** 2) < 21**2)
    folder = _film_folder(tmp_path, film)
    out = tmp_path / "scene.json"
    code = main(["track", str(folder), "-o", str(out), "--points", "30", "--levels", "1",
                 "--fps", "8", "--no-progress"])  # fmt: skip
    printed = capsys.readouterr()
    assert code in (0, 1), printed.err  # (1: a frame failed; the scene is still written)
    assert (tmp_path / "scene.reference.png").exists()
    scene = diffffd.load_scene(out)
    assert scene.playback.fps == 8 and scene.playback.frames == 6
    assert scene.image == (tmp_path / "scene.reference.png").resolve()
    # Opens in `diffffd edit`: the keys on its timeline, the film's playback kept.
    from diffffd._editor.cli import open_document

    doc, _ = open_document(str(out))
    assert len(doc.state.keys) == len(scene.poses) and doc.playback.fps == 8
    # Plays in `diffffd animate` at the film's fps, and renders another picture on the mesh.
    other = tmp_path / "other.png"
    diffffd.write_image(other, np.full((N, N, 3), 0.5))
    gif = tmp_path / "replay.gif"
    assert main(["animate", str(out), "-o", str(gif), "--image", str(other),
                 "--no-progress"]) == 0  # fmt: skip
    film_back = read_film(gif)
    assert len(film_back) == 6 and film_back.fps == pytest.approx(8, rel=0.1)
    inside = film_back.frames[:, 20:28, 20:28]
    assert np.allclose(inside, 0.5, atol=0.02)  # the grey picture, not the reference


def test_merge_search_keeps_fewer_keys_than_greedy_within_tolerance(monkeypatch):
    """A wiggly 40-frame course: the merge search beats greedy insertion and pruning, and the
    keys it keeps hold the tolerance when the scene's Keyframes play them."""
    from diffffd._track import keys as keys_mod

    F = 40
    rng = np.random.default_rng(17)
    f, ph, a = rng.uniform(0.5, 3, 3), rng.uniform(0, 6, 3), rng.uniform(1, 4, 3)
    u = np.arange(F) / (F - 1)
    x = sum(a[i] * np.sin(2 * np.pi * f[i] * u + ph[i]) for i in range(3))
    rest = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    points = rest + np.stack([x, 0.5 * x], 1)[:, None, :] * np.array([[1.0], [-1.0], [0.5]])
    points = points + 0.02 * rng.normal(size=points.shape)
    zeros, times = np.zeros((F, 0)), np.arange(F) / 24.0

    def limit(p, _t, _n):
        return p

    tol = 0.1
    merged = keys_mod.select_keys(limit, (points, zeros, zeros), times, tolerance=tol)
    monkeypatch.setattr(keys_mod, "_merge", lambda frames, best, fitted, tolerance: (frames, best))
    greedy = keys_mod.select_keys(limit, (points, zeros, zeros), times, tolerance=tol)
    assert merged.frames[0] == 0 and merged.frames[-1] == F - 1
    assert merged.frames.size < greedy.frames.size
    mesh = diffffd.ControlMesh(rest, [[0, 1, 2]])
    keyed = zip(merged.points, merged.frames, strict=True)
    poses = [diffffd.Pose(p, time=float(times[i])) for p, i in keyed]
    played = diffffd.Keyframes(mesh, poses, method="cubic").sample(times).points
    worst = float(np.linalg.norm(played - points, axis=2).max())
    assert worst <= tol + 1e-9
    assert np.isclose(worst, merged.errors.max())
