"""The one-sided quad area light and its sampling for next-event estimation.

The light is the parallelogram ``corner + u edge1 + v edge2`` and emits
constant radiance ``radiance`` (RGB) from the side its normal
``edge1 x edge2`` points to; its back side is black.  Its reflectance is 0.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .sampling import sample_parallelogram
from .vec import V3, dot


class QuadLight(eqx.Module):
    corner: Float[Array, "3"]
    edge1: Float[Array, "3"]
    edge2: Float[Array, "3"]
    radiance: Float[Array, "3"]

    @property
    def normal(self) -> V3:
        n = jnp.cross(self.edge1, self.edge2)
        return V3.of(n / jnp.sqrt(jnp.sum(n * n)))

    @property
    def area(self):
        n = jnp.cross(self.edge1, self.edge2)
        return jnp.sqrt(jnp.sum(n * n))


def sample_light(light: QuadLight, x, u1, u2):
    """Sample a point on the light as seen from the points ``x``.

    Returns ``(wi, dist, geom)``: the unit direction to the point, its
    distance, and ``cos_light / dist^2 / pdf_area``, the factor that turns the
    area sample into a solid-angle estimate (0 when ``x`` is behind the light).
    """
    y, pdf_area = sample_parallelogram(light.corner, light.edge1, light.edge2, u1, u2)
    w = y - x
    r2 = dot(w, w)
    ok = r2 > 0
    r2s = jnp.where(ok, r2, 1.0)
    dist = jnp.sqrt(r2s)
    wi = w / dist
    cos_l = -dot(wi, light.normal)
    geom = jnp.where(ok & (cos_l > 0), cos_l / (r2s * pdf_area), 0.0)
    return wi, dist, geom
