"""jaxvpt: a differentiable volumetric path tracer in JAX.

The public names below are loaded on first use, so that ``jaxvpt.cli`` can
configure XLA (one CPU device per core) before JAX is imported.
"""

import importlib

_EXPORTS = {
    "RenderStats": "render",
    "render": "render",
    "render_progressive": "render",
    "render_stats": "render",
    "Scene": "scene",
    "SceneError": "scene",
    "load_scene": "scene",
    "scene_from_dict": "scene",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxvpt' has no attribute {name!r}")


def __dir__():
    return __all__
