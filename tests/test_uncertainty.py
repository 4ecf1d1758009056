"""Error bars: the sandwich covariance of the target's part and the Gauss-Newton covariance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvpt.fitting import goodness
from jaxvpt.fitting.problem import BoxBlur
from jaxvpt.fitting.solver import noise, uncertainty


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
    J = uncertainty.whiten(L, rng.normal(size=(p, h, w, 3)))
    hot = np.zeros((h, w, 1))
    hot[:3, :3] = 30.0  # the target's outlier pixels
    J[:, :3, :3] *= 3.0
    A = np.einsum("jhwc,khwc->jk", J, J)
    errs, reported, render_part = [], [], []
    for _ in range(300):
        render = np.einsum("hwab,hwb->hwa", chol, rng.normal(size=(h, w, 3))) / np.sqrt(K)
        t_noise = np.einsum("hwab,hwb->hwa", chol, rng.standard_t(3, size=(h, w, 3))) / np.sqrt(K)
        t_noise *= target_scale * (1.0 + hot)
        r = uncertainty.whiten(L, render - t_noise)
        errs.append(np.linalg.solve(A, np.einsum("jhwc,hwc->j", J, uncertainty.whiten(L, t_noise))))
        reported.append(np.diag(uncertainty.target_covariance(J, r, L, C, K)))
        render_part.append(np.diag(np.linalg.inv(A)) / K)  # the averaged renders' part (in mc_stderr)
    true_var, rep = np.var(errs, 0), np.mean(reported, 0)
    if target_scale:
        assert np.all(np.abs(rep / true_var - 1) < 0.2), (rep, true_var)
    else:
        assert np.all(rep < 0.2 * np.mean(render_part, 0))


def test_gauss_newton_covariance_matches_least_squares_theory():
    """For a linear model with unit-variance noise, s^2 (J^T J)^-1 over 400 draws has the
    spread of the least-squares estimates (within 15%), and a zero column is singular."""
    rng = np.random.default_rng(5)
    J = rng.normal(size=(2, 12, 12, 3))
    Jm = J.reshape(2, -1).T
    est, rep = [], []
    for _ in range(400):
        r = rng.normal(size=(12, 12, 3))
        est.append(np.linalg.lstsq(Jm, r.ravel(), rcond=None)[0])
        rep.append(np.diag(uncertainty.gauss_newton_covariance(J, r - (Jm @ est[-1]).reshape(r.shape), 432)[0]))
    assert np.all(np.abs(np.mean(rep, 0) / np.var(est, 0) - 1) < 0.15)
    J[1] = 0
    assert uncertainty.gauss_newton_covariance(J, r, 432)[1]


@pytest.mark.parametrize("shape,masked", [((16, 16, 3), False), ((48, 40, 3), True)])
def test_misfit_of_independent_pixel_noise_is_one_with_the_stated_spread(shape, masked):
    """Over 400 draws of independent Gaussian residuals (with a third of the pixels masked
    off in one case) the misfit has mean 1 and the standard deviation it reports; a smooth
    gradient of 0.6 noise sd from top to bottom raises it by many of them."""
    rng = np.random.default_rng(1)
    valid = np.ones(shape, bool)
    if masked:
        valid[:, : shape[1] // 3] = False
    draws = np.array([goodness.misfit(rng.normal(size=shape) * rng.uniform(0.5, 2.0), valid, 2) for _ in range(400)])
    m, sd = draws[:, 0], draws[0, 1]
    assert abs(m.mean() - 1.0) < 4 * sd / np.sqrt(len(m)), m.mean()
    assert 0.85 < m.std() / sd < 1.15, (m.std(), sd)
    ramp = np.linspace(-1.0, 1.0, shape[0])[:, None, None] * np.ones(shape)
    assert goodness.misfit(rng.normal(size=shape) + 0.6 * ramp, valid, 2)[0] > 1.0 + 5 * sd


def test_target_part_takes_each_pixels_own_noise_not_the_smoothed_weights():
    """The renders' share of the sandwich (``B_render``) from the noise measured by pair
    differences: where a few bright pixels are 16x noisier than their neighbours and have
    the large Jacobians, the box-smoothed covariance that weights the pixels is too low there,
    so the target's part comes out too large; each pixel's own measured covariance gives it
    unbiased.  Over 300 averaged residuals (render noise C / K, target noise C / 2K) the mean
    reported part matches ``A^-1 J^T C_target J A^-1`` (within 15%) and the smoothed one is
    over 1.3x too large."""
    rng = np.random.default_rng(7)
    h = w = 12
    K, p, pairs = 16, 2, 400
    var = np.ones((h, w, 3))
    var[4:6, 4:6] = 16.0
    sd = np.sqrt(var)
    sums = noise.empty((h, w, 3), 3, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    for _ in range(pairs):
        sums = noise.add(sums, jnp.asarray(sd * rng.normal(size=(h, w, 3)) * np.sqrt(2.0), sums.sums.dtype), 1.0)
    own = np.asarray(noise.covariance(sums, None), np.float64)
    smooth = np.asarray(noise.covariance(sums, BoxBlur(2)), np.float64)
    L = uncertainty.whitening(smooth, 0.01)  # (the weights, as the fit's)
    J_phys = rng.normal(size=(p, h, w, 3))
    J_phys[:, 4:6, 4:6] *= 4.0
    J = uncertainty.whiten(L[None], J_phys)
    A = np.einsum("jhwc,khwc->jk", J, J)
    Ai = np.linalg.inv(A)
    C_target = np.einsum("hwc,cd->hwcd", var / (2 * K), np.eye(3))
    Ct_w = np.einsum("hwab,hwbc,hwdc->hwad", L, C_target, L)
    true = np.diag(Ai @ np.einsum("jhwa,hwab,khwb->jk", J, Ct_w, J) @ Ai)
    got = {"own": [], "smoothed": []}
    for _ in range(300):
        residual = sd * (rng.normal(size=(h, w, 3)) / np.sqrt(K) - rng.normal(size=(h, w, 3)) / np.sqrt(2 * K))
        r = uncertainty.whiten(L, residual)
        for name, cov in (("own", own), ("smoothed", smooth)):
            got[name].append(np.diag(uncertainty.target_covariance(J, r, L, cov, K)))
    ratio = {k: np.mean(v, 0) / true for k, v in got.items()}
    assert np.all(np.abs(ratio["own"] - 1) < 0.15), ratio
    assert np.all(ratio["smoothed"] > 1.3), ratio


def test_total_stderr_is_never_below_the_monte_carlo_error():
    """With a target part, ``sqrt(mc^2 + target)``; without one (a window restarted too recently),
    at least the Monte Carlo error, and the Gauss-Newton error where there is no Monte Carlo error."""
    mc, gn = np.array([0.03, 0.01]), np.array([0.02, 0.02])
    np.testing.assert_allclose(uncertainty.total_stderr(mc, np.array([0.04**2, 0.0]), gn), [0.05, 0.01])
    np.testing.assert_allclose(uncertainty.total_stderr(mc, None, gn), [0.03, 0.02])
    np.testing.assert_allclose(uncertainty.total_stderr(None, None, gn), gn)


def test_an_unfinished_fit_in_dense_fog_says_its_error_bars_are_too_small():
    from jaxvpt.fitting.report import unfinished_warning

    thin = unfinished_warning(0.005, 128, 2.0, 6.0)
    dense = unfinished_warning(0.005, 128, 7.3, 6.0)
    assert "error bars are valid" in thin and "1.45x their error bars" not in thin
    assert "optical depth 7.3" in dense and "1.45x their error bars" in dense and "valid" not in dense
