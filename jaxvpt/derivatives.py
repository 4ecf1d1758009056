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
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp

from .vec import V3, where


class Gathered(NamedTuple):
    """What a path has gathered: radiance, and with derivatives on, the sums of
    ``-l c`` (``dI / dsigma_t``) and ``n c`` (``sigma_s dI / dsigma_s``)."""

    radiance: V3
    d_sigma_t: Optional[V3] = None
    d_log_sigma_s: Optional[V3] = None


def empty(like, derivatives: bool) -> Gathered:
    """Nothing gathered, for lanes shaped like ``like``."""
    zero = jnp.zeros_like(like)
    black = V3(zero, zero, zero)
    return Gathered(black, black, black) if derivatives else Gathered(black)


def add(g: Gathered, mask, c: V3, length=None, scatters=None) -> Gathered:
    """``g`` plus the contribution ``c`` where ``mask``; ``length`` and ``scatters``
    are its ``l`` and ``n`` (needed only with derivatives on)."""
    c = where(mask, c, 0.0)
    if g.d_sigma_t is None:
        return Gathered(g.radiance + c)
    # a contribution whose length is not finite is 0 (exp(-sigma_t inf)); its unused samples
    # can be NaN (e.g. an equiangular distance where the lane has no segment), so 0 * NaN is kept out
    length = jnp.where(jnp.isfinite(length), length, 0.0)
    return Gathered(g.radiance + c, g.d_sigma_t - c * length, g.d_log_sigma_s + c * scatters)


def stack(g: Gathered, axis: int = -1):
    """The gathered quantities as one array, channels along ``axis``: 3 (radiance)
    or 9 (radiance, ``dI / dsigma_t``, ``sigma_s dI / dsigma_s``)."""
    parts = [v for v in g if v is not None]
    return jnp.concatenate([v.stack(axis=axis) for v in parts], axis=axis)
