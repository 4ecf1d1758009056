"""Chosen paths per pixel (render_allocated); gn's whitening and noise-corrected normal matrix."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvpt
from helpers import load
from jaxvpt.render import render_allocated

F = importlib.import_module("jaxvpt.fit")
SIZE, SPP = 16, 8


@pytest.fixture(scope="module")
def scene():
    return load("cornell_fog", width=SIZE, height=SIZE, spp=SPP, max_depth=6, thin_depth=2)


def _counts(seed, n_pixels, n_paths):
    """Uneven paths per pixel: half the pixels get none, the others 4 or more, summing to n_paths."""
    rng = np.random.default_rng(seed)
    on = rng.permutation(n_pixels)[: n_pixels // 2]
    c = np.zeros(n_pixels, np.int64)
    c[on] = 4
    extra = rng.multinomial(n_paths - c.sum(), rng.dirichlet(np.ones(on.size)))
    c[on] += extra
    return c


def test_uniform_table_reproduces_render(scene):
    """The ordinary render's table gives exactly render()'s image (same paths, same numbers)."""
    table = np.arange(SIZE * SIZE * SPP) % (SIZE * SIZE)
    a = np.asarray(render_allocated(scene, key=jax.random.key(3), pixels=table))
    b = np.asarray(jaxvpt.render(scene, key=jax.random.key(3)))
    np.testing.assert_array_equal(a, b)


def test_allocated_render_is_unbiased_per_pixel(scene):
    """Uneven counts (thinning on, so groups of four lanes share a pixel): every pixel with
    paths agrees with the ordinary render's mean (z-scores over independent renders), and
    pixels without paths are 0."""
    n = SIZE * SIZE
    c = _counts(0, n, n * SPP)
    table = jnp.asarray(np.repeat(np.arange(n), c))
    k = 48
    a = np.array([np.asarray(render_allocated(scene, key=jax.random.key(100 + i), pixels=table)) for i in range(k)])
    b = np.array([np.asarray(jaxvpt.render(scene, key=jax.random.key(900 + i), spp=4 * SPP)) for i in range(k)])
    has = c.reshape(SIZE, SIZE) > 0
    assert np.all(a[:, ~has] == 0)
    a, b = a[:, has].sum(-1), b[:, has].sum(-1)  # per pixel (its channels share paths)
    se = np.sqrt(a.var(0, ddof=1) / k + b.var(0, ddof=1) / k)
    ok = se > 0
    z = (a.mean(0) - b.mean(0))[ok] / se[ok]
    # (the mean of per-pixel z is not tested: with skewed radiance, a pixel's mean and its
    # variance estimate correlate, which biases z at this k)
    assert np.mean(z**2) < 1.5 and np.mean(np.abs(z) > 3.5) < 0.03, (np.mean(z**2), np.abs(z).max())
    # the image's total over the sampled pixels, whose z-score is not dominated by any pixel
    ta, tb = a.sum(1), b.sum(1)
    zt = (ta.mean() - tb.mean()) / np.sqrt(ta.var(ddof=1) / k + tb.var(ddof=1) / k)
    assert abs(zt) < 4, zt


def test_denoised_stays_between_a_quarter_and_all_of_h():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a = rng.normal(size=(2, 2))
        H = a @ a.T + 0.1 * np.eye(2)
        Hc = H - rng.normal(size=(2, 2)) @ rng.normal(size=(2, 2)).T * rng.uniform(0, 3)
        D = F._denoised(H, 0.5 * (Hc + Hc.T))
        mu = np.linalg.eigvalsh(np.linalg.solve(np.linalg.cholesky(H), np.linalg.solve(np.linalg.cholesky(H), D).T))
        assert np.all(mu >= F.GN_MIN_SHRINK - 1e-9) and np.all(mu <= 1 + 1e-9)
    np.testing.assert_allclose(F._denoised(H, H), H)


def test_whitening_inverts_the_channel_covariance():
    """With many measured pairs, L^T L is the inverse covariance of a pixel's mean (the
    measured per-path covariance over its paths, plus the floor), and masked channels drop."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 4, 3, 3))
    C = np.einsum("hwab,hwcb->hwac", a, a) + 0.1 * np.eye(3)  # one path's covariance, per pixel
    C[:] = C[0, 0]  # constant, so the box blur leaves it alone
    n_pairs = 1e6
    counts = np.full((4, 4, 1), 8.0)
    mask = np.ones((4, 4, 3))
    mask[0, 0, 1] = 0
    L = F._whitening(C * n_pairs, np.full((4, 4, 1), n_pairs), counts, mask, t_mean=1.0, spp=8)
    want = np.linalg.inv(C[1, 1] / 8 + (F.NOISE_FLOOR**2) * np.eye(3))
    np.testing.assert_allclose(L[1, 1].T @ L[1, 1], want, rtol=1e-4)
    assert np.all(L[0, 0][:, 1] == 0)
    counts[2, 2] = 0
    assert np.all(F._whitening(C * n_pairs, np.full((4, 4, 1), n_pairs), counts, mask, 1.0, 8)[2, 2] == 0)


