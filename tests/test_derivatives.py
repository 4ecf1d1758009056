"""``render_derivatives``: the image's sigma derivatives from the same pass are exactly
forward-mode AD of ``render`` with the same key; the compacting walk of Russian
roulette takes exactly the scan's paths."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import along, image_jvp, load, tiny

import jaxvpt
from jaxvpt import walks
from jaxvpt.rendering.accumulate import chunk_paths, path_seeds
from jaxvpt.walks.thinning import thinning_depths

CASES = {
    "freeflight": dict(estimator="freeflight"),
    "seed": dict(estimator="seed"),
    "transmittance-branch": dict(estimator="transmittance-branch"),
    "equiangular": dict(estimator="equiangular"),
    "freeflight+equiangular": dict(estimator="freeflight+equiangular"),
    "thinning": dict(estimator="freeflight", thin_depth=2),
    "roulette": dict(estimator="freeflight+equiangular", rr_depth=2),
    "stratified": dict(estimator="freeflight", sampler="stratified"),
}


def _ad_and_one_pass(scene, key, tangent):
    """AD's directional derivative of the image along ``tangent`` (in ``(sigma_s,
    sigma_t)``) and the one-pass derivatives, both compiled."""
    sigma = np.asarray([float(scene.medium.sigma_s), float(scene.medium.sigma_t)], np.float32)
    img, jvp = image_jvp(scene, key, along(scene, sigma_s=tangent[0], sigma_t=tangent[1]))
    return np.asarray(img), np.asarray(jvp), jaxvpt.render_derivatives(scene, key=key), sigma


@pytest.mark.xdist_group("ad-tiny")  # (programs the hard-case gradients share)
@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_derivatives_are_forward_mode_ad_with_the_same_key(case):
    """Per pixel, AD's derivative along a direction that moves both coefficients equals
    the one-pass derivatives' combination (and the images are the same bits)."""
    t = (0.6, -0.8)
    img, jvp, d, sigma = _ad_and_one_pass(tiny(**CASES[case]), jax.random.key(3), t)
    one_pass = t[0] * np.asarray(d.d_log_sigma_s) / sigma[0] + t[1] * np.asarray(d.d_sigma_t)
    np.testing.assert_allclose(np.asarray(d.image), img, rtol=1e-5, atol=1e-7)  # (fused differently)
    np.testing.assert_allclose(one_pass, jvp, atol=3e-6 * np.abs(jvp).max())
    assert np.abs(jvp).max() > 0


def test_each_coefficients_derivative_alone():
    """Along sigma_s alone and sigma_t alone (free flight)."""
    for t, part in (((1.0, 0.0), "d_log_sigma_s"), ((0.0, 1.0), "d_sigma_t")):
        _, jvp, d, sigma = _ad_and_one_pass(tiny(estimator="freeflight"), jax.random.key(3), t)
        mine = np.asarray(getattr(d, part)) / (sigma[0] if part == "d_log_sigma_s" else 1.0)
        np.testing.assert_allclose(mine, jvp, atol=3e-6 * np.abs(jvp).max())


def test_derivatives_with_a_frozen_mixture_proposal_and_groups():
    """With the fit's frozen proposal the derivatives are still AD's, and ``groups``
    splits each pixel's samples into independent renders whose mean is the image."""
    scene = tiny(estimator="freeflight")
    st = float(scene.medium.sigma_t)
    scene = eqx.tree_at(lambda s: s.medium.sigma_sample, scene, jnp.asarray([st / 8, st, 0.2], jnp.float32),
                        is_leaf=lambda x: x is None)
    key = jax.random.key(4)

    J = np.asarray(image_jvp(scene, key, along(scene, sigma_t=1.0))[1])
    d1 = jaxvpt.render_derivatives(scene, key=key)
    np.testing.assert_allclose(np.asarray(d1.d_sigma_t), J, atol=2e-6 * np.abs(J).max())
    d2 = jaxvpt.render_derivatives(scene, key=key, groups=2)
    assert d2.image.shape == (2, 8, 8, 3) and not np.allclose(d2.image[0], d2.image[1])
    np.testing.assert_allclose(np.asarray(d2.image).mean(0), np.asarray(d1.image), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="multiple"):
        jaxvpt.render_derivatives(scene, key=key, groups=3)
    with pytest.raises(ValueError, match="no medium"):
        jaxvpt.render_derivatives(load("nofog", width=4, height=4), key=key)


