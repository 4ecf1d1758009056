"""Phase functions.  Only the isotropic one: p = 1 / (4 pi) per steradian."""

from __future__ import annotations

import jax.numpy as jnp

from .sampling import INV_4PI, sample_uniform_sphere


def eval_phase(cos_theta):
    """Isotropic phase function value, independent of the angle."""
    return jnp.full_like(cos_theta, INV_4PI)


def sample_phase(u1, u2):
    """New direction and weight p / pdf (= 1 for the isotropic phase)."""
    wo, _ = sample_uniform_sphere(u1, u2)
    return wo, jnp.ones_like(u1)
