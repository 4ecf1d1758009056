"""Homogeneous participating medium: transmittance and distance sampling.

The medium fills an axis-aligned box with constant coefficients in inverse
scene units: ``sigma_t`` (extinction) and ``sigma_s <= sigma_t``
(scattering); ``sigma_a = sigma_t - sigma_s``.  They are grey (one value,
shape ``()``) or chromatic (one per channel, shape ``(3,)``: a static choice;
transmittances and weights are then per channel, :class:`jaxvpt.numerics.vec.V3`).  It
does not emit.  The phase function lives in :mod:`jaxvpt.scene.media.phase`.

A ray segment ``[0, t_surface]`` meets the medium on ``[a, b]``
(:func:`medium_segment`).  The surface event is always the geometric hit:
the medium box only clips the *medium* part of the segment, so a wall that
coincides with a face of the box can never be lost to rounding.

Distance samplers (``ESTIMATORS``) pick either the surface at the end of the
segment or a medium point ``t`` in ``[a, b]`` and return the Monte Carlo
weight of that choice, i.e. (transport term) / (probability of the choice):

* ``seed``: the seed derivation's estimator.  Surface or medium with
  probability 1/2 each; a medium distance uniform on ``[a, b]`` (pdf 1/l).
  Weights ``2 T(l)`` and ``2 l sigma_s T(t - a)``.  Where the segment has no
  medium (l = 0) the surface is chosen with probability 1.  Its sampling does
  not depend on sigma, so with a fixed key the image is a smooth function of
  sigma.
* ``freeflight``: exponential distance with pdf ``sigma_t exp(-sigma_t s)``;
  a collision before ``b`` is a medium event with weight ``sigma_s/sigma_t``,
  otherwise the surface with weight 1 (probability ``T(l)`` cancels).  The
  sampled distance is detached and the weights are written
  ``f / stop_gradient(pdf)``, so the same code gives unbiased gradients.
  With ``sigma_sample`` set the pdf uses that value instead and the weights
  become ``(sigma_s/sigma_0) exp(-(sigma_t - sigma_0) s)`` and
  ``exp(-(sigma_t - sigma_0) l)``.  A chromatic medium samples by spectral MIS:
  a channel picked uniformly (by the branch number), its exponential
  distance, and per channel ``f_c / mean_c(pdf_c)`` (detached), unbiased for
  every channel with weights at most 3.
* ``transmittance-branch``: the seed's rejected variant.  The surface with
  probability ``T(l)`` (weight 1), else a medium distance uniform on
  ``[a, b]`` with weight ``l sigma_s T(s) / (1 - T(l))``.  The branch
  probability is detached, so gradients stay unbiased (chromatic: the mean of
  the channels' ``T(l)``).
* ``equiangular`` and ``freeflight+equiangular`` use free flight for this
  choice (the path's continuation) and add an equiangular estimate of the
  light scattered in along the segment (:mod:`jaxvpt.transport.bounce`).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ...numerics.sampling import sample_exponential, sample_transmittance_branch, sample_uniform_segment
from ...numerics.vec import V3, select, where
from ..geometry import AABB, slab
from ..settings import EQUIANGULAR, ESTIMATORS
from . import phase as phase_fn
from .medium import Event, Medium


class BoxMedium(Medium):
    """What every medium of coefficients ``sigma_s``, ``sigma_t`` (grey or per channel) in the
    box ``bounds``, with the phase function of ``g``, does alike: the segment in the box,
    transmittance of a medium length, and the phase function (:mod:`.phase`)."""

    def segment(self, o, d, t_end):
        return medium_segment(self, o, d, t_end)

    def transmittance(self, length):
        return transmittance(self, length)

    @property
    def chromatic(self) -> bool:
        return chromatic(self)

    @property
    def anisotropic(self) -> bool:
        return phase_fn.anisotropic(self)

    def phase(self, cos_theta):
        return phase_fn.eval_phase(self, cos_theta)

    def phase_pdf(self, cos_theta):
        return phase_fn.phase_pdf(self, cos_theta)

    def sample_phase(self, d, u1, u2, with_score: bool = False):
        return phase_fn.sample_phase(self, d, u1, u2, with_score)

    def phase_score(self, cos_theta):
        return phase_fn.hg_score(self.g, cos_theta)


class HomogeneousMedium(BoxMedium):
    """Constant coefficients in a box (the :class:`~.medium.Medium` methods below call
    this module's functions).

    ``sigma_sample`` (optional) freezes the extinction that ``freeflight``
    samples distances from (an importance-sampling proposal): a scalar
    ``sigma_0`` (exponential), or ``(sigma_a, sigma_b, eps)``, a mixture of
    two exponentials with weight ``eps`` on ``sigma_a`` (defensive: weights
    stay below ``sigma_s / (eps sigma_a)`` and ``1 / eps`` wherever
    ``sigma_t >= sigma_a``).  With it set, the image for a
    fixed key is a smooth function of ``sigma_s`` and ``sigma_t`` (what
    :func:`jaxvpt.fit` needs for common random numbers); without it (None)
    distances follow the current ``sigma_t``.  Either way the estimate is
    unbiased.
    """

    sigma_s: Float[Array, ""]
    sigma_t: Float[Array, ""]
    bounds: AABB
    sigma_sample: Optional[Float[Array, "*3"]] = None
    g: Optional[Float[Array, ""]] = None  # Henyey-Greenstein asymmetry (None: isotropic; :mod:`.phase`)

    def sample_event(self, estimator, o, d, a, length, u_branch, u_dist) -> Event:
        return sample_event(estimator, self, a, length, u_branch, u_dist)

    def medium_length(self, o, d, a, s):
        return s

    def shadow_length(self, o, d, dist):
        return shadow_length(self, o, d, dist)

    def freeflight_pdf(self, o, d, a, s):
        return freeflight_pdf(self, s)

    def scattering(self, x):
        return spectrum(self.sigma_s)


def chromatic(medium) -> bool:
    """Static: the coefficients are given per channel (shape ``(3,)``)."""
    return medium is not None and jnp.ndim(medium.sigma_t) == 1


def spectrum(x):
    """A coefficient as the renderer multiplies it: the array (grey) or a :class:`V3`
    of its channels (chromatic)."""
    return V3.of(x) if jnp.ndim(x) == 1 else x


def _exp(x):
    return x.map(jnp.exp) if isinstance(x, V3) else jnp.exp(x)


def _mean(x):
    """The mean over channels of a :class:`V3` (an array stays itself)."""
    return (x.x + x.y + x.z) / 3.0 if isinstance(x, V3) else x


def medium_segment(medium: HomogeneousMedium, o, d, t_end):
    """``(a, length)``: where the segment ``[0, t_end]`` is inside the medium."""
    t0, t1 = slab(medium.bounds, o, d)
    a = jnp.maximum(t0, 0.0)
    b = jnp.minimum(t1, t_end)
    return a, jnp.maximum(b - a, 0.0)


def transmittance(medium: HomogeneousMedium, length):
    """exp(-sigma_t * length) for a path length inside the medium (per channel:
    chromatic)."""
    return _exp(-spectrum(medium.sigma_t) * length)


def shadow_length(medium: HomogeneousMedium, o, d, dist):
    """Length inside the medium of a shadow ray of unit direction to distance ``dist``
    (its transmittance is ``transmittance(medium, shadow_length(...))``)."""
    _, length = medium_segment(medium, o, d, dist)
    return length


def seed_event(medium: HomogeneousMedium, a, length, u_branch, u_dist) -> Event:
    has = length > 0
    in_medium = has & (u_branch < 0.5)
    s = sample_uniform_segment(length, u_dist)
    two = jnp.where(has, 2.0, 1.0).astype(length.dtype)
    w_surface = two * transmittance(medium, length)
    w_medium = 2.0 * length * spectrum(medium.sigma_s) * transmittance(medium, s)
    return Event(in_medium, a + s, select(in_medium, w_medium, w_surface))


def spectral_event(medium: HomogeneousMedium, a, length, u_branch, u_dist) -> Event:
    """Free flight in a chromatic medium by spectral MIS: the channel ``floor(3 u_branch)``
    samples the distance, and each channel's weight divides by the channels' mean
    density (detached)."""
    st0 = jax.lax.stop_gradient(spectrum(medium.sigma_t))
    pick = jnp.minimum((u_branch * 3.0).astype(jnp.int32), 2)
    sig = jnp.where(pick == 0, st0.x, jnp.where(pick == 1, st0.y, st0.z))
    s = jax.lax.stop_gradient(sample_exponential(sig, u_dist))
    in_medium = s < length
    s_safe = jnp.where(in_medium, s, 0.0)
    pdf = _mean(st0 * _exp(st0 * (-s_safe)))
    survive = _mean(_exp(st0 * (-length)))
    w_medium = spectrum(medium.sigma_s) * transmittance(medium, s_safe) / jnp.where(in_medium, pdf, 1.0)
    w_surface = transmittance(medium, length) / jnp.where(survive > 0, survive, 1.0)
    return Event(in_medium, a + s_safe, where(in_medium, w_medium, w_surface))


def freeflight_event(medium: HomogeneousMedium, a, length, u_branch, u_dist) -> Event:
    del u_branch
    st = medium.sigma_t
    st0 = jax.lax.stop_gradient(st if medium.sigma_sample is None else medium.sigma_sample)
    s = jax.lax.stop_gradient(sample_exponential(st0, u_dist))
    in_medium = s < length
    s_safe = jnp.where(in_medium, s, 0.0)
    st_safe = jnp.where(st0 > 0, st0, 1.0)
    # f / detach(pdf): values sigma_s / sigma_t and 1, gradients of T and sigma_s
    w_medium = medium.sigma_s / st_safe * jnp.exp(-(st - st0) * s_safe)
    w_surface = jnp.exp(-(st - st0) * length)
    return Event(in_medium, a + s_safe, jnp.where(in_medium, w_medium, w_surface))


def _mixture(medium: HomogeneousMedium):
    """``(sigma_a, sigma_b, eps)`` of a mixture proposal, detached."""
    return tuple(jax.lax.stop_gradient(medium.sigma_sample[i]) for i in (0, 1, 2))


def is_mixture(medium: HomogeneousMedium) -> bool:
    """Static: whether ``sigma_sample`` is a mixture ``(sigma_a, sigma_b, eps)``."""
    return medium.sigma_sample is not None and jnp.shape(medium.sigma_sample) == (3,)


def mixture_event(medium: HomogeneousMedium, a, length, u_branch, u_dist) -> Event:
    """Free flight from a frozen mixture of two exponentials (log-space weights)."""
    sa, sb, eps = _mixture(medium)
    sig = jnp.where(u_branch < eps, sa, sb)
    s = jax.lax.stop_gradient(sample_exponential(sig, u_dist))
    in_medium = s < length
    s_safe = jnp.where(in_medium, s, 0.0)
    la, lb = jnp.log(eps), jnp.log1p(-eps)
    log_pdf = jnp.logaddexp(la + jnp.log(sa) - sa * s_safe, lb + jnp.log(sb) - sb * s_safe)
    log_surface = jnp.logaddexp(la - sa * length, lb - sb * length)
    w_medium = medium.sigma_s * jnp.exp(-medium.sigma_t * s_safe - log_pdf)
    w_surface = jnp.exp(-medium.sigma_t * length - log_surface)
    return Event(in_medium, a + s_safe, jnp.where(in_medium, w_medium, w_surface))


def transmittance_branch_event(medium: HomogeneousMedium, a, length, u_branch, u_dist) -> Event:
    T = transmittance(medium, length)
    T0 = jax.lax.stop_gradient(_mean(T))
    in_medium, s = sample_transmittance_branch(length, T0, u_branch, u_dist)
    st = spectrum(medium.sigma_t)
    expm1 = st.map(lambda c: jnp.expm1(-c * length)) if isinstance(st, V3) else jnp.expm1(-st * length)
    one_minus = jax.lax.stop_gradient(-_mean(expm1))
    safe = jnp.where(one_minus > 0, one_minus, 1.0)
    w_medium = select(one_minus > 0, length * spectrum(medium.sigma_s) * transmittance(medium, s) / safe, 0.0)
    w_surface = T / jnp.where(T0 > 0, T0, 1.0)
    return Event(in_medium, a + s, select(in_medium, w_medium, w_surface))


def freeflight_pdf(medium: HomogeneousMedium, s):
    """Density (per unit length, detached) of free flight's medium event at
    distance ``s`` past the medium entry, for the proposal ``freeflight`` uses."""
    ss = medium.sigma_sample
    if chromatic(medium):  # spectral MIS: the channels' mean density
        st0 = jax.lax.stop_gradient(spectrum(medium.sigma_t))
        return _mean(st0 * _exp(st0 * (-s)))
    if is_mixture(medium):
        sa, sb, eps = _mixture(medium)
        return eps * sa * jnp.exp(-sa * s) + (1 - eps) * sb * jnp.exp(-sb * s)
    st0 = jax.lax.stop_gradient(medium.sigma_t if ss is None else ss)
    return st0 * jnp.exp(-st0 * s)


def sample_event(estimator: str, medium, a, length, u_branch, u_dist) -> Event:
    """Dispatch on the (static) estimator name."""
    if estimator == "seed":
        return seed_event(medium, a, length, u_branch, u_dist)
    if estimator == "transmittance-branch":
        return transmittance_branch_event(medium, a, length, u_branch, u_dist)
    if estimator in ("freeflight",) + EQUIANGULAR:
        if chromatic(medium):
            if medium.sigma_sample is not None:
                raise ValueError("a chromatic medium samples distances by spectral MIS; it takes no sigma_sample")
            return spectral_event(medium, a, length, u_branch, u_dist)
        if is_mixture(medium):
            return mixture_event(medium, a, length, u_branch, u_dist)
        return freeflight_event(medium, a, length, u_branch, u_dist)
    raise ValueError(f"unknown estimator {estimator!r}; expected one of {ESTIMATORS}")
