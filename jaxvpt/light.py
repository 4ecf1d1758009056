"""One-sided quad area lights and their sampling for next-event estimation.

Light ``k`` is the parallelogram ``corner + u edge1 + v edge2`` emitting
constant RGB ``radiance`` from the side its normal ``edge1 x edge2`` points
to; its back side is black and its reflectance is 0 (paths end on it).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .sampling import sample_parallelogram
from .vec import V3, dot, where


class QuadLights(eqx.Module):
    corner: Float[Array, "k 3"]
    edge1: Float[Array, "k 3"]
    edge2: Float[Array, "k 3"]
    radiance: Float[Array, "k 3"]

    @property
    def count(self) -> int:
        return self.corner.shape[0]

    def normal(self, k: int) -> V3:
        n = jnp.cross(self.edge1[k], self.edge2[k])
        return V3.of(n / jnp.sqrt(jnp.sum(n * n)))


def sample_light(lights: QuadLights, x: V3, u1, u2):
    """Sample a light (uniformly among the K) and a point on it, seen from ``x``.

    ``u1`` picks the light (``floor(u1 K)``) and is then rescaled to [0, 1)
    for the position, so no extra dimension is used; with one light this is
    the identity.  Returns ``(wi, dist, geom, radiance)``: the unit direction
    to the point, its distance, ``cos_light / dist^2 / pdf_area`` (0 when
    ``x`` is behind the light) and the light's RGB radiance.
    """
    K = lights.count
    if K == 1:
        y, pdf = sample_parallelogram(lights.corner[0], lights.edge1[0], lights.edge2[0], u1, u2)
        n, rad = lights.normal(0), V3.of(lights.radiance[0])
        pick = jnp.zeros(jnp.shape(u1), jnp.int32)
    else:
        fpick = jnp.minimum(jnp.floor(u1 * K), K - 1)
        u1 = u1 * K - fpick
        pick = fpick.astype(jnp.int32)
        y = n = rad = pdf = None
        for k in range(K):
            yk, pk = sample_parallelogram(lights.corner[k], lights.edge1[k], lights.edge2[k], u1, u2)
            nk, rk = lights.normal(k), V3.of(lights.radiance[k])
            if k == 0:
                y, pdf, n, rad = yk, pk, nk, rk
            else:
                sel = pick == k
                y, n, rad = where(sel, yk, y), where(sel, nk, n), where(sel, rk, rad)
                pdf = jnp.where(sel, pk, pdf)
        pdf = pdf / K
    w = y - x
    r2 = dot(w, w)
    ok = r2 > 0
    r2s = jnp.where(ok, r2, 1.0)
    dist = jnp.sqrt(r2s)
    wi = w / dist
    cos_l = -dot(wi, n)
    geom = jnp.where(ok & (cos_l > 0), cos_l / (r2s * pdf), 0.0)
    return wi, dist, geom, rad, pick
