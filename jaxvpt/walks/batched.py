"""The walk with one thinning depth as a single scan of one compiled bounce over a quarter
of the lanes."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..transport.bounce import bounce, initial_paths, stratified
from .thinning import THIN_FACTOR, choice, group_number, thin, thinning_depths
from .uniforms import bounce_uniforms


def trace_batched(scene, origin, direction, seeds, index, derivatives: bool = False):
    """:func:`trace_scan`'s walk with one thinning depth ``d`` as a single scan of one
    compiled bounce over ``n / THIN_FACTOR`` lanes.

    The first ``d`` bounces run batch by batch (each ``n / THIN_FACTOR``
    consecutive lanes, ``d`` bounces, then :func:`jaxvpt.walks.thinning.thin`'s choice
    of its paths goes into the buffer of survivors); then the buffer, full,
    runs the remaining bounces.  ``THIN_FACTOR * d + max_depth - d`` bounces
    of a quarter of the lanes, with one program body; the image is
    :func:`trace_scan`'s with the same key.
    """
    n = jnp.shape(index)[0]
    (d,) = thinning_depths(scene, n)
    f, steps, scatter = THIN_FACTOR, scene.max_depth, scene.max_depth > 0
    b = n // f
    t0 = f * d  # the steps of the first d bounces, batch after batch
    dtype = jnp.result_type(direction.x)
    cut = lambda x, q, m: jax.lax.dynamic_slice_in_dim(x, q * m, m)  # noqa: E731
    put = lambda x, y, q, m: jax.lax.dynamic_update_slice_in_dim(x, y, q * m, 0)  # noqa: E731
    choose = lambda cond, a, c: jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, c)  # noqa: E731

    def step(c, t):
        state, counters, buf, buf_counters, bank = c
        first = t < t0
        q, k = jnp.minimum(t // d, f - 1), jnp.where(first, t % d, t - t0 + d)
        fresh = initial_paths(scene, jax.tree.map(lambda x: cut(x, q, b), origin),
                              jax.tree.map(lambda x: cut(x, q, b), direction), derivatives)
        state = choose(first & (k == 0), fresh, choose(t == t0, buf, state))
        counters = jnp.where(first & (k == 0), cut(index, q, b), jnp.where(t == t0, buf_counters, counters))
        u = bounce_uniforms(scene, seeds[k], counters, k, stratified(scene))
        state = bounce(scene, state, u.astype(dtype), k, scatter)

        def thin_batch(c):
            state, counters, buf, buf_counters, bank = c
            bank = jax.tree.map(lambda x, g: put(x, g, q, b), bank, state.gathered)
            sub, sub_counters, _ = thin(state, counters, seeds[d, 0], 1, f)
            buf = jax.tree.map(lambda x, y: put(x, y, q, b // f), buf, sub)
            return state, counters, buf, put(buf_counters, sub_counters, q, b // f), bank

        c = jax.lax.cond(first & (k == d - 1), thin_batch, lambda c: c, (state, counters, buf, buf_counters, bank))
        return c, None

    empty = initial_paths(scene, jax.tree.map(lambda x: x[:b], origin), jax.tree.map(lambda x: x[:b], direction),
                          derivatives)
    bank = jax.tree.map(lambda x: jnp.zeros((n,), x.dtype), empty.gathered)
    c = (empty, index[:b], empty, index[:b], bank)
    (state, _, _, _, bank), _ = jax.lax.scan(step, c, jnp.arange(t0 + steps - d))
    # the survivors' lanes: lane i of the buffer is group i's chosen path
    home = f * jnp.arange(b) + choice(seeds[d, 0], group_number(index[::f], 1, f))
    out = jax.tree.map(lambda x, g: x.at[home].add(g), bank, state.gathered)
    return out if derivatives else out.radiance
