"""Two-sided Lambertian BRDF, f = albedo / pi."""

from __future__ import annotations

import jax.numpy as jnp

from ..numerics.sampling import INV_PI, sample_cosine_hemisphere
from ..numerics.vec import dot, to_world


def eval_lambert(albedo, normal, wi):
    """BRDF times the cosine at the surface, ``albedo / pi * max(0, n . wi)``.

    ``normal`` faces the side the path arrived from; ``wi`` is unit.
    """
    return albedo * lambert_cosine(normal, wi)


def lambert_cosine(normal, wi):
    """The grey part of :func:`eval_lambert`, ``max(0, n . wi) / pi``."""
    return INV_PI * jnp.maximum(dot(normal, wi), 0.0)


def sample_lambert(albedo, normal, u1, u2):
    """Cosine-weighted direction about ``normal``; weight f cos / pdf = albedo."""
    local, _ = sample_cosine_hemisphere(u1, u2)
    return to_world(local, normal), albedo
