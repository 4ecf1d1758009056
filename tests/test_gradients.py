"""Gradients of the renderer: same-key finite differences, statistical checks, hard cases."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    ad_leaves,
    ad_names,
    along,
    assert_agree,
    generic_tangents,
    image_jvp,
    image_sum_grad,
    load,
    tiny,
    with_values,
)

import jaxvpt
from jaxvpt.scene.settings import ESTIMATORS

SIGMA = (0.8e-3, 1e-3)  # cornell_fog's (sigma_s, sigma_t)


def _to64(tree):
    return jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if eqx.is_inexact_array(x) else x, tree)


def _set_sigma(scene, p):
    return eqx.tree_at(lambda s: (s.medium.sigma_s, s.medium.sigma_t), scene, (p[0], p[1]))


FD_LEAVES = {"sigma": ("sigma_s", "sigma_t"), "albedo": ("quads_albedo", "boxes_albedo"), "radiance": ("radiance",)}


# ----------------------------------------------------------------------------- same-key FD (x64)


FD_CASES = [(e, leaf) for e in ("seed", "freeflight-frozen") for leaf in ("sigma", "albedo", "radiance")]
FD_CASES += [("freeflight+equiangular-frozen", "sigma")]


@pytest.mark.parametrize("estimator,leaf", FD_CASES)
def test_same_key_finite_differences_x64(leaf, estimator):
    """For a fixed key these estimators are smooth in the values: AD = central FD."""
    with jax.enable_x64(True):
        scene = _to64(load("cornell_fog", width=8, height=8, spp=8, max_depth=3))
        if estimator.endswith("-frozen"):
            scene = eqx.tree_at(lambda s: s.medium.sigma_sample, scene, jnp.float64(1.3e-3),
                                is_leaf=lambda x: x is None)
            scene = scene.replace(estimator=estimator.removesuffix("-frozen"))
        else:
            scene = scene.replace(estimator="seed")
        x0 = ad_leaves(scene)
        rng = np.random.default_rng(0)  # a random direction in this leaf's values, zero in the others'
        tangent = tuple(jnp.asarray(rng.normal(size=x.shape) * np.asarray(x) * 0.5) if name in FD_LEAVES[leaf]
                        else jnp.zeros_like(x) for name, x in zip(ad_names(scene), x0))
        key = jax.random.key(7)
        _, jvp = image_jvp(scene, key, tangent)  # (one program for every leaf)
        h = 1e-4

        def shifted(c):
            xs = tuple(x + c * h * t for x, t in zip(x0, tangent))
            return jaxvpt.render(eqx.tree_at(ad_leaves, scene, xs), key=key)

        fd = (shifted(1.0) - shifted(-1.0)) / (2 * h)
        jvp, fd = np.asarray(jvp), np.asarray(fd)
        assert np.abs(jvp).max() > 0
        np.testing.assert_allclose(jvp, fd, rtol=1e-6, atol=1e-7 * np.abs(jvp).max())


# ----------------------------------------------------------------------------- AD modes agree


@pytest.mark.xdist_group("ad-tiny")  # (the hard cases' programs)
def test_grad_jacfwd_jvp_agree():
    """Reverse mode, forward mode's Jacobian and its directional derivatives agree."""
    scene = tiny()
    key = jax.random.key(3)
    p0 = jnp.array(SIGMA, jnp.float32)
    g = image_sum_grad(scene, key)
    j = jax.jit(jax.jacfwd(lambda p: jaxvpt.render(_set_sigma(scene, p), key=key).sum()))(p0)
    for i, leaf in enumerate(("sigma_s", "sigma_t")):
        t0 = image_jvp(scene, key, along(scene, **{leaf: 1.0}))[1].sum()
        np.testing.assert_allclose(g[i], j[i], rtol=2e-4)
        np.testing.assert_allclose(g[i], t0, rtol=2e-4)


def test_checkpoint_gives_the_same_gradient():
    scene = load("cornell_fog", width=8, height=8, spp=8, max_depth=4, chunk=128)
    key = jax.random.key(4)
    p0 = jnp.array(SIGMA, jnp.float32)

    def grad(checkpoint):
        f = lambda p: jaxvpt.render(_set_sigma(scene, p), key=key, checkpoint=checkpoint).sum()  # noqa: E731
        return np.asarray(jax.jit(jax.grad(f))(p0))

    np.testing.assert_allclose(grad(True), grad(False), rtol=1e-5)


