"""Fast initial estimates of the motion between two images, for :func:`diffffd.register`
(docs/method.md §Registration).

Both estimate the dense flow ``flow (H, W, 2)`` on the source grid with ``source(p) ~
target(p + flow(p))`` (pixels, ``(dx, dy)``) and a confidence ``(H, W)`` in [0, 1]:

- ``"dis"``: OpenCV's DIS optical flow (``cv2.DISOpticalFlow``, preset MEDIUM, finest scale
  0), an optional dependency (``pip install 'diffffd[flow]'``), run forwards and backwards;
  the confidence is ``1 / (1 + (e / 1 px)^2)`` of the forward-backward error ``e`` (occluded
  pixels, whose backward flow does not return, get little weight), 0 where the flow leaves the
  target.
- ``"search"``: this module's own coarse-to-fine block matching (NumPy/SciPy only): on the
  coarsest level of a Gaussian pyramid every integer shift within ``radius`` px is tried
  (sum of squared differences over a box window, zero-mean per window), then each finer level
  refines the doubled flow by shifts of -1..1 px against the target warped by it, with a
  parabola through the cost for sub-pixel shifts; the same forward-backward confidence.

:func:`initial_flow` picks DIS when OpenCV imports, else the search, and says which it used.
Nothing here imports JAX.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from diffffd._errors import FitError

__all__ = ["Flow", "initial_flow", "dis_flow", "search_flow", "has_opencv"]

METHODS = ("auto", "dis", "search")


@dataclasses.dataclass(frozen=True, eq=False)
class Flow:
    """A dense flow estimate: ``flow (H, W, 2)`` (source -> target, pixels), ``confidence (H,
    W)`` in [0, 1], ``method`` (``"dis"`` or ``"search"``) and a ``note`` for the report."""

    flow: np.ndarray
    confidence: np.ndarray
    method: str
    note: str


def has_opencv() -> bool:
    """Whether OpenCV's DIS optical flow can be imported (the ``flow`` extra)."""
    try:
        import cv2
    except ImportError:
        return False
    return hasattr(cv2, "DISOpticalFlow_create")


def _u8(a: np.ndarray) -> np.ndarray:
    lo, hi = float(a.min()), float(a.max())
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    return np.clip((a - lo) * scale + 0.5, 0, 255).astype(np.uint8)


