"""The residual's Monte Carlo noise, measured from pairs of independent renders,
and the whitening it gives.

Two independent replicas ``a`` and ``b`` of a residual differ only by noise,
so ``(a - b)(a - b)^T / 2`` is an unbiased estimate of one replica's
covariance.  Components in the last axis of the residual form a block whose
noise is correlated (an image's three colour channels share their paths), so
the estimate keeps the full ``block x block`` covariance there.  Whitening by
``C^-1/2`` (generalised least squares) weights each pixel by its measured
noise; weights measured from earlier iterations are independent of the
current residual, so they leave the estimating equations unbiased.
"""

from __future__ import annotations

from typing import Callable, Optional

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int


class NoiseSums(eqx.Module):
    """Running sum of ``weight (a - b)(a - b)^T / 2`` per block and the number of terms."""

    sums: Float[Array, "*f b b"]
    count: Int[Array, ""]


def empty(shape: tuple, block: int, dtype) -> NoiseSums:
    """No measurement yet, for residuals of ``shape`` (last axis: ``block``; with
    ``block = 1`` any shape, every component on its own)."""
    if block > 1 and shape[-1] != block:
        raise ValueError(f"the residual's last axis ({shape[-1]}) must be the noise block ({block})")
    blocks = shape[:-1] if block > 1 else shape
    return NoiseSums(jnp.zeros(blocks + (block, block), dtype), jnp.zeros((), jnp.int32))


def add(noise: NoiseSums, difference, weight) -> NoiseSums:
    """One more pair: ``difference = a - b``; ``weight`` scales its term (``pairs`` when
    ``a`` and ``b`` are each means of that many renders, so the sums estimate one
    render's covariance)."""
    d = difference[..., None] if noise.sums.shape[-1] == 1 else difference
    term = 0.5 * d[..., :, None] * d[..., None, :]
    return NoiseSums(noise.sums + weight * term, noise.count + 1)


def covariance(noise: NoiseSums, smooth: Optional[Callable] = None, shrink: float = 2.0):
    """One replica's covariance per block: the mean term, smoothed by ``smooth`` (a
    linear map over the blocks, e.g. a box blur over pixels), with the off-diagonal
    correlations shrunk by ``shrink / (shrink + count)`` (a noisy block estimate
    has near-singular directions, which whitening would amplify)."""
    n = jnp.maximum(noise.count, 1).astype(noise.sums.dtype)
    c = noise.sums / n
    if smooth is not None:
        c = smooth(c)
    lam = shrink / (shrink + noise.count.astype(c.dtype))
    return c * (1.0 - lam * (1.0 - _eye_like(c)))


def _eye_like(c):
    """The identity in the trailing two axes of ``c``, with ``c``'s rank."""
    b = c.shape[-1]
    return jnp.eye(b, dtype=c.dtype).reshape((1,) * (c.ndim - 2) + (b, b))


def factor(cov, floor: float):
    """Per block the lower-triangular ``L = K^-1`` with ``K K^T = cov + floor^2 I``, so
    that ``L^T L`` is the inverse covariance (closed-form Cholesky and inverse, plain
    elementwise arithmetic); for blocks of 1, ``1 / sd``."""
    b = cov.shape[-1]
    if b == 1:
        return 1.0 / jnp.sqrt(cov[..., 0, 0] + floor * floor)
    c = cov + (floor * floor) * _eye_like(cov)
    zero = jnp.zeros_like(c[..., 0, 0])
    K = [[zero] * b for _ in range(b)]
    for i in range(b):  # Cholesky, row by row
        for j in range(i + 1):
            s = c[..., i, j] - sum((K[i][k] * K[j][k] for k in range(j)), zero)
            K[i][j] = jnp.sqrt(jnp.maximum(s, (floor * floor) * 1e-6 + 1e-30)) if i == j else s / K[j][j]
    L = [[zero] * b for _ in range(b)]
    for i in range(b):  # inverse of the triangle, column by column
        L[i][i] = 1.0 / K[i][i]
        for j in range(i):
            L[i][j] = -sum((K[i][k] * L[k][j] for k in range(j, i)), zero) / K[i][i]
    return jnp.stack([jnp.stack(row, -1) for row in L], -2)


def whitened_covariance(L, cov, block: int):
    """``L cov L^T`` per block, flattened like a whitened residual: for blocks of 1 the
    variance of each component, else ``(n, b, b)`` with ``n`` blocks."""
    if block == 1:
        return (L * L * cov[..., 0, 0]).ravel()
    return jnp.einsum("...ab,...bc,...dc->...ad", L, cov, L).reshape(-1, block, block)


def whiten(L, x, block: int):
    """``L x`` per block: ``L`` from :func:`factor`, ``x`` ``(..., *f)`` (blocks of
    ``block`` components in its last axis)."""
    if block == 1:
        return L.reshape((1,) * (x.ndim - L.ndim) + L.shape) * x
    return jnp.einsum("...ab,...b->...a", L, x)
