"""Inverse rendering: recover sigma_s, sigma_t (per channel for coloured fog), g and the
exposure from a target image; a density grid (and its albedo and g) from images of several views
(:mod:`.volume`).

``fit`` drives :class:`StochasticGaussNewton` (an optimistix least-squares
solver) over the residual :func:`fog_residual`; :func:`setup` builds what
``optx.least_squares`` needs to run the same fit as one compiled program.
The method is described in ``docs/fitting.md``.
"""

from .build import FitSetup, image_solver, setup
from .config import FitConfig
from .driver import SOLVERS, fit
from .params import PARAMS, SIGMA, FitError, FogCoordinates
from .problem import BoxBlur, FogProblem, Proposal, camera_fog_length, fog_residual
from .result import FitResult
from .solver.coordinates import Coordinates
from .solver.stochastic_gn import GNState, StochasticGaussNewton
from .volume import DensityAdam, VolumeConfig, VolumeFit, with_view

__all__ = [
    "BoxBlur", "Coordinates", "DensityAdam", "FitConfig", "FitError", "FitResult", "FitSetup", "FogCoordinates",
    "FogProblem",
    "GNState", "PARAMS", "Proposal", "SIGMA", "SOLVERS", "StochasticGaussNewton", "camera_fog_length", "fit",
    "fog_residual", "image_solver", "setup",
    "VolumeConfig", "VolumeFit", "with_view",
]