def _sample(field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field (H, W[, K])`` at ``(x, y)`` arrays, border extended."""
    from scipy.ndimage import map_coordinates

    if field.ndim == 2:
        return map_coordinates(field, [y, x], order=1, mode="nearest")
    return np.stack(
        [map_coordinates(field[..., k], [y, x], order=1, mode="nearest") for k in range(2)], -1
    )


def consistency(forward: np.ndarray, backward: np.ndarray) -> np.ndarray:
    """``1 / (1 + e^2)`` of the forward-backward error ``e = |f(p) + b(p + f(p))|`` (px), 0
    where ``p + f(p)`` leaves the target grid ``(H, W)`` of ``backward``."""
    h, w = forward.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    qx, qy = xx + forward[..., 0], yy + forward[..., 1]
    hb, wb = backward.shape[:2]
    back = _sample(backward, qx, qy)
    e2 = np.sum((forward + back) ** 2, axis=-1)
    inside = (qx >= 0) & (qx <= wb - 1) & (qy >= 0) & (qy <= hb - 1)
    return np.where(inside, 1.0 / (1.0 + e2), 0.0)


def median5(a: np.ndarray) -> np.ndarray:
    """The 5 px median filter of a float image (edges replicated): OpenCV's ``medianBlur``
    where it imports and ``a`` holds float32 values exactly (DIS flow; the same medians, a
    hundredth of the time), else SciPy's ``median_filter``."""
    a32 = a.astype(np.float32)
    if has_opencv() and np.array_equal(a32, a):
        import cv2

        return cv2.medianBlur(np.ascontiguousarray(a32), 5).astype(np.float64)
    from scipy.ndimage import median_filter

    return median_filter(a, 5, mode="nearest")


def dis_flow(source: np.ndarray, target: np.ndarray) -> Flow:
    """OpenCV DIS (MEDIUM, finest scale 0) forwards and backwards on grey images in [0, 1]."""
    try:
        import cv2
    except ImportError:
        raise FitError(
            "initial='dis' needs OpenCV: pip install 'diffffd[flow]' (opencv-contrib-python-"
            "headless), or use initial='search' (no extra dependency)."
        ) from None
    a, b = _u8(source), _u8(target)
    if a.shape != b.shape:
        raise FitError(
            f"initial='dis' needs source and target of one size; got {a.shape} and {b.shape}: "
            "use initial='search'."
        )
    dis = cv2.DISOpticalFlow_create(cv2.DISOpticalFlow_PRESET_MEDIUM)
    dis.setFinestScale(0)
    fwd = dis.calc(a, b, None).astype(np.float64)
    bwd = dis.calc(b, a, None).astype(np.float64)
    return Flow(fwd, consistency(fwd, bwd), "dis", "initial flow: OpenCV DIS (MEDIUM)")


# --- the coarse-to-fine search --------------------------------------------------------------


def _box_ssd(a: np.ndarray, b: np.ndarray, window: int) -> np.ndarray:
    """Zero-mean sum of squared differences of ``a - b`` over a ``window`` box per pixel."""
    from scipy.ndimage import uniform_filter

    d = a - b
    m = uniform_filter(d, window, mode="nearest")
    return uniform_filter(d * d, window, mode="nearest") - m * m


def _shifted(image: np.ndarray, flow: np.ndarray, dx: float, dy: float) -> np.ndarray:
    h, w = image.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return _sample(image, xx + flow[..., 0] + dx, yy + flow[..., 1] + dy)


def _refine(src: np.ndarray, tgt: np.ndarray, flow: np.ndarray, radius: int, window: int):
    """Every integer shift in ``[-radius, radius]^2`` around ``flow``: the best per pixel,
    with a parabola through the costs of its neighbours (sub-pixel)."""
    shifts = np.arange(-radius, radius + 1)
    costs = np.empty((shifts.size, shifts.size, *src.shape))
    for i, dy in enumerate(shifts):
        for j, dx in enumerate(shifts):
            costs[i, j] = _box_ssd(src, _shifted(tgt, flow, float(dx), float(dy)), window)
    k = shifts.size
    flat = costs.reshape(k * k, *src.shape)
    best = np.argmin(flat, axis=0)
    bi, bj = best // k, best % k
    out = flow.copy()
    for axis, b in enumerate((bj, bi)):  # x from the column index, y from the row index
        lo = np.clip(b - 1, 0, k - 1)
        hi = np.clip(b + 1, 0, k - 1)
        c0 = np.take_along_axis(flat, ((bi * k + lo) if axis == 0 else (lo * k + bj))[None], 0)[0]
        c1 = np.take_along_axis(flat, best[None], 0)[0]
        c2 = np.take_along_axis(flat, ((bi * k + hi) if axis == 0 else (hi * k + bj))[None], 0)[0]
        den = c0 - 2.0 * c1 + c2
        inner = (b > 0) & (b < k - 1) & (den > 1e-12)
        frac = np.where(inner, 0.5 * (c0 - c2) / np.where(inner, den, 1.0), 0.0)
        out[..., axis] += shifts[b] + np.clip(frac, -0.5, 0.5)
    return out


def _search_one_way(src: np.ndarray, tgt: np.ndarray, radius: int, window: int) -> np.ndarray:
    from scipy.ndimage import median_filter, zoom
    from skimage.transform import pyramid_gaussian

    levels = 1
    while min(src.shape) / 2**levels >= 24 and levels < 6:
        levels += 1
    ps = list(pyramid_gaussian(src, max_layer=levels - 1, downscale=2))
    pt = list(pyramid_gaussian(tgt, max_layer=levels - 1, downscale=2))
    flow = np.zeros((*ps[-1].shape, 2))
    for lv in range(levels - 1, -1, -1):
        s, t = ps[lv], pt[lv]
        if flow.shape[:2] != s.shape:
            f = [zoom(flow[..., k], (s.shape[0] / flow.shape[0], s.shape[1] / flow.shape[1]),
                      order=1, mode="nearest") for k in range(2)]  # fmt: skip
            flow = 2.0 * np.stack(f, -1)[: s.shape[0], : s.shape[1]]
        r = radius if lv == levels - 1 else 1
        flow = _refine(s, t, flow, r, window)
        flow = np.stack([median_filter(flow[..., k], 5, mode="nearest") for k in range(2)], -1)
    return flow


def search_flow(
    source: np.ndarray, target: np.ndarray, *, radius: int = 4, window: int = 7
) -> Flow:
    """The coarse-to-fine block-matching search (see the module), forwards and backwards."""
    if source.shape != target.shape:
        raise FitError(
            f"the initial search needs source and target of one size; got {source.shape} and "
            f"{target.shape}: use initial='none'."
        )
    fwd = _search_one_way(source, target, radius, window)
    bwd = _search_one_way(target, source, radius, window)
    return Flow(
        fwd, consistency(fwd, bwd), "search", "initial flow: diffffd's coarse-to-fine search"
    )


def initial_flow(source: np.ndarray, target: np.ndarray, method: str = "auto") -> Flow:
    """The initial flow of grey images ``(H, W)`` in [0, 1] by ``method`` (``"auto"``: DIS
    when OpenCV imports, else the search, with a note saying so)."""
    if method not in METHODS:
        raise FitError(f"`initial` must be one of {METHODS + ('none',)}; got {method!r}.")
    if method == "dis" or (method == "auto" and has_opencv()):
        return dis_flow(source, target)
    out = search_flow(source, target)
    if method == "auto":
        note = out.note + " (OpenCV is not installed: pip install 'diffffd[flow]' for DIS)"
        out = dataclasses.replace(out, note=note)
    return out
