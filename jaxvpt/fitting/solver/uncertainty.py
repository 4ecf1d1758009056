"""Error bars of a fit, from the averaged residual and Jacobian of its window.

* ``stderr``: the Gauss-Newton covariance ``s^2 (J^T J)^-1`` with whitened
  ``J`` (scene units) and ``s^2 = r^T r / (n - p)``.  The averaged residual
  holds the averaged renders' noise (already in the Monte Carlo error of the
  estimate) as well as the target's noise and any model mismatch.
* the target's part: the sandwich ``A^-1 (B - B_render) A^-1``
  (:func:`target_covariance`), robust to whatever the target's noise is per
  pixel.
* ``total_stderr = sqrt(mc_stderr^2 + diag(target part))`` (:func:`total_stderr`).

Host-side NumPy, once per fit.
"""

from __future__ import annotations

import numpy as np


def whitening(cov, floor: float):
    """Per block ``L = K^-1`` with ``K K^T = cov + floor^2 I`` (so ``L^T L`` is its inverse)."""
    c = np.asarray(cov, np.float64)
    K = np.linalg.cholesky(c + floor**2 * np.eye(c.shape[-1]))
    return np.linalg.inv(K)


def whiten(L, x):
    """``L @ x`` per block: ``L`` ``(*f[:-1], b, b)``, ``x`` ``(..., *f)``."""
    return np.einsum("...ab,...b->...a", L, x)


def gauss_newton_covariance(J, r, dof: int):
    """``(cov, singular)``: ``s^2 (J^T J)^-1`` for whitened ``J`` ``(p, *f)`` and ``r`` ``(*f)``."""
    p = J.shape[0]
    Jm = J.reshape(p, -1).T
    s2 = float(r.ravel() @ r.ravel()) / max(dof - p, 1)
    try:
        cov = s2 * np.linalg.inv(Jm.T @ Jm)
        if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
            raise np.linalg.LinAlgError
        return cov, False
    except np.linalg.LinAlgError:
        return np.full((p, p), np.inf), True


def target_covariance(J, r, L, cov_render, renders: int):
    """The coefficients' covariance from the target's noise and any model mismatch.

    The sandwich ``A^-1 (B - B_render) A^-1`` with ``A = J^T J``, ``B`` the sum
    over pixels of ``(J_p^T r_p)(J_p^T r_p)^T`` (heteroscedasticity-consistent:
    whatever the target's noise is per pixel) and ``B_render`` that sum's
    expectation from the averaged renders' own noise (which the Monte Carlo
    error already holds).  ``J``: whitened Jacobian ``(p, h, w, b)``; ``r``: the
    whitened averaged residual ``(h, w, b)``; ``L``: the whitening;
    ``cov_render``: one render's covariance, each pixel's own (not smoothed over its
    neighbours, which would bias ``B_render``) ``(h, w, b, b)``;
    ``renders``: how many renders the averaged residual holds.  Clipped to be
    positive semi-definite.  It cannot see rare bright paths that the one target
    lacks (heavy-tailed dense fog; ``docs/fitting.md``).
    """
    p, b = J.shape[0], J.shape[-1]
    Jp, rp = J.reshape(p, -1, b), r.reshape(-1, b)  # per pixel
    Lp, Cp = L.reshape(-1, b, b), cov_render.reshape(-1, b, b)
    A = np.einsum("jna,kna->jk", Jp, Jp)
    score = np.einsum("jna,na->nj", Jp, rp)
    M = np.einsum("nab,nbc,ndc->nad", Lp, Cp, Lp) / max(renders, 1)  # L C L^T / renders
    B = score.T @ score - np.einsum("jna,nab,knb->jk", Jp, M, Jp)
    Ai = np.linalg.inv(A)
    e, V = np.linalg.eigh(Ai @ B @ Ai)
    return (V * np.clip(e, 0.0, None)) @ V.T


def total_stderr(mc, target, gauss_newton):
    """The error to quote: ``sqrt(mc^2 + target)``; without a target part (too few residuals
    since the window restarted) at least the Monte Carlo error ``mc``, else ``gauss_newton``."""
    if mc is not None and target is not None:
        return np.sqrt(mc**2 + target)
    return gauss_newton if mc is None else np.maximum(gauss_newton, mc)


def correlation(cov):
    se = np.sqrt(np.diag(cov))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / np.outer(se, se)
    c = np.where(np.isfinite(c), c, 0.0)
    np.fill_diagonal(c, 1.0)
    return c