@pytest.mark.parametrize("rr, thin, block, reversible",
                         [(2, 0, 16, True), (2, 0, 64, False), (0, 3, 16, True), (2, 3, 64, False), (0, 0, 64, False)],
                         ids=["roulette-16", "roulette-64-loop", "thinning-16", "both-64-loop", "escapes-64-loop"])
def test_compacting_walk_takes_the_scans_paths(rr, thin, block, reversible):
    """With Russian roulette and/or thinning (or neither: paths that escape), the walk
    that compacts ended paths away, as scans or as loops over the live paths, gathers
    what the fixed-length scan over every lane (with thinning: over a quarter of the
    lanes after each depth) gathers, path by path (to float rounding), derivatives
    included."""
    scene = load("cornell_fog", width=8, height=8, spp=4, max_depth=12, rr_depth=rr, thin_depth=thin,
                 sampler="stratified")
    seeds = path_seeds(scene, jax.random.key(5))
    p, _, _, o, d = chunk_paths(scene, seeds, jnp.uint32(0))
    a = jax.jit(lambda o, d: walks.scan.trace_scan(scene, o, d, seeds[1:], p, derivatives=True))(o, d)
    b = jax.jit(lambda o, d: walks.compacted.trace_compacted(scene, o, d, seeds[1:], p, derivatives=True, block=block,
                                                            reversible=reversible))(o, d)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):  # (two programs: rounding differs)
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-5, atol=1e-6 * np.abs(np.asarray(x)).max())



def test_batched_walk_takes_the_narrowing_scans_paths():
    """With one thinning depth, the single-body walk (batches of a quarter of the lanes,
    then the survivors) gathers what the narrowing scans gather, path by path, and
    ``trace`` uses it for the derivatives."""
    scene = load("cornell_fog", width=8, height=8, spp=4, max_depth=9, thin_depth=3, thin_levels=1,
                 estimator="equiangular", sampler="stratified")
    seeds = path_seeds(scene, jax.random.key(6))
    p, _, _, o, d = chunk_paths(scene, seeds, jnp.uint32(0))
    assert thinning_depths(scene, p.shape[0]) == (3,)
    a = jax.jit(lambda o, d: walks.scan.trace_scan(scene, o, d, seeds[1:], p, derivatives=True))(o, d)
    b = jax.jit(lambda o, d: walks.trace(scene, o, d, seeds[1:], p, derivatives=True))(o, d)
    walk = str(jax.make_jaxpr(lambda o, d: walks.trace(scene, o, d, seeds[1:], p, derivatives=True))(o, d))
    assert "length=18" in walk  # one scan: 4 batches x 3 bounces, then 6 bounces of the survivors
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-5, atol=1e-6 * np.abs(np.asarray(x)).max())
    c = jax.jit(lambda o, d: walks.batched.trace_batched(scene, o, d, seeds[1:], p, derivatives=False))(o, d)
    np.testing.assert_allclose(np.asarray(c.x), np.asarray(a.radiance.x), rtol=1e-5, atol=1e-6)


def test_thinned_images_do_not_depend_on_the_chunk_size():
    """Thinning numbers its groups by path counters, so the paths it keeps, and the
    image, are the same however the paths are split into chunks."""
    scene = load("cornell_fog", width=8, height=8, spp=16, max_depth=6, thin_depth=2, estimator="freeflight")
    assert thinning_depths(scene.replace(chunk=64), 64) == (2, 4)
    key = jax.random.key(8)
    a, b = (np.asarray(jaxvpt.render(scene.replace(chunk=c), key=key)) for c in (64, 1024))
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * np.abs(b).max())


