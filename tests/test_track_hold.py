"""diffffd._track.hold: where the texture holds a tracked mesh, and the continuation of the
held control points over the rest (host only, tiny meshes)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import Delaunay

from diffffd._track.hold import Filler, noise_level, texture_confidence

G = np.linspace(0.0, 40.0, 5)
GRID = np.stack([a.ravel() for a in np.meshgrid(G, G)], 1)  # 25 points, row-major in y
TRI = Delaunay(GRID).simplices
HELD = GRID[:, 0] <= 10.0  # the two left columns


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=20, max_size=20), st.floats(-3, 3), st.floats(-3, 3))
def test_unheld_points_follow_the_held_ones_within_their_range(values, dx, dy):
    # The maximum principle of the membrane: each unheld point's displacement lies within the
    # held points' range (per component); a translation of the held points is continued
    # exactly; the held points and their neighbours' own (astray) values do not matter.
    conf = np.where(HELD, 1.0, 0.0)
    fill = Filler(GRID, TRI, conf)
    u = np.zeros_like(GRID)
    u[HELD] = np.reshape(values[: 2 * HELD.sum()], (-1, 2))
    astray = GRID + u
    astray[~HELD] += 40.0  # wherever the unheld points went, they are replaced
    out = fill(astray) - GRID
    np.testing.assert_allclose(out[HELD], u[HELD], atol=1e-12)
    lo, hi = u[HELD].min(axis=0) - 1e-9, u[HELD].max(axis=0) + 1e-9
    assert np.all((out[~HELD] >= lo) & (out[~HELD] <= hi))
    moved = fill(GRID + [dx, dy] + np.where(HELD[:, None], 0.0, 7.0))
    np.testing.assert_allclose(moved, GRID + [dx, dy], atol=1e-9)


def test_partly_held_points_blend_and_unanchored_groups_keep_their_place():
    conf = np.where(HELD, 1.0, 0.0)
    conf[GRID[:, 0] == 20.0] = 0.25  # the middle column: half its own, half the continuation
    fill = Filler(GRID, TRI, conf)
    p = GRID + np.where(GRID[:, :1] == 20.0, [4.0, 0.0], [0.0, 0.0])
    out = fill(p) - GRID
    np.testing.assert_allclose(out[GRID[:, 0] == 20.0], [[2.0, 0.0]] * 5, atol=1e-9)
    # Nothing held: no filler at all; two components, one without any held point, keep it.
    assert not Filler(GRID, TRI, np.zeros(25)).active
    two = np.concatenate([GRID, GRID + [100.0, 0.0]])
    tri2 = np.concatenate([TRI, TRI + 25])
    f2 = Filler(two, tri2, np.concatenate([conf, np.zeros(25)]))
    q = two + [1.0, -1.0]
    np.testing.assert_allclose(f2(q)[25:], q[25:])


def test_noise_is_not_texture_and_the_noise_level_is_measured():
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:48, 0:48].astype(float)
    left = xx < 24
    texture = 0.5 + 0.25 * np.sin(xx / 2.3) * np.cos(yy / 3.1)
    img = np.where(left, texture, 0.6) + rng.normal(0, 0.01, (48, 48))
    assert abs(noise_level(img[:, :, None]) - 0.01) < 0.002
    pix = np.arange(48 * 48)
    halves = sp.csr_matrix(np.stack([left.ravel(), ~left.ravel()], 1).astype(float))
    c = texture_confidence(img[:, :, None], pix, halves)
    assert c[0] > 0.9 and c[1] < 0.1  # the noisy flat half is not held
    pure = 0.5 + rng.normal(0, 0.02, (48, 48, 1))
    assert texture_confidence(pure, pix, halves).max() < 0.5  # noise alone holds nothing
