"""Coloured (chromatic) media: sigma per channel, free flight by spectral MIS.

A chromatic render's channel c estimates what a grey render with channel c's
coefficients gives (every estimator, per pixel); single scattering matches
quadrature per channel; white chromatic fog in a furnace is the furnace's
radiance; the one-pass derivatives are AD's (with g and an exposure too); hard cases stay
finite."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import along, assert_agree, image_jvp, scene_dict, stats, trace_ray

import jaxvpt
from jaxvpt.scene.media.homogeneous import chromatic
from jaxvpt.scene.settings import ESTIMATORS

ST = [1e-3, 2.5e-3, 0.4e-3]  # channels 6x apart
SS = [0.8e-3, 1.5e-3, 0.4e-3]  # the blue channel does not absorb


def _room(sigma_s, sigma_t, **kw):
    d = scene_dict()
    d["medium"].update(sigma_s=sigma_s, sigma_t=sigma_t)
    return jaxvpt.scene_from_dict(d, "chromatic", **(dict(width=8, height=8, spp=256, max_depth=4) | kw))


@pytest.fixture(scope="module")
def grey_channels():
    """Per channel c, a grey free-flight render with channel c's coefficients (one program)."""
    out = []
    for c in range(3):
        m, se = stats(_room(SS[c], ST[c], estimator="freeflight"), seed=2)
        out.append((m[..., c], se[..., c]))
    return out


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_each_channel_renders_as_the_grey_medium_of_its_coefficients(grey_channels, estimator):
    m, se = stats(_room(SS, ST, estimator=estimator), seed=1)
    for c, (mg, seg) in enumerate(grey_channels):
        assert_agree(m[..., c], se[..., c], mg, seg, alpha=1e-3 / 3, what=f"{estimator}, channel {c}")


def test_grey_files_build_grey_media_and_lists_chromatic_ones():
    assert not chromatic(_room(0.8e-3, 1e-3).medium)
    assert chromatic(_room(SS, ST).medium) and chromatic(_room(0.4e-3, ST).medium)
    np.testing.assert_array_equal(np.asarray(_room(0.4e-3, ST).medium.sigma_s), np.float32([0.4e-3] * 3))


def _single_scatter(estimator, sigma_s, sigma_t):
    from test_transport import _single_scatter_scene

    s = _single_scatter_scene(estimator)
    return eqx.tree_at(lambda s: (s.medium.sigma_s, s.medium.sigma_t), s,
                       (jnp.asarray(sigma_s, jnp.float32), jnp.asarray(sigma_t, jnp.float32)))


@pytest.mark.parametrize("estimator", ["freeflight", "transmittance-branch", "freeflight+equiangular"])
def test_single_scattering_per_channel_matches_quadrature(estimator):
    """The single-scattering ray of test_transport with coefficients 10x apart across
    channels: each channel against its own quadrature."""
    from test_transport import _single_scatter_reference

    ss, st = [3e-3, 1e-3, 0.3e-3], [4e-3, 8e-3, 0.4e-3]
    m, se = trace_ray(_single_scatter(estimator, ss, st), (0.0, 0.0, -300.0), (0.0, 0.0, 1.0), 1 << 18,
                      jax.random.key(13))
    ref = np.array([_single_scatter_reference(ss=ss[c], st=st[c])[c] for c in range(3)])
    z = (m - ref) / se
    assert np.all(np.abs(z) < 4.0), (m, ref, z)
    assert np.all(se < 0.03 * ref)


def test_furnace_white_chromatic_fog():
    """White fog whose extinction differs 5x across channels, in the closed box of
    emitting walls: every pixel is the walls' radiance in every channel (the depth
    truncation, below L q^49 with q the chance of a scattering before a wall, is far
    below the noise)."""
    from test_transport import FURNACE_L, _furnace_scene

    st = [0.01, 0.002, 0.005]
    scene = eqx.tree_at(lambda s: (s.medium.sigma_s, s.medium.sigma_t), _furnace_scene(48, 0.01),
                        (jnp.asarray(st, jnp.float32), jnp.asarray(st, jnp.float32)))
    m, se = stats(scene, seed=4)
    q = 1 - np.exp(-np.asarray(st) * 100 * math.sqrt(3))
    z = (m - FURNACE_L) / se
    assert np.all(np.abs(z) < 4.5), z
    assert np.all(FURNACE_L * q**49 < 0.1 * se.min(axis=(0, 1)))
    assert np.all(se < 0.05 * FURNACE_L)