# ----------------------------------------------------------------------------- statistical checks


def _per_key_jacobians(scene, estimator, keys):
    """Per-key forward-mode Jacobian of the image with respect to (sigma_s, sigma_t)."""
    p0 = jnp.array(SIGMA, jnp.float32)
    s = scene.replace(estimator=estimator)
    jac = jax.jit(jax.jacfwd(lambda p, k: jaxvpt.render(_set_sigma(s, p), key=k)))
    return np.stack([np.asarray(jac(p0, k), np.float64) for k in keys])


def _mean_se(x):
    return x.mean(0), x.std(0, ddof=1) / np.sqrt(x.shape[0])


@pytest.fixture(scope="module")
def grad_scene():
    return load("cornell_fog", width=8, height=8, spp=32, max_depth=3)


@pytest.fixture(scope="module")
def freeflight_jacobians(grad_scene):
    keys = jax.random.split(jax.random.key(11), 48)
    return _per_key_jacobians(grad_scene, "freeflight", keys)


def test_freeflight_gradient_matches_seed_gradient(grad_scene, freeflight_jacobians):
    keys = jax.random.split(jax.random.key(12), 48)
    seed = _per_key_jacobians(grad_scene, "seed", keys)
    m1, se1 = _mean_se(freeflight_jacobians)
    m2, se2 = _mean_se(seed)
    assert_agree(m1, se1, m2, se2, what="d image / d sigma: freeflight vs seed")


@pytest.mark.parametrize("estimator", ["transmittance-branch", "freeflight+equiangular"])
def test_other_estimators_gradient_matches_freeflight(grad_scene, freeflight_jacobians, estimator):
    keys = jax.random.split(jax.random.key(14), 48)
    other = _per_key_jacobians(grad_scene, estimator, keys)
    m1, se1 = _mean_se(freeflight_jacobians)
    m2, se2 = _mean_se(other)
    assert_agree(m1, se1, m2, se2, what=f"d image / d sigma: freeflight vs {estimator}")


def test_freeflight_gradient_matches_fd_of_mean_image(grad_scene, freeflight_jacobians):
    """Mean AD gradient vs central differences of the mean image (independent keys)."""
    keys = jax.random.split(jax.random.key(13), 48)
    s = grad_scene.replace(estimator="freeflight")
    img = jax.jit(lambda p, k: jaxvpt.render(_set_sigma(s, p), key=k))
    m_ad, se_ad = _mean_se(freeflight_jacobians)
    for i in range(2):
        h = 0.1 * SIGMA[i]
        e = np.zeros(2, np.float32)
        e[i] = h
        p0 = np.array(SIGMA, np.float32)
        fd = np.stack([
            (np.asarray(img(jnp.asarray(p0 + e), k), np.float64) - np.asarray(img(jnp.asarray(p0 - e), k), np.float64))
            / (2 * h)
            for k in keys
        ])
        m_fd, se_fd = _mean_se(fd)
        assert_agree(m_ad[..., i], se_ad[..., i], m_fd, se_fd, what=f"d image / d sigma[{i}]: AD vs FD")


def test_g_gradient_matches_fd_of_mean_image(grad_scene):
    """Henyey-Greenstein fog (g = 0.6, depth 3): the mean one-pass ``dI / dg`` (AD's, same
    key: test_derivatives) against central differences of the mean image.  Directions
    follow g, so the renders at g +- h differ in their paths; each is unbiased for its
    mean image, and sharing a key only lowers the difference's variance."""
    g0, h = 0.6, 0.05
    s = eqx.tree_at(lambda s: s.medium.g, grad_scene.replace(estimator="freeflight"), jnp.float32(g0),
                    is_leaf=lambda x: x is None)
    img = jax.jit(lambda g, k: jaxvpt.render(eqx.tree_at(lambda s: s.medium.g, s, g), key=k))
    keys = jax.random.split(jax.random.key(15), 48)
    d_g = np.stack([np.asarray(jaxvpt.render_derivatives(s, key=k).d_g, np.float64) for k in keys])
    fd = np.stack([(np.asarray(img(jnp.float32(g0 + h), k), np.float64)
                    - np.asarray(img(jnp.float32(g0 - h), k), np.float64)) / (2 * h) for k in keys])
    (m_ad, se_ad), (m_fd, se_fd) = _mean_se(d_g), _mean_se(fd)
    assert_agree(m_ad, se_ad, m_fd, se_fd, what="d image / d g: one-pass vs FD")
    # the image's total has the power per-pixel tests lack here: without the continuation
    # directions' scores (single scattering's only) it is 1.4 +- 0.2 against FD's 4.3 +- 0.6
    (m_ad, se_ad), (m_fd, se_fd) = _mean_se(d_g.sum(axis=(1, 2, 3))), _mean_se(fd.sum(axis=(1, 2, 3)))
    assert_agree(m_ad, se_ad, m_fd, se_fd, what="d total / d g: one-pass vs FD")
    assert abs(m_ad) > 5 * se_ad  # g matters to this image


