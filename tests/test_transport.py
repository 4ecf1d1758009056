"""Light transport against analytic answers and between independent estimators."""

import math

import equinox as eqx
import helpers
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_agree, load, render_mod, scene_dict, stats, trace_ray, with_values

import jaxvpt
from jaxvpt.scene.settings import ESTIMATORS
from jaxvpt.transport import bounce as integrator
from jaxvpt.walks import thinning

# ----------------------------------------------------------------------------- single scattering

LIGHT_Y, FOG_TOP, ST, SS = 100.0, 80.0, 4e-3, 3e-3
LE = np.array([2.0, 1.0, 0.5])


def _single_scatter_scene(estimator, g=0.0):
    d = dict(
        width=1, height=1, spp=1, max_depth=1, estimator=estimator,
        camera=dict(eye=[0.0, 0.0, -300.0], look_at=[0.0, 0.0, 0.0], fov=10.0),
        light=dict(corner=[-50.0, LIGHT_Y, -50.0], edge1=[100.0, 0.0, 0.0], edge2=[0.0, 0.0, 100.0],
                   radiance=LE.tolist()),
        medium=dict(sigma_t=ST, sigma_s=SS, box_min=[-200.0, -200.0, -200.0], box_max=[200.0, FOG_TOP, 200.0], g=g),
    )
    return jaxvpt.scene_from_dict(d, "single_scatter")


def _single_scatter_reference(g=0.0, ss=SS, st=ST):
    """L along the ray (0,0,-300) + t (0,0,1) by Gauss-Legendre quadrature.

    L = int_a^b T(t - a) sigma_s p(cos) int_light Le cos_l / r^2 T_shadow dA dt,
    p the Henyey-Greenstein phase function of the angle between the ray and the
    direction to the light point (isotropic, 1 / (4 pi), for g = 0), and the
    coefficients ``ss``, ``st`` (default SS, ST),
    with the fog on z in [-200, 200] (t in [100, 500]) and the shadow ray in
    fog for the fraction FOG_TOP / LIGHT_Y of its length (the ray starts at y = 0).
    """
    xt, wt = np.polynomial.legendre.leggauss(96)
    xl, wl = np.polynomial.legendre.leggauss(48)
    t = 100 + (xt + 1) * 200
    wt = wt * 200
    lx = (xl + 1) * 50 - 50
    wl = wl * 50
    z = -300 + t
    X, Z, LX, LZ = np.meshgrid(np.zeros(1), z, lx, lx, indexing="ij")
    W = (wt[:, None, None] * wl[None, :, None] * wl[None, None, :])[None]
    r2 = (LX - X) ** 2 + LIGHT_Y**2 + (LZ - Z) ** 2
    r = np.sqrt(r2)
    cos_l = LIGHT_Y / r
    t_shadow = np.exp(-st * r * FOG_TOP / LIGHT_Y)
    t_cam = np.exp(-st * (t - 100))[None, :, None, None]
    cos = (LZ - Z) / r
    p = (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * cos) ** 1.5)
    val = np.sum(W * t_cam * ss * p * cos_l / r2 * t_shadow)
    return val * LE


@pytest.mark.parametrize("estimator", list(ESTIMATORS) + ["freeflight+equiangular/power"])
def test_single_scattering_matches_quadrature(estimator):
    estimator, _, mis = estimator.partition("/")
    scene = _single_scatter_scene(estimator).replace(mis=mis or None)
    m, se = trace_ray(scene, (0.0, 0.0, -300.0), (0.0, 0.0, 1.0), 1 << 18, jax.random.key(11))
    ref = _single_scatter_reference()
    z = (m - ref) / se
    assert np.all(np.abs(z) < 4.0), (m, ref, z)
    assert np.all(se < 0.02 * ref)  # the test has power: 2% resolution


@pytest.mark.parametrize("estimator,g", [("freeflight", 0.6), ("equiangular", 0.6), ("freeflight+equiangular", 0.6),
                                         ("seed", -0.7), ("transmittance-branch", -0.7)])
