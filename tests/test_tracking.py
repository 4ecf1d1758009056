"""Delta and ratio tracking through density grids against the optical depth of the trilinear
field by quadrature, with majorant grids coarser, equal and finer than the density grid."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxvpt.scene.media import grid, replay, tracking

BOX_MIN, BOX_MAX = (0.0, 0.0, 0.0), (40.0, 20.0, 30.0)
EYE = (-5.0, 3.0, 2.0)
END = (45.0, 17.0, 27.0)  # the ray crosses the box corner to corner, entering at t0 and leaving at t1


def _ray():
    o, e = np.array(EYE), np.array(END)
    d = (e - o) / np.linalg.norm(e - o)
    t = [(np.array(lim) - o) / d for lim in (BOX_MIN, BOX_MAX)]
    t0, t1 = np.max(np.minimum(*t)), np.min(np.maximum(*t))
    return tuple(map(float, d)), float(t0), float(t1)


def _grid(kind, rng):
    if kind == "smooth":
        z, y, x = np.meshgrid(*(np.linspace(0, 1, n) for n in (6, 5, 8)), indexing="ij")
        return np.exp(-((x - 0.5) ** 2 + (y - 0.6) ** 2 + (z - 0.4) ** 2) / 0.05) + 0.1
    if kind == "spike":
        v = rng.random((7, 7, 7)) * 0.1
        v[3, 3, 3] = 100.0  # 1000x its neighbours
        return v
    if kind == "one cell":
        return np.full((1, 1, 1), 0.7)
    return np.zeros((4, 3, 5))


def _optical_depth(values, sigma_t, d, t0, t, n=40001, cumulative=False):
    """``sigma_t`` times the trilinear density integrated along the ray from ``t0`` to ``t``
    (trapezoids on ``n`` points; ``cumulative``: at each of them)."""
    s = np.linspace(t0, t, n)
    pts = [jnp.asarray(EYE[k] + s * d[k], jnp.float32) for k in range(3)]
    rho = np.asarray(grid.density(jnp.asarray(values, jnp.float32), BOX_MIN, BOX_MAX, *pts), np.float64)
    if cumulative:
        return sigma_t * np.concatenate([[0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(s))])
    return sigma_t * np.trapezoid(rho, s)


def _seeds(key, n):
    return jax.random.bits(jax.random.key(key), (n,), jnp.uint32)


def _distance(values, majorants, sigma_t, *ray):
    return tracking.sample_distance(values, majorants, sigma_t, sigma_t, *ray)


def _run(fn, values, majorants, sigma_t, seeds, t1=None):
    d, t0, t_end = _ray()
    t1 = t_end if t1 is None else t1
    f = jax.jit(jax.vmap(lambda k: fn(values, majorants, jnp.asarray(sigma_t, jnp.float32), BOX_MIN, BOX_MAX,
                                      tuple(map(jnp.float32, EYE)), tuple(map(jnp.float32, d)), jnp.float32(t0),
                                      jnp.float32(t1), k)))
    return f(seeds)


CASES = [("smooth", (3, 2, 4), 0.05), ("smooth", (6, 5, 8), 0.05), ("smooth", (12, 10, 16), 0.05),
         ("spike", (2, 2, 2), 0.002), ("one cell", (1, 1, 1), 0.03)]


@pytest.mark.parametrize("kind,maj_shape,sigma_t", CASES)
def test_ratio_tracking_transmittance_is_exp_minus_tau(kind, maj_shape, sigma_t):
    values = jnp.asarray(_grid(kind, np.random.default_rng(0)), jnp.float32)
    maj = grid.majorant_grid(values, maj_shape)
    d, t0, t1 = _ray()
    expected = np.exp(-_optical_depth(np.asarray(values), sigma_t, d, t0, t1))
    T = np.asarray(_run(tracking.transmittance, values, maj, sigma_t, _seeds(1, 20000)),
                   np.float64)
    se = T.std(ddof=1) / np.sqrt(T.size)
    assert abs(T.mean() - expected) < 4 * se + 1e-6, (T.mean(), expected, se)
    assert 0.05 < expected < 0.95 and se < 0.02 * expected  # (a test with power)


@pytest.mark.parametrize("kind,maj_shape,sigma_t", CASES[:2] + CASES[3:4])
def test_delta_tracking_distances_follow_the_true_density(kind, maj_shape, sigma_t):
    """The collision distances' distribution is ``1 - exp(-tau(t))`` (chi-square over 12
    bins of equal probability plus the escapes), and the uniform grid's distribution is
    rejected (the test has power)."""
    values = jnp.asarray(_grid(kind, np.random.default_rng(0)), jnp.float32)
    maj = grid.majorant_grid(values, maj_shape)
    d, t0, t1 = _ray()
    n = 20000
    t, w, hit = (np.asarray(a) for a in _run(_distance, values, maj, sigma_t, _seeds(2, n)))
    assert np.allclose(w, 1.0, atol=1e-5)  # (sigma_s = sigma_t: every weight is 1 in value)
    s = np.linspace(t0, t1, 40001)
    tau = _optical_depth(np.asarray(values), sigma_t, d, t0, t1, cumulative=True)
    cdf = 1 - np.exp(-tau)
    p_hit = cdf[-1]
    edges = np.interp(np.linspace(0, p_hit, 13), cdf, s)
    counts = np.append(np.histogram(t[hit], edges)[0], (~hit).sum())
    expect = np.append(np.full(12, n * p_hit / 12), n * (1 - p_hit))
    assert stats.chisquare(counts, expect).pvalue > 1e-3, counts
    flat = np.histogram(t[hit], np.linspace(t0, t1, 13))[0]
    assert stats.chisquare(flat, np.full(12, hit.sum() / 12)).pvalue < 1e-6  # not uniform along the ray


def test_hard_grids_stay_finite():
    """An all-zero grid transmits everything and never collides; optical depth 100 along the
    ray gives a finite transmittance near 0; forward-mode derivatives of ratio tracking in
    sigma_t and every voxel are finite and, for the constant one-cell grid, average to
    ``-tau / sigma_t exp(-tau)``."""
    keys = _seeds(3, 4000)
    zero = jnp.zeros((4, 3, 5), jnp.float32)
    T = np.asarray(_run(tracking.transmittance, zero, grid.majorant_grid(zero, (2, 2, 2)), 0.05, keys))
    assert np.all(T == 1.0)
    _, _, hit = _run(_distance, zero, grid.majorant_grid(zero, (2, 2, 2)), 0.05, keys)
    assert not np.any(np.asarray(hit))
    one = jnp.full((1, 1, 1), 1.0, jnp.float32)
    d, t0, t1 = _ray()
    deep = 100.0 / (t1 - t0)
    T = np.asarray(_run(tracking.transmittance, one, one, deep, keys[:200]))
    assert np.all(np.isfinite(T)) and np.all(T >= 0) and T.mean() < 1e-3
    sig = 1.0 / (t1 - t0)  # tau = 1

    def dT(k):
        f = lambda s, v: tracking.transmittance(v, one, s, BOX_MIN, BOX_MAX, tuple(map(jnp.float32, EYE)),  # noqa: E731
                                                tuple(map(jnp.float32, d)), jnp.float32(t0), jnp.float32(t1), k)
        return jax.jvp(f, (jnp.float32(sig), one), (jnp.float32(1.0), jnp.zeros_like(one)))[1], \
            jax.jvp(f, (jnp.float32(sig), one), (jnp.float32(0.0), jnp.ones_like(one)))[1]

    ds, dv = (np.asarray(a, np.float64) for a in jax.jit(jax.vmap(dT))(keys))
    assert np.all(np.isfinite(ds)) and np.all(np.isfinite(dv))
    expected = -(t1 - t0) * np.exp(-1.0)
    assert abs(ds.mean() - expected) < 4 * ds.std() / np.sqrt(ds.size), (ds.mean(), expected)


def test_coloured_tracking_is_unbiased_per_channel():
    """Coloured extinction: ratio tracking's mean is each channel's ``exp(-tau_c)``, and delta
    tracking's weights (spectral tracking) give each channel's escape and collision
    probabilities, ``T_c`` and ``1 - T_c`` (with ``sigma_s = sigma_t``)."""
    values = jnp.asarray(_grid("smooth", None), jnp.float32)
    maj = grid.majorant_grid(values, (3, 2, 4))
    sigma_t = np.array([0.02, 0.05, 0.1])
    d, t0, t1 = _ray()
    expected = np.exp(-np.array([_optical_depth(np.asarray(values), s, d, t0, t1) for s in sigma_t]))
    T = np.asarray(_run(tracking.transmittance, values, maj, sigma_t, _seeds(4, 20000)), np.float64)
    _, w, hit = (np.asarray(a, np.float64) for a in _run(_distance, values, maj, sigma_t, _seeds(5, 20000)))
    for est, want in ((T, expected), (w * (1 - hit[:, None]), expected), (w * hit[:, None], 1 - expected)):
        se = est.std(axis=0, ddof=1) / np.sqrt(est.shape[0])
        assert np.all(np.abs(est.mean(axis=0) - want) < 4 * se), (est.mean(axis=0), want, se)
        assert np.all(se < 0.03 * want)  # (a test with power)


@pytest.mark.parametrize("colour", [False, True], ids=["grey", "coloured"])
@pytest.mark.parametrize("ratio", [True, False], ids=["ratio", "delta"])
def test_replayed_reverse_mode_is_forward_mode(ratio, colour):
    """``jax.grad`` through :func:`replay.walks` (the walks replayed from their seeds in the
    backward pass) dotted with random tangents equals ``jax.jvp`` of the plain walks, for every
    voxel, ``sigma_t`` and ``sigma_s``, 512 rays; the forward values are the same bits."""
    rng = np.random.default_rng(7)
    values = jnp.asarray(rng.random((5, 4, 6)) + 0.2, jnp.float32)
    maj = grid.majorant_grid(values, (2, 2, 3)) * 1.1
    _, t0, t1 = _ray()
    n = 512
    o = jnp.asarray(np.tile(EYE, (n, 1)), jnp.float32)
    dirs = np.array(END) + rng.normal(scale=3.0, size=(n, 3)) - np.array(EYE)
    dirs = jnp.asarray(dirs / np.linalg.norm(dirs, axis=1, keepdims=True), jnp.float32)
    a, b = jnp.full(n, t0, jnp.float32), jnp.full(n, t1, jnp.float32)
    seeds = _seeds(6, n)
    sigma_t = jnp.asarray([0.05, 0.08, 0.12], jnp.float32) if colour else jnp.float32(0.08)
    c = jnp.asarray(rng.normal(size=(n,) + sigma_t.shape), jnp.float32)

    def plain(v, st, ss):
        def one(o_, d_, s):
            if ratio:
                return tracking.transmittance(v, maj, st, BOX_MIN, BOX_MAX, tuple(o_), tuple(d_), a[0], b[0], s)
            return tracking.sample_distance(v, maj, st, ss, BOX_MIN, BOX_MAX, tuple(o_), tuple(d_), a[0], b[0], s)[1]
        return jnp.sum(c * jax.vmap(one)(o, dirs, seeds))

    def replayed(v, st, ss):
        ss = jnp.zeros_like(st) if ratio else ss
        return jnp.sum(c * replay.walks(ratio, 256, v, st, ss, maj, BOX_MIN, BOX_MAX, o, dirs, a, b, seeds)[1])

    args = (values, sigma_t, 0.7 * sigma_t)
    assert float(plain(*args)) == float(replayed(*args))
    grads = jax.jit(jax.grad(replayed, argnums=(0, 1, 2)))(*args)
    tangents = (jnp.asarray(rng.normal(size=values.shape), jnp.float32), 0.3 * jnp.ones_like(sigma_t),
                0.2 * jnp.ones_like(sigma_t))
    forward = jax.jit(lambda: jax.jvp(plain, args, tangents)[1])()
    reverse = sum(jnp.sum(g * t) for g, t in zip(grads, tangents))
    assert abs(float(forward)) > 1.0
    assert np.isclose(float(reverse), float(forward), rtol=2e-5), (float(reverse), float(forward))
    assert not ratio or float(jnp.abs(grads[2]).max()) == 0.0  # (ratio tracking has no sigma_s)


@pytest.mark.parametrize("ratio", [True, False], ids=["ratio", "delta"])
def test_voxel_derivatives_of_transmittance_match_quadrature(ratio):
    """Forward-mode ``dT / dv_j`` for every voxel ``j`` of a 3 x 3 x 4 grid, averaged over 20000
    walks (ratio tracking's weight; delta tracking's weight where the ray escapes), against
    ``-T d tau / dv_j`` with ``tau`` by quadrature of the trilinear field, differentiated."""
    rng = np.random.default_rng(8)
    values = jnp.asarray(rng.random((3, 3, 4)) + 0.3, jnp.float32)
    maj = grid.majorant_grid(values, (2, 2, 2)) * 1.1
    sigma_t = 0.04
    d, t0, t1 = _ray()

    def estimate(v, seed):
        ray = (BOX_MIN, BOX_MAX, tuple(map(jnp.float32, EYE)), tuple(map(jnp.float32, d)), jnp.float32(t0),
               jnp.float32(t1), seed)
        if ratio:
            return tracking.transmittance(v, maj, jnp.float32(sigma_t), *ray)
        _, w, hit = tracking.sample_distance(v, maj, jnp.float32(sigma_t), jnp.float32(sigma_t), *ray)
        return jnp.where(hit, 0.0, w)

    jac = np.asarray(jax.jit(jax.vmap(jax.jacfwd(estimate), in_axes=(None, 0)))(values, _seeds(9, 20000)),
                     np.float64).reshape(20000, -1)
    s = jnp.linspace(t0, t1, 20001)
    pts = [jnp.asarray(EYE[k] + s * d[k], jnp.float32) for k in range(3)]
    tau = lambda v: sigma_t * jnp.trapezoid(grid.density(v, BOX_MIN, BOX_MAX, *pts), s)  # noqa: E731
    T = np.exp(-float(tau(values)))
    expected = -T * np.asarray(jax.grad(tau)(values), np.float64).ravel()
    se = jac.std(0, ddof=1) / np.sqrt(jac.shape[0])
    off = se == 0  # voxels the ray's lookups never touch
    assert np.all(jac.mean(0)[off] == 0) and np.allclose(expected[off], 0, atol=1e-7)
    z = (jac.mean(0)[~off] - expected[~off]) / se[~off]
    assert np.all(np.abs(z) < 4.5), (z, jac.mean(0), expected)
    assert np.sum(np.abs(expected) > 5 * se) >= 10  # (a test with power: most voxels' derivatives are resolved)
