"""diffffd: differentiable free-form deformation of 2D textured objects.

Public API (explicit re-exports; everything else is internal).
"""

from diffffd.mesh import ControlMesh
from diffffd.surface import Surface
from diffffd.locate import Location, locate_pixels, locate_points
from diffffd.warp import PullWarp, sample_bilinear
from diffffd.render import Renderer, render, render_mesh
from diffffd.io.images import read_image, write_image
from diffffd.keyframes import Keyframe, Keyframes, Pose, PoseBatch, poses_at
from diffffd.authoring import (
    add_points,
    cut,
    flip_edge,
    mesh_from_image,
    mesh_from_points,
    move_points,
    remove_points,
    remove_triangles,
    set_interpolating,
    set_layers,
    unset_interpolating,
)
from diffffd.io.meshfile import Scene, load_mesh, load_scene, save_mesh, save_scene
from diffffd.fit import FitResult, fit_image, fit_landmarks, fit_pose
from diffffd.animate import frame_times, keyframes_from_scene, render_frames
from diffffd.io.animation import AnimationResult, ResumeError, write_animation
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
    "Location",
    "locate_points",
    "locate_pixels",
    "PullWarp",
    "sample_bilinear",
    "Renderer",
    "render",
    "render_mesh",
    "read_image",
    "write_image",
    "Keyframe",
    "Keyframes",
    "Pose",
    "PoseBatch",
    "poses_at",
    "mesh_from_points",
    "mesh_from_image",
    "remove_triangles",
    "cut",
    "add_points",
    "remove_points",
    "move_points",
    "flip_edge",
    "set_interpolating",
    "unset_interpolating",
    "set_layers",
    "load_mesh",
    "save_mesh",
    "load_scene",
    "save_scene",
    "Scene",
    "fit_landmarks",
    "fit_pose",
    "fit_image",
    "FitResult",
    "render_frames",
    "frame_times",
    "keyframes_from_scene",
    "write_animation",
    "AnimationResult",
    "ResumeError",
    "DiffffdError",
    "FileFormatError",
    "FitError",
    "GhostError",
    "ImageError",
    "KeyframeError",
    "MeshError",
]
