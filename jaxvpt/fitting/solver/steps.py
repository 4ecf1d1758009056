"""Gauss-Newton steps from two independent noisy residuals.

With two independent replicas ``a`` and ``b`` of the residual ``r`` and its
Jacobian ``J`` (both whitened), ``g = (J_a^T r_b + J_b^T r_a) / 2`` pairs each
residual with the other replica's Jacobian, so ``E[g] = 0`` where the mean
residual is 0 (the fixed point is unbiased), and ``(J_a^T J_b + J_b^T J_a) / 2``
estimates the noise-free ``J^T J`` (``J_a^T J_a`` is inflated by the
Jacobian's noise, which shortens every step).  With a Jacobian ``J`` that is
independent of both replicas (the window's mean, from earlier iterations),
``g = J^T (r_a + r_b) / 2`` and ``H = J^T J`` less that mean's noise: the Gram of the
mean of the replicas' half-differences, whitened by the same weights (a sum of each step's
Gram under that step's weights overstated it in g against an independent render's Jacobian).
"""

from __future__ import annotations

import itertools
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np


class Measured(eqx.Module):
    """What one step of :class:`.StochasticGaussNewton` measured."""

    white: Any  # the whitening factor used
    residual: Any
    jacobian_x: Any  # the replicas' Jacobians in physical coordinates
    step: Any  # the whole Gauss-Newton step
    half_diff: Any  # half the difference of the replicas' steps (its noise)
    loss: Any
    step_cov: Any  # the step's covariance from the renders' measured noise (``y`` coordinates)


def solve_small(A, b):
    """``A^-1 b`` for a small symmetric positive semi-definite ``A``, regularised by
    ``1e-9 trace(A)`` (0 where ``A`` is 0): closed form up to 2 x 2, which compiles to
    plain arithmetic, a pseudo-inverse above."""
    p = b.shape[0]
    reg = 1e-9 * jnp.trace(A) + 1e-30
    if p == 1:
        return b / (A[0, 0] + reg)
    if p == 2:
        a, c, d = A[0, 0] + reg, A[0, 1], A[1, 1] + reg
        det = a * d - c * c
        det = jnp.where(det > 0, det, jnp.inf)
        return jnp.stack([d * b[0] - c * b[1], a * b[1] - c * b[0]]) / det
    return jnp.linalg.pinv(A) @ b


def _eigh(A):
    """Eigenvalues and eigenvectors of a symmetric ``A`` (closed form for 2 x 2)."""
    if A.shape[0] != 2:
        return jnp.linalg.eigh(A)
    a, b, d = A[0, 0], A[0, 1], A[1, 1]
    mean, r = 0.5 * (a + d), jnp.hypot(0.5 * (a - d), b)
    angle = 0.5 * jnp.arctan2(2.0 * b, a - d)
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([mean + r, mean - r]), jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def denoised(H, Hc, min_shrink: float):
    """``Hc`` (an unbiased but noisy estimate of the noise-free normal matrix) kept
    within ``[min_shrink, 1] * H`` in every direction (``H``: the noise-inflated
    one), by clipping the eigenvalues of ``H^-1/2 Hc H^-1/2``; ``H`` itself where
    it is not positive definite."""
    Hc = 0.5 * (Hc + Hc.T)
    e, V = _eigh(H)
    ok = jnp.all(e > 0) & jnp.all(jnp.isfinite(Hc))
    e = jnp.where(ok, e, 1.0)
    S, Si = (V * jnp.sqrt(e)[None]) @ V.T, (V / jnp.sqrt(e)[None]) @ V.T
    mu, Q = _eigh(Si @ Hc @ Si)
    out = S @ (Q * jnp.clip(mu, min_shrink, 1.0)[None]) @ Q.T @ S
    return jnp.where(ok, out, H)


def bounded_step(H, g, lo, hi):
    """The minimiser of the model ``g.s + s.H.s / 2`` over the box ``[lo, hi]``
    (``-H^-1 g`` where that is inside), exactly: every face is tried (each
    coordinate free, at ``lo`` or at ``hi``; ``3^p`` cases), the free ones solved
    given the others.  Scaling a too-long step down along its direction instead
    freezes fits where one column of J vanishes (albedo 1: the logit's step is
    huge, and the other coordinate's step would shrink to nothing)."""
    p = g.shape[0]
    if p == 2:
        return _bounded_step_2(H, g, lo, hi)
    if p >= 3:
        return _bounded_step_batched(H, g, lo, hi)
    best, best_q = jnp.zeros_like(g), jnp.zeros((), g.dtype)
    for faces in itertools.product((None, 0, 1), repeat=p):
        free = [j for j, f in enumerate(faces) if f is None]
        fixed = [j for j, f in enumerate(faces) if f is not None]
        s = jnp.zeros_like(g)
        for j in fixed:
            s = s.at[j].set((lo, hi)[faces[j]][j])
        if free:
            fi, xi = jnp.array(free), jnp.array(fixed, dtype=jnp.int32)
            rhs = g[fi] + (H[jnp.ix_(fi, xi)] @ s[xi] if fixed else 0.0)
            s = s.at[fi].set(-solve_small(H[jnp.ix_(fi, fi)], rhs))
        s = jnp.clip(s, lo, hi)
        q = g @ s + 0.5 * s @ H @ s
        better = jnp.isfinite(q) & (q < best_q)
        best, best_q = jnp.where(better, s, best), jnp.where(better, q, best_q)
    return best


