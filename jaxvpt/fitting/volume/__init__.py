"""Density-grid fits from several views: the objective (two independent renders per view),
the optimiser (:class:`DensityAdam`), the views file and the host loop."""

from .driver import VolumeConfig, reconstruct
from .result import VolumeFit
from .solver import DensityAdam, DensityAdamState
from .views import load_views, with_view

__all__ = ["DensityAdam", "DensityAdamState", "VolumeConfig", "VolumeFit", "load_views", "reconstruct", "with_view"]
