"""Height fog: the exponential profile's closed forms against quadrature, exact free-flight
sampling, and the renders of every estimator against free flight and an analytic answer."""

import math

import equinox as eqx
import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import single_scatter
from scipy import integrate, stats

import jaxvpt
from jaxvpt.numerics.vec import V3
from jaxvpt.scene.media import exponential

BASE = 0.0
# (o_y, d_y, a, s, H): steep, gentle, horizontal, nearly horizontal, downward, tiny and huge H
RAYS = [
    (100.0, 0.8, 0.0, 300.0, 250.0),
    (100.0, -0.6, 10.0, 150.0, 250.0),
    (273.0, 0.0, 5.0, 900.0, 250.0),
    (273.0, 1e-7, 5.0, 900.0, 250.0),
    (273.0, -3e-5, 0.0, 1200.0, 100.0),
    (540.0, -0.99, 0.0, 540.0, 1.0),
    (2.0, 0.3, 0.0, 100.0, 1.0),
    (50.0, 0.5, 0.0, 400.0, 1e9),
    (50.0, -0.5, 0.0, 90.0, 1e-1),
]


def _quadrature(o_y, d_y, a, s, H):
    f = lambda t: math.exp(-(o_y + t * d_y - BASE) / H)  # noqa: E731
    knots = np.linspace(a, a + s, 65)  # (a sharp profile: integrate piecewise)
    return sum(integrate.quad(f, lo, hi, epsabs=0, epsrel=1e-11)[0] for lo, hi in zip(knots[:-1], knots[1:]))


@jax.jit
def _length(v):
    return exponential.medium_length(v[0], v[1], v[2], v[3], v[4], BASE)


_grad, _jacfwd = jax.jit(jax.grad(_length)), jax.jit(jax.jacfwd(_length))


@jax.jit
def _distance(v, ell):
    return exponential.distance(v[0], v[1], v[2], ell, v[4], BASE)


@pytest.mark.parametrize("ray", RAYS)
def test_medium_length_matches_quadrature(ray):
    got = float(_length(jnp.asarray(ray, jnp.float32)))
    ref = _quadrature(*ray)
    assert math.isclose(got, ref, rel_tol=3e-5, abs_tol=1e-30), (got, ref)


@pytest.mark.parametrize("ray", RAYS)
def test_medium_length_is_finite_in_both_derivative_modes(ray):
    """Horizontal rays (0/0 in the closed form), tiny and huge scale heights: value, gradient
    and forward-mode derivatives are finite in every argument, and the scale height's
    derivative matches a central difference."""
    x = jnp.asarray(ray, jnp.float32)
    assert np.isfinite(float(_length(x)))
    assert np.all(np.isfinite(np.asarray(_grad(x)))) and np.all(np.isfinite(np.asarray(_jacfwd(x))))
    H = ray[4]
    if 1.0 <= H <= 1e4:
        fd = (_quadrature(*ray[:4], H * (1 + 1e-4)) - _quadrature(*ray[:4], H * (1 - 1e-4))) / (2e-4 * H)
        assert math.isclose(float(_grad(x)[4]), fd, rel_tol=2e-3, abs_tol=1e-6 * abs(_quadrature(*ray))), fd


@pytest.mark.parametrize("ray", RAYS)
def test_distance_inverts_the_medium_length(ray):
    """For medium lengths up to the ray's total to infinity, :func:`distance` returns the
    distance that has them (upward rays escape beyond it: inf)."""
    o_y, d_y, a, _, H = ray
    to_inf = math.inf if d_y <= 0 else math.exp(-(o_y + a * d_y - BASE) / H) * H / d_y
    ell = np.geomspace(1e-3, 1e3, 25) * (1.0 if math.isinf(to_inf) else to_inf / 10)
    ell = ell[ell < 0.999 * to_inf] if math.isfinite(to_inf) else ell
    s = np.asarray(_distance(jnp.asarray(ray, jnp.float32), jnp.asarray(ell, jnp.float32)), np.float64)
    finite = np.isfinite(s)
    back = np.array([_quadrature(o_y, d_y, a, si, H) for si in s[finite]])
    np.testing.assert_allclose(back, ell[finite], rtol=2e-4)
    assert finite.mean() > 0.5
    if math.isfinite(to_inf):
        assert np.all(np.isinf(np.asarray(_distance(jnp.asarray(ray, jnp.float32), jnp.full(25, 1.01 * to_inf)))))


def _height_fog(**medium):
    scene = jaxvpt.load_scene("height_fog")
    return scene.medium if not medium else type(scene.medium)(**(vars_of(scene.medium) | medium))


