"""The walk with ended paths compacted away (Russian roulette, and thinning, that save time).

In a fixed-length scan a path that Russian roulette ends still costs a lane
for every later bounce.  Here, after every bounce the live paths are moved
to the front of the lane array (a stable partition) and the next bounce runs
only over the blocks of ``block`` lanes that hold live paths (a scan over
blocks whose body is skipped past the live ones), so the work follows the
number of live paths while the program has a single bounce body, and both
forward and reverse mode differentiate it.  With ``reversible=False`` (the
one-pass derivatives, which nothing differentiates again) the loops run
only as long as paths live (a ``while_loop``: faster, forward mode only).

Every path keeps its counter, so its random numbers, and the image, are
those of :func:`jaxvpt.walks.trace` with the same key (to float
rounding of the sums); what a path gathered is moved back to its lane at the
end.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..numerics.narrowing import live_first
from ..transport.bounce import bounce, initial_paths, stratified
from .thinning import thin_in_place, thinning_depths
from .uniforms import bounce_uniforms

BLOCK = 1024  # lanes per block (``python experiments/bench.py --blocks`` compares block sizes)


def block_size(n: int, target: int) -> int:
    """The largest divisor of ``n`` not above ``target`` (the lanes of one block)."""
    b = max(1, min(n, target))
    while n % b:
        b -= 1
    return b


def trace_compacted(scene, origin, direction, seeds, index, derivatives: bool = False, block: int = BLOCK,
                    reversible: bool = True):
    """:func:`jaxvpt.walks.trace` for scenes with Russian roulette, and for the
    one-pass derivatives: every bounce traces only the blocks of live paths (their
    lanes gathered, bounced and put back), so ended paths cost nothing.
    ``reversible=False`` runs the bounces and blocks as loops that end with the
    last live path (forward mode only).  With thinning as well, it ends
    paths in place (:func:`jaxvpt.walks.thinning.thin_in_place`), so every depth runs
    the same compiled bounce.  (Thinning alone runs faster in :func:`trace_scan`'s
    narrowing scans: there each level is a full-width bounce, at the price of
    one compiled body per level, experiments/results/fit_settings.md.)"""
    n = jnp.shape(index)[0]
    b = block_size(n, block)
    steps = max(scene.max_depth, 1)
    scatter = scene.max_depth > 0
    dtype = jnp.result_type(direction.x)
    state = initial_paths(scene, origin, direction, derivatives)

    blocks = jnp.arange(n // b)
    cuts = jnp.asarray(thinning_depths(scene, n) or (-1,), jnp.int32)  # the bounces before which paths are thinned

    def one_bounce(carry, k):
        state, order, live = carry

        def run(j, state):
            lanes = jax.lax.dynamic_slice_in_dim(order, j * b, b)  # distinct lanes (live ones first)
            sub = jax.tree.map(lambda x: x[lanes], state)
            u = bounce_uniforms(scene, seeds[k], index[lanes], k, stratified(scene))
            new = bounce(scene, sub, u.astype(dtype), k, scatter)
            return jax.tree.map(lambda x, y: x.at[lanes].set(y, unique_indices=True), state, new)

        if reversible:  # blocks past the live ones are skipped
            state, _ = jax.lax.scan(lambda s, j: (jax.lax.cond(j * b < live, run, lambda _, s: s, j, s), None),
                                    state, blocks)
        else:  # a loop over the live blocks only (forward mode only)
            state = jax.lax.fori_loop(0, (live + b - 1) // b, run, state)
        if scene.thin_depth > 0:
            level = jnp.sum(cuts <= k + 1)  # the thinning depths passed after this bounce
            row = seeds[jnp.minimum(k + 1, steps - 1), 0]
            with jax.named_scope("thinning"):
                state = jax.lax.cond(jnp.any(cuts == k + 1), lambda s: thin_in_place(s, index, level, row),
                                     lambda s: s, state)
        return (state,) + live_first(state.alive), None

    if scene.checkpoint:  # reverse mode stores only the carry between bounces
        one_bounce = jax.checkpoint(one_bounce)
    carry = (state,) + live_first(state.alive)
    if reversible:
        (state, _, _), _ = jax.lax.scan(one_bounce, carry, jnp.arange(steps))
    else:  # until every path has ended
        def body(c):
            return (c[0] + 1,) + one_bounce(c[1:], c[0])[0]

        _, state, _, _ = jax.lax.while_loop(lambda c: (c[0] < steps) & (c[3] > 0), body, (jnp.int32(0),) + carry)
    return state.gathered if derivatives else state.gathered.radiance
