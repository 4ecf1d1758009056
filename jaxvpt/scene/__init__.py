"""The scene: its pytree, its static render settings (defined once), loading and
validation of scene files (the bundled ones by name), the camera, geometry, lights
and media."""

from .loading import bundled_scenes, load_scene, scene_from_dict
from .scene import Scene
from .validate import SceneError

__all__ = ["Scene", "SceneError", "bundled_scenes", "load_scene", "scene_from_dict"]