def vars_of(m):
    return {k: getattr(m, k) for k in ("sigma_s", "sigma_t", "bounds", "scale_height", "base", "sigma_sample", "g")}


@jax.jit
def _free_flight(m, d_y, u):
    """Free-flight events on the ray from (278, 60, -100) up or down at ``d_y`` through ``m``'s box."""
    n = u.shape[1]
    o = V3(*(jnp.full(n, c, jnp.float32) for c in (278.0, 60.0, -100.0)))
    d = V3(jnp.zeros(n), jnp.full(n, d_y), jnp.full(n, jnp.sqrt(1 - d_y * d_y)))
    a, length = m.segment(o, d, jnp.full(n, 2000.0, jnp.float32))
    return m.sample_event("freeflight", o, d, a, length, u[0], u[1]), a, length


@pytest.mark.parametrize("d_y,H", [(0.6, 250.0), (-0.8, 250.0), (0.0, 250.0), (0.9, 40.0)])
def test_free_flight_distances_follow_the_exact_density(d_y, H):
    """Free flight in height fog: sampled distances on a segment (binned, and the surface at
    its end) against the exact probabilities ``T(s_i) - T(s_i+1)``, chi-square; an upward ray
    in thin high fog escapes with the probability the closed form says."""
    m = _height_fog(scale_height=jnp.float32(H), sigma_t=jnp.float32(4e-3), sigma_s=jnp.float32(3e-3))
    ev, a, length = _free_flight(m, jnp.float32(d_y), jax.random.uniform(jax.random.key(0), (2, 1 << 16)))
    n = a.shape[0]
    a0, L = float(a[0]), float(length[0])
    t, inside = np.asarray(ev.t, np.float64), np.asarray(ev.in_medium)
    edges = a0 + np.linspace(0.0, L, 17)
    T = np.array([math.exp(-4e-3 * _quadrature(60.0 + a0 * d_y, d_y, 0.0, e - a0, H)) for e in edges])
    expected = np.append(-np.diff(T), T[-1]) * n
    counts = np.append(np.histogram(t[inside], edges)[0], (~inside).sum())
    keep = expected > 5
    chi2 = float(np.sum((counts[keep] - expected[keep]) ** 2 / expected[keep]))
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-3, (counts, expected.round())
    if d_y != 0:  # (the test has power: the homogeneous fog of the entry's density is rejected)
        T_h = np.exp(-4e-3 * math.exp(-(60.0 + a0 * d_y - BASE) / H) * (edges - a0))
        e_h = np.append(-np.diff(T_h), T_h[-1]) * n
        assert stats.chi2.sf(float(np.sum((counts - e_h) ** 2 / np.maximum(e_h, 1.0))), len(e_h) - 1) < 1e-6
    assert np.allclose(np.asarray(ev.weight)[inside], 0.75, rtol=1e-5)  # the albedo


# ----------------------------------------------------------------------------- renders

H1 = 60.0  # the single-scatter ray's fog: density e-fold 60 mm, base y = -200


def _rho(y):
    return np.exp(-(y + 200.0) / H1)


@pytest.mark.parametrize("estimator", ["freeflight", "seed", "transmittance-branch", "equiangular",
                                       "freeflight+equiangular"])
def test_single_scattering_in_height_fog_matches_quadrature(estimator):
    scene = single_scatter.scene("height_single_scatter", estimator=estimator, scale_height=H1)
    m, se = helpers.trace_ray(scene, tuple(single_scatter.O1), tuple(single_scatter.D1), 1 << 18, jax.random.key(21))
    ref = single_scatter.reference(_rho)
    z = (m - ref) / se
    assert np.all(np.abs(z) < 4.0), (m, ref, z)
    assert np.all(se < 0.02 * ref)  # the test has power: 2% resolution


@pytest.fixture(scope="module")
def small_height_fog():
    return jaxvpt.load_scene("height_fog", width=12, height=12, spp=512, max_depth=8)


@pytest.fixture(scope="module")
def height_reference(small_height_fog):
    return helpers.stats(small_height_fog, seed=2, estimator="freeflight")


AGREE = {  # estimator, static settings
    "seed": ("seed", {}),
    "transmittance-branch": ("transmittance-branch", {}),
    "equiangular": ("equiangular", {}),
    "freeflight+equiangular/thinning+roulette": ("freeflight+equiangular", dict(thin_depth=2, rr_depth=2)),
}


@pytest.mark.parametrize("case", list(AGREE), ids=list(AGREE))
def test_estimators_agree_with_freeflight_in_height_fog(small_height_fog, height_reference, case):
    est, settings = AGREE[case]
    m1, s1 = helpers.stats(small_height_fog.replace(**settings), seed=1, estimator=est)
    helpers.assert_agree(m1, s1, *height_reference, alpha=1e-3, what=f"{case} vs freeflight in height fog")
    assert m1.mean() > 0.01


