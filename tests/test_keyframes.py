"""Keyframes and scripted poses (docs/method.md §Keyframes and animation).

Invariant (docs/method.md §Invariants): keyframe-commutes.
"""

import numpy as np
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st

from diffffd import ControlMesh, KeyframeError, Surface
from diffffd._keyframes import Keyframe, Keyframes, Pose, hermite_weights, poses_at

PTS, TRI = zoo.jittered_grid(4, 4, seed=2)
MESH = ControlMesh(PTS, TRI, interpolating=[5, 1])


def _keys(times, seed=0, scale=3.0):
    rng = np.random.default_rng(seed)
    return [
        Keyframe(
            t,
            PTS + rng.normal(scale=scale, size=PTS.shape),
            tension=rng.uniform(0.3, 3.0, 2),
            normal=rng.uniform(-1, 1, 2),
        )
        for t in times
    ]


@pytest.mark.parametrize("method", ["linear", "cubic"])
def test_keys_are_reproduced_exactly_at_their_times(method):
    keys = _keys([0.0, 0.4, 1.5, 2.0])
    kf = Keyframes(MESH, keys, method=method)
    batch = kf.sample([k.time for k in keys])
    for i, k in enumerate(keys):
        np.testing.assert_allclose(batch.points[i], k.points, atol=1e-12)
        np.testing.assert_allclose(batch.tension[i], k.tension, rtol=1e-12)
        np.testing.assert_allclose(batch.normal[i], k.normal, atol=1e-12)


@given(
    st.lists(st.floats(0.05, 2.0), min_size=1, max_size=6),
    st.sampled_from(["linear", "cubic"]),
    st.floats(-1.0, 4.0),
)
def test_weights_sum_to_one(gaps, method, t):
    times = np.cumsum(gaps)
    W = hermite_weights(times, np.array([t, times[0], times[-1]]), method)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)


@pytest.fixture(scope="module")
def surface():
    return Surface(MESH, levels=2)


@given(st.integers(0, 1000), st.sampled_from(["linear", "cubic"]))
def test_keyframe_then_subdivide_equals_subdivide_then_keyframe(surface, seed, method):
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.1, 1.0, 4))
    keys = [Keyframe(t, PTS + rng.normal(scale=3, size=PTS.shape)) for t in times]
    kf = Keyframes(MESH, keys, method=method)
    t = rng.uniform(times[0], times[-1], 3)
    S = surface.limit_stencil.to_csr()
    direct = [S @ surface.extended_points_numpy(p) for p in kf.sample(t).points]
    fine_keys = np.stack([S @ surface.extended_points_numpy(k.points) for k in keys])
    W = hermite_weights(times, t, method)
    then = np.einsum("tk,knd->tnd", W, fine_keys)
    np.testing.assert_allclose(np.stack(direct), then, atol=1e-9)


def test_tension_in_log_space_and_normal_as_angle():
    k0 = Keyframe(0.0, PTS, tension=[1.0, 1.0], normal=[0.0, -1.0])
    k1 = Keyframe(1.0, PTS, tension=[4.0, 0.25], normal=[2.0, 1.0])
    mid = Keyframes(MESH, [k0, k1], method="linear")(0.5)
    np.testing.assert_allclose(mid.tension, [2.0, 0.5])
    np.testing.assert_allclose(mid.normal, [1.0, 0.0])


def test_cubic_is_c1_at_interior_keys():
    kf = Keyframes(MESH, _keys([0.0, 1.0, 1.5, 3.0], seed=5), method="cubic")
    h = 1e-6
    for t in (1.0, 1.5):
        p = kf.sample([t - h, t, t + h]).points
        left = (p[1] - p[0]) / h
        right = (p[2] - p[1]) / h
        np.testing.assert_allclose(left, right, atol=1e-3)


def test_outside_the_key_range_holds_the_end_poses():
    keys = _keys([1.0, 2.0])
    kf = Keyframes(MESH, keys)
    b = kf.sample([0.0, 5.0])
    np.testing.assert_allclose(b.points[0], keys[0].points)
    np.testing.assert_allclose(b.points[1], keys[1].points)


@pytest.mark.parametrize(
    ("keys", "match"),
    [
        (
            [{"time": 0.0, "points": PTS}, {"time": 0.0, "points": PTS}],
            r"key 1 at time 0 duplicates key 0",
        ),
        (
            [{"time": 1.0, "points": PTS}, {"time": 0.5, "points": PTS}],
            r"key 1 at time 0.5 comes before key 0",
        ),
        (
            [{"time": 0.0, "points": PTS[:-1]}],
            r"key 0: `points` has shape \(15, 2\) but the mesh has 16",
        ),
        ([{"time": 0.0, "points": PTS, "tension": [1.0]}], r"key 0: `tension` has shape \(1,\)"),
        ([{"time": 0.0, "points": PTS, "tension": [1.0, -2.0]}], r"key 0: tension entry 1"),
        ([{"time": np.nan, "points": PTS}], r"key 0: `time` must be finite"),
        (
            [{"time": 0.0, "points": PTS}, {"time": 1.0}],
            r"key 1: a keyframe needs `time` and `points`",
        ),
        ([], r"`keys` is empty"),
    ],
)
def test_bad_keyframes_name_the_key(keys, match):
    with pytest.raises(KeyframeError, match=match):
        Keyframes(MESH, keys)


def test_scripted_poses():
    def wave(t):
        p = PTS.copy()
        p[:, 1] += 2 * np.sin(t + PTS[:, 0] / 10)
        return Pose(p, np.array([1.0 + t, 1.0]), np.array([0.0, 0.1 * t]))

    batch = poses_at(MESH, wave, [0.0, 0.5, 1.0])
    assert batch.points.shape == (3, 16, 2)
    np.testing.assert_allclose(batch.tension[:, 0], [1.0, 1.5, 2.0])
    np.testing.assert_allclose(batch[2].points, wave(1.0).points)
    with pytest.raises(KeyframeError, match=r"scripted pose at time 0 \(frame 0\)"):
        poses_at(MESH, lambda t: PTS, [0.0])
    with pytest.raises(KeyframeError, match=r"scripted pose at time 0 \(frame 0\): `points`"):
        poses_at(MESH, lambda t: (PTS[:3], None, None), [0.0])


def test_checked_keys_are_kept_and_rebuild_the_same_keyframes():
    keys = _keys([0.0, 0.5, 1.25])
    kf = Keyframes(MESH, keys)
    assert [k.time for k in kf.keys] == [0.0, 0.5, 1.25]
    for mine, given_key in zip(kf.keys, keys, strict=True):
        np.testing.assert_array_equal(mine.points, given_key.points)
        np.testing.assert_array_equal(mine.tension, given_key.tension)
    again = Keyframes(MESH, kf.keys)  # e.g. after a scene file round trip
    t = np.linspace(-0.2, 1.5, 17)
    a, b = kf.sample(t), again.sample(t)
    for name in ("points", "tension", "normal"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))  # bit for bit
    # Defaults filled in: a key without tension/normal takes the mesh's own.
    plain = Keyframes(MESH, [Keyframe(0.0, MESH.points)])
    np.testing.assert_array_equal(plain.keys[0].tension, MESH.tension)


@pytest.mark.parametrize("tension", [1e-9, 0.0, -1.0, 2e3])
def test_tension_outside_the_documented_range_is_refused(tension):
    with pytest.raises(KeyframeError, match=r"tension must be a finite number in \[0.001, 1000\]"):
        Keyframes(MESH, [Keyframe(0.0, MESH.points, tension=[1.0, tension])])
