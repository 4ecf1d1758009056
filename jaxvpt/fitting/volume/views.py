"""The views of a multi-view fit: one camera per target image, from ``[[view]]`` tables.

A view holds ``eye`` and ``look_at`` and optionally ``up`` and ``fov`` (the scene camera's
where absent); every view renders at the targets' size with the scene camera's exposure.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ...scene.loading import parse_camera
from ...scene.validate import SceneError
from ..params import FitError

VIEW_KEYS = ("eye", "look_at", "up", "fov")


def load_views(path) -> list[dict]:
    """The ``[[view]]`` tables of a TOML file, in order (each checked by :func:`view_cameras`)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise FitError(f"{path}: cannot read the views file ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise FitError(f"{path}: not valid TOML ({e})") from None
    views = data.get("view")
    extra = sorted(set(data) - {"view"})
    if extra:
        raise FitError(f"{path}: unknown key {extra[0]!r}; a views file holds only [[view]] tables")
    if not isinstance(views, list) or not views or not all(isinstance(v, dict) for v in views):
        raise FitError(f"{path}: expected one [[view]] table per target image, each with eye and look_at")
    return views


def view_cameras(scene, views, width: int, height: int, where: str = "views") -> list:
    """A :class:`jaxvpt.scene.camera.Camera` per view: the scene camera with the view's
    placement, ``width x height`` pixels."""
    cam = scene.camera
    default = {"up": np.asarray(cam.up).tolist(), "fov": float(cam.fov)}
    out = []
    for i, view in enumerate(views):
        if not isinstance(view, dict):
            raise FitError(f"{where}: view {i} is {type(view).__name__}; expected a table with eye and look_at")
        unknown = sorted(set(view) - set(VIEW_KEYS))
        if unknown:
            raise FitError(f"{where}: view {i} has unknown key {unknown[0]!r} (a view takes eye, look_at, up, fov)")
        for k in ("eye", "look_at"):
            if k not in view:
                raise FitError(f"{where}: view {i} has no {k}")
        try:
            eye, look, up, fov, _ = parse_camera(f"{where}, view {i}", {**default, **view})
        except SceneError as e:
            raise FitError(str(e).replace("camera.", "")) from None
        f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
        out.append(dataclasses.replace(cam, eye=f32(eye), look_at=f32(look), up=f32(up), fov=jnp.float32(fov),
                                       width=width, height=height))
    return out


def with_view(scene, view: dict):
    """``scene`` seen from ``view`` (``eye``, ``look_at``, optionally ``up`` and ``fov``), at its
    size: e.g. to render a multi-view fit's targets, ``jaxvpt.render(with_view(scene, v), ...)``."""
    return dataclasses.replace(scene, camera=view_cameras(scene, [view], scene.width, scene.height)[0])
