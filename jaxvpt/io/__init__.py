"""Files: EXR images, PNG previews, JSON, triangle-mesh export and plots."""

from .files import atomic_path, export_mesh, read_exr, scene_mesh, to_srgb8, write_exr, write_json, write_png

__all__ = ["atomic_path", "export_mesh", "read_exr", "scene_mesh", "to_srgb8", "write_exr", "write_json", "write_png"]
