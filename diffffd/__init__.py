"""diffffd: differentiable free-form deformation of 2D textured objects.

The public API, re-exported here layer by layer (each layer imports only those above it):
mesh and topology -> subdivision surface -> images (locate, warp, render) -> fitting ->
animation -> files. Everything else is internal.
"""
# ruff: noqa: I001  (imports are listed in layer order on purpose)

from diffffd._errors import (
    DiffffdError,
    FileFormatError,
    FitError,
    GhostError,
    ImageError,
    KeyframeError,
    MeshError,
    ResumeError,
)
from diffffd._mesh import ControlMesh
from diffffd._surface import Surface, SurfaceMap, evaluate_map
from diffffd._authoring import (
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
from diffffd._locate import Location, locate_pixels, locate_points
from diffffd._warp import PullWarp, sample_bilinear
from diffffd._render import Renderer, render, render_mesh
from diffffd._fit import FitResult, fit_image, fit_landmarks, fit_pose
from diffffd._keyframes import Keyframe, Keyframes, Pose, PoseBatch, poses_at
from diffffd._animate import frame_times, keyframes_from_scene, render_frames
from diffffd._io.images import read_image, write_image
from diffffd._io.meshfile import Scene, load_mesh, load_scene, save_mesh, save_scene
from diffffd._io.animation import AnimationResult, write_animation

__all__ = [
    # errors
    "DiffffdError",
    "FileFormatError",
    "FitError",
    "GhostError",
    "ImageError",
    "KeyframeError",
    "MeshError",
    "ResumeError",
    # mesh and surface
    "ControlMesh",
    "Surface",
    "SurfaceMap",
    "evaluate_map",
    # authoring
    "add_points",
    "cut",
    "flip_edge",
    "mesh_from_image",
    "mesh_from_points",
    "move_points",
    "remove_points",
    "remove_triangles",
    "set_interpolating",
    "set_layers",
    "unset_interpolating",
    # images
    "Location",
    "locate_pixels",
    "locate_points",
    "PullWarp",
    "sample_bilinear",
    "Renderer",
    "render",
    "render_mesh",
    # fitting
    "FitResult",
    "fit_image",
    "fit_landmarks",
    "fit_pose",
    # animation
    "Keyframe",
    "Keyframes",
    "Pose",
    "PoseBatch",
    "poses_at",
    "frame_times",
    "keyframes_from_scene",
    "render_frames",
    # files
    "read_image",
    "write_image",
    "Scene",
    "load_mesh",
    "load_scene",
    "save_mesh",
    "save_scene",
    "AnimationResult",
    "write_animation",
]
