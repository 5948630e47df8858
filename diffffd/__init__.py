"""diffffd: differentiable free-form deformation of 2D textured objects.

The public names are listed once, in ``diffffd/__init__.pyi`` (layer by layer, each layer
importing only those below it: mesh and topology -> subdivision surface -> authoring -> images
-> fitting -> animation -> files -> commands -> front ends; README "What is in the box").
They are attached lazily with ``lazy_loader.attach_stub`` (as scikit-image does):
``import diffffd`` and the command line's ``--help`` do not pay for importing JAX;
``diffffd.X`` imports X's module on first use. Everything else is internal.

Examples:
    >>> import diffffd
    >>> "ControlMesh" in diffffd.__all__ and "Scene" in dir(diffffd)
    True
"""

import lazy_loader as _lazy

from diffffd import _cache

_cache.configure()  # persistent JAX compilation cache (no JAX import; DIFFFFD_NO_COMPILE_CACHE=1)

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)
