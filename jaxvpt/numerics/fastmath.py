"""Trigonometry that XLA's CPU backend vectorises.

XLA:CPU evaluates ``sin``, ``cos``, ``tan``, ``atan`` and ``atan2`` one element
at a time through a library call, an order of magnitude slower than ``exp`` or
a multiply-add (``experiments/results/fastmath_cost.md``).  A bounce samples a
direction (a sine and a cosine) and the equiangular estimators add a ``tan``
and two ``atan2``, so these calls would be a large part of a bounce.  The functions here are range
reduction plus a polynomial in plain elementwise operations, which XLA fuses
and vectorises.  They are accurate to a few float32 ulps on their domains
(``tests/test_sampling.py`` checks them against float64 NumPy) and
differentiable like any other ``jnp`` code.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi
_QUARTER_PI = 0.25 * math.pi
_TAN_PI_8 = math.tan(math.pi / 8)


def _horner(x, coeffs):
    acc = coeffs[0]
    for c in coeffs[1:]:
        acc = acc * x + c
    return acc


# Taylor coefficients, highest power first; on |x| <= pi/4 the first omitted
# terms are below 1e-8 (sin: x^11/11!, cos: x^10/10!)
_SIN = [1.0 / 362880.0, -1.0 / 5040.0, 1.0 / 120.0, -1.0 / 6.0, 1.0]
_COS = [1.0 / 40320.0, -1.0 / 720.0, 1.0 / 24.0, -0.5, 1.0]


def sincos_turns(u):
    """``(cos(2 pi u), sin(2 pi u))`` for any real ``u`` (an angle in turns).

    The reduction to the nearest quarter turn is exact in floating point for
    ``|u|`` below 2^20 or so (the unit uniforms of the samplers are exact).
    """
    r = u - jnp.round(u)  # [-1/2, 1/2]
    k = jnp.round(4.0 * r)  # quarter turns, -2..2
    x = (r - 0.25 * k) * _TWO_PI  # [-pi/4, pi/4]
    x2 = x * x
    s = x * _horner(x2, _SIN)
    c = _horner(x2, _COS)
    q = k.astype(jnp.int32) & 3  # rotate by k quarter turns
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    return cos, sin


def tan(x):
    """``tan(x)``, as sine over cosine of the reduced angle."""
    c, s = sincos_turns(x * (1.0 / _TWO_PI))
    return s / c


# atan on |z| <= tan(pi/8): odd Taylor series, first omitted term z^17/17 < 2e-8
_ATAN = [-1.0 / 15.0, 1.0 / 13.0, -1.0 / 11.0, 1.0 / 9.0, -1.0 / 7.0, 1.0 / 5.0, -1.0 / 3.0, 1.0]


def _atan_unit(a):
    """atan(a) for a in [0, 1]: about pi/4 the argument is (a - 1) / (a + 1)."""
    far = a > _TAN_PI_8
    z = jnp.where(far, (a - 1.0) / (a + 1.0), a)
    r = z * _horner(z * z, _ATAN)
    return jnp.where(far, r + _QUARTER_PI, r)


def atan2(y, x):
    """``atan2(y, x)`` in ``[-pi, pi]``, with ``atan2(0, 0) = 0`` as in NumPy
    (signed zeros aside)."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax  # (a where, not max/min: their gradients split at ties)
    hi = jnp.where(swap, ay, ax)
    lo = jnp.where(swap, ax, ay)
    a = lo / jnp.where(hi > 0, hi, 1.0)
    r = _atan_unit(a)
    r = jnp.where(swap, _HALF_PI - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)
