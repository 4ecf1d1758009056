"""The stochastic Gauss-Newton solver: least squares on a residual known only up to Monte
Carlo noise.  It imports nothing of the renderer."""

from .coordinates import Coordinates
from .state import GNState
from .stochastic_gn import StochasticGaussNewton

__all__ = ["Coordinates", "GNState", "StochasticGaussNewton"]
