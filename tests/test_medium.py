"""The medium interface: the walk asks a medium only through :class:`Medium`'s methods."""

import dataclasses

import jax
import numpy as np
import pytest
from helpers import tiny

import jaxvpt
from jaxvpt.scene.media.homogeneous import HomogeneousMedium
from jaxvpt.scene.media.medium import Medium


class Relayed(Medium):
    """A medium with none of the homogeneous medium's fields: every question is relayed
    to ``inner`` through the interface."""

    inner: HomogeneousMedium

    def segment(self, o, d, t_end):
        return self.inner.segment(o, d, t_end)

    def sample_event(self, estimator, o, d, a, length, u_branch, u_dist):
        return self.inner.sample_event(estimator, o, d, a, length, u_branch, u_dist)

    def medium_length(self, o, d, a, s):
        return self.inner.medium_length(o, d, a, s)

    def shadow_length(self, o, d, dist):
        return self.inner.shadow_length(o, d, dist)

    def transmittance(self, length):
        return self.inner.transmittance(length)

    def freeflight_pdf(self, o, d, a, s):
        return self.inner.freeflight_pdf(o, d, a, s)

    def scattering(self, x):
        return self.inner.scattering(x)

    @property
    def chromatic(self):
        return self.inner.chromatic

    @property
    def anisotropic(self):
        return self.inner.anisotropic

    def phase(self, cos_theta):
        return self.inner.phase(cos_theta)

    def phase_pdf(self, cos_theta):
        return self.inner.phase_pdf(cos_theta)

    def sample_phase(self, d, u1, u2, with_score=False):
        return self.inner.sample_phase(d, u1, u2, with_score)

    def phase_score(self, cos_theta):
        return self.inner.phase_score(cos_theta)


def test_a_medium_is_the_interface_it_implements():
    with pytest.raises(TypeError):
        Medium()


@pytest.mark.parametrize("name", ["droplet_fog", "haze_rgb"])
def test_the_walk_knows_a_medium_only_by_its_interface(name):
    """Images and one-pass derivatives through a relaying medium are those of the medium it
    relays to, bit for bit (forward-scattering and coloured fog, equiangular NEE)."""
    scene = tiny(name, estimator="freeflight+equiangular")  # (test_derivatives' and test_chromatic's programs)
    relayed = dataclasses.replace(scene, medium=Relayed(scene.medium))
    key = jax.random.key(4)
    a, b = jaxvpt.render_derivatives(scene, key=key), jaxvpt.render_derivatives(relayed, key=key)
    for x, y in zip(a, b):
        if x is not None:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
