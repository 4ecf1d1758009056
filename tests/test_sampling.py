"""Samplers: pdfs integrate to 1; chi-square goodness of fit of every warp.

The uniforms come from jaxvpt's own counter-based hash, so these tests also
check the random numbers the renderer uses.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from jaxvpt.numerics import rng, sampling
from jaxvpt.numerics.vec import V3
from jaxvpt.scene import light as light_mod
from jaxvpt.scene.geometry import AABB
from jaxvpt.scene.media import homogeneous as medium_mod
from jaxvpt.scene.settings import ESTIMATORS

N = 200_000
ALPHA = 1e-3


def _u(k, n=N):
    s = rng.seeds(jax.random.key(k), (2,))
    idx = jnp.arange(n, dtype=jnp.uint32)
    return rng.hash_uniform(s[0], idx), rng.hash_uniform(s[1], idx)


def _chi2(counts, expected):
    counts, expected = np.asarray(counts, np.float64).ravel(), np.asarray(expected, np.float64).ravel()
    expected = expected * counts.sum() / expected.sum()
    assert expected.min() >= 5
    p = stats.chisquare(counts, expected).pvalue
    assert p > ALPHA, f"chi-square p = {p:.2e}"


def test_hash_uniform_is_uniform_and_independent():
    u1, u2 = _u(0)
    u1, u2 = np.asarray(u1), np.asarray(u2)
    assert u1.min() >= 0 and u1.max() < 1
    h, _, _ = np.histogram2d(u1, u2, bins=20, range=[[0, 1], [0, 1]])
    _chi2(h, np.ones_like(h))
    # consecutive counters are not correlated
    assert abs(np.corrcoef(u1[:-1], u1[1:])[0, 1]) < 5 / np.sqrt(N)


@pytest.mark.parametrize("spp,groups", [(1, 1), (2, 1), (16, 1), (64, 1), (16, 2), (8, 4)])
def test_stratified_uniforms_are_latin_hypercubes(spp, groups):
    """Each pixel's spp paths hit each of spp strata exactly once in every dimension;
    with ``groups``, each set of spp / groups consecutive samples does, with its own
    strata order."""
    pixels, per = 97, spp // groups
    idx = jnp.arange(pixels * spp, dtype=jnp.uint32)
    u = np.asarray(rng.stratified_uniforms(rng.seeds(jax.random.key(3), (5,)), idx, pixels, spp, groups))
    assert u.min() >= 0 and u.max() < 1
    strata = np.floor(u * per).astype(int).reshape(5, groups, per, pixels)  # (dim, set, sample, pixel)
    assert np.all(np.sort(strata, axis=2) == np.arange(per)[None, None, :, None])
    if groups > 1:  # the sets' orders differ (are not one permutation repeated)
        assert np.mean(strata[:, 0] != strata[:, 1]) > 0.5


def test_stratified_uniforms_are_uniform_per_path():
    """A single path's numbers are uniform on the cube: for a fixed sample index the
    (dimension 0, dimension 1) pairs over many pixels fill a grid evenly, and each
    number is uniform inside its stratum (unbiased estimators need exactly this),
    also where a pixel's samples are stratified in sets."""
    spp, pixels = 16, 20000
    for s, groups in ((0, 1), (5, 1), (13, 2)):
        idx = (s * pixels + jnp.arange(pixels)).astype(jnp.uint32)
        u = np.asarray(rng.stratified_uniforms(rng.seeds(jax.random.key(4 + s), (2,)), idx, pixels, spp, groups))
        h, _, _ = np.histogram2d(u[0], u[1], bins=16, range=[[0, 1], [0, 1]])
        _chi2(h, np.ones_like(h))
        _chi2(np.histogram(np.mod(u[0] * (spp // groups), 1.0), bins=20, range=(0, 1))[0], np.ones(20))


def test_cosine_hemisphere_pdf_integrates_to_one():
    val, _ = integrate.dblquad(
        lambda th, ph: float(sampling.pdf_cosine_hemisphere(np.cos(th))) * np.sin(th), 0, 2 * np.pi, 0, np.pi / 2
    )
    assert abs(val - 1) < 1e-6


def test_cosine_hemisphere_chi2():
    u1, u2 = _u(1)
    w, pdf = sampling.sample_cosine_hemisphere(u1, u2)
    z = np.asarray(w.z)
    phi = np.mod(np.arctan2(np.asarray(w.y), np.asarray(w.x)), 2 * np.pi)
    assert np.allclose(np.asarray(pdf), z / np.pi, rtol=1e-5)
    assert np.allclose(np.asarray(w.x) ** 2 + np.asarray(w.y) ** 2 + z**2, 1, atol=1e-5)
    # bins in cos(theta) and phi; expected mass of [c0, c1] x [p0, p1] is (c1^2 - c0^2) (p1 - p0) / (2 pi)
    cb = np.linspace(0, 1, 11)
    pb = np.linspace(0, 2 * np.pi, 13)
    h, _, _ = np.histogram2d(z, phi, bins=[cb, pb])
    exp = np.outer(np.diff(cb**2), np.diff(pb) / (2 * np.pi))
    _chi2(h, exp * N)


def test_uniform_sphere_chi2_and_pdf():
    u1, u2 = _u(2)
    w, pdf = sampling.sample_uniform_sphere(u1, u2)
    assert np.allclose(np.asarray(pdf) * 4 * np.pi, 1)
    z = np.asarray(w.z)
    phi = np.mod(np.arctan2(np.asarray(w.y), np.asarray(w.x)), 2 * np.pi)
    h, _, _ = np.histogram2d(z, phi, bins=[10, 12], range=[[-1, 1], [0, 2 * np.pi]])
    _chi2(h, np.ones_like(h))


def test_parallelogram_chi2_and_pdf():
    corner = jnp.array([343.0, 548.5, 227.0])
    e1, e2 = jnp.array([0.0, 0.0, 105.0]), jnp.array([-130.0, 0.0, 0.0])
    u1, u2 = _u(3)
    p, pdf = sampling.sample_parallelogram(corner, e1, e2, u1, u2)
    assert np.allclose(np.asarray(pdf), 1 / (105 * 130))
    assert np.allclose(np.asarray(p.y), 548.5)
    a = (np.asarray(p.z) - 227.0) / 105.0
    b = (343.0 - np.asarray(p.x)) / 130.0
    h, _, _ = np.histogram2d(a, b, bins=12, range=[[0, 1], [0, 1]])
    _chi2(h, np.ones_like(h))


@pytest.mark.parametrize("sigma", [1e-3, 0.5, 10.0])
def test_exponential_pdf_and_chi2(sigma):
    val, _ = integrate.quad(lambda s: float(sampling.pdf_exponential(sigma, s)), 0, np.inf)
    assert abs(val - 1) < 1e-6
    u1, _ = _u(4)
    s = np.asarray(sampling.sample_exponential(jnp.float32(sigma), u1), np.float64)
    # equal-probability bins under the exponential CDF
    edges = -np.log1p(-np.linspace(0, 1, 21)[:-1]) / sigma
    counts = np.histogram(s, bins=np.append(edges, np.inf))[0]
    _chi2(counts, np.ones(20))


def test_exponential_zero_sigma_never_collides():
    u1, _ = _u(5, 1000)
    assert np.all(np.isinf(np.asarray(sampling.sample_exponential(jnp.float32(0.0), u1))))


def _segment_medium(st, ss):
    return medium_mod.HomogeneousMedium(jnp.float32(ss), jnp.float32(st), AABB(jnp.zeros(3), jnp.ones(3)))


@pytest.mark.parametrize("estimator", ["seed", "freeflight", "transmittance-branch"])
def test_distance_sampler_chi2(estimator):
    """Medium events on a segment of length l follow the estimator's law.

    seed: P(medium) = 1/2 and t uniform on [a, a + l]; freeflight: P(medium)
    = 1 - T(l) and t - a truncated exponential; transmittance-branch:
    P(medium) = 1 - T(l) and t uniform.  One chi-square test on the
    joint histogram (distance bins + the surface outcome).
    """
    st, length, a = 2e-3, 600.0, 100.0
    med = _segment_medium(st, 0.8 * st)
    u1, u2 = _u(6)
    ev = medium_mod.sample_event(estimator, med, jnp.float32(a), jnp.full(N, length, jnp.float32), u1, u2)
    t = np.asarray(ev.t, np.float64)[np.asarray(ev.in_medium)] - a
    edges = np.linspace(0, length, 11)
    if estimator == "seed":
        mass = np.full(10, 0.5 / 10)
        p_surface = 0.5
    elif estimator == "transmittance-branch":
        p_surface = np.exp(-st * length)
        mass = np.full(10, (1 - p_surface) / 10)
    else:
        cdf = 1 - np.exp(-st * edges)
        mass = np.diff(cdf)
        p_surface = np.exp(-st * length)
    counts = np.append(np.histogram(t, bins=edges)[0], N - len(t))
    _chi2(counts, np.append(mass, p_surface) * N)


@pytest.mark.parametrize("estimator", list(ESTIMATORS))
def test_event_weights_are_unbiased(estimator):
    """E[weight * 1{medium} * g(t)] = int sigma_s T(s) g ds and E[weight * 1{surface}] = T(l)."""
    st, ss, length = 2e-3, 1.5e-3, 600.0
    med = _segment_medium(st, ss)
    u1, u2 = _u(7)
    ev = medium_mod.sample_event(estimator, med, jnp.float32(0.0), jnp.full(N, length, jnp.float32), u1, u2)
    w = np.asarray(ev.weight, np.float64)
    m = np.asarray(ev.in_medium)
    g = lambda s: 1.0 + np.cos(s / 100.0)  # noqa: E731
    est_m = np.where(m, w * g(np.asarray(ev.t, np.float64)), 0.0)
    est_s = np.where(m, 0.0, w)
    ref_m = integrate.quad(lambda s: ss * np.exp(-st * s) * g(s), 0, length)[0]
    ref_s = np.exp(-st * length)
    for est, ref in ((est_m, ref_m), (est_s, ref_s)):
        z = (est.mean() - ref) / (est.std() / np.sqrt(N))
        assert abs(z) < 4.0, (est.mean(), ref, z)


# ----------------------------------------------------------------------------- equiangular


def _ray(o, d, n=N):
    d = np.asarray(d, np.float64) / np.linalg.norm(d)
    return (V3(*(jnp.full(n, c, jnp.float32) for c in o)), V3(*(jnp.full(n, c, jnp.float32) for c in d)))


def _eq_cdf(o, d, y, a, t):
    """Equiangular CDF on [a, t] (unnormalised: the subtended angle), in float64."""
    o, d, y = (np.asarray(v, np.float64) for v in (o, d, y))
    d = d / np.linalg.norm(d)
    delta = (y - o) @ d
    D = np.linalg.norm(y - o - delta * d)
    return np.arctan((t - delta) / D) - np.arctan((a - delta) / D)


EQ_CASES = {  # o, d, light point y, a, b
    "generic": ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (30.0, 50.0, 200.0), 10.0, 600.0),
    "point-before-segment": ((0.0, 0.0, 0.0), (0.3, 0.1, 1.0), (0.0, 20.0, -50.0), 5.0, 900.0),
    "tiny-range": ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (5000.0, 0.0, 0.0), 10.0, 10.01),  # angle ~2e-6
    "infinite": ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (30.0, 50.0, 200.0), 10.0, np.inf),
}


@pytest.mark.parametrize("case", list(EQ_CASES), ids=list(EQ_CASES))
def test_equiangular_chi2_and_pdf(case):
    """Samples follow the equiangular law on [a, b] and the returned pdf is its density."""
    o, d, y, a, b = EQ_CASES[case]
    ro, rd = _ray(o, d)
    yy = V3(*(jnp.float32(c) for c in y))
    u1, _ = _u(8)
    t, pdf = sampling.sample_equiangular(ro, rd, yy, jnp.float32(a), jnp.float32(b), u1)
    t, pdf = np.asarray(t, np.float64), np.asarray(pdf, np.float64)
    assert np.all(np.isfinite(t)) and np.all(np.isfinite(pdf)) and np.all(pdf > 0)
    assert np.all((t >= np.float32(a)) & (t <= np.float32(b)))
    total = _eq_cdf(o, d, y, a, b)
    # equal-probability bins from the exact CDF (tan of equally spaced angles)
    q = np.linspace(0, 1, 21)
    w = np.asarray(d, np.float64) / np.linalg.norm(d)
    delta = (np.asarray(y) - np.asarray(o)) @ w
    D = np.linalg.norm(np.asarray(y) - np.asarray(o) - delta * w)
    th_a = np.arctan((a - delta) / D)
    edges = delta + D * np.tan(th_a + q * total)
    edges[0], edges[-1] = -np.inf, np.inf
    _chi2(np.histogram(t, bins=edges)[0], np.full(20, N / 20))
    # the density the sampler reports is the exact one (relative 1e-3 in float32)
    exact = D / (total * (D * D + (t - delta) ** 2))
    assert np.allclose(pdf, exact, rtol=2e-3)
    pdf_at = np.asarray(sampling.pdf_equiangular(ro, rd, yy, jnp.float32(a), jnp.float32(b),
                                                 jnp.asarray(t, jnp.float32)))
    assert np.allclose(pdf_at, pdf, rtol=1e-5)


def test_equiangular_ray_through_the_light_point():
    """D = 0 (the ray passes through y): still a proper, finite pdf on [a, b]."""
    ro, rd = _ray((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), n=4096)
    yy = V3(jnp.float32(0.0), jnp.float32(0.0), jnp.float32(300.0))
    u1, _ = _u(9, 4096)
    t, pdf = sampling.sample_equiangular(ro, rd, yy, jnp.float32(10.0), jnp.float32(600.0), u1)
    t, pdf = np.asarray(t), np.asarray(pdf)
    assert np.all(np.isfinite(t)) and np.all(np.isfinite(pdf)) and np.all(pdf > 0)
    assert np.all((t >= 10.0) & (t <= 600.0))
    # the angle it subtends is pi: half the samples on each side of y
    assert abs(np.mean(t < 300.0) - 0.5) < 4 * 0.5 / np.sqrt(4096)


def test_equiangular_empty_segment_has_zero_pdf():
    ro, rd = _ray((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), n=8)
    yy = V3(jnp.float32(30.0), jnp.float32(50.0), jnp.float32(200.0))
    t, pdf = sampling.sample_equiangular(ro, rd, yy, jnp.float32(40.0), jnp.float32(40.0),
                                         jnp.full(8, 0.5, jnp.float32))
    assert np.all(np.asarray(pdf) == 0) and np.all(np.asarray(t) == 40.0)


@pytest.mark.parametrize(
    "o,d,expect",
    [
        ((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 100.0)),  # rising toward the light: stops at its plane
        ((0.0, 200.0, 0.0), (0.0, -1.0, 0.0), (100.0, 500.0)),  # starts behind the plane: starts there
        ((0.0, 150.0, 0.0), (1.0, 0.0, 0.0), None),  # parallel, behind: empty
        ((0.0, 50.0, 0.0), (1.0, 0.0, 0.0), (0.0, 500.0)),  # parallel, in front: unchanged
    ],
    ids=["rising", "from-behind", "parallel-behind", "parallel-front"],
)
def test_front_segment_clips_to_the_lit_side(o, d, expect):
    """Only the part of a segment in front of a one-sided light can receive its light."""
    lp = light_mod.LightPoint(V3(*(jnp.float32(c) for c in (0.0, 100.0, 0.0))),
                              V3(jnp.float32(0.0), jnp.float32(-1.0), jnp.float32(0.0)), None, None, None)
    ro, rd = _ray(o, d, n=1)
    a2, b2 = light_mod.front_segment(lp, ro, rd, jnp.float32(0.0), jnp.float32(500.0))
    a2, b2 = float(a2[0]), float(b2[0])
    if expect is None:
        assert b2 <= a2
    else:
        assert np.allclose((a2, b2), expect, atol=1e-3)


def test_fastmath_matches_numpy():
    """The vectorised trigonometry the samplers use, against float64 NumPy on
    dense grids that include the reduction boundaries and the octants."""
    from jaxvpt.numerics import fastmath

    u = np.concatenate([np.linspace(-2, 2, 200_001), np.arange(-8, 9) / 8.0])
    c, s = jax.jit(fastmath.sincos_turns)(jnp.asarray(u, jnp.float32))
    uf = np.asarray(jnp.asarray(u, jnp.float32), np.float64)  # the float32 inputs it saw
    assert np.abs(np.asarray(c) - np.cos(2 * np.pi * uf)).max() < 1e-6
    assert np.abs(np.asarray(s) - np.sin(2 * np.pi * uf)).max() < 1e-6

    x = np.linspace(0, 1.55, 100_001).astype(np.float32)
    t = np.asarray(jax.jit(fastmath.tan)(jnp.asarray(x)), np.float64)
    ref = np.tan(x.astype(np.float64))
    assert np.all(np.abs(t - ref) <= 2e-6 * np.maximum(1.0, np.abs(ref)) ** 2)

    ang = np.linspace(-np.pi, np.pi, 100_001)
    r = np.concatenate([np.geomspace(1e-30, 1e30, 61), [0.0]])
    y = (np.sin(ang)[:, None] * r[None]).astype(np.float32).ravel()
    x = (np.cos(ang)[:, None] * r[None]).astype(np.float32).ravel()
    # tiny and huge ratios: the precision the equiangular angle of a short segment needs
    y = np.concatenate([y, np.float32([1e-20, 1e-20, 3e-8, 1.0, 1.0, 0.0, 0.0, 5.0])])
    x = np.concatenate([x, np.float32([1.0, -1.0, 2.0, 1e-20, -1e-20, 0.0, -2.0, 0.0])])
    a = np.asarray(jax.jit(fastmath.atan2)(jnp.asarray(y), jnp.asarray(x)), np.float64)
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    tiny = np.finfo(np.float32).tiny  # XLA flushes subnormals to zero
    normal = ((np.abs(y) >= tiny) | (y == 0)) & ((np.abs(x) >= tiny) | (x == 0))
    keep = normal & ~((y == 0) & np.signbit(x))  # -0.0 vs +0.0 sign conventions aside
    assert np.all(np.abs(a - ref)[keep] <= 4e-7 * np.maximum(np.abs(ref[keep]), 1e-30) + 1e-7)
    small = np.abs(ref) < 1e-3  # relative accuracy for small angles
    assert np.all(np.abs(a - ref)[small & keep] <= 1e-6 * np.abs(ref[small & keep]) + 1e-37)
    assert np.all(np.isfinite(a))


def test_fastmath_gradients_match_numpy():
    from jaxvpt.numerics import fastmath

    y = jnp.asarray([0.3, -2.0, 1e-5, 4.0], jnp.float32)
    x = jnp.asarray([1.0, -0.5, 3.0, -4.0], jnp.float32)
    gy, gx = jax.vmap(jax.grad(fastmath.atan2, argnums=(0, 1)))(y, x)
    yy, xx = np.asarray(y, np.float64), np.asarray(x, np.float64)
    r2 = xx * xx + yy * yy
    assert np.allclose(np.asarray(gy), xx / r2, rtol=1e-4) and np.allclose(np.asarray(gx), -yy / r2, rtol=1e-4)
    u = jnp.linspace(0.0, 1.0, 17)
    dc = jax.vmap(jax.grad(lambda v: fastmath.sincos_turns(v)[0]))(u)
    assert np.allclose(np.asarray(dc), -2 * np.pi * np.sin(2 * np.pi * np.asarray(u, np.float64)), atol=2e-5)
