"""Puppets: compositing against a peer, bindings on the parent's deformed surface, gradients
through chains, draw-order keys, clipping, and the layered-file goal (diffffd._rig)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from jax.test_util import check_grads

from diffffd._animate import RenderSettings
from diffffd._io.layers import read_layers, write_ora
from diffffd._keyframes import Pose
from diffffd._mesh import ControlMesh
from diffffd._puppet import (
    Layer,
    LayeredImage,
    OrderKey,
    Part,
    Puppet,
    part_poses,
    puppet_from_layers,
)
from diffffd._render import render_mesh
from diffffd._rig import (
    PuppetProgram,
    bind_points,
    composite,
    puppet_program_for,
    render_puppet,
)
from diffffd._surface import Surface

S = 32  # canvas side


# Eager calls: the program runs its compiled per-part steps (shared by parts and programs of
# the same size buckets) instead of one compile of the whole puppet per test.
def control_points(program, points, tension, normal):
    return program.control_points(tuple(points), tuple(tension), tuple(normal))


def layers_of(program, fine):
    return program.layers(tuple(fine))


def rest_layers(program):
    """The fine rest positions of the parts and their layers."""
    fine = program.control_points(*program.rest_pose())[1]
    return fine, np.asarray(program.layers(fine))


def grid_mesh(x0, y0, x1, y1, nx=3, ny=3):
    xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    pts = np.array([[x, y] for y in ys for x in xs], float)
    tri = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i
            tri += [[a, b, c], [a, c, d]]
    return ControlMesh(pts, tri)


def picture(seed, alpha=1.0):
    rng = np.random.default_rng(seed)
    img = rng.random((S, S, 4))
    img[..., 3] = alpha
    return img


@pytest.fixture(scope="module")
def chain():
    """Three parts: a body, an arm bound to it, a hand bound to the arm (level 1)."""
    body = Part("body", grid_mesh(4, 4, 24, 24), picture(0))
    arm = Part("arm", grid_mesh(14, 10, 28, 18), picture(1, 0.7), parent="body", opacity=0.8)
    hand = Part("hand", grid_mesh(22, 12, 30, 16, 2, 2), picture(2), parent="arm")
    puppet = Puppet([body, arm, hand], (S, S), levels=1)
    return puppet, PuppetProgram.build(puppet)


def over(stack):
    """Straight RGBA layers composited bottom first (the textbook rule, NumPy)."""
    out = np.zeros(stack[0][0].shape[:2] + (4,))
    for rgb, a in stack:
        out = np.concatenate([rgb * a, a], -1) + (1 - a) * out
    a = out[..., 3:]
    return np.concatenate([np.where(a > 0, out[..., :3] / np.where(a > 0, a, 1), 0), a], -1)


def test_rest_frame_is_the_parts_rendered_and_composited(chain):
    puppet, program = chain
    _, fine = control_points(program, *program.rest_pose())
    # (the same positions as the peer's: a pixel centre exactly on the border flips with the
    # last bit of a position, and the jitted frame fuses the evaluation differently)
    frame = np.asarray(composite(layers_of(program, fine), jnp.arange(3), jnp.zeros(4)))
    jitted = np.asarray(program.frame(*program.rest_pose(), order=[0, 1, 2]))
    assert np.mean(np.any(np.abs(jitted - frame) > 1e-9, -1)) < 0.01
    stack = []
    for part, x in zip(puppet.parts, fine, strict=True):
        s = Surface(part.mesh, levels=1)
        r = np.asarray(render_mesh(x, part.image, s.rest, s.triangles, shape=(S, S)))
        stack.append((r[..., :3], r[..., 3:] * part.opacity))
    want = over(stack)
    np.testing.assert_allclose(frame, want, atol=1e-9)


def barycentric_oracle(p, rest, tri):
    """The finest rest triangle holding p and its weights, by a plain loop."""
    for t, (a, b, c) in enumerate(rest[tri]):
        m = np.array([b - a, c - a]).T
        u, v = np.linalg.solve(m, p - a)
        if u >= -1e-12 and v >= -1e-12 and u + v <= 1 + 1e-12:
            return tri[t], np.array([1 - u - v, u, v])
    return None


@given(
    st.lists(st.floats(-3, 3), min_size=18, max_size=18),
    st.floats(-0.4, 0.4),
    st.lists(st.floats(-2, 2), min_size=2, max_size=2),
)
def test_bound_points_lie_on_the_deformed_parent(chain, moves, angle, own):
    puppet, program = chain
    body, arm = puppet.parts[0], puppet.parts[1]
    c, s = np.cos(angle), np.sin(angle)
    pose = (body.mesh.points - 14) @ np.array([[c, s], [-s, c]]) + 14 + np.reshape(moves, (9, 2))
    arm_pose = arm.mesh.points + np.asarray(own)  # the arm's own offset
    points = (jnp.asarray(pose), jnp.asarray(arm_pose), program.rest_points[2])
    ctrl, fine = control_points(program, points, program.rest_tension, program.rest_normal)
    parent = Surface(body.mesh, levels=1)
    deformed = np.asarray(parent.evaluate(pose))
    np.testing.assert_allclose(np.asarray(fine[0]), deformed, atol=1e-9)
    checked = 0
    for i, p in enumerate(arm.mesh.points):
        hit = barycentric_oracle(p, parent.rest, parent.triangles)
        if hit is None:
            continue
        vertices, w = hit
        np.testing.assert_allclose(np.asarray(ctrl[1][i]), w @ deformed[vertices] + own, atol=1e-6)
        checked += 1
    assert checked >= 3  # the shoulder points of the arm lie on the body


def test_outside_points_move_rigidly_with_a_rigid_parent(chain):
    puppet, program = chain
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, s], [-s, c]])  # row vectors: x @ rot turns by +0.3
    pts = tuple((np.asarray(p) - 14) @ rot + 14 + [1.5, -2.0] for p in program.rest_points)
    ctrl, _ = control_points(
        program,
        (pts[0], program.rest_points[1], program.rest_points[2]),
        program.rest_tension,
        program.rest_normal,
    )
    np.testing.assert_allclose(np.asarray(ctrl[1]), pts[1], atol=1e-6)  # the whole arm
    np.testing.assert_allclose(np.asarray(ctrl[2]), pts[2], atol=1e-6)  # and the hand on it


def test_binding_of_points_outside_is_the_nearest_border_point():
    rest = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    b = bind_points([[2.0, -1.0], [5.0, 5.0]], rest, [[0, 1, 2]])
    q = np.einsum("pk,pkd->pd", b.weights, rest[b.vertices])
    np.testing.assert_allclose(q, [[2.0, 0.0], [2.0, 2.0]])
    np.testing.assert_allclose(b.offset, [[0.0, -1.0], [3.0, 3.0]])


def test_gradients_through_a_two_level_chain(chain):
    puppet, program = chain
    rest = program.rest_points

    def hand_positions(body_points):
        _, fine = control_points(
            program, (body_points, rest[1], rest[2]), program.rest_tension, program.rest_normal
        )
        return fine[2][::3]

    pose = np.asarray(rest[0]) + np.random.default_rng(3).normal(0, 1, (9, 2))
    check_grads(hand_positions, (jnp.asarray(pose),), order=1, modes=("rev", "fwd"))
    moved = np.asarray(hand_positions(jnp.asarray(pose + [1.0, 0.0])))
    assert np.abs(moved - np.asarray(hand_positions(jnp.asarray(pose)))).max() > 0.1  # it follows


def test_order_key_switches_at_its_time_and_changes_only_the_overlap():
    a = Part("a", grid_mesh(2, 2, 20, 20), picture(4))
    b = Part("b", grid_mesh(12, 12, 30, 30), picture(5))
    puppet = Puppet([a, b], (S, S), levels=1, order_keys=[OrderKey(1.0, ["b", "a"])])
    render = RenderSettings(batch_size=3)
    frames = dict(render_puppet(puppet, [0.0, 1.0 - 1e-6, 1.0], render=render))
    assert np.array_equal(frames[0], frames[1])
    # drawn in boxes (render_puppet) or on the whole canvas: the same frames
    program = PuppetProgram.build(puppet)
    whole = dict(render_puppet(puppet, [0.0, 1.0 - 1e-6, 1.0], render=render, program=program))
    for i in range(3):
        assert np.mean(np.any(np.abs(whole[i] - frames[i]) > 1e-9, -1)) < 0.01
    before, after = frames[1], frames[2]
    alpha = rest_layers(program)[1][..., 3]
    overlap = (alpha[0] > 0) & (alpha[1] > 0)
    changed = np.any(before != after, axis=-1)
    assert changed.any() and not (changed & ~overlap).any()


def test_a_clipped_part_has_no_alpha_where_its_clip_has_none():
    eye_white = Part("white", grid_mesh(6, 6, 20, 20), picture(6), visible=False)
    pupil = Part("pupil", grid_mesh(14, 10, 28, 24), picture(7), clip="white")
    puppet = Puppet([eye_white, pupil], (S, S), levels=1)
    program = PuppetProgram.build(puppet)
    fine, layers = rest_layers(program)
    white = np.asarray(program.render_part(0, fine[0]))[..., 3]
    assert (layers[1][..., 3][white == 0] == 0).all()
    assert (layers[1][..., 3] > 0).any() and (layers[0] == 0).all()  # the hidden clip not drawn
    frame = np.asarray(program.frame(*program.rest_pose(), order=[0, 1]))
    assert (frame[..., 3][white == 0] == 0).all()
    # drawn in boxes (the clip's box is not the pupil's): composited in the boxes alike
    boxed = puppet_program_for(puppet, [part_poses(p, np.array([0.0])) for p in puppet.parts])
    assert boxed.windows[0] != boxed.windows[1]
    in_boxes = np.asarray(boxed.frame(*boxed.rest_pose(), order=[1, 0], background=[0, 0, 1, 0.5]))
    peer = composite(jnp.asarray(layers), jnp.asarray([1, 0]), jnp.asarray([0, 0, 1, 0.5]))
    assert np.mean(np.any(np.abs(in_boxes - np.asarray(peer)) > 1e-9, -1)) < 0.01


def test_bad_puppets_are_refused():
    mesh = grid_mesh(2, 2, 10, 10)
    a = Part("a", mesh, picture(0))
    with pytest.raises(ValueError, match="unique"):
        Puppet([a, a], (S, S))
    with pytest.raises(ValueError, match="parent 'x' names no part"):
        Puppet([Part("b", mesh, picture(0), parent="x")], (S, S))
    with pytest.raises(ValueError, match="loops"):
        Puppet(
            [Part("a", mesh, picture(0), parent="b"), Part("b", mesh, picture(0), parent="a")],
            (S, S),
        )
    with pytest.raises(ValueError, match="every part once"):
        Puppet([a], (S, S), order_keys=[OrderKey(0.0, ["a", "a"])])
    with pytest.raises(ValueError, match="poses\\[0\\] must be a diffffd.Pose with a time"):
        Part("c", mesh, picture(0), poses=[Pose(mesh.points)])


def _psnr(a, b):
    return 10 * np.log10(1.0 / np.mean((a - b) ** 2))


def test_moving_the_arm_reveals_the_torso_of_a_three_layer_ora(tmp_path):
    """The goal: background, torso, arm over the torso; moving the arm shows the torso's own
    pixels where the arm was (PSNR > 40 dB against the torso layer there)."""
    h = w = 64
    rng = np.random.default_rng(8)
    yy, xx = np.mgrid[:h, :w]
    back = np.concatenate([rng.random((h, w, 3)) * 0.3, np.ones((h, w, 1))], -1)
    torso = np.zeros((40, 24, 4))
    torso[4:36, 2:22] = np.concatenate(
        [
            np.stack([np.sin(xx[4:36, 2:22] / 3) * 0.4 + 0.5] * 3, -1) * [1, 0.8, 0.6],
            np.ones((32, 20, 1)),
        ],
        -1,
    )
    arm = np.zeros((10, 30, 4))
    arm[2:8, 1:29] = [0.9, 0.1, 0.1, 1.0]
    pic = LayeredImage(
        (h, w),
        [
            Layer("background", back),
            Layer("torso", torso, offset=(20, 12)),
            Layer("arm", arm, offset=(24, 24)),
        ],
    )
    pic = read_layers(write_ora(tmp_path / "character.ora", pic))
    puppet = puppet_from_layers(pic, n_points=40, levels=1, parents={"arm": "torso"})
    arm_part = puppet.parts[2]
    lifted = arm_part.mesh.points + [0.0, 30.0]  # the arm swings down, off the torso
    puppet = puppet.replace_part("arm", poses=[Pose(time=0.0), Pose(lifted, time=1.0)])
    # the program render_puppet builds (parts drawn in their boxes), kept for the layers
    program = puppet_program_for(
        puppet, [part_poses(p, np.array([0.0, 1.0])) for p in puppet.parts]
    )
    frames = render_puppet(puppet, [0.0, 1.0], render=RenderSettings(batch_size=2), program=program)
    rest, moved = (f for _, f in frames)
    arm_alpha = rest_layers(program)[1][2][..., 3]
    torso_canvas = np.zeros((h, w, 4))
    torso_canvas[12:52, 20:44] = pic.layers[1].image
    solid = torso_canvas[..., 3] == 1
    from scipy.ndimage import binary_erosion

    solid = binary_erosion(solid, iterations=2)
    pts = puppet.parts[2].poses[1].points
    moved_arm = np.zeros((h, w), bool)
    moved_arm[
        int(pts[:, 1].min()) - 1 : int(pts[:, 1].max()) + 2,
        int(pts[:, 0].min()) - 1 : int(pts[:, 0].max()) + 2,
    ] = True
    revealed = (arm_alpha > 0.99) & solid & ~moved_arm
    assert revealed.sum() > 60
    arm_colour = pic.layers[2].image[4, 4, :3]
    assert np.abs(rest[revealed][:, :3] - arm_colour).max() < 1e-6  # the arm there at rest
    psnr = _psnr(moved[revealed][:, :3], torso_canvas[revealed][:, :3])
    assert psnr > 40, psnr


def test_films_in_batches_equal_frames_one_by_one(chain):
    """A film of at least two batches is rendered batch by batch (each step looping over the
    frames, the last batch padded); its frames are the frame-by-frame ones (a bound arm, an
    order key)."""
    puppet, _ = chain
    body = puppet.parts[0]
    moved = body.mesh.points + np.array([1.5, -1.0])
    parts = [
        dataclasses.replace(body, poses=(Pose(time=0.0), Pose(moved, time=1.0))),
        puppet.parts[1],
    ]
    film = Puppet(parts, puppet.shape, levels=1, order_keys=[OrderKey(0.5, ["arm", "body"])])
    times = np.linspace(0.0, 1.0, 5)
    batched = dict(render_puppet(film, times, render=RenderSettings(batch_size=2)))
    single = dict(render_puppet(film, times, render=RenderSettings(batch_size=8)))
    assert sorted(batched) == list(range(5))
    for i in range(5):
        np.testing.assert_allclose(batched[i], single[i], atol=1e-9)
    assert np.abs(batched[0] - batched[4]).max() > 0.1  # the film moves
