"""The residual's replica pairs, and where a step renders them."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def eval_point(y, options, step):
    """Where step ``step`` renders: the presearch's candidate during the presearch, else ``y``."""
    cands = options.get("presearch")
    if cands is None:
        return y
    n = cands.shape[0]
    return jnp.where(step < n, cands[jnp.minimum(step, n - 1)], y)


def replica_pairs(fn, y, args, i, pairs, shape):
    """The mean of ``pairs`` independent replica pairs of the residual (each of
    ``shape``) and their Jacobians with respect to ``y`` (forward mode, one tangent
    per coordinate), one render in the program whatever ``pairs`` is."""
    key, data = args
    key_i = jax.random.fold_in(key, i)
    eye = jnp.eye(y.shape[0], dtype=y.dtype)

    def body(j, acc):
        a = (jax.random.fold_in(key_i, j), data)
        f = lambda z: fn(z, a)[0]  # noqa: E731
        r, J = jax.vmap(lambda t: jax.jvp(f, (y,), (t,)), out_axes=(None, 1))(eye)
        return acc[0] + r, acc[1] + J

    zero = jnp.zeros((2,) + shape, y.dtype), jnp.zeros((2, y.shape[0]) + shape, y.dtype)
    r, J = jax.lax.fori_loop(0, pairs, body, zero)
    k = pairs.astype(y.dtype)
    return r / k, J / k