def test_single_scattering_with_hg_matches_quadrature(estimator, g):
    """The same, with forward (g = 0.6) or backward (g = -0.7) Henyey-Greenstein scattering."""
    scene = _single_scatter_scene(estimator, g)
    m, se = trace_ray(scene, (0.0, 0.0, -300.0), (0.0, 0.0, 1.0), 1 << 18, jax.random.key(12))
    ref = _single_scatter_reference(g)
    z = (m - ref) / se
    assert np.all(np.abs(z) < 4.0), (m, ref, z)
    assert np.all(se < 0.03 * ref)
    assert abs(ref[0] / _single_scatter_reference()[0] - 1) > 0.1  # the phase function matters here


# ----------------------------------------------------------------------------- furnace

FURNACE_L = np.array([1.0, 0.5, 0.25])


def _furnace_scene(max_depth, sigma_t):
    lights = []
    for k in range(3):
        e = np.eye(3) * 100.0
        a, b = e[(k + 1) % 3], e[(k + 2) % 3]
        lights.append(dict(corner=[0.0, 0.0, 0.0], edge1=a.tolist(), edge2=b.tolist(), radiance=FURNACE_L.tolist()))
        lights.append(dict(corner=e[k].tolist(), edge1=b.tolist(), edge2=a.tolist(), radiance=FURNACE_L.tolist()))
    d = dict(
        width=3, height=3, spp=8192, max_depth=max_depth, estimator="freeflight",
        camera=dict(eye=[50.0, 50.0, 50.0], look_at=[50.0, 50.0, 100.0], fov=90.0),
        light=lights,
        medium=dict(sigma_t=sigma_t, sigma_s=sigma_t, box_min=[0.0, 0.0, 0.0], box_max=[100.0, 100.0, 100.0]),
    )
    return jaxvpt.scene_from_dict(d, "furnace")


@pytest.mark.parametrize("max_depth", [3, 48])
def test_furnace_non_absorbing_fog(max_depth):
    """A closed box of emitting, non-reflecting walls filled with white fog.

    Every pixel is L exactly for infinite depth.  A path is cut when it needs
    more than max_depth scatterings; each scattering happens with probability
    at most q = 1 - exp(-sigma_t * diagonal), so L (1 - q^(D+1)) <= E <= L.
    """
    st = 0.01
    scene = _furnace_scene(max_depth, st)
    m, se = stats(scene, seed=3)
    q = 1 - math.exp(-st * 100 * math.sqrt(3))
    lo = FURNACE_L * (1 - q ** (max_depth + 1))
    k = 4.5  # |z| bound, about 1e-3 familywise over 27 entries
    assert np.all(m <= FURNACE_L + k * se), (m.max(), se.max())
    assert np.all(m >= lo - k * se), (m.min(), lo)
    assert np.all(se < 0.05 * FURNACE_L), "too few samples for the bound to mean anything"
    if max_depth >= 48:
        z = (m - FURNACE_L) / se
        assert np.all(np.abs(z) < k), z


# ----------------------------------------------------------------------------- estimators agree


@pytest.fixture(scope="module")
def small_fog():
    return load("cornell_fog", width=12, height=12, spp=512, max_depth=8)


@pytest.fixture(scope="module")
def freeflight_reference(small_fog):
    return stats(small_fog, seed=2, estimator="freeflight")


AGREE = {  # estimator, static settings
    "seed": ("seed", {}),
    "transmittance-branch": ("transmittance-branch", {}),
    "equiangular": ("equiangular", {}),
    "freeflight+equiangular": ("freeflight+equiangular", {}),
    "freeflight+equiangular/power": ("freeflight+equiangular", dict(mis="power")),
    "freeflight/roulette": ("freeflight", dict(rr_depth=2)),
    "freeflight+equiangular/roulette": ("freeflight+equiangular", dict(rr_depth=3)),
    # two thinnings (bounces 3-5 on a quarter of the lanes, 6-7 on a sixteenth)
    "freeflight/thinning": ("freeflight", dict(thin_depth=3)),
    "freeflight/stratified": ("freeflight", dict(sampler="stratified")),
    "seed/stratified+thinning": ("seed", dict(sampler="stratified", thin_depth=3)),
    "freeflight+equiangular/thinning+roulette": ("freeflight+equiangular", dict(thin_depth=2, rr_depth=2)),
}


