"""jaxvpt: a differentiable volumetric path tracer in JAX.

Note: the names ``jaxvpt.render`` and ``jaxvpt.fit`` are the functions; their
modules are ``importlib.import_module("jaxvpt.render")`` / ``("jaxvpt.fit")``.
"""

from .fit import FitError, FitResult, fit
from .render import RenderStats, render, render_allocated, render_progressive, render_stats
from .scene import Scene, SceneError, load_scene, scene_from_dict

__all__ = [
    "FitError",
    "FitResult",
    "fit",
    "RenderStats",
    "Scene",
    "SceneError",
    "load_scene",
    "render",
    "render_allocated",
    "render_progressive",
    "render_stats",
    "scene_from_dict",
]
