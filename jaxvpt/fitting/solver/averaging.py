"""Averaging iterates: the estimate, its Monte Carlo error, and drift.

Once past burn-in, a stochastic Gauss-Newton fit's iterates scatter about the
fixed point with the noise of one iteration's renders; their mean is the
estimate and the spread of the window's rows gives its Monte Carlo error.
The rows may instead be the points the whole Gauss-Newton steps land on
(``y + step``, where the fit moves a fraction ``a`` of the way): nearly
independent, and free of the damped approach that the iterates' mean holds
(``d / (a K)`` for a window of ``K`` rows that opens ``d`` off the fixed point).
The window lives in a fixed-size buffer of rows ``history[lo:hi]`` (masked), so
everything here compiles to a few small reductions.

Rows are averaged in theta (not in scene units): a Gauss-Newton step's noise
is linear in the renders' noise, so it has mean 0 in theta, while
``sigma = exp(log sigma_t)`` of a noisy row is biased up by about half its
variance.
"""

from __future__ import annotations

import jax.numpy as jnp


def _mask(n_rows: int, lo, hi):
    rows = jnp.arange(n_rows)
    return (rows >= lo) & (rows < hi)


def window_mean(history, lo, hi):
    """Mean of the rows ``lo..hi-1`` (the first row where the window is empty)."""
    m = _mask(history.shape[0], lo, hi).astype(history.dtype)
    k = jnp.sum(m)
    mean = jnp.sum(history * m[:, None], 0) / jnp.maximum(k, 1.0)
    return jnp.where(k > 0, mean, history[jnp.clip(lo, 0, history.shape[0] - 1)])


def mc_stderr(values, mask, rho_min=0.0, rho_max=0.9):
    """The mean of the rows of ``values`` ``(n, q)`` where ``mask`` and the standard
    error of that mean for autocorrelated rows: ``sd / sqrt(K)`` inflated by
    ``(1 + rho) / (1 - rho)``, ``rho`` the lag-1 autocorrelation corrected for its
    small-sample bias (``+ (1 + 3 rho) / K``, Kendall's approximation) and clipped to
    ``[rho_min, max(rho_max, rho_min)]`` (``rho_min``: the autocorrelation the rows are known
    to have, ``1 - a`` for iterates of steps of a fraction ``a``, which a short window
    underestimates); inf for fewer than 3 rows."""
    m = mask.astype(values.dtype)[:, None]
    k = jnp.sum(m)
    mean = jnp.sum(values * m, 0) / jnp.maximum(k, 1.0)
    x = (values - mean[None]) * m
    ss = jnp.sum(x * x, 0)
    var = ss / jnp.maximum(k - 1.0, 1.0)
    lag = jnp.sum(x[1:] * x[:-1], 0)  # (rows outside the mask are 0)
    rho = jnp.where(ss > 0, lag / jnp.where(ss > 0, ss, 1.0), 0.0)
    rho = jnp.clip(rho + (1.0 + 3.0 * rho) / jnp.maximum(k, 1.0), rho_min, jnp.maximum(rho_max, rho_min))
    se = jnp.sqrt(var / jnp.maximum(k, 1.0) * (1.0 + rho) / (1.0 - rho))
    return mean, jnp.where(k >= 3, se, jnp.inf)


def window(history, lo, hi, jacobian_of_map, min_rows: int, z: float, rho_min=0.0):
    """Statistics of the window ``lo..hi-1`` in mapped coordinates (rows linearised
    with ``jacobian_of_map``, ``d map / d y`` at the window's mean: the delta method).

    Returns ``(se, drift, se_late)``: the Monte Carlo error of the window's mean,
    whether the window still drifts (the means of its two halves differ by more
    than ``z`` combined standard errors in some coordinate, a Geweke-style check;
    never below ``min_rows`` rows) and the error of its later half alone (the
    window after a drift drops the older half); ``rho_min`` as for :func:`mc_stderr`.
    """
    n = history.shape[0]
    mid = lo + (hi - lo) // 2
    v = history @ jacobian_of_map.T
    _, se = mc_stderr(v, _mask(n, lo, hi), rho_min)
    early, se_early = mc_stderr(v, _mask(n, lo, mid), rho_min)
    late, se_late = mc_stderr(v, _mask(n, mid, hi), rho_min)
    drift = (hi - lo >= min_rows) & jnp.any(jnp.abs(late - early) > z * jnp.hypot(se_early, se_late))
    return se, drift, se_late


def landing_stderr_from_iterates(history, lo, hi, jacobian_of_map, gain):
    """The Monte Carlo error of the mean of the landing rows ``lo..hi-1``, from the iterates:
    that mean is the mean of the iterates the steps start from plus
    ``(history[hi-1] - history[lo-1]) / (a K)`` (``K`` rows, gain ``a`` constant over the
    window), so its error is about the iterates' mean's (lag-1 autocorrelation measured, not
    assumed) and the end term's.  Where a noisy normal matrix makes the steps overshoot, the landing
    rows scatter more than their mean errs, and this is the smaller, right one."""
    n = history.shape[0]
    v = history @ jacobian_of_map.T
    m = _mask(n, lo, hi)
    _, se_mean = mc_stderr(v, m, 0.0, 0.98)
    k = jnp.maximum(jnp.sum(m.astype(v.dtype)), 1.0)
    w = m.astype(v.dtype)[:, None]
    mean = jnp.sum(v * w, 0) / k
    var = jnp.sum(((v - mean) * w) ** 2, 0) / jnp.maximum(k - 1.0, 1.0)
    return jnp.sqrt(se_mean**2 + 2.0 * var / (gain * k) ** 2)


def model_stderr(step_cov, jacobian_of_map, rows):
    """The Monte Carlo error of the mean of ``rows`` landing rows from the renders' measured
    noise: ``diag(T C T^T) / K`` with ``C`` one window step's noise covariance (``H^-1 Cov(g)
    H^-1``, the window's normal matrix ``H``).  The landing mean is, to first order, the solution
    of the window's averaged estimating equation whatever ``H`` the steps used, so its error is
    the averaged renders' noise through the normal matrix; the rows' own scatter also holds the
    steps' overshoot where ``H`` is noisy.  ``C`` takes each pixel's own measured noise: the smoothed
    noise that weights the pixels is too small where the Jacobian is large beside quieter pixels
    (``docs/fitting.md``).  inf for fewer than 3 rows."""
    k = jnp.asarray(rows).astype(step_cov.dtype)
    var = jnp.einsum("ij,jk,ik->i", jacobian_of_map, step_cov, jacobian_of_map)
    return jnp.where(k >= 3, jnp.sqrt(jnp.maximum(var, 0.0) / jnp.maximum(k, 1.0)), jnp.inf)