def test_a_very_large_scale_height_renders_the_homogeneous_image(small_height_fog, height_reference):
    """``scale_height`` 1e9 mm with cornell_fog's coefficients renders cornell_fog (the
    homogeneous program), per pixel; the scene's own 250 mm does not."""
    homogeneous = jaxvpt.load_scene("cornell_fog", width=12, height=12, spp=512, max_depth=8)
    flat = eqx.tree_at(lambda s: (s.medium.sigma_s, s.medium.sigma_t, s.medium.scale_height), small_height_fog,
                       (homogeneous.medium.sigma_s, homogeneous.medium.sigma_t, jnp.float32(1e9)))
    ref = helpers.stats(homogeneous, seed=3)
    helpers.assert_agree(*helpers.stats(flat, seed=4), *ref, alpha=1e-3, what="H = 1e9 vs homogeneous")
    z = (height_reference[0] - ref[0]) / np.hypot(height_reference[1], ref[1])
    assert np.abs(z.mean()) * np.sqrt(z.size) > 5  # (the test could tell)


@pytest.mark.xdist_group("height-ad")  # (the hard cases' programs)
@pytest.mark.parametrize("estimator", ["freeflight+equiangular"])
def test_one_pass_derivatives_are_forward_mode_ad_in_height_fog(estimator):
    """The derivatives from the same pass (medium lengths weighted by the density, and the
    height score for ``scale_height``) equal AD's along a direction in (sigma_s, sigma_t,
    scale_height), per pixel, equiangular NEE included, and ``dI / dscale_height`` alone too."""
    scene = helpers.tiny("height_fog", estimator=estimator)
    key = jax.random.key(3)
    t = (0.6, -0.8, 0.3)
    img, jvp = helpers.image_jvp(scene, key, helpers.along(scene, sigma_s=t[0], sigma_t=t[1], scale_height=t[2]))
    d = jaxvpt.render_derivatives(scene, key=key)
    one_pass = (t[0] * np.asarray(d.d_log_sigma_s) / float(scene.medium.sigma_s) + t[1] * np.asarray(d.d_sigma_t)
                + t[2] * np.asarray(d.d_scale_height))
    np.testing.assert_allclose(np.asarray(d.image), np.asarray(img), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(one_pass, np.asarray(jvp), atol=3e-6 * np.abs(np.asarray(jvp)).max())
    _, jvp_h = helpers.image_jvp(scene, key, helpers.along(scene, scale_height=1.0))
    jvp_h = np.asarray(jvp_h)
    np.testing.assert_allclose(np.asarray(d.d_scale_height), jvp_h, atol=3e-6 * np.abs(jvp_h).max())
    assert np.abs(np.asarray(jvp_h)).max() > 0
    assert jaxvpt.render_derivatives(helpers.tiny(), key=key).d_scale_height is None  # (homogeneous: none)


@pytest.mark.xdist_group("height-ad")  # (the one-pass test's programs)
def test_scale_height_gradient_matches_finite_differences_of_the_mean_image():
    """Forward-mode AD of the image in ``scale_height`` (sampling detached, the density in
    the weights), averaged over 256 keys, against central differences of independent renders
    over H = 250 +- 125 mm; AD is taken at the two Gauss-Legendre points of that interval, whose
    mean is the difference quotient's exact expectation up to the profile's fourth derivative."""
    scene = helpers.tiny("height_fog", estimator="freeflight+equiangular")
    H0, h = 250.0, 125.0
    at = lambda H: eqx.tree_at(lambda s: s.medium.scale_height, scene, jnp.float32(H))  # noqa: E731
    tangent = helpers.along(scene, scale_height=1.0)
    jvp = lambda H, k: np.asarray(helpers.image_jvp(at(H), k, tangent), np.float64)  # noqa: E731  (image, d/dH)
    keys = jax.random.split(jax.random.key(31), 256)
    node = h / math.sqrt(3.0)
    ad = np.stack([0.5 * (jvp(H0 - node, jax.random.fold_in(k, 3))[1] + jvp(H0 + node, jax.random.fold_in(k, 4))[1])
                   for k in keys])
    fd = np.stack([(jvp(H0 + h, jax.random.fold_in(k, 1))[0] - jvp(H0 - h, jax.random.fold_in(k, 2))[0]) / (2 * h)
                   for k in keys])
    se = lambda x: x.std(0, ddof=1) / np.sqrt(len(x))  # noqa: E731
    helpers.assert_agree(ad.mean(0), se(ad), fd.mean(0), se(fd), what="d image / d scale_height: AD vs FD")
    tot_ad, tot_fd = ad.sum(axis=(1, 2, 3)), fd.sum(axis=(1, 2, 3))
    helpers.assert_agree(tot_ad.mean(), se(tot_ad), tot_fd.mean(), se(tot_fd), what="d total / d scale_height")
    assert np.hypot(se(tot_ad), se(tot_fd)) < 0.2 * abs(tot_ad.mean())  # power: a derivative 40% off fails


HARD = {
    "H = 1 mm": dict(scale_height=1.0),
    "H = 1e12 mm": dict(scale_height=1e12),
    "base above the floor": dict(base=300.0, scale_height=20.0),
}


@pytest.mark.xdist_group("height-ad")
@pytest.mark.parametrize("case", list(HARD), ids=list(HARD))
def test_height_fog_is_finite_in_hard_cases(case):
    """Value and forward-mode derivatives in every value (sigma, scale height, base height,
    albedos, light) finite for the estimators with their own height-fog code (free flight
    within ``freeflight+equiangular``), reverse mode for free flight; the camera's central
    rows are horizontal (its eye and target at one height)."""
    scene = helpers.tiny("height_fog")
    scene = eqx.tree_at(lambda s: tuple(getattr(s.medium, k) for k in HARD[case]), scene,
                        tuple(jnp.float32(v) for v in HARD[case].values()))
    key = jax.random.key(0)
    for est in ("freeflight+equiangular", "seed", "transmittance-branch", "freeflight"):
        s = scene.replace(estimator=est)
        if est == "freeflight":
            for x, name in zip(helpers.image_sum_grad(s, key), helpers.ad_names(s)):
                assert np.all(np.isfinite(np.asarray(x))), (case, est, name)
            continue
        img, jvp = helpers.image_jvp(s, key, helpers.generic_tangents(s))
        assert np.all(np.isfinite(np.asarray(img))) and np.all(np.isfinite(np.asarray(jvp))), (case, est)


def test_a_base_height_that_makes_the_floor_overflow_is_refused():
    d = helpers.scene_dict("height_fog")
    d["medium"] |= dict(scale_height=1.0, base_y=200.0)
    with pytest.raises(jaxvpt.SceneError, match="200 scale heights above the floor.*lower medium.base_y"):
        jaxvpt.scene_from_dict(d, "height_fog.toml")
    d["medium"]["base_y"] = 50.0  # 50 e-folds: dense, but a float32 holds it
    assert float(jaxvpt.scene_from_dict(d, "height_fog.toml").medium.base) == 50.0


def test_coloured_height_fog_with_a_channel_without_fog_is_finite():
    """Coloured height fog (haze_rgb's coefficients, scale height 250 mm) whose blue channel has
    no fog at all: image and forward-mode derivatives in every value finite (spectral MIS
    samples from the two channels that have fog), and the one-pass derivatives per channel
    (sigma_t, sigma_s, scale_height) are AD's with the same key."""
    d = helpers.scene_dict("haze_rgb")
    d["medium"] |= dict(scale_height=250.0, sigma_t=[0.9e-3, 1.3e-3, 0.0], sigma_s=[0.7e-3, 1.1e-3, 0.0])
    scene = jaxvpt.scene_from_dict(d, "haze_rgb.toml", **helpers.TINY, estimator="freeflight+equiangular")
    key = jax.random.key(0)
    img, jvp = helpers.image_jvp(scene, key, helpers.generic_tangents(scene))
    assert np.all(np.isfinite(np.asarray(img))) and np.all(np.isfinite(np.asarray(jvp)))
    assert np.asarray(img)[..., :2].mean() > 0
    d = jaxvpt.render_derivatives(scene, key=key)
    t_s, t_t, t_h = np.array([0.5, -0.7, 0.0]), np.array([0.8, 0.3, 0.0]), 0.4
    _, jvp = helpers.image_jvp(scene, key, helpers.along(scene, sigma_s=t_s, sigma_t=t_t, scale_height=t_h))
    ss = np.asarray(scene.medium.sigma_s)
    per_s = np.where(ss > 0, t_s / np.where(ss > 0, ss, 1.0), 0.0)
    one_pass = np.asarray(d.d_log_sigma_s) * per_s + np.asarray(d.d_sigma_t) * t_t + np.asarray(d.d_scale_height) * t_h
    jvp = np.asarray(jvp)
    np.testing.assert_allclose(one_pass, jvp, atol=3e-6 * np.abs(jvp).max())
