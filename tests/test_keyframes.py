"""Keyframes and scripted poses (docs/method.md §Keyframes and animation).

Invariant (docs/method.md §Invariants): keyframe-commutes.
"""

import numpy as np
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st

from diffffd import ControlMesh, KeyframeError, Surface
from diffffd._keyframes import Keyframes, Pose, hermite_weights, poses_at

PTS, TRI = zoo.jittered_grid(4, 4, seed=2)
MESH = ControlMesh(PTS, TRI, interpolating=[5, 1])


def _keys(times, seed=0, scale=3.0):
    rng = np.random.default_rng(seed)
    return [
        Pose(
            PTS + rng.normal(scale=scale, size=PTS.shape),
            time=t,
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
    keys = [Pose(time=t, points=PTS + rng.normal(scale=3, size=PTS.shape)) for t in times]
    kf = Keyframes(MESH, keys, method=method)
    t = rng.uniform(times[0], times[-1], 3)
    S = surface.limit_stencil.to_csr()
    direct = [S @ surface.extended_points_numpy(p) for p in kf.sample(t).points]
    fine_keys = np.stack([S @ surface.extended_points_numpy(k.points) for k in keys])
    W = hermite_weights(times, t, method)
    then = np.einsum("tk,knd->tnd", W, fine_keys)
    np.testing.assert_allclose(np.stack(direct), then, atol=1e-9)


def test_tension_in_log_space_and_normal_as_angle():
    k0 = Pose(time=0.0, points=PTS, tension=[1.0, 1.0], normal=[0.0, -1.0])
    k1 = Pose(time=1.0, points=PTS, tension=[4.0, 0.25], normal=[2.0, 1.0])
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
    plain = Keyframes(MESH, [Pose(time=0.0, points=MESH.points)])
    np.testing.assert_array_equal(plain.keys[0].tension, MESH.tension)


@pytest.mark.parametrize("tension", [1e-9, 0.0, -1.0, 2e3])
def test_tension_outside_the_documented_range_is_refused(tension):
    with pytest.raises(KeyframeError, match=r"tension must be a finite number in \[0.001, 1000\]"):
        Keyframes(MESH, [Pose(time=0.0, points=MESH.points, tension=[1.0, tension])])


# --- the interpolation of each key (the segment from it to the next key) ---------------------


def _reference(times, values, methods, t):
    """Per-segment reference: the interpolant of ``values (K, D)`` at the scalar ``t``, as a
    cubic polynomial in ``s = t - t_i`` per segment (docs/method.md §Keyframes: a cubic takes
    Catmull-Rom tangents, one-sided at the ends, and a linear neighbour's slope)."""
    K = len(times)
    t = min(max(t, times[0]), times[-1])
    if K == 1:
        return values[0]
    i = min(int(np.searchsorted(times, t, side="right")) - 1, K - 2)
    t0, t1, v0, v1 = times[i], times[i + 1], values[i], values[i + 1]
    h = t1 - t0
    if methods[i] == "linear":
        return v0 + (t - t0) / h * (v1 - v0)

    def slope(a, b):
        return (values[b] - values[a]) / (times[b] - times[a])

    if i == 0:
        m0 = slope(0, 1)
    elif methods[i - 1] == "linear":
        m0 = slope(i - 1, i)
    else:
        m0 = slope(i - 1, i + 1)
    j = i + 1
    if j == K - 1:
        m1 = slope(j - 1, j)
    elif methods[j] == "linear":
        m1 = slope(j, j + 1)
    else:
        m1 = slope(j - 1, j + 1)
    s = t - t0
    c = (3 * (v1 - v0) / h - 2 * m0 - m1) / h
    d = (m0 + m1 - 2 * (v1 - v0) / h) / h**2
    return v0 + m0 * s + c * s**2 + d * s**3


def _old_hermite_weights(key_times, times, method):
    """The interpolation weights before keys had methods of their own (one per scene)."""
    kt = np.asarray(key_times, dtype=np.float64)
    t = np.clip(np.asarray(times, dtype=np.float64), kt[0], kt[-1])
    K = kt.size
    W = np.zeros((t.size, K))
    if K == 1:
        W[:, 0] = 1.0
        return W
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, K - 2)
    t0, t1 = kt[seg], kt[seg + 1]
    h = t1 - t0
    u = (t - t0) / h
    rows = np.arange(t.size)
    if method == "linear":
        W[rows, seg] += 1 - u
        W[rows, seg + 1] += u
        return W
    W[rows, seg] += 2 * u**3 - 3 * u**2 + 1
    W[rows, seg + 1] += -2 * u**3 + 3 * u**2
    for end, hb in ((seg, u**3 - 2 * u**2 + u), (seg + 1, u**3 - u**2)):
        lo = np.maximum(end - 1, 0)
        hi = np.minimum(end + 1, K - 1)
        scale = hb * h / (kt[hi] - kt[lo])
        np.add.at(W, (rows, hi), scale)
        np.add.at(W, (rows, lo), -scale)
    return W


_METHOD_LISTS = st.integers(1, 7).flatmap(
    lambda k: st.tuples(
        st.lists(st.floats(0.05, 2.0), min_size=k, max_size=k),
        st.lists(st.sampled_from(["linear", "cubic"]), min_size=k, max_size=k),
    )
)


@given(_METHOD_LISTS, st.integers(0, 2**16), st.lists(st.floats(-0.5, 12.0), max_size=8))
def test_mixed_methods_equal_a_per_segment_reference(gaps_methods, seed, extra):
    gaps, methods = gaps_methods
    times = np.cumsum(gaps) - gaps[0]
    keys = _keys(times, seed=seed)
    kf = Keyframes(MESH, keys, methods=methods)
    assert kf.methods == tuple(methods)
    t = np.concatenate([np.linspace(-0.3, times[-1] + 0.3, 41), times, extra])
    got = poses_at(MESH, kf, t)
    pts = np.stack([k.points.reshape(-1) for k in keys])
    logt = np.log(np.stack([k.tension for k in keys]))
    nor = np.stack([k.normal for k in keys])
    for i, ti in enumerate(t):
        want = _reference(times, pts, methods, ti).reshape(-1, 2)
        np.testing.assert_allclose(got.points[i], want, atol=1e-9)
        np.testing.assert_allclose(
            np.log(got.tension[i]), _reference(times, logt, methods, ti), atol=1e-9
        )
        np.testing.assert_allclose(got.normal[i], _reference(times, nor, methods, ti), atol=1e-9)


@given(_METHOD_LISTS, st.integers(0, 2**16))
def test_mixed_methods_are_continuous_at_every_key(gaps_methods, seed):
    gaps, methods = gaps_methods
    times = np.cumsum(gaps)
    keys = _keys(times, seed=seed)
    kf = Keyframes(MESH, keys, methods=methods)
    eps = 1e-7
    for i, k in enumerate(keys):
        near = kf.sample([k.time - eps, k.time, k.time + eps])
        for j in range(3):
            # slopes are at most ~ 2 * 6 px / 0.05 s, so eps moves a pose by < 1e-4 px
            np.testing.assert_allclose(near.points[j], k.points, atol=1e-4, err_msg=f"key {i}")
            np.testing.assert_allclose(near.normal[j], k.normal, atol=1e-4)
            np.testing.assert_allclose(near.tension[j], k.tension, rtol=1e-4)


def test_a_cubic_segment_takes_the_slope_of_a_linear_neighbour():
    times = [0.0, 1.0, 1.5, 3.0, 3.5]
    methods = ["linear", "cubic", "linear", "cubic", "cubic"]
    kf = Keyframes(MESH, _keys(times, seed=3), methods=methods)
    h = 1e-6
    for t in (1.0, 1.5, 3.0):  # linear -> cubic, cubic -> linear, linear -> cubic
        p = kf.sample([t - h, t, t + h]).points
        np.testing.assert_allclose((p[1] - p[0]) / h, (p[2] - p[1]) / h, atol=1e-3)
    # a cubic segment changes the poses against all-linear (it is not a line)
    lin = Keyframes(MESH, kf.keys, methods=["linear"] * 5)
    assert np.abs(kf(1.25).points - lin(1.25).points).max() > 0.1
    np.testing.assert_array_equal(kf(0.5).points, lin(0.5).points)  # the linear segment


@given(
    st.lists(st.floats(0.05, 2.0), min_size=1, max_size=7),
    st.sampled_from(["linear", "cubic"]),
    st.lists(st.floats(-1.0, 12.0), min_size=1, max_size=10),
)
def test_one_method_for_every_key_is_the_old_interpolation(gaps, method, t):
    times, t = np.cumsum(gaps), np.array(t)
    old = _old_hermite_weights(times, t, method)
    np.testing.assert_allclose(hermite_weights(times, t, method), old, atol=1e-12)
    np.testing.assert_allclose(hermite_weights(times, t, [method] * len(times)), old, atol=1e-12)
    keys = _keys(times, seed=len(gaps))
    by_list = Keyframes(MESH, keys, methods=[method] * len(keys)).sample(t)
    by_scene = Keyframes(MESH, keys, method=method).sample(t)
    by_key = Keyframes(
        MESH, [Pose(k.points, k.tension, k.normal, time=k.time, method=method) for k in keys]
    )
    for other in (by_list, by_key.sample(t)):
        np.testing.assert_array_equal(other.points, by_scene.points)
    if method == "linear":
        for d in range(2):
            want = [np.interp(t, times, [k.points[7, d] for k in keys])]
            np.testing.assert_allclose(by_scene.points[:, 7, d], want[0], atol=1e-9)


def test_a_keys_own_method_and_the_default():
    keys = _keys([0.0, 1.0, 2.0, 3.0], seed=1)
    own = [
        Pose(k.points, k.tension, k.normal, time=k.time, method=m)
        for k, m in zip(keys, ["linear", None, "linear", None], strict=True)
    ]
    assert Keyframes(MESH, own).methods == ("linear", "cubic", "linear", "cubic")
    assert Keyframes(MESH, own, method="linear").methods == ("linear",) * 4
    as_dicts = [{"time": k.time, "points": k.points, "method": "linear"} for k in keys]
    assert Keyframes(MESH, as_dicts).methods == ("linear",) * 4
    kf = Keyframes(MESH, own)
    assert [k.method for k in kf.keys] == list(kf.methods)  # a round trip keeps them
    assert Keyframes(MESH, kf.keys, method="linear").methods == kf.methods
    assert Keyframes(MESH, kf.keys, methods=["cubic"] * 4).methods == ("cubic",) * 4  # wins


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            {"method": "quadratic"},
            r"`method` must be one of \('linear', 'cubic'\); got 'quadratic'",
        ),
        ({"methods": ["linear", "cubic"]}, r"`methods` has 2 entries but there are 3 keys"),
        ({"methods": "linear"}, r"`methods` must be a list of methods .* use `method=`"),
        ({"methods": ["linear", "Cubic", "linear"]}, r"key 1: methods\[1\] must be one of"),
        ({"own": "spline"}, r"key 2: `method` must be one of \('linear', 'cubic'\) or None"),
    ],
)
def test_bad_methods_name_the_key(kwargs, match):
    keys = _keys([0.0, 1.0, 2.0])
    own = kwargs.pop("own", None)
    if own is not None:
        k = keys[2]
        keys[2] = Pose(k.points, k.tension, k.normal, time=k.time, method=own)
    with pytest.raises(KeyframeError, match=match):
        Keyframes(MESH, keys, **kwargs)
    with pytest.raises(KeyframeError, match=r"one per key \(3\)"):
        hermite_weights(np.array([0.0, 1.0, 2.0]), np.array([0.5]), ["linear", "cubic"])
