"""diffffd: differentiable free-form deformation of 2D textured objects.

The public API, re-exported here layer by layer (each layer imports only those above it):
mesh and topology -> subdivision surface -> images (locate, warp, render) -> fitting ->
animation -> files. Everything else is internal.
"""
# ruff: noqa: I001  (imports are listed in layer order on purpose)

# The names are imported lazily (PEP 562): ``import diffffd`` and the command line's ``--help``
# must not pay for importing JAX. ``from diffffd import X`` and ``diffffd.X`` import X's module
# on first use; type checkers read the imports below.
from typing import TYPE_CHECKING

from diffffd import _cache

_cache.configure()  # persistent JAX compilation cache (no JAX import; DIFFFFD_NO_COMPILE_CACHE=1)

if TYPE_CHECKING:
    from diffffd._errors import (
        DiffffdError,
        FileFormatError,
        FitError,
        FoldWarning,
        GhostError,
        ImageError,
        KeyframeError,
        MeshError,
        OutputError,
        PinError,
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
    from diffffd._pins import Pins, arap_energy
    from diffffd._fit import FitResult, fit_image, fit_landmarks, fit_pose
    from diffffd._fit import (
        DisplacementField,
        FitWarning,
        ImageTerm,
        LandmarkTerm,
        PoseTerm,
        Pyramid,
        Regularisation,
        SolverOptions,
        Unknowns,
        displacement_field,
        fit,
    )
    from diffffd._keyframes import Keyframe, Keyframes, Pose, PoseBatch, poses_at
    from diffffd._animate import frame_times, keyframes_from_scene, render_frames
    from diffffd._io.images import read_image, write_image
    from diffffd._io.meshfile import (
        Playback,
        Scene,
        ScenePose,
        load_mesh,
        load_scene,
        save_mesh,
        save_scene,
    )
    from diffffd._io.animation import AnimationResult, write_animation

_LAZY = {
    "DiffffdError": "diffffd._errors",
    "FileFormatError": "diffffd._errors",
    "FitError": "diffffd._errors",
    "GhostError": "diffffd._errors",
    "ImageError": "diffffd._errors",
    "KeyframeError": "diffffd._errors",
    "MeshError": "diffffd._errors",
    "ResumeError": "diffffd._errors",
    "PinError": "diffffd._errors",
    "OutputError": "diffffd._errors",
    "ControlMesh": "diffffd._mesh",
    "Surface": "diffffd._surface",
    "SurfaceMap": "diffffd._surface",
    "evaluate_map": "diffffd._surface",
    "add_points": "diffffd._authoring",
    "cut": "diffffd._authoring",
    "flip_edge": "diffffd._authoring",
    "mesh_from_image": "diffffd._authoring",
    "mesh_from_points": "diffffd._authoring",
    "move_points": "diffffd._authoring",
    "remove_points": "diffffd._authoring",
    "remove_triangles": "diffffd._authoring",
    "set_interpolating": "diffffd._authoring",
    "set_layers": "diffffd._authoring",
    "unset_interpolating": "diffffd._authoring",
    "Location": "diffffd._locate",
    "locate_pixels": "diffffd._locate",
    "locate_points": "diffffd._locate",
    "PullWarp": "diffffd._warp",
    "sample_bilinear": "diffffd._warp",
    "Renderer": "diffffd._render",
    "render": "diffffd._render",
    "render_mesh": "diffffd._render",
    "Pins": "diffffd._pins",
    "arap_energy": "diffffd._pins",
    "FitResult": "diffffd._fit",
    "fit_image": "diffffd._fit",
    "fit_landmarks": "diffffd._fit",
    "fit_pose": "diffffd._fit",
    "fit": "diffffd._fit",
    "DisplacementField": "diffffd._fit",
    "displacement_field": "diffffd._fit",
    "FitWarning": "diffffd._fit",
    "FoldWarning": "diffffd._errors",
    "ImageTerm": "diffffd._fit",
    "LandmarkTerm": "diffffd._fit",
    "PoseTerm": "diffffd._fit",
    "Pyramid": "diffffd._fit",
    "Regularisation": "diffffd._fit",
    "SolverOptions": "diffffd._fit",
    "Unknowns": "diffffd._fit",
    "Keyframe": "diffffd._keyframes",
    "Keyframes": "diffffd._keyframes",
    "Pose": "diffffd._keyframes",
    "PoseBatch": "diffffd._keyframes",
    "poses_at": "diffffd._keyframes",
    "frame_times": "diffffd._animate",
    "keyframes_from_scene": "diffffd._animate",
    "render_frames": "diffffd._animate",
    "read_image": "diffffd._io.images",
    "write_image": "diffffd._io.images",
    "Scene": "diffffd._io.meshfile",
    "ScenePose": "diffffd._io.meshfile",
    "Playback": "diffffd._io.meshfile",
    "load_mesh": "diffffd._io.meshfile",
    "load_scene": "diffffd._io.meshfile",
    "save_mesh": "diffffd._io.meshfile",
    "save_scene": "diffffd._io.meshfile",
    "AnimationResult": "diffffd._io.animation",
    "write_animation": "diffffd._io.animation",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'diffffd' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


__all__ = [
    # errors
    "DiffffdError",
    "FileFormatError",
    "FitError",
    "FoldWarning",
    "GhostError",
    "ImageError",
    "KeyframeError",
    "MeshError",
    "OutputError",
    "ResumeError",
    "PinError",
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
    # pins
    "Pins",
    "arap_energy",
    # fitting
    "FitResult",
    "fit_image",
    "fit_landmarks",
    "fit_pose",
    "fit",
    "DisplacementField",
    "displacement_field",
    "FitWarning",
    "ImageTerm",
    "LandmarkTerm",
    "PoseTerm",
    "Pyramid",
    "Regularisation",
    "SolverOptions",
    "Unknowns",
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
    "ScenePose",
    "Playback",
    "load_mesh",
    "load_scene",
    "save_mesh",
    "save_scene",
    "AnimationResult",
    "write_animation",
]