@pytest.mark.parametrize("case", list(AGREE), ids=list(AGREE))
def test_estimators_agree_with_freeflight(small_fog, freeflight_reference, case):
    """Every estimator (and Russian roulette) renders the same image as freeflight, per pixel."""
    est, settings = AGREE[case]
    m1, s1 = stats(small_fog.replace(**settings), seed=1, estimator=est)
    m2, s2 = freeflight_reference
    assert_agree(m1, s1, m2, s2, alpha=1e-3, what=f"{case} vs freeflight")
    assert m1.mean() > 0.01  # not trivially black


@pytest.fixture(scope="module")
def hg_fog():
    """small_fog with forward Henyey-Greenstein scattering (g = 0.6)."""
    d = scene_dict()
    d["medium"]["g"] = 0.6
    return jaxvpt.scene_from_dict(d, "hg", width=12, height=12, spp=512, max_depth=8)


@pytest.fixture(scope="module")
def hg_reference(hg_fog):
    return stats(hg_fog, seed=2, estimator="freeflight")


@pytest.mark.parametrize("estimator", ["seed", "transmittance-branch", "equiangular", "freeflight+equiangular"])
def test_estimators_agree_with_freeflight_under_hg(hg_fog, hg_reference, estimator):
    """Every estimator renders freeflight's image with a Henyey-Greenstein medium
    (phase sampling, phase NEE and their MIS weights), per pixel."""
    m1, s1 = stats(hg_fog, seed=1, estimator=estimator)
    assert_agree(m1, s1, *hg_reference, alpha=1e-3, what=f"{estimator} vs freeflight, g = 0.6")


def test_hg_tends_to_the_isotropic_image(hg_fog, hg_reference, small_fog, freeflight_reference):
    """g -> 0 in the Henyey-Greenstein program (both of its branches) renders the
    isotropic program's image; g = 0.6 does not."""
    for g in (0.0, 2e-3):
        scene = eqx.tree_at(lambda s: s.medium.g, hg_fog, jnp.float32(g))
        assert_agree(*stats(scene, seed=4), *freeflight_reference, alpha=1e-3, what=f"g = {g} vs isotropic")
    z = (hg_reference[0] - freeflight_reference[0]) / np.hypot(hg_reference[1], freeflight_reference[1])
    assert np.abs(z.mean()) * np.sqrt(z.size) > 5  # (the test could tell)


def test_thinning_depths_are_static():
    """Thinning happens at multiples of thin_depth below max_depth, at most thin_levels times,
    while the lanes divide by 4."""
    s = load("cornell_fog", width=4, height=4, spp=1, max_depth=8)
    assert thinning.thinning_depths(s.replace(thin_depth=3), 4096) == (3, 6)
    assert thinning.thinning_depths(s.replace(thin_depth=3, thin_levels=1), 4096) == (3,)  # at most thin_levels
    assert thinning.thinning_depths(s.replace(thin_depth=2, thin_levels=2), 4096) == (2, 4)
    assert thinning.thinning_depths(s.replace(thin_depth=3), 8) == (3,)  # 8 -> 2 lanes, 2 % 4 != 0
    assert thinning.thinning_depths(s.replace(thin_depth=3), 6) == ()
    assert thinning.thinning_depths(s.replace(thin_depth=8), 4096) == ()  # nothing below max_depth
    assert thinning.thinning_depths(s, 4096) == ()  # off


def test_mixture_proposal_agrees_with_freeflight(small_fog, freeflight_reference):
    """Free flight from the fit's frozen mixture proposal (sigma_t / 8 with weight 0.3, and
    2 sigma_t) renders the same image as free flight from sigma_t."""
    st = float(small_fog.medium.sigma_t)
    prop = jnp.asarray([st / 8, 2 * st, 0.3], jnp.float32)
    scene = eqx.tree_at(lambda s: s.medium.sigma_sample, small_fog, prop, is_leaf=lambda x: x is None)
    m1, s1 = stats(scene, seed=4)
    m2, s2 = freeflight_reference
    assert_agree(m1, s1, m2, s2, alpha=1e-3, what="mixture proposal vs freeflight")


