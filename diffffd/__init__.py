"""diffffd: differentiable free-form deformation of 2D textured objects.

Public API (explicit re-exports; everything else is internal).
"""

from diffffd.mesh import ControlMesh
from diffffd.surface import Surface
from diffffd.errors import (
    DiffffdError,
    FileFormatError,
    FitError,
    GhostError,
    ImageError,
    KeyframeError,
    MeshError,
)

__all__ = [
    "ControlMesh",
    "Surface",
    "DiffffdError",
    "FileFormatError",
    "FitError",
    "GhostError",
    "ImageError",
    "KeyframeError",
    "MeshError",
]
