"""Height fog: coefficients that fall exponentially with height, sampled exactly.

``sigma_t rho(x)`` and ``sigma_s rho(x)`` with ``rho(x) = exp(-(x_y - base) / scale_height)``
inside the medium box (the albedo is the same everywhere).  The optical depth along a
ray has a closed form (:mod:`.exponential`), so transmittance is exact and free-flight
distances are sampled by inverting it: no tracking, no null collisions.  Every
estimator of :mod:`.homogeneous` works here in *medium lengths* ``ell`` (the integral of
``rho`` along the ray) instead of distances; a medium point's weight also holds ``rho``
where the distance was not sampled in proportion to it (``seed``,
``transmittance-branch``).

Sampling is detached from every value (sigma, ``scale_height``, ``base``) and the weights
are written ``f / stop_gradient(p)``: ``exp(log rho - stop_gradient(log rho))`` is 1 in
value and carries ``d log rho``, so gradients with respect to ``scale_height`` are unbiased
too.  The one-pass derivatives with respect to sigma (:mod:`jaxvpt.transport.derivatives`)
hold unchanged with ``l`` the medium length.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ...numerics.sampling import sample_exponential, sample_transmittance_branch, sample_uniform_segment
from ...numerics.vec import V3, select
from ..geometry import AABB
from ..settings import EQUIANGULAR, ESTIMATORS
from . import exponential, homogeneous
from .homogeneous import BoxMedium, _exp, _mean, _mixture, chromatic, is_mixture, medium_segment, spectrum
from .medium import Event

sg = jax.lax.stop_gradient


class HeightFog(BoxMedium):
    """Exponential height fog in a box: ``sigma_s``, ``sigma_t`` (grey or per channel) at
    the height ``base``, falling by ``e`` every ``scale_height`` upward; ``sigma_sample`` and
    ``g`` as in :class:`~.homogeneous.HomogeneousMedium` (a proposal extinction at density 1)."""

    sigma_s: Float[Array, "*3"]
    sigma_t: Float[Array, "*3"]
    bounds: AABB
    scale_height: Float[Array, ""]
    base: Float[Array, ""]
    sigma_sample: Optional[Float[Array, "*3"]] = None
    g: Optional[Float[Array, ""]] = None

    def log_density(self, x: V3):
        """``log rho`` at the point ``x``."""
        return exponential.log_density(x.y, self.scale_height, self.base)

    def medium_length(self, o, d, a, s):
        a = jnp.where(s > 0, a, 0.0)  # (a is inf where a ray misses the box)
        return exponential.medium_length(o.y, d.y, a, s, self.scale_height, self.base)

    def distance(self, o, d, a, ell):
        """The detached distance past ``a`` at which the medium length reaches ``ell``."""
        return sg(exponential.distance(o.y, d.y, a, ell, self.scale_height, self.base))

    @property
    def height_profile(self) -> bool:
        return True

    def d_medium_length(self, o, d, a, s):
        a = jnp.where(s > 0, a, 0.0)
        f = lambda H: exponential.medium_length(o.y, d.y, a, s, H, self.base)  # noqa: E731
        return jax.jvp(f, (self.scale_height,), (jnp.ones_like(self.scale_height),))[1]

    def d_shadow_length(self, o, d, dist):
        a, length = medium_segment(self, o, d, dist)
        return self.d_medium_length(o, d, a, length)

    def d_log_density(self, x):
        return (x.y - self.base) / (self.scale_height * self.scale_height)

    def height_score(self, x, length_h, density_h):
        return density_h - spectrum(self.sigma_t) * length_h

    def sample_event(self, estimator, o, d, a, length, u_branch, u_dist) -> Event:
        return sample_event(estimator, self, o, d, a, length, u_branch, u_dist)

    def shadow_length(self, o, d, dist):
        a, length = medium_segment(self, o, d, dist)
        return self.medium_length(o, d, jnp.where(length > 0, a, 0.0), length)

    def freeflight_pdf(self, o, d, a, s):
        per_length = homogeneous.freeflight_pdf(self, sg(self.medium_length(o, d, a, s)))  # (detached)
        return sg(per_length * jnp.exp(self.log_density(o + d * (a + s))))

    def scattering(self, x):
        return spectrum(self.sigma_s) * jnp.exp(self.log_density(x))



def _point(m: HeightFog, o, d, a, s):
    """``(ell, rho_ratio, rho)`` at ``a + s``: the medium length from ``a`` (attached),
    ``rho / stop_gradient(rho)`` (1, carrying ``d log rho``) and ``rho`` itself."""
    lr = m.log_density(o + d * sg(a + s))
    return m.medium_length(o, d, a, s), jnp.exp(lr - sg(lr)), jnp.exp(lr)


def _sampled_ell(m: HeightFog, u_branch, u_dist):
    """A detached medium length from free flight's proposal (per unit medium length)."""
    if chromatic(m):
        st0 = sg(spectrum(m.sigma_t))
        pick = jnp.minimum((u_branch * 3.0).astype(jnp.int32), 2)
        sig = jnp.where(pick == 0, st0.x, jnp.where(pick == 1, st0.y, st0.z))
    elif is_mixture(m):
        sa, sb, eps = _mixture(m)
        sig = jnp.where(u_branch < eps, sa, sb)
    else:
        sig = sg(m.sigma_t if m.sigma_sample is None else m.sigma_sample)
    return sg(sample_exponential(sig, u_dist))