def test_vanishing_fog_equals_no_fog():
    """With sigma_t -> 0 the fog scene equals the nofog scene pixel by pixel.

    The fog box's faces coincide with the walls; a surface hit lost to
    rounding at that boundary would darken the image.  freeflight with
    sigma_t = 0 takes exactly the nofog paths (same random numbers), so the
    two images must match to float rounding; sigma_t = 1e-12 with the seed
    estimator (which still branches into the medium half the time) must
    agree within statistical error.
    """
    kw = dict(width=12, height=12, spp=512, max_depth=8)  # small_fog's: its programs
    nofog = load("nofog", **kw)
    fog = load("cornell_fog", **kw)
    m0, s0 = stats(nofog, seed=5)
    m_ff, _ = stats(with_values(fog, sigma_t=0.0, sigma_s=0.0), seed=5, estimator="freeflight")
    assert np.allclose(m_ff, m0, rtol=2e-5, atol=1e-7)
    m_seed, s_seed = stats(with_values(fog, sigma_t=1e-12, sigma_s=0.8e-12), seed=6, estimator="seed")
    assert_agree(m_seed, s_seed, m0, s0, alpha=1e-3, what="seed sigma_t=1e-12 vs nofog")


# ----------------------------------------------------------------------------- static structure


def _primitive_counts(scene):
    """Primitive counts of the render's jaxpr, plus ``scope:NAME`` counts of
    the equations traced inside ``jax.named_scope(NAME)``."""
    jaxpr = jax.make_jaxpr(lambda s, k: jaxvpt.render_stats(s, key=k).mean)(scene, jax.random.key(0))
    counts = {}

    def walk(j):
        for eq in j.eqns:
            counts[eq.primitive.name] = counts.get(eq.primitive.name, 0) + 1
            for scope in str(eq.source_info.name_stack).split("/"):
                if scope:
                    counts["scope:" + scope] = counts.get("scope:" + scope, 0) + 1
            for sub in jax.extend.core.jaxprs_in_params(eq.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return counts


def test_no_fog_compiles_no_medium_code():
    kw = dict(width=4, height=4, spp=1, max_depth=2)
    fog = _primitive_counts(load("cornell_fog", **kw))
    nofog = _primitive_counts(load("nofog", **kw))
    # transmittance (exp) and free-flight sampling (log1p) exist only with fog
    assert fog.get("exp", 0) > 0 and fog.get("log1p", 0) > 0
    assert nofog.get("exp", 0) == 0 and nofog.get("log1p", 0) == 0
    assert sum(nofog.values()) < sum(fog.values())
    seed = _primitive_counts(load("cornell_fog", estimator="seed", **kw))
    assert seed.get("log1p", 0) == 0  # the seed estimator samples no exponential


def test_only_requested_effects_are_compiled():
    """Equiangular sampling and roulette exist only where asked for."""
    kw = dict(width=4, height=4, spp=1, max_depth=2)
    ff = _primitive_counts(load("cornell_fog", **kw))
    eq = _primitive_counts(load("cornell_fog", estimator="freeflight+equiangular", **kw))
    rr = _primitive_counts(load("cornell_fog", rr_depth=1, **kw))
    nofog_eq = _primitive_counts(load("nofog", estimator="freeflight+equiangular", **kw))
    nofog = _primitive_counts(load("nofog", **kw))
    assert eq.get("scope:equiangular", 0) > 50 and eq.get("scope:roulette", 0) == 0
    for c in (ff, rr, nofog_eq, nofog):
        assert c.get("scope:equiangular", 0) == 0
    assert sum(eq.values()) > sum(ff.values()) + 50
    assert rr.get("scope:roulette", 0) > 0 and ff.get("scope:roulette", 0) == 0
    assert nofog_eq == nofog
    assert rr.get("scope:compaction", 0) > 0 and ff.get("scope:compaction", 0) == 0  # jaxvpt.wavefront
    assert nofog_eq.get("exp", 0) == 0  # a fog-free scene has no medium code, whatever the estimator
    strat = _primitive_counts(load("cornell_fog", sampler="stratified", **kw))
    assert strat.get("scope:stratified", 0) > 0 and strat.get("cond", 0) == ff.get("cond", 0) + 1
    thin = _primitive_counts(load("cornell_fog", thin_depth=1, **kw))
    assert thin.get("scope:thinning", 0) > 0
    height = _primitive_counts(load("height_fog", **kw))
    assert height.get("scope:height_fog", 0) > 20
    for c in (ff, eq, rr, thin, nofog):
        assert c.get("scope:height_fog", 0) == 0
    for c in (ff, eq, rr, nofog):
        assert c.get("scope:thinning", 0) == 0 and c.get("scope:stratified", 0) == 0
    grid = _primitive_counts(load("blobs", **kw))
    assert grid.get("scope:density_grid", 0) > 20 and grid.get("scope:height_fog", 0) == 0
    for c in (ff, eq, rr, thin, nofog, height):
        assert c.get("scope:density_grid", 0) == 0


# ----------------------------------------------------------------------------- determinism and compilation


@pytest.fixture(scope="module")
def tiny():
    return helpers.tiny()


def test_same_key_same_bits_and_chunking_invariance(tiny):
    a = np.asarray(jaxvpt.render(tiny, key=jax.random.key(7)))
    b = np.asarray(jaxvpt.render(tiny, key=jax.random.key(7)))
    c = np.asarray(jaxvpt.render(tiny, key=jax.random.key(8)))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    d = np.asarray(jaxvpt.render(tiny.replace(chunk=37), key=jax.random.key(7)))
    assert np.allclose(a, d, rtol=1e-5, atol=1e-7)  # same paths, other summation order
    p = jaxvpt.render_progressive(tiny, key=jax.random.key(7), progress=False)
    assert np.allclose(a, np.asarray(p.mean), rtol=1e-5, atol=1e-7)


def test_no_retrace_for_new_values(tiny):
    counted = eqx.debug.assert_max_traces(lambda s, k: jaxvpt.render_stats(s, key=k), max_traces=1)
    f = eqx.filter_jit(counted)
    for st in (1e-3, 2e-3, 5e-4):
        f(with_values(tiny, sigma_t=st, sigma_s=0.5 * st), jax.random.key(0)).mean.block_until_ready()


def test_bounce_carry_changes(tiny):
    seeds = render_mod.path_seeds(tiny, jax.random.key(0))
    n = 256
    idx = jnp.arange(n, dtype=jnp.uint32)
    from jaxvpt.numerics.rng import uniforms
    from jaxvpt.scene.camera import generate_rays

    u = uniforms(seeds[0, :2], idx)
    o, d = generate_rays(tiny.camera, jnp.arange(n) % 64, u[0], u[1])
    s0 = integrator.initial_state(o, d)
    s1 = integrator.bounce(tiny, s0, uniforms(seeds[1], idx), 0, True)
    s2 = integrator.bounce(tiny, s1, uniforms(seeds[2], idx), 1, True)
    for a, b in ((s0, s1), (s1, s2)):
        assert not np.allclose(np.asarray(a.origin.stack()), np.asarray(b.origin.stack()))
        assert not np.allclose(np.asarray(a.direction.stack()), np.asarray(b.direction.stack()))
        assert not np.allclose(np.asarray(a.throughput.stack()), np.asarray(b.throughput.stack()))
    assert np.asarray(s2.gathered.radiance.stack()).sum() > np.asarray(s0.gathered.radiance.stack()).sum()


def test_vmap_over_sigma_matches_individual_renders(tiny):
    sig = jnp.array([5e-4, 1e-3, 3e-3], jnp.float32)
    key = jax.random.key(9)
    batch = jax.vmap(lambda st: jaxvpt.render(with_values(tiny, sigma_t=st, sigma_s=0.8 * st), key=key))(sig)
    for i, st in enumerate(np.asarray(sig)):
        one = jaxvpt.render(with_values(tiny, sigma_t=float(st), sigma_s=0.8 * float(st)), key=key)
        assert np.allclose(np.asarray(batch[i]), np.asarray(one), rtol=1e-4, atol=1e-6)


def test_light_and_scatter_mis_agrees_with_nee_only():
    """The MIS of NEE with emitter hits (power heuristic) renders the NEE-only image
    (``mis = "nee"``: light samples weight 1, emitter hits after the camera segment
    weight 0, the estimator without MIS, unbiased but with infinite variance next
    to the light)."""
    scene = load("cornell_fog", width=10, height=10, spp=1024, max_depth=4, estimator="freeflight")
    m1, s1 = stats(scene.replace(mis="power"), seed=3)
    m0, s0 = stats(scene.replace(mis="nee"), seed=4)
    assert_agree(m1, s1, m0, s0, alpha=1e-3, what="MIS vs NEE only")
