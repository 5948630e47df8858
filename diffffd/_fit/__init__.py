"""Fitting control meshes to landmarks, poses and images (docs/method.md §Fitting).

Modules, in dependency order:

- :mod:`~diffffd._fit.residuals`: residual terms (equinox modules) and the linear maps of the
  linear fits;
- :mod:`~diffffd._fit.options`: settings objects (regularisation, unknowns, pyramid, solver);
- :mod:`~diffffd._fit.terms`: the data terms of the general :func:`fit`;
- :mod:`~diffffd._fit.report`: :class:`FitResult` and plain-words messages (:class:`FitWarning`
  itself lives in :mod:`diffffd._errors`, below this package);
- :mod:`~diffffd._fit.problem`: parameters, pose map, weighted residuals, per-surface caches;
- :mod:`~diffffd._fit.solve`: optimistix solvers and the compiled solve;
- :mod:`~diffffd._fit.sparse`: the host Levenberg-Marquardt / Gauss-Newton on sparse normal
  equations (the default nonlinear solver; nothing compiled);
- :mod:`~diffffd._fit.linear`: the sparse linear least-squares fit;
- :mod:`~diffffd._fit.arap`: local-global (as-rigid-as-possible) iterations of positions-only
  landmark and pose fits with rigidity;
- :mod:`~diffffd._fit.observations`: landmark and pose fits;
- :mod:`~diffffd._fit.image`: coarse-to-fine image fits (``fit_pyramid``: one record per
  pyramid level, solved on the host or compiled);
- :mod:`~diffffd._fit.field`: dense displacement fields for other tools;
- :mod:`~diffffd._fit.api`: :func:`fit` and its wrappers;
- :mod:`~diffffd._fit.flow`: fast initial motion estimates (OpenCV DIS, or a coarse-to-fine
  search of our own);
- :mod:`~diffffd._fit.register`: :func:`register`, one-call registration (mesh, estimate,
  fit, slits, refinement).
"""

from diffffd._errors import FitWarning as FitWarning
from diffffd._fit.api import fit as fit
from diffffd._fit.api import fit_image as fit_image
from diffffd._fit.api import fit_landmarks as fit_landmarks
from diffffd._fit.api import fit_pose as fit_pose
from diffffd._fit.field import DisplacementField as DisplacementField
from diffffd._fit.field import displacement_field as displacement_field
from diffffd._fit.options import Pyramid as Pyramid
from diffffd._fit.options import Regularisation as Regularisation
from diffffd._fit.options import SolverOptions as SolverOptions
from diffffd._fit.options import Unknowns as Unknowns
from diffffd._fit.register import RegisterSettings as RegisterSettings
from diffffd._fit.register import register as register
from diffffd._fit.report import FitResult as FitResult
from diffffd._fit.terms import ImageTerm as ImageTerm
from diffffd._fit.terms import LandmarkTerm as LandmarkTerm
from diffffd._fit.terms import PoseTerm as PoseTerm

__all__ = [
    "fit",
    "fit_image",
    "fit_landmarks",
    "fit_pose",
    "DisplacementField",
    "displacement_field",
    "Pyramid",
    "Regularisation",
    "SolverOptions",
    "Unknowns",
    "FitResult",
    "RegisterSettings",
    "register",
    "FitWarning",
    "ImageTerm",
    "LandmarkTerm",
    "PoseTerm",
]
