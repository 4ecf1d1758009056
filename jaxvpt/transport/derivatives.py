"""Exact derivatives of path contributions with respect to the medium's coefficients.

In a homogeneous medium every contribution ``c`` that a path adds to its
pixel has the form ``c = K sigma_s^n exp(-sigma_t l) / p``: ``n`` is the
number of medium scattering events behind it (the vertex of an NEE or
equiangular sample in the medium included), ``l`` the length its light
travelled inside the medium (path segments and shadow ray), ``K`` everything
else (BSDFs, phase functions, geometry, emission, MIS weights) and ``p`` the
density of the samples, which every estimator detaches from sigma (a stopped
gradient or a proposal extinction).  So

    sigma_s dc / dsigma_s = n c,        dc / dsigma_t = -l c,

and a path that carries ``(l, n)`` along and adds ``(-l c, n c)`` next to
``c`` gives the image's derivatives from the same paths in the same pass.
They are what forward-mode AD of the same estimator with the same key gives
(``tests/test_derivatives.py``), without a derivative trace of the bounce.
The ``sigma_s`` part is kept as ``sigma_s dI / dsigma_s`` (``d_log_sigma_s``)
so that nothing divides by ``sigma_s``.

With a Henyey-Greenstein phase function ``K`` also holds ``p_g(cos_i)`` for
every phase evaluation ``i`` behind ``c`` (continuation directions, sampled at
a detached ``g``, and the NEE or equiangular connection), so

    dc / dg = c sum_i d log p_g(cos_i) / dg,

and a path that carries that sum (its *score*) adds ``score c`` as ``dI / dg``.
The exposure scales every contribution, so ``dI / dlog exposure = I``.

In height fog (``rho(x) = exp(-(x_y - y0) / H)``) ``l`` is the medium length (the
integral of ``rho``) and ``K`` holds ``rho`` at every medium scattering point, so

    dc / dH = c (sum_i d log rho(x_i) / dH - sigma_t sum_j d l_j / dH),

and a path that carries both sums (its *height score*) adds ``score_H c`` as ``dI / dH``.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp

from ..numerics.vec import V3, where


class Gathered(NamedTuple):
    """What a path has gathered: radiance, and with derivatives on, the sums of
    ``-l c`` (``dI / dsigma_t``) and ``n c`` (``sigma_s dI / dsigma_s``), and with a
    Henyey-Greenstein medium ``score c`` (``dI / dg``)."""

    radiance: V3
    d_sigma_t: Optional[V3] = None
    d_log_sigma_s: Optional[V3] = None
    d_g: Optional[V3] = None
    d_scale_height: Optional[V3] = None


def empty(like, derivatives: bool, phase: bool = False, height: bool = False) -> Gathered:
    """Nothing gathered, for lanes shaped like ``like`` (``phase``: with ``dI / dg``;
    ``height``: with ``dI / dscale_height``)."""
    zero = jnp.zeros_like(like)
    black = V3(zero, zero, zero)
    if not derivatives:
        return Gathered(black)
    return Gathered(black, black, black, black if phase else None, black if height else None)


def _finite(x):
    return x.map(lambda a: jnp.where(jnp.isfinite(a), a, 0.0)) if isinstance(x, V3) else \
        jnp.where(jnp.isfinite(x), x, 0.0)


def add(g: Gathered, mask, c: V3, length=None, scatters=None, score=None, height_score=None) -> Gathered:
    """``g`` plus the contribution ``c`` where ``mask``; ``length``, ``scatters``, ``score``
    and ``height_score`` are its ``l``, ``n``, phase score and height score (needed only
    with derivatives on; the scores only with ``dI / dg`` and ``dI / dscale_height``)."""
    c = where(mask, c, 0.0)
    if g.d_sigma_t is None:
        return Gathered(g.radiance + c)
    # a contribution whose length is not finite is 0 (exp(-sigma_t inf)); its unused samples
    # can be NaN (e.g. an equiangular distance where the lane has no segment), so 0 * NaN is kept out
    length = jnp.where(jnp.isfinite(length), length, 0.0)
    d_g = None
    if g.d_g is not None:
        d_g = g.d_g + c * jnp.where(jnp.isfinite(score), score, 0.0)
    d_h = None if g.d_scale_height is None else g.d_scale_height + c * _finite(height_score)
    return Gathered(g.radiance + c, g.d_sigma_t - c * length, g.d_log_sigma_s + c * scatters, d_g, d_h)


def stack(g: Gathered, axis: int = -1):
    """The gathered quantities as one array, channels along ``axis``: 3 (radiance),
    9 (radiance, ``dI / dsigma_t``, ``sigma_s dI / dsigma_s``), and 3 more for each of
    ``dI / dg`` and ``dI / dscale_height`` that is gathered."""
    parts = [v for v in g if v is not None]
    return jnp.concatenate([v.stack(axis=axis) for v in parts], axis=axis)