def test_stratified_renders_of_one_pass_are_independent():
    """With the stratified sampler, ``groups`` stratifies each render's samples alone, so
    the renders stay independent: over keys, the two renders' pixel values are
    uncorrelated (stratifying a pixel's 8 samples together would correlate its halves
    negatively).  Under independence each pixel's correlation over K keys has mean 0 and
    variance 1 / (K - 1) whatever the distribution, and the pixels are independent."""
    scene = load("cornell_fog", width=32, height=32, spp=8, max_depth=3, estimator="freeflight", sampler="stratified")
    keys = 24
    a = np.stack([np.asarray(jaxvpt.render_derivatives(scene, key=jax.random.key(100 + i), groups=2).image).sum(-1)
                  for i in range(keys)]).reshape(keys, 2, -1)  # (key, render, pixel)
    x, y = a[:, 0] - a[:, 0].mean(0), a[:, 1] - a[:, 1].mean(0)
    ok = (x.std(0) > 0) & (y.std(0) > 0)
    r = (x * y).sum(0)[ok] / np.sqrt((x**2).sum(0) * (y**2).sum(0))[ok]
    z = r.mean() * np.sqrt((keys - 1) * ok.sum())
    assert ok.sum() > 500 and abs(z) < 4, f"the two renders correlate: mean r = {r.mean():+.3f}, z = {z:+.1f}"


SPREAD = """
import jax, numpy as np
jax.config.update("jax_num_cpu_devices", 2)
import jaxvpt
from jaxvpt.rendering.images import spread_devices
for thin, depth in ((0, 3), (2, 4)):  # (thinned once: each device numbers its groups by their paths)
    scene = jaxvpt.load_scene("scenes/cornell_fog.toml", width=8, height=8, spp=8, max_depth=depth,
                              thin_depth=thin, estimator="equiangular")
    assert len(spread_devices(scene)) == 2
    two = jaxvpt.render_derivatives(scene, key=jax.random.key(4), groups=2)
    one = jaxvpt.render_derivatives(scene, key=jax.random.key(4), groups=2, devices=jax.devices()[:1])
    for a, b in zip(jax.tree.leaves(two), jax.tree.leaves(one)):  # (isotropic: no d_g)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6 * np.abs(np.asarray(b)).max())
print("same")
"""


def test_paths_spread_over_two_devices_give_the_one_device_image():
    """With two CPU devices the one-pass render splits its paths between them in one
    program; the image and derivatives are the one-device ones (to float rounding),
    with path thinning too."""
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run([sys.executable, "-c", SPREAD], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0 and out.stdout.strip().endswith("same"), out.stderr[-2000:]


@pytest.mark.parametrize("estimator", ["freeflight+equiangular", "seed"])
def test_g_derivative_is_forward_mode_ad_with_the_same_key(estimator):
    """With Henyey-Greenstein fog the one-pass ``dI / dg`` (phase scores of the sampled
    directions and of the NEE / equiangular connections) is AD's, per pixel; an
    isotropic scene has none."""
    scene = eqx.tree_at(lambda s: s.medium.g, tiny(estimator=estimator), jnp.float32(0.6),
                        is_leaf=lambda x: x is None)
    key = jax.random.key(3)
    jvp = np.asarray(image_jvp(scene, key, along(scene, g=1.0))[1])
    d = jaxvpt.render_derivatives(scene, key=key)
    np.testing.assert_allclose(np.asarray(d.d_g), jvp, atol=3e-6 * np.abs(jvp).max())
    assert np.abs(jvp).max() > 0
    assert jaxvpt.render_derivatives(tiny(estimator=estimator), key=key).d_g is None


def test_exposure_scales_the_image_and_its_derivatives():
    """A camera exposure multiplies the image and its sigma derivatives (same key), and
    AD's derivative with respect to it is the image over the exposure."""
    scene = tiny(estimator="freeflight")
    exposed = eqx.tree_at(lambda s: s.camera.exposure, scene, jnp.float32(2.5), is_leaf=lambda x: x is None)
    key = jax.random.key(7)
    a, b = jaxvpt.render_derivatives(scene, key=key), jaxvpt.render_derivatives(exposed, key=key)
    for x, y in zip(a[:3], b[:3]):
        np.testing.assert_allclose(np.asarray(y), 2.5 * np.asarray(x), rtol=1e-5, atol=1e-7)

    img, jvp = image_jvp(exposed, key, along(exposed, exposure=1.0))
    np.testing.assert_allclose(np.asarray(jvp), np.asarray(img) / 2.5, rtol=1e-5, atol=1e-7)
