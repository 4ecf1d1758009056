"""Warps from uniforms to the distributions the integrator samples, with pdfs.

Each ``sample_*`` returns the sample and its density with respect to the
measure named in its docstring; each ``pdf_*`` evaluates that density, so a
test can integrate it and a chi-square test can compare the two.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .vec import V3

INV_PI = 1.0 / jnp.pi
INV_4PI = 1.0 / (4.0 * jnp.pi)


def sample_cosine_hemisphere(u1, u2) -> tuple[Float[Array, "3 *b"], Float[Array, "*b"]]:
    """Direction about +z in the local frame, pdf cos(theta)/pi per steradian."""
    r = jnp.sqrt(u1)
    phi = 2.0 * jnp.pi * u2
    z = jnp.sqrt(jnp.maximum(0.0, 1.0 - u1))
    return V3(r * jnp.cos(phi), r * jnp.sin(phi), z), z * INV_PI


def pdf_cosine_hemisphere(cos_theta):
    return jnp.maximum(cos_theta, 0.0) * INV_PI


def sample_uniform_sphere(u1, u2) -> tuple[Float[Array, "3 *b"], Float[Array, "*b"]]:
    """Direction uniform on the unit sphere, pdf 1/(4 pi) per steradian."""
    z = 1.0 - 2.0 * u1
    r = jnp.sqrt(jnp.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * jnp.pi * u2
    return V3(r * jnp.cos(phi), r * jnp.sin(phi), z), jnp.full_like(z, INV_4PI)


def sample_parallelogram(corner, edge1, edge2, u1, u2):
    """Point uniform on the parallelogram corner + u edge1 + v edge2.

    Returns the point and its pdf per unit area, 1 / |edge1 x edge2|.
    """
    n = jnp.cross(edge1, edge2)
    area = jnp.sqrt(jnp.sum(n * n))
    p = V3.of(corner) + V3.of(edge1) * u1 + V3.of(edge2) * u2
    return p, jnp.broadcast_to(1.0 / area, jnp.shape(u1))


def sample_exponential(sigma, u):
    """Free-flight distance with pdf sigma exp(-sigma s) on [0, inf).

    sigma = 0 gives s = inf (the photon never collides); never NaN.
    """
    pos = sigma > 0
    safe = jnp.where(pos, sigma, 1.0)
    s = -jnp.log1p(-u) / safe
    return jnp.where(pos, s, jnp.inf)


def pdf_exponential(sigma, s):
    return sigma * jnp.exp(-sigma * s)


def sample_uniform_segment(length, u):
    """Distance uniform on [0, length], pdf 1/length."""
    return u * length