def freeflight_event(m: HeightFog, o, d, a, length, u_branch, u_dist) -> Event:
    """Free flight: the medium length to the collision from the proposal, mapped to a distance."""
    a0 = jnp.where(length > 0, a, 0.0)
    s = m.distance(o, d, a0, _sampled_ell(m, u_branch, u_dist))
    in_medium = s < length
    s_safe = jnp.where(in_medium, s, 0.0)
    ell, ratio, _ = _point(m, o, d, a0, s_safe)
    total = m.medium_length(o, d, a0, length)
    if chromatic(m):  # spectral MIS, as in a homogeneous medium
        st0 = sg(spectrum(m.sigma_t))
        pdf = _mean(st0 * _exp(st0 * (-sg(ell))))
        survive = _mean(_exp(st0 * (-sg(total))))
        w_medium = spectrum(m.sigma_s) * m.transmittance(ell) * (ratio / jnp.where(in_medium, pdf, 1.0))
        w_surface = m.transmittance(total) * (1.0 / jnp.where(survive > 0, survive, 1.0))
    elif is_mixture(m):  # (log-space, as in a homogeneous medium)
        sa, sb, eps = _mixture(m)
        la, lb = jnp.log(eps), jnp.log1p(-eps)
        e, t = sg(ell), sg(total)
        log_pdf = jnp.logaddexp(la + jnp.log(sa) - sa * e, lb + jnp.log(sb) - sb * e)
        log_surface = jnp.logaddexp(la - sa * t, lb - sb * t)
        w_medium = m.sigma_s * jnp.exp(-m.sigma_t * ell - log_pdf) * ratio
        w_surface = jnp.exp(-m.sigma_t * total - log_surface)
    else:
        st0 = sg(m.sigma_t if m.sigma_sample is None else m.sigma_sample)
        st_safe = jnp.where(st0 > 0, st0, 1.0)
        w_medium = m.sigma_s / st_safe * jnp.exp(-m.sigma_t * ell + st0 * sg(ell)) * ratio
        w_surface = jnp.exp(-m.sigma_t * total + st0 * sg(total))
    return Event(in_medium, a0 + s_safe, select(in_medium, w_medium, w_surface))


def seed_event(m: HeightFog, o, d, a, length, u_branch, u_dist) -> Event:
    has = length > 0
    a0 = jnp.where(has, a, 0.0)
    in_medium = has & (u_branch < 0.5)
    s = sample_uniform_segment(length, u_dist)
    ell, _, rho = _point(m, o, d, a0, s)
    two = jnp.where(has, 2.0, 1.0).astype(length.dtype)
    w_surface = two * m.transmittance(m.medium_length(o, d, a0, length))
    w_medium = 2.0 * length * spectrum(m.sigma_s) * (rho * m.transmittance(ell))
    return Event(in_medium, a0 + s, select(in_medium, w_medium, w_surface))


def transmittance_branch_event(m: HeightFog, o, d, a, length, u_branch, u_dist) -> Event:
    a0 = jnp.where(length > 0, a, 0.0)
    total = m.medium_length(o, d, a0, length)
    T = m.transmittance(total)
    T0 = sg(_mean(T))
    in_medium, s = sample_transmittance_branch(length, T0, u_branch, u_dist)
    st = spectrum(m.sigma_t)
    expm1 = st.map(lambda c: jnp.expm1(-c * total)) if isinstance(st, V3) else jnp.expm1(-st * total)
    one_minus = sg(-_mean(expm1))
    safe = jnp.where(one_minus > 0, one_minus, 1.0)
    ell, _, rho = _point(m, o, d, a0, s)
    w_medium = select(one_minus > 0, length * spectrum(m.sigma_s) * (rho * m.transmittance(ell)) * (1.0 / safe), 0.0)
    w_surface = T * (1.0 / jnp.where(T0 > 0, T0, 1.0))
    return Event(in_medium, a0 + s, select(in_medium, w_medium, w_surface))


def sample_event(estimator: str, m: HeightFog, o, d, a, length, u_branch, u_dist) -> Event:
    """Dispatch on the (static) estimator name."""
    if estimator == "seed":
        return seed_event(m, o, d, a, length, u_branch, u_dist)
    if estimator == "transmittance-branch":
        return transmittance_branch_event(m, o, d, a, length, u_branch, u_dist)
    if estimator in ("freeflight",) + EQUIANGULAR:
        if chromatic(m) and m.sigma_sample is not None:
            raise ValueError("a chromatic medium samples distances by spectral MIS; it takes no sigma_sample")
        return freeflight_event(m, o, d, a, length, u_branch, u_dist)
    raise ValueError(f"unknown estimator {estimator!r}; expected one of {ESTIMATORS}")
