"""The exponential height profile: density, medium length along a ray, and its inverse.

Height fog has coefficients ``sigma rho(x)`` with ``rho(x) = exp(-(x_y - y0) / H)``
(``H``: the scale height, ``y0``: the base height where ``rho = 1``).  Along a ray
``x(t) = o + t d`` the *medium length* of ``[a, a + s]`` is

    ell = integral rho dt = s * (rho_a - rho_b) / (log rho_a - log rho_b),

``s`` times the logarithmic mean of the densities at the two ends, so the
transmittance is ``exp(-sigma_t ell)`` as in a homogeneous medium of density 1
and ``dT / dsigma_t = -ell T``.  The logarithmic mean is computed as
``max(rho_a, rho_b) * phi(|log rho_a - log rho_b|)`` with ``phi(x) = -expm1(-x) / x``
(a series for small ``x``): no overflow for any ``H`` and no 0/0 for horizontal
rays, in value or in either derivative mode.

:func:`distance` inverts it (free-flight sampling): the ``s`` at which the medium
length reaches ``ell``, infinite where an upward ray escapes first (the medium
length to infinity is finite, ``rho_a H / d_y``).  It is used on detached
samples only, so it needs no derivative.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SERIES = 1e-3  # below this |x| the series are used (their first dropped term is < 1e-13)


def log_density(y, scale_height, base):
    """``log rho`` at height ``y``."""
    with jax.named_scope("height_fog"):
        return -(y - base) / scale_height


def _phi(x):
    """``(1 - exp(-x)) / x`` for ``x >= 0`` (1 at 0)."""
    small = x < SERIES
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 - x / 2.0 + x * x / 6.0 - x * x * x / 24.0, -jnp.expm1(-xs) / xs)


def medium_length(o_y, d_y, a, s, scale_height, base):
    """``integral_a^{a+s} rho(o_y + t d_y) dt`` for ``s >= 0`` (``s`` may be 0; not inf)."""
    with jax.named_scope("height_fog"):
        la = log_density(o_y + a * d_y, scale_height, base)
        lb = la - d_y * s / scale_height
        return s * jnp.exp(jnp.maximum(la, lb)) * _phi(jnp.abs(la - lb))


def _psi(q):
    """``-log1p(-q) / q`` for ``q < 1`` (1 at 0)."""
    small = jnp.abs(q) < SERIES
    qs = jnp.where(small, 0.5, q)
    return jnp.where(small, 1.0 + q / 2.0 + q * q / 3.0 + q * q * q / 4.0, -jnp.log1p(-qs) / qs)


def distance(o_y, d_y, a, ell, scale_height, base):
    """The ``s`` with ``medium_length(o_y, d_y, a, s) = ell`` (``ell >= 0``); inf where the ray's
    medium length to infinity is ``ell`` or less (only upward rays).  Detached use only."""
    la = log_density(o_y + a * d_y, scale_height, base)
    kappa = d_y / scale_height  # d log rho / dt = -kappa
    # ell e^{-la} is the distance at the entry's density; q = kappa times it
    lw = jnp.log(jnp.maximum(ell, 1e-38)) - la
    w = jnp.exp(jnp.minimum(lw, 80.0))
    q = kappa * w
    up = q >= 1.0
    near = jnp.where(up, 0.0, w * _psi(jnp.where(up, 0.0, q)))  # upward or gently downward
    # steeply downward (q << -1, where e^{-la} may overflow): s = log(1 + |kappa| w) / |kappa|
    k = jnp.where(kappa < 0, -kappa, 1.0)
    far = jnp.logaddexp(0.0, jnp.log(k) + lw) / k
    s = jnp.where(q < -1.0, far, near)
    s = jnp.where(up | ((lw >= 80.0) & (kappa >= 0)), jnp.inf, s)
    return jnp.where(ell > 0, s, 0.0)