@pytest.mark.parametrize("estimator", ["freeflight+equiangular", "transmittance-branch"])
def test_one_pass_derivatives_are_ad_per_channel(estimator):
    """dI_c / dsigma_t,c and sigma_s,c dI_c / dsigma_s,c from one pass equal AD's with the
    same key (the sampling is detached, so a channel's image depends on its own
    coefficients only); a channel with sigma = 0 included."""
    s = _room([0.8e-3, 1.5e-3, 0.0], [1e-3, 2.5e-3, 0.0], spp=4, estimator=estimator)
    key = jax.random.key(3)
    jt = np.asarray(image_jvp(s, key, along(s, sigma_t=1.0))[1])
    js = np.asarray(image_jvp(s, key, along(s, sigma_s=s.medium.sigma_s))[1])  # (one program)
    d = jaxvpt.render_derivatives(s, key=key)
    np.testing.assert_allclose(np.asarray(d.d_sigma_t), jt, atol=3e-6 * np.abs(jt).max())
    np.testing.assert_allclose(np.asarray(d.d_log_sigma_s), js, atol=3e-6 * np.abs(js).max())
    assert np.abs(jt[..., :2]).max() > 0



def test_coloured_forward_scattering_fog_under_an_exposure_differentiates_as_ad():
    """Coloured Henyey-Greenstein fog with a camera exposure: the one-pass derivatives
    (per channel in sigma, dI / dg summed over the channels' paths) are AD's with the
    same key, and the exposure scales the image and every derivative."""
    s = _room(SS, ST, spp=4, estimator="freeflight+equiangular")
    s = eqx.tree_at(lambda q: (q.medium.g, q.camera.exposure), s, (jnp.float32(0.5), jnp.float32(1.7)),
                    is_leaf=lambda x: x is None)
    key = jax.random.key(5)
    jt = np.asarray(image_jvp(s, key, along(s, sigma_t=1.0))[1])
    jg = np.asarray(image_jvp(s, key, along(s, g=1.0))[1])  # (one program)
    d = jaxvpt.render_derivatives(s, key=key)
    np.testing.assert_allclose(np.asarray(d.d_sigma_t), jt, atol=3e-6 * np.abs(jt).max())
    np.testing.assert_allclose(np.asarray(d.d_g), jg, atol=3e-6 * np.abs(jg).max())
    assert np.abs(jg).max() > 0 and np.abs(jt).max() > 0
    unexposed = jaxvpt.render_derivatives(eqx.tree_at(lambda q: q.camera.exposure, s, jnp.float32(1.0)), key=key)
    for name in ("image", "d_sigma_t", "d_log_sigma_s", "d_g"):
        np.testing.assert_allclose(np.asarray(getattr(d, name)), 1.7 * np.asarray(getattr(unexposed, name)),
                                   rtol=1e-5, atol=1e-7 * np.abs(np.asarray(getattr(d, name))).max())

HARD = {
    "a channel without fog": ([0.8e-3, 0.0, 0.8e-3], [1e-3, 0.0, 1e-3]),
    "a channel with albedo 1": ([0.8e-3, 2e-3, 0.5e-3], [1e-3, 2e-3, 1e-3]),
    "channels 100x apart": ([0.8e-4, 0.8e-3, 0.8e-2], [1e-4, 1e-3, 1e-2]),
    "one dense channel": ([0.8e-3, 0.8e-3, 0.16], [1e-3, 1e-3, 0.2]),
}


@pytest.mark.parametrize("case", list(HARD), ids=list(HARD))
def test_hard_chromatic_cases_are_finite(case):
    """Values and one-pass derivatives finite, images non-negative (free flight with
    equiangular NEE: spectral MIS, its mean pdf in the MIS weights)."""
    ss, st = HARD[case]
    s = _room(ss, st, spp=4, estimator="freeflight+equiangular")
    d = jaxvpt.render_derivatives(s, key=jax.random.key(9))
    img = np.asarray(d.image)
    assert np.all(np.isfinite(img)) and np.all(img >= 0)
    for part in (d.d_sigma_t, d.d_log_sigma_s):
        assert np.all(np.isfinite(np.asarray(part)))