def _bounded_step_batched(H, g, lo, hi):
    """:func:`bounded_step` for ``p >= 3``: the ``3^p`` faces as one batch (one
    eigendecomposition per face, a pseudo-inverse of the free block, instead of a
    program that grows with ``3^p``: 729 unrolled solves at ``p = 6`` did not compile
    in 24 GB)."""
    p = g.shape[0]
    faces = np.array(list(itertools.product((0, 1, 2), repeat=p)))  # 0: free, 1: at lo, 2: at hi
    free = jnp.asarray(faces == 0, g.dtype)
    s_fixed = jnp.where(faces == 1, lo[None], jnp.where(faces == 2, hi[None], 0.0))
    b = free * (g[None] + s_fixed @ H)  # the free rows of g + H s_fixed (H symmetric)
    w, V = jnp.linalg.eigh(free[:, :, None] * H[None] * free[:, None, :])  # fixed rows and columns: 0
    cut = jnp.max(jnp.abs(w), axis=-1, keepdims=True) * (10 * p * jnp.finfo(g.dtype).eps)  # (pinv's rtol)
    keep = jnp.abs(w) > cut
    inv_w = jnp.where(keep, 1.0 / jnp.where(keep, w, 1.0), 0.0)
    s = jnp.clip(s_fixed - jnp.einsum("kij,kj,klj,kl->ki", V, inv_w, V, b), lo[None], hi[None])
    q = s @ g + 0.5 * jnp.einsum("ki,ij,kj->k", s, H, s)
    q = jnp.where(jnp.isfinite(q), q, jnp.inf)
    k = jnp.argmin(q)
    return jnp.where(q[k] < 0, s[k], jnp.zeros_like(g))


def _bounded_step_2(H, g, lo, hi):
    """:func:`bounded_step` for ``p = 2``, its nine candidates as one array (few ops
    to compile): the free minimum, each coordinate at either bound with the other
    solved given it, and the four corners."""
    reg = 1e-9 * jnp.trace(H) + 1e-30
    h00, h01, h11 = H[0, 0] + reg, H[0, 1], H[1, 1] + reg
    b0, b1 = jnp.stack([lo[0], hi[0]]), jnp.stack([lo[1], hi[1]])
    free = solve_small(H, -g)
    s1_given0 = -(g[1] + h01 * b0) / h11  # coordinate 0 at a bound
    s0_given1 = -(g[0] + h01 * b1) / h00
    c0, c1 = jnp.meshgrid(b0, b1, indexing="ij")
    cand = jnp.concatenate([free[None], jnp.stack([b0, s1_given0], -1), jnp.stack([s0_given1, b1], -1),
                            jnp.stack([c0.ravel(), c1.ravel()], -1)])
    cand = jnp.clip(cand, lo[None], hi[None])
    q = cand @ g + 0.5 * jnp.einsum("ci,ij,cj->c", cand, H, cand)
    q = jnp.where(jnp.isfinite(q), q, jnp.inf)
    k = jnp.argmin(q)
    return jnp.where(q[k] < 0, cand[k], jnp.zeros_like(g))


def inverse_small(A):
    """``A^-1`` of a small square matrix (closed form for 2 x 2)."""
    if A.shape[0] == 1:
        return 1.0 / A
    if A.shape[0] == 2:
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        return jnp.stack([jnp.stack([A[1, 1], -A[0, 1]]), jnp.stack([-A[1, 0], A[0, 0]])]) / det
    return jnp.linalg.inv(A)


def flat(x):
    """``(p, *f) -> (n, p)``: Jacobian columns as a matrix."""
    return x.reshape(x.shape[0], -1).T


def cross_step_terms(ra, rb, Ja, Jb):
    """``(g_a, g_b, H, H_c)`` of the burn-in form: each residual with the other
    replica's Jacobian (whitened; ``r``: ``(n,)``, ``J``: ``(n, p)``); ``H`` is
    inflated by the Jacobians' noise, ``H_c`` is not (see :func:`denoised`)."""
    return Jb.T @ ra, Ja.T @ rb, 0.5 * (Ja.T @ Ja + Jb.T @ Jb), 0.5 * (Ja.T @ Jb + Jb.T @ Ja)


def window_step_terms(ra, rb, J, mean_noise):
    """``(g_a, g_b, H, H_c)`` with a Jacobian ``J`` independent of both residuals
    (``mean_noise``: the estimated noise in ``J^T J``, removed in ``H_c``)."""
    H = J.T @ J
    return J.T @ ra, J.T @ rb, H, H - mean_noise


def step_covariance(M, J, H):
    """``H^-1 Cov(g) H^-1``, the covariance of the noise of a step ``H^-1 g`` with
    ``g = J^T (r_a + r_b) / 2`` (``J`` ``(n, p)`` independent of the replicas) from the whitened
    replicas' covariance ``M``: per component ``(n,)``, or per block ``(n / b, b, b)``."""
    if M.ndim == 1:
        B = J.T @ (M[:, None] * J)
    else:
        Jb = J.reshape(M.shape[0], M.shape[-1], J.shape[-1])
        B = jnp.einsum("nap,nab,nbq->pq", Jb, M, Jb)
    Hi = jnp.linalg.pinv(H) if H.shape[0] > 2 else inverse_small(H)
    out = 0.5 * Hi @ B @ Hi
    return jnp.where(jnp.all(jnp.isfinite(out)), out, jnp.inf)
