"""The medium interface: everything the walk asks of a participating medium.

The walk (:mod:`jaxvpt.transport`) calls these methods and nothing else, so it does
not know which medium it walks through; the scene's static structure (which
``Medium`` subclass, and its static fields) decides what is compiled.  A segment
``[0, t_end]`` of a ray meets the medium on ``[a, a + length]`` (:meth:`segment`);
:meth:`sample_event` chooses the surface at its end or a medium point on it, with
the Monte Carlo weight of that choice; a light sample's shadow ray is attenuated by
``transmittance(shadow_length(...))``.  The coefficients are ``sigma rho(x)``: ``sigma``
the medium's values, ``rho`` a density that is 1 in a homogeneous medium.  *Medium
lengths* are integrals of ``rho`` along a path (its length where ``rho = 1``): what
transmittance (``exp(-sigma_t l)``) and the one-pass derivatives
(:mod:`jaxvpt.transport.derivatives`: ``dc / dsigma_t = -l c``) are functions of.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

import equinox as eqx
from jaxtyping import Array, Bool, Float

from ...numerics.vec import V3


class Event(NamedTuple):
    in_medium: Bool[Array, "*b"]  # medium event (else: the surface at the end)
    t: Float[Array, "*b"]  # distance of a medium event (undefined otherwise)
    weight: Float[Array, "*b"] | V3  # transport / probability of the choice (per channel: chromatic)


class Medium(eqx.Module):
    """A participating medium, as the walk sees it."""

    @abc.abstractmethod
    def segment(self, o: V3, d: V3, t_end):
        """``(a, length)``: where the ray segment ``[0, t_end]`` is inside the medium."""

    @abc.abstractmethod
    def sample_event(self, estimator: str, o: V3, d: V3, a, length, u_branch, u_dist) -> Event:
        """The surface at the segment's end or a medium point on ``[a, a + length]`` of the
        ray ``o + t d``, chosen by the (static) ``estimator``, and its weight."""

    @abc.abstractmethod
    def medium_length(self, o: V3, d: V3, a, s):
        """The medium length of ``[a, a + s]`` on the ray ``o + t d`` (``s`` in a homogeneous
        medium; ``a`` may be inf where ``s`` is 0)."""

    @abc.abstractmethod
    def shadow_length(self, o: V3, d: V3, dist):
        """The medium length of the shadow ray from ``o`` along the unit ``d`` to ``dist``."""

    @abc.abstractmethod
    def transmittance(self, length):
        """The transmittance of a medium length (per channel for a chromatic medium)."""

    @abc.abstractmethod
    def freeflight_pdf(self, o: V3, d: V3, a, s):
        """The density (per unit distance, detached) of free flight's medium event at ``s``
        past the medium's entry ``a``: what MIS against another distance sampler needs."""

    @abc.abstractmethod
    def scattering(self, x: V3):
        """The scattering coefficient at ``x`` as the renderer multiplies it (an array, or a
        :class:`~jaxvpt.numerics.vec.V3` of channels)."""

    @property
    def tracked(self) -> bool:
        """Static: transmittance is estimated by tracking (:meth:`shadow_transmittance`), with no
        medium lengths (so no one-pass derivatives)."""
        return False

    def shadow_transmittance(self, o: V3, d: V3, dist, u1, u2):
        """The transmittance (or an unbiased estimate of it) of the shadow ray from ``o`` along
        the unit ``d`` to ``dist``; ``u1``, ``u2``: the light sample's uniforms, which seed a
        tracked medium's walk."""
        return self.transmittance(self.shadow_length(o, d, dist))

    @property
    def height_profile(self) -> bool:
        """Static: the density falls with height (height fog), so the one-pass derivatives
        include ``dI / dscale_height`` through the three methods below."""
        return False

    def d_medium_length(self, o: V3, d: V3, a, s):
        """``d medium_length(o, d, a, s) / d scale_height`` (height fog only)."""
        raise NotImplementedError

    def d_shadow_length(self, o: V3, d: V3, dist):
        """``d shadow_length(o, d, dist) / d scale_height`` (height fog only)."""
        raise NotImplementedError

    def height_score(self, x: V3, length_h, density_h):
        """``d log c / d scale_height`` of a contribution whose medium lengths have the
        derivative ``length_h`` and whose scattering points' ``d log rho`` sum to ``density_h``
        (per channel for a chromatic medium; height fog only)."""
        raise NotImplementedError

    def d_log_density(self, x: V3):
        """``d log rho(x) / d scale_height`` (height fog only)."""
        raise NotImplementedError

    @property
    @abc.abstractmethod
    def chromatic(self) -> bool:
        """Static: the coefficients are given per channel."""

    # the phase function

    @property
    @abc.abstractmethod
    def anisotropic(self) -> bool:
        """Static: the phase function depends on the angle (else isotropic)."""

    @abc.abstractmethod
    def phase(self, cos_theta):
        """The phase function per steradian at ``cos_theta`` (between the directions
        before and after scattering)."""

    @abc.abstractmethod
    def phase_pdf(self, cos_theta):
        """The pdf (per steradian, detached) of :meth:`sample_phase`'s directions."""

    @abc.abstractmethod
    def sample_phase(self, d: V3, u1, u2, with_score: bool = False):
        """A direction after scattering ``d``, its weight and pdf (and with ``with_score``
        the score :meth:`phase_score` of the sampled cosine; None when isotropic)."""

    @abc.abstractmethod
    def phase_score(self, cos_theta):
        """``d log p(cos_theta) / d g`` of an anisotropic phase function (its one-pass
        derivative with respect to its parameter)."""
