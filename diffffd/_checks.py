"""Value checks shared by the checked API (``Surface.evaluate``, ``Renderer.__call__``, ...).

On concrete arrays they run on the host and raise the given :class:`~diffffd._errors.DiffffdError`
subclass at once; on traced values (inside ``jit``, ``grad``, ``vmap``) they become
:func:`equinox.error_if` runtime checks with the same words, on the value that is returned
(use it). The unchecked cores (:func:`diffffd.evaluate_map`) call none of these.
"""

from __future__ import annotations

import numpy as np

from diffffd._errors import DiffffdError
from diffffd._lazy import jax_loaded, lazy
from diffffd._mesh import TENSION_MAX, TENSION_MIN, TENSION_RULE

__all__ = ["checked_finite", "checked_tension", "checked_unit_range", "UNIT_TOLERANCE"]

eqx, jax, jnp = lazy("equinox"), lazy("jax"), lazy("jax.numpy")  # imported on first use

#: Values this far outside [0, 1] are float rounding (e.g. of an antialiased render), not a
#: wrongly scaled image.
UNIT_TOLERANCE = 1e-5


def _traced(x) -> bool:
    return jax_loaded() and isinstance(x, jax.core.Tracer)


def checked_finite(x, name: str, error: type[DiffffdError], fix: str):
    """``x`` after checking that every value is finite (NaN and infinities are refused)."""
    if _traced(x):
        return eqx.error_if(
            x, ~jnp.all(jnp.isfinite(x)), f"`{name}` has NaN or infinite values; {fix}"
        )
    a = np.asarray(x)
    ok = np.isfinite(a)
    if not ok.all():
        rows = ok.reshape(a.shape[0], -1).all(axis=1) if a.ndim >= 2 else ok
        i = int(np.flatnonzero(~rows)[0]) if a.ndim >= 1 else 0
        what = f"row {i} is {a[i].tolist()}" if a.ndim >= 2 else f"entry {i} is {a.ravel()[i]}"
        raise error(f"`{name}` has NaN or infinite values ({what}); {fix}")
    return x


def checked_tension(t, name: str, error: type[DiffffdError]):
    """``t`` after checking the documented tension range ``[TENSION_MIN, TENSION_MAX]``."""
    if _traced(t):
        bad = ~jnp.all(jnp.isfinite(t) & (t >= TENSION_MIN) & (t <= TENSION_MAX))
        return eqx.error_if(t, bad, f"`{name}` is out of range; {TENSION_RULE}.")
    a = np.asarray(t, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        bad = ~(np.isfinite(a) & (a >= TENSION_MIN) & (a <= TENSION_MAX))
    if bad.any():
        j = int(np.flatnonzero(bad.ravel())[0])
        raise error(f"`{name}` entry {j} is {a.ravel()[j]}; {TENSION_RULE}.")
    return t


def checked_unit_range(image, name: str, error: type[DiffffdError]):
    """``image`` after checking that its values are finite and in [0, 1] (within
    :data:`UNIT_TOLERANCE`)."""
    fix = (
        "an image holds floats in [0, 1]: divide 8-bit data (0-255) by 255 and 16-bit data by "
        "65535, or read files with diffffd.read_image"
    )
    if _traced(image):
        bad = ~jnp.all(
            jnp.isfinite(image) & (image >= -UNIT_TOLERANCE) & (image <= 1 + UNIT_TOLERANCE)
        )
        return eqx.error_if(image, bad, f"`{name}` has values outside [0, 1] or NaN; {fix}.")
    if isinstance(image, np.ndarray) or not jax_loaded():
        lo, hi = float(np.min(image)), float(np.max(image))
    else:
        lo, hi = (float(v) for v in jax.device_get((jnp.min(image), jnp.max(image))))
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise error(f"`{name}` has NaN or infinite values; {fix}.")
    if lo < -UNIT_TOLERANCE or hi > 1 + UNIT_TOLERANCE:
        raise error(f"`{name}` has values in [{lo:g}, {hi:g}], outside [0, 1]; {fix}.")
    return image
