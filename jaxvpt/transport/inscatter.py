"""The equiangular estimate of light scattered in along a segment.

The ``equiangular`` and ``freeflight+equiangular`` estimators add, for every
segment through the medium, one light point and one distance sampled
equiangularly about it (Kulla and Fajardo 2012), then NEE from there.  With
``freeflight+equiangular`` it is combined by MIS with free flight's own
medium vertex (:func:`freeflight_nee_weight`).
"""

from __future__ import annotations

import jax.numpy as jnp

from ..numerics import sampling
from ..numerics.stage import stage
from ..numerics.vec import V3, dot, select
from ..scene import geometry
from ..scene import light as light_mod
from .mis import mis_weight


def equiangular_next_event(scene, o: V3, d: V3, a, length, u, go=True, with_length: bool = False):
    """In-scattered light along the medium part ``[a, a + length]`` of a segment.

    Per unit throughput at the segment's start:
    ``T(t - a) sigma_s phase G T_shadow Le / (pdf_area pdf_t)`` times the MIS
    weight against free flight's medium sample (``equiangular``: weight 1).
    The distance pdf does not depend on sigma, so nothing here needs a
    detached sample.  The grey factor is one stage (:mod:`jaxvpt.numerics.stage`).
    With ``with_length``, also returns the medium length behind the estimate
    (to ``t`` and on to the light), and its phase score (None when isotropic;
    :mod:`jaxvpt.transport.derivatives`); in height fog also the scale-height derivatives
    of that medium length and of ``log rho`` at ``t``.
    """
    lp = light_mod.sample_light_point(scene.lights, u[0], u[1])
    out = stage(go, lambda *args: _equiangular_factor(scene, *args, with_length), o, d, a, length, u[2], lp)
    if with_length:
        return (lp.radiance * out[0], *out[1:])
    return lp.radiance * out


def _equiangular_factor(scene, o, d, a, length, u, lp, with_length):
    med = scene.medium
    a2, b2 = light_mod.front_segment(lp, o, d, a, a + length)
    nonempty = b2 > a2
    t, pdf_t = sampling.sample_equiangular(o, d, lp.point, a2, jnp.where(nonempty, b2, a2), u)
    x = o + d * t
    wi, dist, geom = light_mod.connect(x, lp)
    blocked = geometry.occluded(scene.quads, scene.boxes, scene.lights, x, wi, dist, geometry.MISS, lp.pick)
    ok = nonempty & (pdf_t > 0) & ~blocked
    shadow = med.shadow_length(x, wi, dist)
    ell = med.medium_length(o, d, a, t - a) + shadow
    tr = med.transmittance(ell)
    if scene.estimator == "equiangular":
        inv_pdf = 1.0 / jnp.where(ok, pdf_t, 1.0)
    else:  # MIS weight / pdf
        p_ff = med.freeflight_pdf(o, d, a, t - a)
        inv_pdf = mis_weight(scene.mis, pdf_t, p_ff) / jnp.where(ok, pdf_t, 1.0)
    cos_phase = dot(d, wi) if med.anisotropic else t  # (isotropic: any array of the batch shape)
    factor = select(ok, med.scattering(x) * med.phase(cos_phase) * geom * tr * inv_pdf, 0.0)  # (per channel)
    if not with_length:
        return factor
    score = jnp.where(ok, med.phase_score(cos_phase), 0.0) if med.anisotropic else None
    if not med.height_profile:
        return factor, ell, score
    # height fog: the scale-height derivatives of the medium lengths and of log rho at t
    ell_h = med.d_medium_length(o, d, a, t - a) + med.d_shadow_length(x, wi, dist)
    return factor, ell, score, ell_h, med.d_log_density(x)


def freeflight_nee_weight(scene, o, d, a, length, t, lp):
    """MIS weight of NEE at free flight's medium vertex ``t`` (light point ``lp``)
    against the equiangular estimate (0 with ``equiangular``, which counts only
    its own)."""
    if scene.estimator == "equiangular":
        return jnp.zeros_like(t)
    a2, b2 = light_mod.front_segment(lp, o, d, a, a + length)
    p_eq = sampling.pdf_equiangular(o, d, lp.point, a2, jnp.maximum(a2, b2), t)
    p_ff = scene.medium.freeflight_pdf(o, d, a, t - a)
    return mis_weight(scene.mis, p_ff, p_eq)
