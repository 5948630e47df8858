# ruff: noqa: I001  (listed layer by layer on purpose)
# The one list of diffffd's public names, layer by layer (each layer imports only those below
# it; README "What is in the box"). ``diffffd/__init__.py`` reads this stub with
# ``lazy_loader.attach_stub``: ``import diffffd`` imports none of the modules below (no JAX),
# ``diffffd.X`` imports X's module on first use, and type checkers read the names from here.
# Add a public name here, and only here.

# errors and warnings
from ._errors import BatchError as BatchError
from ._errors import DiffffdError as DiffffdError
from ._errors import FileFormatError as FileFormatError
from ._errors import FitError as FitError
from ._errors import FitWarning as FitWarning
from ._errors import FoldWarning as FoldWarning
from ._errors import GhostError as GhostError
from ._errors import ImageError as ImageError
from ._errors import KeyframeError as KeyframeError
from ._errors import LayerWarning as LayerWarning
from ._errors import MeshError as MeshError
from ._errors import OutputError as OutputError
from ._errors import PinError as PinError
from ._errors import ResumeError as ResumeError

# mesh and surface
from ._mesh import ControlMesh as ControlMesh
from ._surface import Surface as Surface
from ._surface import SurfaceMap as SurfaceMap
from ._surface import evaluate_map as evaluate_map

# authoring
from ._authoring import Cleanup as Cleanup
from ._authoring import OutlineOptions as OutlineOptions
from ._authoring import add_points as add_points
from ._authoring import connect_vertices as connect_vertices
from ._authoring import constraint_path as constraint_path
from ._authoring import delaunay_flips as delaunay_flips
from ._authoring import mesh_from_outline as mesh_from_outline
from ._authoring import cut as cut
from ._authoring import fix_tag as fix_tag
from ._authoring import flip_edge as flip_edge
from ._authoring import mesh_from_image as mesh_from_image
from ._authoring import mesh_from_picture as mesh_from_picture
from ._authoring import mesh_from_points as mesh_from_points
from ._authoring import move_points as move_points
from ._authoring import remove_points as remove_points
from ._authoring import remove_triangles as remove_triangles
from ._authoring import set_interpolating as set_interpolating
from ._authoring import set_layers as set_layers
from ._authoring import unset_interpolating as unset_interpolating

# pins
from ._pins import Pins as Pins
from ._pins import arap_energy as arap_energy

# images
from ._locate import Location as Location
from ._locate import locate_pixels as locate_pixels
from ._locate import locate_points as locate_points
from ._warp import PullWarp as PullWarp
from ._warp import sample_bilinear as sample_bilinear
from ._render import Renderer as Renderer
from ._render import render as render
from ._render import render_mesh as render_mesh

# fitting
from ._fit import DisplacementField as DisplacementField
from ._fit import FitResult as FitResult
from ._fit import ImageTerm as ImageTerm
from ._fit import LandmarkTerm as LandmarkTerm
from ._fit import PoseTerm as PoseTerm
from ._fit import Pyramid as Pyramid
from ._fit import Regularisation as Regularisation
from ._fit import SolverOptions as SolverOptions
from ._fit import Unknowns as Unknowns
from ._fit import displacement_field as displacement_field
from ._fit import fit as fit
from ._fit import fit_image as fit_image
from ._fit import fit_landmarks as fit_landmarks
from ._fit import fit_pose as fit_pose
from ._fit import RegisterSettings as RegisterSettings
from ._fit import register as register

# animation: poses, keyframes, scenes, frames
from ._keyframes import Keyframe as Keyframe
from ._keyframes import Keyframes as Keyframes
from ._keyframes import Pose as Pose
from ._keyframes import PoseBatch as PoseBatch
from ._keyframes import frame_times as frame_times
from ._keyframes import poses_at as poses_at
from ._scene import Playback as Playback
from ._scene import Scene as Scene
from ._scene import ScenePose as ScenePose
from ._scene import keyframes_from_scene as keyframes_from_scene
from ._animate import RenderSettings as RenderSettings
from ._animate import render_frames as render_frames
from ._track import TrackResult as TrackResult
from ._track import TrackSettings as TrackSettings
from ._puppet import Layer as Layer
from ._puppet import LayeredImage as LayeredImage
from ._puppet import OrderKey as OrderKey
from ._puppet import Part as Part
from ._puppet import Puppet as Puppet
from ._puppet import puppet_from_layers as puppet_from_layers
from ._rig import Binding as Binding
from ._rig import PuppetProgram as PuppetProgram
from ._rig import bind_points as bind_points
from ._rig import render_puppet as render_puppet
from ._puppet_fit import PuppetFitResult as PuppetFitResult
from ._puppet_fit import PuppetFitSettings as PuppetFitSettings
from ._puppet_fit import fit_puppet as fit_puppet

# files
from ._io.images import read_image as read_image
from ._io.images import write_image as write_image
from ._io.meshfile import load_mesh as load_mesh
from ._io.meshfile import load_scene as load_scene
from ._io.meshfile import save_mesh as save_mesh
from ._io.meshfile import save_scene as save_scene
from ._io.film import AnimationResult as AnimationResult
from ._io.film import FilmOptions as FilmOptions
from ._io.film import write_animation as write_animation
from ._io.frames import Film as Film
from ._io.frames import read_film as read_film
from ._io.layers import read_layers as read_layers
from ._io.layers import write_ora as write_ora
from ._io.puppetfile import load_puppet as load_puppet
from ._io.puppetfile import save_puppet as save_puppet

# commands
from ._commands.track import track as track

# commands: batches of fits and films (Dask)
from ._commands.fit import FitSettings as FitSettings
from ._commands.batch import AnimateSettings as AnimateSettings
from ._commands.batch import BatchItem as BatchItem
from ._commands.batch import BatchReport as BatchReport
from ._commands.batch import BatchSettings as BatchSettings
from ._commands.batch import FilmRow as FilmRow
from ._commands.batch import FitRow as FitRow
from ._commands.batch import TrackRow as TrackRow
from ._commands.batch import batch_animate as batch_animate
from ._commands.batch import batch_fit as batch_fit
from ._commands.batch import batch_track as batch_track
