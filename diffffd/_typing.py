"""The array vocabulary of diffffd's annotations (jaxtyping shapes, checked while the tests run).

The test suite runs with jaxtyping's import hook and beartype
(``--jaxtyping-packages=diffffd,beartype.beartype``), so every annotation in the package is
checked at each call, shapes included: a dimension name (``n``, ``M``, ``H W``) must mean one
size across the parameters and the return value of one call. The kinds of array:

- ``Float[Array, "N 2"]``: a JAX array (what jitted code returns, and every traced value).
- ``Float[np.ndarray, "N 2"]``: a host NumPy array (topology, point location, files).
- ``Float[AnyArray, "N 2"]`` (or jaxtyping's ``Float[ArrayLike, "N 2"]`` in modules that run
  JAX anyway): either of them. :class:`AnyArray` is a protocol, so host-only modules annotate
  with it without importing JAX (``import diffffd._mesh`` stays fast).

A public entry point that converts and validates an argument itself -- shape, dtype,
finiteness, raising :class:`~diffffd.DiffffdError` subclasses whose messages name the
offender and the fix -- annotates it as ``Real[AnyArray, "n 2"] | ArrayInput``: the shape
says what it expects, and :data:`ArrayInput` (anything :func:`numpy.asarray` reads, nested
lists included) lets a wrong shape through to the function's own check and message instead
of a type-checker error. What it returns, and the functions it calls after validation, carry
strict shapes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, TypeAlias, runtime_checkable

import numpy as np
from jaxtyping import Int, Real

__all__ = ["AnyArray", "ArrayInput", "RestMesh", "LayeredRestMesh"]


@runtime_checkable
class AnyArray(Protocol):
    """A NumPy or JAX array (or a JAX tracer): anything with ``shape``, ``dtype`` and
    ``__array__``. Use as jaxtyping's array type: ``Float[AnyArray, "n 2"]``."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def dtype(self) -> Any: ...

    def __array__(self, *args: Any, **kwargs: Any) -> Any: ...


#: Array input checked by the function itself: NumPy or JAX arrays, NumPy or Python scalars,
#: nested lists or tuples of numbers.
ArrayInput: TypeAlias = AnyArray | Sequence | int | float | complex | np.generic


@runtime_checkable
class RestMesh(Protocol):
    """What the image code reads of a :class:`~diffffd.Surface`: its finest rest mesh.

    Any object with these attributes will do (the image layer does not depend on how the mesh
    was made).
    """

    #: ``(N, 2)`` rest finest positions = texture coordinates, pixels.
    rest: Real[AnyArray, "N 2"]
    #: ``(M, 3)`` finest triangles, positive signed area at rest.
    triangles: Int[AnyArray, "M 3"]


@runtime_checkable
class LayeredRestMesh(RestMesh, Protocol):
    """A :class:`RestMesh` with a drawing layer per triangle (what the renderer reads)."""

    #: ``(M,)`` integer layer of each finest triangle (higher on top).
    layers: Int[AnyArray, " M"]
