"""Files: EXR images, PNG previews, triangle-mesh export, JSON; all atomic.

Every write goes to a temporary file in the destination's folder and is then
renamed over the final name, so an interrupted run never leaves a truncated
file under that name.  OpenEXR and trimesh are imported here only, never on
the render path.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path next to ``path``; rename it over ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file an ordinary file's mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_exr(path, image) -> None:
    """Write ``(H, W, 3)`` linear RGB as float32 EXR (ZIP compressed)."""
    import OpenEXR

    rgb = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_exr: expected an (H, W, 3) image, got shape {rgb.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, {"RGB": rgb}) as f:
            f.write(str(tmp))


def read_exr(path) -> np.ndarray:
    """Read an EXR's RGB channels as float32 ``(H, W, 3)``.

    Accepts an interleaved ``RGB``/``RGBA`` channel or separate ``R``, ``G``,
    ``B`` channels (as most renderers write them).
    """
    import OpenEXR

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with OpenEXR.File(str(path)) as f:
            ch = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises plain exceptions on corrupt files
        raise ValueError(f"{path}: not a readable EXR file ({e})") from None
    if "RGB" in ch:
        img = ch["RGB"]
    elif "RGBA" in ch:
        img = ch["RGBA"][..., :3]
    elif all(c in ch for c in "RGB"):
        img = np.stack([ch["R"], ch["G"], ch["B"]], axis=-1)
    else:
        raise ValueError(f"{path}: no RGB channels (found {sorted(ch)})")
    return img.astype(np.float32)


def to_srgb8(image, exposure: float = 1.0) -> np.ndarray:
    """Tone map linear radiance to 8-bit sRGB (clamp, sRGB transfer curve)."""
    x = np.clip(np.nan_to_num(np.asarray(image, np.float64) * exposure), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def write_png(path, image, exposure: float = 1.0) -> None:
    """Write a tone-mapped sRGB preview of a linear ``(H, W, 3)`` image."""
    import matplotlib.image

    with atomic_path(path) as tmp:
        matplotlib.image.imsave(str(tmp), to_srgb8(image, exposure), format="png")


def write_json(path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_jsonable) + "\n")


def _jsonable(x):
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


# ----------------------------------------------------------------------------- meshes


def scene_mesh(scene):
    """The analytic scene as one trimesh.Trimesh (walls, blocks, light).

    Each quad becomes two triangles, each box twelve; face colours carry the
    albedo (the light is drawn in its normalised radiance).  Medium boxes are
    not part of the mesh.
    """
    import trimesh

    verts, faces, colours = [], [], []

    def add_quad(c, e1, e2, rgb):
        base = sum(len(v) for v in verts)
        verts.append(np.array([c, c + e1, c + e1 + e2, c + e2]))
        faces.append(np.array([[0, 1, 2], [0, 2, 3]]) + base)
        colours.extend([rgb, rgb])

    q = scene.quads
    for i in range(q.count):
        add_quad(*(np.asarray(a[i], np.float64) for a in (q.corner, q.edge1, q.edge2)), np.asarray(q.albedo[i]))
    lt = scene.lights
    for k in range(lt.count):
        rad = np.asarray(lt.radiance[k], np.float64)
        corners = (np.asarray(a[k], np.float64) for a in (lt.corner, lt.edge1, lt.edge2))
        add_quad(*corners, rad / max(rad.max(), 1e-30))
    b = scene.boxes
    for j in range(b.count):
        yaw = float(b.yaw[j])
        u = np.array([math.cos(yaw), 0.0, math.sin(yaw)])
        w = np.array([-math.sin(yaw), 0.0, math.cos(yaw)])
        y = np.array([0.0, 1.0, 0.0])
        h = 0.5 * np.asarray(b.size[j], np.float64)
        axes = [u * h[0], y * h[1], w * h[2]]
        c = np.asarray(b.center[j], np.float64)
        rgb = np.asarray(b.albedo[j])
        for k in range(3):
            a1, a2 = axes[(k + 1) % 3], axes[(k + 2) % 3]
            for sgn in (-1.0, 1.0):
                add_quad(c + sgn * axes[k] - a1 - a2, 2 * a1, 2 * a2, rgb)
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    mesh.visual.face_colors = np.clip(np.round(np.array(colours) * 255), 0, 255).astype(np.uint8)
    return mesh


def export_mesh(scene, path) -> None:
    """Write the scene's triangle mesh; format from the suffix (.ply, .obj, .glb)."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("ply", "obj", "glb"):
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r} (use .ply, .obj or .glb)")
    mesh = scene_mesh(scene)
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type=fmt)
