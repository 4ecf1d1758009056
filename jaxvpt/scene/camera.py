"""Pinhole camera with a box pixel filter.

Conventions (those of ``docs/cornell_fog_spec.md``): image row 0 is the top (+up),
columns increase toward ``forward x up`` (for the Cornell box, toward -x, so
the red wall at x = 556 is on the left).  ``fov`` is the full vertical field
of view in degrees; pixels are square.  Ray directions are unit vectors, so
ray parameters are distances in scene units.
"""

from __future__ import annotations

from typing import Optional

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..numerics.vec import V3, cross, normalize


class Camera(eqx.Module):
    eye: Float[Array, "3"]
    look_at: Float[Array, "3"]
    up: Float[Array, "3"]
    fov: Float[Array, ""]  # degrees, vertical
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    # linear factor on the image (on every light's radiance); None: 1, with no multiply traced
    exposure: Optional[Float[Array, ""]] = None


def generate_rays(camera: Camera, pixel, u1, u2) -> tuple[V3, V3]:
    """Primary rays through pixels ``pixel`` (flat index row * width + col).

    ``u1, u2`` in [0, 1) place the sample uniformly inside the pixel.
    """
    eye = V3.of(camera.eye)
    forward = normalize(V3.of(camera.look_at) - eye)
    right = normalize(cross(forward, V3.of(camera.up)))
    up = cross(right, forward)
    row = (pixel // camera.width).astype(u1.dtype)
    col = (pixel % camera.width).astype(u1.dtype)
    tan_half = jnp.tan(jnp.deg2rad(camera.fov) * 0.5)
    aspect = camera.width / camera.height
    x = (2.0 * (col + u1) / camera.width - 1.0) * tan_half * aspect
    y = (1.0 - 2.0 * (row + u2) / camera.height) * tan_half
    d = normalize(forward + right * x + up * y)
    o = eye.map(lambda c: jnp.broadcast_to(c, jnp.shape(u1)))
    return o, d
