"""A zoo of named small control meshes, each stressing one feature (valid and invalid)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay


def oriented(pts, tri):
    """``tri`` with every face turned to positive signed area (for raw Delaunay output)."""
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = tri.copy()
    tri[area < 0] = tri[area < 0][:, [0, 2, 1]]
    return tri


def fan(k: int, radius: float = 10.0):
    """One interior vertex (0) of valence k; the ring vertices are border vertices of valence 3."""
    ang = 2 * np.pi * np.arange(k) / k
    pts = np.concatenate([[[0.0, 0.0]], radius * np.stack([np.cos(ang), np.sin(ang)], 1)])
    tri = np.array([[0, 1 + i, 1 + (i + 1) % k] for i in range(k)])
    return pts + 50.0, tri


def grid(nx: int = 5, ny: int = 5, h: float = 10.0, alternate: bool = False):
    """A regular grid: interior valence 6; border vertices of valence 2, 3 and 4."""
    xs, ys = np.meshgrid(np.arange(nx), np.arange(ny))
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(float) * h
    tri = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a = j * nx + i
            b, c, d = a + 1, a + nx, a + nx + 1
            if alternate and (i + j) % 2:
                tri += [[a, b, c], [b, d, c]]
            else:
                tri += [[a, b, d], [a, d, c]]
    return pts, np.array(tri)


def jittered_grid(nx=6, ny=6, h=10.0, amount=0.25, seed=0):
    pts, tri = grid(nx, ny, h, alternate=True)
    rng = np.random.default_rng(seed)
    return pts + rng.uniform(-amount, amount, pts.shape) * h, tri


def with_hole():
    """A 6x6 grid with one cell in the middle removed (an inner boundary loop)."""
    pts, tri = grid(6, 6)
    cent = pts[tri].mean(axis=1)
    keep = ~((cent[:, 0] > 20) & (cent[:, 0] < 30) & (cent[:, 1] > 20) & (cent[:, 1] < 30))
    return pts, tri[keep]


def with_slit():
    """A 6x5 grid cut along y = 20 from x = 0 to x = 30: the vertices on the cut are duplicated."""
    nx = 6
    pts, tri = grid(nx, 5)
    cut = [j for j in range(pts.shape[0]) if pts[j, 1] == 20 and pts[j, 0] < 30]
    new_index = {}
    pts = list(map(tuple, pts))
    for v in cut:
        new_index[v] = len(pts)
        pts.append(pts[v])
    pts = np.array(pts)
    tri = tri.copy()
    cent = pts[tri].mean(axis=1)
    below = cent[:, 1] > 20
    for f in np.flatnonzero(below):
        tri[f] = [new_index.get(int(v), int(v)) for v in tri[f]]
    return pts, tri, cut, [new_index[v] for v in cut]


def with_limb():
    """A blob with a one-triangle-wide limb (a strip) sticking out."""
    pts, tri = grid(4, 4)
    pts = list(map(tuple, pts))
    tri = list(map(list, tri))
    a, b = 7, 11  # right border vertices (30, 10) and (30, 20)
    prev_a, prev_b = a, b
    for step in range(1, 5):
        pts.append((30 + 10 * step, 12.0))
        pts.append((30 + 10 * step, 18.0))
        na, nb = len(pts) - 2, len(pts) - 1
        tri.append([prev_a, na, nb])
        tri.append([prev_a, nb, prev_b])
        prev_a, prev_b = na, nb
    return np.array(pts), np.array(tri)


def two_components():
    p1, t1 = grid(3, 3)
    p2, t2 = fan(5)
    p2 = p2 + np.array([100.0, 0.0])
    return np.concatenate([p1, p2]), np.concatenate([t1, t2 + p1.shape[0]])


def random_delaunay(n=40, seed=0, size=100.0, min_dist=None):
    """Delaunay triangulation of random points kept apart (a dart-throwing sample), with the
    sliver triangles on the convex hull stripped (they would fold under Loop's border rules)."""
    rng = np.random.default_rng(seed)
    min_dist = 0.5 * size / np.sqrt(n) if min_dist is None else min_dist
    pts = []
    while len(pts) < n:
        p = rng.uniform(0, size, 2)
        if all(np.hypot(*(p - q)) >= min_dist for q in pts):
            pts.append(p)
    pts = np.array(pts)
    tri = Delaunay(pts).simplices
    for _ in range(10):
        edges = {}
        for f, t in enumerate(tri):
            for j in range(3):
                edges.setdefault(frozenset((t[j], t[(j + 1) % 3])), []).append(f)
        on_border = {v for e, fs in edges.items() if len(fs) == 1 for v in e}
        drop = set()
        for e, fs in edges.items():
            if len(fs) != 1:
                continue
            t = tri[fs[0]]
            (opp,) = set(t.tolist()) - set(e)
            a, b = (pts[v] for v in e)
            c = pts[opp]
            ang = np.arccos(np.dot(a - c, b - c) / np.hypot(*(a - c)) / np.hypot(*(b - c)))
            if ang > np.radians(120) and opp not in on_border:
                drop.add(fs[0])
        if not drop:
            break
        tri = np.delete(tri, sorted(drop), axis=0)
    used = np.unique(tri)
    remap = -np.ones(n, dtype=int)
    remap[used] = np.arange(used.size)
    return pts[used], remap[tri]


# --- invalid meshes ----------------------------------------------------------------------------


def bowtie():
    pts = np.array([[0, 0], [10, 0], [0, 10], [-10, 0], [0, -10.0]])
    return pts, np.array([[0, 1, 2], [0, 3, 4]])


def fin():
    pts = np.array([[0, 0], [10, 0], [5, 8], [5, -8], [12, 5.0]])
    return pts, np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])


def flipped():
    pts, tri = grid(4, 4)
    tri = tri.copy()
    tri[5] = tri[5][[0, 2, 1]]
    return pts, tri, 5


VALID = {
    "fan3": lambda: fan(3),
    "fan4": lambda: fan(4),
    "fan5": lambda: fan(5),
    "fan7": lambda: fan(7),
    "fan8": lambda: fan(8),
    "fan10": lambda: fan(10),
    "fan16": lambda: fan(16),
    "grid": lambda: grid(5, 5),
    "grid_alt": lambda: grid(5, 4, alternate=True),
    "jittered": lambda: jittered_grid(),
    "hole": with_hole,
    "slit": lambda: with_slit()[:2],
    "limb": with_limb,
    "two_components": two_components,
    "delaunay": lambda: random_delaunay(40, 1),
}


def textured_disk(size: int) -> np.ndarray:
    """A textured disk on black, ``(size, size, 3)`` RGB in [0, 1] (the editor tests' picture;
    the object is bright enough to threshold)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    c = size / 2
    img = np.stack(
        [0.4 + 0.6 * xx / size, 0.4 + 0.6 * yy / size, 0.7 + 0.3 * np.sin(xx / 4) * np.cos(yy / 5)],
        axis=-1,
    )
    img[(xx - c) ** 2 + (yy - c) ** 2 >= (0.36 * size) ** 2] = 0.0
    return img
