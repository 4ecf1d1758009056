"""Phase functions: isotropic, or Henyey-Greenstein with asymmetry ``g``.

``cos_theta`` is the cosine between the propagation directions before and
after scattering, so ``g > 0`` scatters forward (the mean cosine is ``g``).
A medium without ``g`` (None, the scene files' default and ``g = 0``)
compiles the isotropic code; with ``g`` the Henyey-Greenstein code.

Directions are sampled from the phase function at a detached ``g``
(exact inversion of its CDF), weighted by ``p_g / detach(p_g)``: the weight is
1, and its derivative gives unbiased gradients with respect to ``g`` without
moving the sampled direction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ...numerics.sampling import INV_4PI, sample_uniform_sphere
from ...numerics.vec import V3, to_world


def anisotropic(medium) -> bool:
    """Static: the medium has a Henyey-Greenstein phase function (else isotropic)."""
    return medium is not None and medium.g is not None


def henyey_greenstein(g, cos_theta):
    """Henyey-Greenstein phase function per steradian."""
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return INV_4PI * (1.0 - g * g) / (denom * jnp.sqrt(denom))


def hg_score(g, cos_theta):
    """``d log p_g(cos_theta) / dg`` of the Henyey-Greenstein phase function: the one-pass
    derivative with respect to ``g`` of a contribution that evaluates it
    (:mod:`jaxvpt.transport.derivatives`)."""
    return -2.0 * g / (1.0 - g * g) + 3.0 * (cos_theta - g) / (1.0 + g * g - 2.0 * g * cos_theta)


def eval_phase(medium, cos_theta):
    """The medium's phase function per steradian at ``cos_theta``."""
    if not anisotropic(medium):
        return jnp.full_like(cos_theta, INV_4PI)
    return henyey_greenstein(medium.g, cos_theta)


def phase_pdf(medium, cos_theta):
    """The pdf (per steradian, detached) of :func:`sample_phase`'s directions, for MIS."""
    if not anisotropic(medium):
        return jnp.full_like(cos_theta, INV_4PI)
    return hg_sample_pdf(jax.lax.stop_gradient(medium.g), cos_theta)


def _nearly_isotropic(g):
    """Where the inversion's cancellation costs float32 precision: there cosines are
    sampled uniformly instead (with their own pdf, so the estimate stays unbiased)."""
    return jnp.abs(g) < 1e-3


def sample_hg_cos(g, u):
    """``cos_theta`` distributed as Henyey-Greenstein (inverse CDF at ``u``); uniform
    where :func:`_nearly_isotropic`."""
    small = _nearly_isotropic(g)
    gs = jnp.where(small, 1.0, g)
    s = (1.0 - gs * gs) / (1.0 - gs + 2.0 * gs * u)
    cos = (1.0 + gs * gs - s * s) / (2.0 * gs)
    return jnp.clip(jnp.where(small, 1.0 - 2.0 * u, cos), -1.0, 1.0)


def hg_sample_pdf(g, cos_theta):
    """The pdf per steradian of :func:`sample_hg_cos`'s directions."""
    return jnp.where(_nearly_isotropic(g), INV_4PI, henyey_greenstein(g, cos_theta))


def sample_phase(medium, d: V3, u1, u2, with_score: bool = False):
    """A new direction after scattering the unit direction ``d``, its weight
    ``p / pdf`` (1 in value) and its pdf (detached, for MIS); with ``with_score``
    also :func:`hg_score` of the sampled cosine (None when isotropic)."""
    if not anisotropic(medium):
        wo, _ = sample_uniform_sphere(u1, u2)
        out = wo, jnp.ones_like(u1), jnp.full_like(u1, INV_4PI)
        return out + (None,) if with_score else out
    g0 = jax.lax.stop_gradient(medium.g)
    cos = jax.lax.stop_gradient(sample_hg_cos(g0, u1))
    sin = jnp.sqrt(jnp.maximum(1.0 - cos * cos, 0.0))
    phi = 2.0 * jnp.pi * u2
    wo = to_world(V3(sin * jnp.cos(phi), sin * jnp.sin(phi), cos), d)
    pdf = hg_sample_pdf(g0, cos)
    out = wo, henyey_greenstein(medium.g, cos) / pdf, pdf
    return out + (hg_score(medium.g, cos),) if with_score else out