# ----------------------------------------------------------------------------- against an analytic answer


@pytest.mark.parametrize("estimator", ["freeflight", "transmittance-branch", "freeflight+equiangular"])
def test_single_scattering_gradient_matches_quadrature(estimator):
    """d L / d sigma of the single-scattering ray of test_transport, by quadrature."""
    from test_transport import FOG_TOP, LE, LIGHT_Y, SS, ST, _single_scatter_scene

    xt, wt = np.polynomial.legendre.leggauss(96)
    xl, wl = np.polynomial.legendre.leggauss(48)
    t = 100 + (xt + 1) * 200
    lx = (xl + 1) * 50 - 50
    z = -300 + t
    Z, LX, LZ = np.meshgrid(z, lx, lx, indexing="ij")
    W = (wt * 200)[:, None, None] * (wl * 50)[None, :, None] * (wl * 50)[None, None, :]
    r2 = LX**2 + LIGHT_Y**2 + (LZ - Z) ** 2
    r = np.sqrt(r2)
    optical = (t - 100)[:, None, None] + r * FOG_TOP / LIGHT_Y  # path length in fog
    f = W * SS / (4 * np.pi) * (LIGHT_Y / r) / r2 * np.exp(-ST * optical)
    ref = np.array([f.sum() / SS, -(f * optical).sum()])[None, :] * LE[:, None]  # (3, 2)

    from helpers import render_mod

    from jaxvpt import walks
    from jaxvpt.numerics.vec import V3

    scene = _single_scatter_scene(estimator)
    n, chunk = 1 << 18, 1 << 15

    @jax.jit
    def jac(p, start, key):
        s = _set_sigma(scene, p)
        seeds = render_mod.path_seeds(s, key)
        idx = start + jnp.arange(chunk, dtype=jnp.uint32)
        o = V3(*(jnp.full(chunk, c, jnp.float32) for c in (0.0, 0.0, -300.0)))
        d = V3(*(jnp.full(chunk, c, jnp.float32) for c in (0.0, 0.0, 1.0)))

        def L(p):
            return walks.trace(_set_sigma(scene, p), o, d, seeds[1:], idx).stack(axis=-1)

        return jax.jacfwd(L)(p)  # (chunk, 3, 2)

    p0 = jnp.array([SS, ST], jnp.float32)
    acc, acc2 = np.zeros((3, 2)), np.zeros((3, 2))
    for i in range(n // chunk):
        j = np.asarray(jac(p0, jnp.uint32(i * chunk), jax.random.key(5)), np.float64)
        acc += j.sum(0)
        acc2 += (j * j).sum(0)
    m = acc / n
    se = np.sqrt((acc2 / n - m * m) / (n - 1))
    assert_agree(m, se, ref, np.zeros_like(ref), what="single-scattering gradient vs quadrature")


@pytest.mark.parametrize("estimator,g", [("freeflight", 0.6), ("freeflight+equiangular", 0.6), ("seed", -0.7)])
def test_single_scattering_g_gradient_matches_quadrature(estimator, g):
    """d L / d g of the single-scattering ray of test_transport (Henyey-Greenstein fog)
    against a central difference of its quadrature in float64: the derivative AD takes
    through the phase function of NEE and of the equiangular sample."""
    from test_transport import _single_scatter_reference, _single_scatter_scene

    h = 1e-4
    ref = (_single_scatter_reference(g + h) - _single_scatter_reference(g - h)) / (2 * h)
    m, se = _ray_jacobian(_single_scatter_scene(estimator, g), lambda s: s.medium.g, jnp.float32(g), 1 << 18)
    assert_agree(m, se, ref, np.zeros_like(ref), what="single-scattering d/dg vs quadrature")
    assert np.all(np.abs(ref) > 6 * se)  # the test has power: the sign and size of d/dg matter


def _ray_jacobian(scene, where, value, n: int, chunk: int = 1 << 15):
    """Mean and standard error of AD's derivative of the radiance along the ray
    ``(0, 0, -300) + t (0, 0, 1)`` with respect to the leaf ``where(scene)``."""
    from helpers import render_mod

    from jaxvpt import walks
    from jaxvpt.numerics.vec import V3

    @jax.jit
    def jac(p, start, key):
        seeds = render_mod.path_seeds(scene, key)
        idx = start + jnp.arange(chunk, dtype=jnp.uint32)
        o = V3(*(jnp.full(chunk, c, jnp.float32) for c in (0.0, 0.0, -300.0)))
        d = V3(*(jnp.full(chunk, c, jnp.float32) for c in (0.0, 0.0, 1.0)))

        def L(p):
            return walks.trace(eqx.tree_at(where, scene, p), o, d, seeds[1:], idx).stack(axis=-1)

        return jax.jacfwd(L)(p)  # (chunk, 3)

    acc, acc2 = 0.0, 0.0
    for i in range(n // chunk):
        j = np.asarray(jac(value, jnp.uint32(i * chunk), jax.random.key(5)), np.float64)
        acc, acc2 = acc + j.sum(0), acc2 + (j * j).sum(0)
    m = acc / n
    return m, np.sqrt((acc2 / n - m * m) / (n - 1))


# ----------------------------------------------------------------------------- hard cases


HARD = {
    "sigma_t->0": dict(sigma_s=0.8e-12, sigma_t=1e-12),
    "sigma_t=0": dict(sigma_s=0.0, sigma_t=0.0),
    "sigma_s=0": dict(sigma_s=0.0, sigma_t=1e-3),
    "sigma_s=sigma_t": dict(sigma_s=1e-3, sigma_t=1e-3),
    "dense": dict(sigma_s=0.16, sigma_t=0.2),  # optical depth > 100 along every camera ray in the room
    "max_depth=0": dict(max_depth=0),
    "max_depth=1": dict(max_depth=1),
    "grazing": dict(eye=(278.0, 0.0, -100.0), look_at=(278.0, 0.0, 300.0)),
    "roulette": dict(rr_depth=2),
}

# reverse mode for these (the seed's, the default and the most involved); forward mode for all
REVERSE = ("seed", "freeflight", "freeflight+equiangular")


@pytest.mark.xdist_group("ad-tiny")  # one worker compiles test_derivatives' and these programs once
@pytest.mark.parametrize("case", list(HARD), ids=list(HARD))
def test_gradients_finite_in_hard_cases(case):
    """Forward mode along tangents that move every value (finite only if every partial
    derivative is) for every estimator, reverse mode per value for three; the value
    cases run test_derivatives' programs (same structure and size, values traced)."""
    kw = dict(HARD[case])
    depth, rr = kw.pop("max_depth", None), kw.pop("rr_depth", None)
    scene = with_values(tiny(), **kw).replace(max_depth=depth, rr_depth=rr)
    # roulette is independent of the distance sampler: one estimator suffices there
    estimators = ("freeflight+equiangular",) if rr else ESTIMATORS
    # the depth cases change the program's structure (one more compile per estimator and mode):
    # reverse mode there for the default estimator only
    reverse = ("freeflight",) if depth is not None else REVERSE
    key = jax.random.key(0)
    for est in estimators:
        s = scene.replace(estimator=est)
        img, jvp = image_jvp(s, key, generic_tangents(s))
        assert np.all(np.isfinite(np.asarray(img))), f"{case}, {est}: image not finite"
        assert np.all(np.isfinite(np.asarray(jvp))), f"{case}, {est}: forward-mode derivative not finite"
        if est in reverse:
            for x, leaf in zip(image_sum_grad(s, key), ad_names(s)):
                assert np.all(np.isfinite(np.asarray(x))), f"{case}, {est}, reverse mode: d/d{leaf} not finite"
