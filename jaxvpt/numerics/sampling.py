"""Warps from uniforms to the distributions the integrator samples, with pdfs.

Each ``sample_*`` returns the sample and its density with respect to the
measure named in its docstring; each ``pdf_*`` evaluates that density, so a
test can integrate it and a chi-square test can compare the two.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .fastmath import atan2, sincos_turns, tan
from .vec import V3

INV_PI = 1.0 / jnp.pi
INV_4PI = 1.0 / (4.0 * jnp.pi)


def sample_cosine_hemisphere(u1, u2) -> tuple[Float[Array, "3 *b"], Float[Array, "*b"]]:
    """Direction about +z in the local frame, pdf cos(theta)/pi per steradian."""
    r = jnp.sqrt(u1)
    cos, sin = sincos_turns(u2)  # of the azimuth 2 pi u2
    z = jnp.sqrt(jnp.maximum(0.0, 1.0 - u1))
    return V3(r * cos, r * sin, z), z * INV_PI


def pdf_cosine_hemisphere(cos_theta):
    return jnp.maximum(cos_theta, 0.0) * INV_PI


def sample_uniform_sphere(u1, u2) -> tuple[Float[Array, "3 *b"], Float[Array, "*b"]]:
    """Direction uniform on the unit sphere, pdf 1/(4 pi) per steradian."""
    z = 1.0 - 2.0 * u1
    r = jnp.sqrt(jnp.maximum(0.0, 1.0 - z * z))
    cos, sin = sincos_turns(u2)  # of the azimuth 2 pi u2
    return V3(r * cos, r * sin, z), jnp.full_like(z, INV_4PI)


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


def sample_transmittance_branch(length, transmittance, u_branch, u_dist):
    """The seed's rejected branch: the surface with probability T, else a medium
    distance uniform on [0, length].  Returns ``(in_medium, s)``."""
    in_medium = (length > 0) & (u_branch >= transmittance)
    return in_medium, sample_uniform_segment(length, u_dist)


# ----------------------------------------------------------------------------- equiangular


def _equiangular_frame(o: V3, d: V3, y: V3, a, b):
    """``(delta, D, alpha, dtheta)`` for the segment ``[a, b]`` of the ray o + t d.

    ``delta``: ray parameter of the point closest to ``y``; ``D``: distance of
    ``y`` from the ray, kept >= a tiny positive floor (a ray through ``y`` still
    gets a proper pdf; the floor only changes which proper pdf is used);
    ``alpha = a - delta``; ``dtheta``: the angle the segment subtends at ``y``,
    computed as one ``atan2`` so it stays accurate for tiny ranges, and as
    ``pi/2 - atan(alpha / D)`` for an infinite segment (b = inf).
    """
    w = y - o
    delta = w.x * d.x + w.y * d.y + w.z * d.z
    p = w - d * delta
    D = jnp.sqrt(p.x * p.x + p.y * p.y + p.z * p.z)
    alpha = a - delta
    finite = jnp.isfinite(b)
    length = jnp.where(finite, b - a, 0.0)
    D = jnp.maximum(D, 1e-6 * (jnp.abs(alpha) + length) + 1e-30)
    beta = jnp.where(finite, b, a) - delta
    dtheta = jnp.where(finite, atan2(D * length, D * D + alpha * beta), atan2(D, alpha))
    return delta, D, alpha, dtheta


def sample_equiangular(o: V3, d: V3, y: V3, a, b, u):
    """Distance t on ``[a, b]`` with pdf proportional to 1 / (D^2 + (t - delta)^2).

    Kulla and Fajardo's equiangular sampling: uniform in the angle subtended
    at the point ``y``, i.e. ``t = delta + D tan(theta_a + u dtheta)``, written
    as ``a + tau (D^2 + alpha^2) / (D - alpha tau)`` with ``tau = tan(u dtheta)``
    so that short segments far from ``y`` keep their precision.  Returns
    ``(t, pdf)`` (per unit length); pdf = 0 where the segment is empty.
    """
    delta, D, alpha, dtheta = _equiangular_frame(o, d, y, a, b)
    tau = tan(u * dtheta)
    den = D - alpha * tau
    den = jnp.where(den == 0, 1e-30, den)
    t = jnp.clip(a + tau * (D * D + alpha * alpha) / den, a, b)
    return t, _equiangular_density(delta, D, dtheta, t)


def _equiangular_density(delta, D, dtheta, t):
    ok = dtheta > 0
    r = t - delta
    return jnp.where(ok, D / (jnp.where(ok, dtheta, 1.0) * (D * D + r * r)), 0.0)


def pdf_equiangular(o: V3, d: V3, y: V3, a, b, t):
    """Density of :func:`sample_equiangular` at ``t`` (0 outside ``[a, b]``)."""
    delta, D, _, dtheta = _equiangular_frame(o, d, y, a, b)
    inside = (t >= a) & (t <= b)
    return jnp.where(inside, _equiangular_density(delta, D, dtheta, t), 0.0)


def russian_roulette(beta: V3, u):
    """Keep a path with probability q = min(1, max component of its throughput)
    (detached) and divide by q; returns ``(beta, survived)``."""
    m = jax.lax.stop_gradient(jnp.maximum(jnp.maximum(beta.x, beta.y), beta.z))
    q = jnp.minimum(m, 1.0)
    keep = u < q
    inv = jnp.where(keep, 1.0 / jnp.where(keep, q, 1.0), 0.0)
    return beta * inv, keep
