"""The Henyey-Greenstein phase function: normalisation, mean cosine, sampling, weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import scene_dict, sidak_alpha
from scipy import stats as sps

import jaxvpt
from jaxvpt.numerics.vec import V3, dot
from jaxvpt.scene.geometry import AABB
from jaxvpt.scene.media import phase
from jaxvpt.scene.media.homogeneous import HomogeneousMedium

GS = [-0.95, -0.5, 5e-4, 0.3, 0.95]  # 5e-4: the nearly isotropic branch
MU = np.linspace(-1.0, 1.0, 400_001)


def _hg64(g, mu):
    """The Henyey-Greenstein phase function in float64, written out independently."""
    return (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * mu) ** 1.5)


@pytest.mark.parametrize("g", GS + [0.0])
def test_hg_integrates_to_one_with_mean_cosine_g(g):
    p = np.asarray(phase.henyey_greenstein(jnp.float32(g), jnp.asarray(MU, jnp.float32)), np.float64)
    np.testing.assert_allclose(p, _hg64(g, MU), rtol=5e-4)  # (float32 near the peak)
    w = 2 * np.pi * np.gradient(MU)  # trapezoid weights in mu, times the azimuth
    w[[0, -1]] *= 0.5
    assert abs(np.sum(w * p) - 1.0) < 1e-3
    assert abs(np.sum(w * p * MU) - g) < 1e-3


@pytest.mark.parametrize("g", GS)
def test_sampled_cosines_follow_hg(g):
    """Chi-square of 200k sampled cosines in 40 bins against the bins' integrals of p."""
    u = jax.random.uniform(jax.random.key(7), (200_000,))
    mu = np.asarray(phase.sample_hg_cos(jnp.float32(g), u), np.float64)
    edges = np.linspace(-1.0, 1.0, 41)
    counts, _ = np.histogram(mu, edges)
    fine = np.linspace(-1.0, 1.0, 40 * 2000 + 1)
    dens = 2 * np.pi * _hg64(g, fine)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(fine))])
    prob = np.diff(cum[::2000])
    prob = prob / prob.sum()
    assert np.all(prob * len(mu) > 5)
    p = sps.chisquare(counts, prob * len(mu)).pvalue
    assert p > sidak_alpha(len(GS), 1e-3), (g, p)


def _medium(g):
    box = AABB(jnp.zeros(3), jnp.ones(3))
    return HomogeneousMedium(jnp.float32(0.5), jnp.float32(1.0), box, g=jnp.asarray(g, jnp.float32))


@pytest.mark.parametrize("g", [-0.7, 0.9])
def test_sampled_directions_have_the_sampled_cosine_and_unit_weight(g):
    k1, k2, k3 = jax.random.split(jax.random.key(3), 3)
    n = 4096
    dd = jax.random.normal(k1, (3, n))
    d = V3(*(dd / jnp.linalg.norm(dd, axis=0, keepdims=True)))
    u1, u2 = jax.random.uniform(k2, (n,)), jax.random.uniform(k3, (n,))
    wo, w, pdf = phase.sample_phase(_medium(g), d, u1, u2)
    np.testing.assert_allclose(np.asarray(dot(wo, wo)), 1.0, atol=1e-5)
    cos = np.asarray(phase.sample_hg_cos(jnp.float32(g), u1))
    np.testing.assert_allclose(np.asarray(dot(wo, d)), cos, atol=2e-5)
    np.testing.assert_allclose(np.asarray(w), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(pdf), _hg64(g, cos), rtol=1e-3)


def test_g_moves_the_weight_not_the_direction():
    """d/dg of a sampled direction is 0, and of its weight d log p / dg: the derivative
    of an expectation over the phase function (the score of a detached sample)."""
    u1, u2 = jnp.linspace(0.01, 0.99, 64), jnp.full(64, 0.3)
    d = V3(jnp.zeros(64), jnp.zeros(64), jnp.ones(64))

    def out(g):
        wo, w, _ = phase.sample_phase(_medium(g), d, u1, u2)
        return wo.z, w

    g = jnp.float32(0.6)
    (_, w), (dz, dw) = jax.jvp(out, (g,), (jnp.float32(1.0),))
    assert np.all(np.asarray(dz) == 0.0)
    cos = np.asarray(phase.sample_hg_cos(g, u1), np.float64)
    h = 1e-5
    score = (np.log(_hg64(0.6 + h, cos)) - np.log(_hg64(0.6 - h, cos))) / (2 * h)
    np.testing.assert_allclose(np.asarray(dw), score, rtol=1e-3, atol=1e-4)


def test_g_zero_or_absent_compiles_the_isotropic_phase():
    d = scene_dict()
    assert jaxvpt.scene_from_dict(d).medium.g is None
    d["medium"]["g"] = 0.0
    assert jaxvpt.scene_from_dict(d).medium.g is None
    d["medium"]["g"] = 0.7
    assert float(jaxvpt.scene_from_dict(d).medium.g) == pytest.approx(0.7)
