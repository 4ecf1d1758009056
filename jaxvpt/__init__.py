"""jaxvpt: a differentiable volumetric path tracer in JAX."""

from .render import RenderStats, render, render_progressive, render_stats
from .scene import Scene, SceneError, load_scene, scene_from_dict

__all__ = [
    "RenderStats",
    "Scene",
    "SceneError",
    "load_scene",
    "render",
    "render_progressive",
    "render_stats",
    "scene_from_dict",
]
