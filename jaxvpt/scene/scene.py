"""The Scene pytree.

A Scene's *structure* is static: how many quads and boxes there are,
whether a medium exists (``medium is None`` or not), the estimator, the
image size, samples per pixel, ``max_depth`` and the chunk size.  Changing
any of these compiles a different program.  Its *values* (coefficients,
albedos, radiance, camera and box placements) are array leaves, so
``jax.grad``/``jax.jacfwd``/``jax.vmap`` work over them without retracing.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import equinox as eqx

from .camera import Camera
from .geometry import Boxes, Quads
from .light import QuadLights
from .media.medium import Medium
from .settings import DEFAULTS, NAMES, check_names, check_settings


class Scene(eqx.Module):
    """A scene: its values are array leaves (differentiable, vmappable), its structure and
    render settings static.  The settings' meanings, defaults and checks are those of
    :data:`jaxvpt.scene.settings.SETTINGS` (``width`` and ``height`` live in the camera);
    :meth:`replace` changes them, validated."""

    camera: Camera
    quads: Quads
    boxes: Boxes
    lights: QuadLights
    medium: Optional[Medium]
    spp: int = eqx.field(static=True, default=DEFAULTS["spp"])
    max_depth: int = eqx.field(static=True, default=DEFAULTS["max_depth"])
    estimator: str = eqx.field(static=True, default=DEFAULTS["estimator"])
    chunk: int = eqx.field(static=True, default=DEFAULTS["chunk"])
    checkpoint: bool = eqx.field(static=True, default=DEFAULTS["checkpoint"])
    mis: str = eqx.field(static=True, default=DEFAULTS["mis"])
    rr_depth: int = eqx.field(static=True, default=DEFAULTS["rr_depth"])
    thin_depth: int = eqx.field(static=True, default=DEFAULTS["thin_depth"])
    thin_levels: int = eqx.field(static=True, default=DEFAULTS["thin_levels"])
    sampler: str = eqx.field(static=True, default=DEFAULTS["sampler"])
    # independent sets a pixel's samples form (render_derivatives' groups), each stratified alone
    strata_groups: int = eqx.field(static=True, default=1)

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def height(self) -> int:
        return self.camera.height

    @property
    def settings(self) -> dict:
        """The static render settings (:mod:`jaxvpt.scene.settings`), by name."""
        return {k: getattr(self, k) for k in NAMES}

    def replace(self, **settings) -> "Scene":
        """A copy with some static settings changed (None keeps the value), validated."""
        settings = {k: v for k, v in settings.items() if v is not None}
        check_names("override", settings)
        merged = check_settings("override", {**self.settings, **settings})
        cam = dataclasses.replace(self.camera, width=merged["width"], height=merged["height"])
        s = dataclasses.replace(self, camera=cam)
        return dataclasses.replace(s, **{k: merged[k] for k in NAMES if k not in ("width", "height")})
