"""Multiple importance sampling weights of direct light.

Direct light is estimated by two strategies: the light sample of next-event
estimation and the continuation ray when it hits an emitter.  ``scene.mis``
names the heuristic: ``"balance"``, ``"power"``, or ``"nee"`` (light samples
alone: unbiased, but with infinite variance next to the light; a reference).  Each weight
below is written so that nothing divides by 0, and every pdf is per solid
angle and independent of the scene's values (so the weights carry no
derivative with respect to sigma).
"""

from __future__ import annotations

import jax.numpy as jnp

from ..numerics.vec import V3, dot
from ..scene import geometry
from ..scene import light as light_mod


def mis_weight(heuristic: str, p, q):
    """Weight of the strategy with density ``p`` against one with density ``q``
    (one sample each): balance ``p / (p + q)`` or power ``p^2 / (p^2 + q^2)``."""
    if heuristic == "power":
        p, q = p * p, q * q
    s = p + q
    return jnp.where(s > 0, p / jnp.where(s > 0, s, 1.0), 0.0)


def light_sample_weight(heuristic: str, geom, p_scatter):
    """MIS weight of a light sample with ``geom = cos_l / (r^2 pdf_area)``
    (= 1 / its solid-angle pdf) against a scattering pdf ``p_scatter``.

    Written with both pdfs multiplied by ``geom`` (``1 / (1 + q)``, ``q >= 0``),
    so nothing divides by 0.  ``"nee"``: 1 (light samples alone).
    """
    if heuristic == "nee":
        return jnp.ones_like(geom)
    q = p_scatter * geom
    return 1.0 / (1.0 + (q * q if heuristic == "power" else q))


def emitter_hit_weight(heuristic: str, lights, quads_count: int, hit: geometry.Hit, d: V3, p_scatter):
    """MIS weight of an emitter hit by a continuation ray sampled with solid-angle
    pdf ``p_scatter`` against NEE's light sample of the same point
    (``pdf_area t^2 / cos_l`` per solid angle); ``"nee"``: 0 (light samples alone)."""
    if heuristic == "nee":
        return jnp.zeros_like(hit.t)
    pick = hit.prim - quads_count
    pdf_area = light_mod.area_pdf(lights, pick)
    cos_l = jnp.abs(dot(hit.normal, d))
    t = jnp.where(jnp.isfinite(hit.t), hit.t, 0.0)
    return mis_weight(heuristic, p_scatter * cos_l, pdf_area * t * t)
