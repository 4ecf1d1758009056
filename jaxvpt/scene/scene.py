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
from .media.homogeneous import HomogeneousMedium
from .settings import NAMES, check_names, check_settings


class Scene(eqx.Module):
    camera: Camera
    quads: Quads
    boxes: Boxes
    lights: QuadLights
    medium: Optional[HomogeneousMedium]
    spp: int = eqx.field(static=True)
    max_depth: int = eqx.field(static=True)
    estimator: str = eqx.field(static=True)
    chunk: int = eqx.field(static=True)
    # reverse mode: recompute each bounce and chunk instead of storing them
    checkpoint: bool = eqx.field(static=True, default=False)
    # MIS of light samples and emitter hits: "balance", "power" or "nee" (light samples alone, a reference)
    mis: str = eqx.field(static=True, default="balance")
    # Russian roulette after this many vertices (0: off)
    rr_depth: int = eqx.field(static=True, default=0)
    # path thinning: every thin_depth bounces, a random quarter of the paths goes on (weight 4); 0: off
    thin_depth: int = eqx.field(static=True, default=0)
    # at most this many thinning depths (0: every thin_depth bounces down to max_depth)
    thin_levels: int = eqx.field(static=True, default=0)
    # "stratified": the camera jitter and the first bounce's numbers are a Latin hypercube per pixel
    sampler: str = eqx.field(static=True, default="independent")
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