def test_bounded_step_solves_the_free_coordinate_on_the_face():
    """A coordinate held at its bound leaves the other the minimiser of the quadratic
    model given it (not a step scaled down along the unbounded direction)."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        A = rng.normal(size=(2, 2))
        H = A @ A.T + 1e-3 * np.eye(2)
        g = rng.normal(size=2) * 10
        lo, hi = np.array([-0.5, -0.3]), np.array([0.5, 0.3])
        s = F._bounded_step(H, g, lo, hi)
        assert np.all(s >= lo - 1e-12) and np.all(s <= hi + 1e-12)
        free = -np.linalg.solve(H, g)
        if np.all((free >= lo) & (free <= hi)):
            np.testing.assert_allclose(s, free, rtol=1e-9)
            continue
        # no point of the box has a lower model value q(s) = g.s + s.H.s / 2 (grid check)
        q = lambda x: g @ x + 0.5 * x @ H @ x  # noqa: E731
        grid = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 101), np.linspace(lo[1], hi[1], 101)), -1).reshape(-1, 2)
        qs = np.einsum("i,ni->n", g, grid) + 0.5 * np.einsum("ni,ij,nj->n", grid, H, grid)
        assert q(s) <= qs.min() + 1e-6 * (1 + abs(qs.min()))


def test_saturated_albedo_does_not_freeze_sigma_t():
    """At albedo 1 the logit's column of J vanishes and its Gauss-Newton step is huge;
    the log sigma_t step must still be the one given the logit held at its bound."""
    J = np.array([[1.0, 1e-6], [0.5, 2e-6], [0.2, 1e-6]])  # columns: log sigma_t, logit
    r = np.array([0.1, 0.05, 0.02])
    H, g = J.T @ J, J.T @ r
    lo, hi = F._step_limits(F.PARAMS, np.array([0.0, F.GN_LOGIT_BOUND - 0.01]))
    s = F._bounded_step(H, g, lo, hi)
    assert s[1] <= 0.01 + 1e-12
    expect = -(g[0] + H[0, 1] * s[1]) / H[0, 0]
    np.testing.assert_allclose(s[0], expect, rtol=1e-6)
    assert abs(s[0]) > 0.09  # ... and not ~0 as when the whole step was scaled to the logit's room


@pytest.mark.parametrize("target_scale", [0.0, 1.0, 3.0])
def test_target_covariance_matches_the_spread_the_target_causes(target_scale):
    """_target_covariance on a synthetic linear problem: an averaged image of K renders
    (per-pixel channel covariance C / K, C random and correlated) minus a target whose noise
    is heteroscedastic and heavy-tailed in a way the weights (L^T L = C^-1) do not know
    (a few pixels 30x noisier, where the Jacobian is large).  Over 300 targets, the mean of
    the reported covariance's diagonal matches the variance of the estimate's error that the
    target causes, A^-1 J^T r_target (within 20%; the classic s^2 (J^T J)^-1 times the
    target's share is 5-9x too small here, checked), and with a noise-free target it is near 0
    against the renders' part."""
    rng = np.random.default_rng(int(10 * target_scale) + 1)
    h = w = 16
    K, p = 12, 2
    A_ = rng.normal(size=(h, w, 3, 3))
    C = A_ @ np.swapaxes(A_, -1, -2) + 0.2 * np.eye(3)  # one render's covariance per pixel
    L = np.swapaxes(np.linalg.cholesky(np.linalg.inv(C)), -1, -2)
    chol = np.linalg.cholesky(C)
    J = F.whiten(L, rng.normal(size=(p, h, w, 3)))
    hot = np.zeros((h, w, 1))
    hot[:3, :3] = 30.0  # the target's outlier pixels
    J[:, :3, :3] *= 3.0
    A = np.einsum("jhwc,khwc->jk", J, J)
    errs, reported, render_part = [], [], []
    for _ in range(300):
        render = np.einsum("hwab,hwb->hwa", chol, rng.normal(size=(h, w, 3))) / np.sqrt(K)
        t_noise = np.einsum("hwab,hwb->hwa", chol, rng.standard_t(3, size=(h, w, 3))) / np.sqrt(K)
        t_noise *= target_scale * (1.0 + hot)
        r = F.whiten(L, render - t_noise)
        errs.append(np.linalg.solve(A, np.einsum("jhwc,hwc->j", J, F.whiten(L, t_noise))))
        reported.append(np.diag(F._target_covariance(J, r, L, C, K)))
        render_part.append(np.diag(np.linalg.inv(A)) / K)  # the averaged renders' part (in mc_stderr)
    true_var, rep = np.var(errs, 0), np.mean(reported, 0)
    if target_scale:
        assert np.all(np.abs(rep / true_var - 1) < 0.2), (rep, true_var)
    else:
        assert np.all(rep < 0.2 * np.mean(render_part, 0))
