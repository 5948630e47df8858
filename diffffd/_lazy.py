"""Modules imported when first used: the host path runs without importing JAX.

A fit solved on the host (NumPy/SciPy: :func:`diffffd.register` with its defaults, ``diffffd
fit`` without ``--mesh``) needs no JAX, and ``import jax`` costs about 2 s in a fresh process.
Modules that serve both the host and the compiled paths bind ``jax = lazy("jax")``,
``jnp = lazy("jax.numpy")``, ...: an attribute read (``jnp.asarray``) imports the module then,
and never before. Host code that asks "is this a JAX array or tracer?" asks
:func:`jax_loaded` first: no value can be one while JAX was never imported.
"""

from __future__ import annotations

import importlib
import sys
import types

__all__ = ["lazy", "jax_loaded"]


class _Lazy(types.ModuleType):
    """A stand-in for the module ``name``, imported on the first attribute read."""

    def __init__(self, name: str):
        super().__init__(name)
        self.__dict__["_lazy_name"] = name

    def __getattr__(self, attr: str):
        if attr.startswith("__") and attr.endswith("__"):
            raise AttributeError(attr)
        module = importlib.import_module(self.__dict__["_lazy_name"])
        value = getattr(module, attr)
        if not isinstance(value, types.ModuleType):
            self.__dict__[attr] = value  # later reads skip __getattr__
        return value

    def __repr__(self) -> str:
        return f"<lazy module {self.__dict__['_lazy_name']!r}>"


def lazy(name: str) -> types.ModuleType:
    """The module ``name`` (``"jax"``, ``"jax.numpy"``, ``"optimistix"``), imported when an
    attribute of it is first read.

    Examples:
        >>> jnp = lazy("jax.numpy")
        >>> float(jnp.asarray(2.0) + 1)
        3.0
    """
    return _Lazy(name)


def jax_loaded() -> bool:
    """Whether JAX has been imported in this process (no JAX array or tracer exists before).

    Examples:
        >>> isinstance(jax_loaded(), bool)
        True
    """
    return "jax" in sys.modules
