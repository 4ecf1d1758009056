"""jaxvpt: a differentiable volumetric path tracer in JAX, and an inverse renderer that
recovers fog coefficients from images.

Importing it changes no global JAX setting.  JAX's persistent compilation cache is
the caller's choice: :func:`enable_compilation_cache` points it at jaxvpt's cache
directory (the command line does so).  The implementation lives in subpackages:
``scene``, ``media``, ``transport``, ``walks``, ``rendering``, ``fitting`` (its
solver core in ``fitting.solver``), ``runtime`` and ``io``.
"""

from .fitting import (
    DensityAdam,
    FitConfig,
    FitError,
    FitResult,
    StochasticGaussNewton,
    VolumeConfig,
    VolumeFit,
    fit,
    fog_residual,
    image_solver,
    with_view,
)
from .fitting import setup as fit_setup
from .rendering import (
    Derivatives,
    RenderStats,
    render,
    render_allocated,
    render_depths,
    render_derivatives,
    render_progressive,
    render_stats,
)
from .runtime.cache import enable as enable_compilation_cache
from .scene import Scene, SceneError, bundled_scenes, load_scene, scene_from_dict

__all__ = [
    "DensityAdam", "Derivatives", "FitConfig", "FitError", "FitResult", "RenderStats", "Scene", "SceneError",
    "StochasticGaussNewton", "bundled_scenes", "enable_compilation_cache", "fit", "fit_setup", "fog_residual",
    "image_solver",
    "load_scene", "render", "render_allocated", "render_depths", "render_derivatives", "render_progressive",
    "render_stats", "scene_from_dict", "VolumeConfig", "VolumeFit",
    "with_view",
]
