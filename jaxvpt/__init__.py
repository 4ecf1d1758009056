"""jaxvpt: a differentiable volumetric path tracer in JAX.

Importing it points JAX's persistent compilation cache at jaxvpt's cache
directory (:mod:`jaxvpt.cache`; ``JAXVPT_CACHE_DIR=off`` disables it).  The
names ``jaxvpt.render`` and ``jaxvpt.fit`` are the functions; their modules are
``importlib.import_module("jaxvpt.render")`` / ``("jaxvpt.fit")``.
"""

from . import cache as _cache

_cache.enable()

from .fit import (  # noqa: E402
    FitConfig, FitError, FitResult, StochasticGaussNewton, fit, fog_residual, image_solver, setup as fit_setup,
)
from .progressive import render_progressive  # noqa: E402
from .render import (  # noqa: E402
    Derivatives, RenderStats, render, render_allocated, render_derivatives, render_stats,
)
from .scene import Scene, SceneError, load_scene, scene_from_dict  # noqa: E402

__all__ = [
    "Derivatives", "FitConfig", "FitError", "FitResult", "RenderStats", "Scene", "SceneError",
    "StochasticGaussNewton", "fit", "fit_setup", "fog_residual", "image_solver", "load_scene", "render",
    "render_allocated", "render_derivatives", "render_progressive", "render_stats", "scene_from_dict",
]
