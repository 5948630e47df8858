"""diffffd: differentiable free-form deformation of 2D textured objects.

Public API (explicit re-exports; everything else is internal).
"""

from diffffd.mesh import ControlMesh
from diffffd.surface import Surface
from diffffd.keyframes import Keyframe, Keyframes, Pose, PoseBatch, poses_at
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
    "Keyframe",
    "Keyframes",
    "Pose",
    "PoseBatch",
    "poses_at",
    "DiffffdError",
    "FileFormatError",
    "FitError",
    "GhostError",
    "ImageError",
    "KeyframeError",
    "MeshError",
]
