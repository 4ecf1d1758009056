"""A loop over a batch of lanes that narrows as lanes finish.

A ``while_loop`` over a batch runs every lane until the last one is done, so its cost
is the batch width times the longest lane's steps.  Here, once no more than a
``1 / factor`` of the lanes are still running, they are moved to the front (a stable
partition, :func:`live_first`) and the loop goes on over that many lanes only, and so on
down to ``min_width``; the results are put back in their lanes at the end.  Every
width is static, so it is one program; forward mode differentiates it (a
``while_loop`` has no reverse mode: the replay's custom VJP runs it in its backward
pass instead).  A delta-tracking walk through ``blobs`` takes 3 steps at the median
and 14 at most over 65536 rays: the narrowing loop runs 1.8-1.9x faster than a
full-width one there, and 1.15-1.2x over 1024 rays narrowing down to 256
(``experiments/results/narrowing_cost.md``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def live_first(alive):
    """Lane indices, live lanes first in order (a stable partition from prefix sums,
    O(n); a sort is far slower on the CPU), and the number of live lanes."""
    with jax.named_scope("compaction"):
        a = alive.astype(jnp.int32)
        live = jnp.sum(a)
        dest = jnp.where(a > 0, jnp.cumsum(a) - 1, live + jnp.cumsum(1 - a) - 1)
        order = jnp.zeros_like(dest).at[dest].set(jnp.arange(dest.shape[0], dtype=dest.dtype), unique_indices=True)
    return order, live


def narrowing_while(body, done, lanes, shared=(), factor: int = 4, min_width: int = 256):
    """``(lanes, shared)`` after ``body`` has run until ``done(lanes)`` holds in every lane.

    ``lanes``: a pytree of arrays with one leading lane axis; ``shared``: a pytree
    without one (e.g. a sum over lanes); ``body(lanes, shared) -> (lanes, shared)`` must
    leave done lanes unchanged; ``done(lanes)``: a bool per lane."""
    def run_all(lanes, shared):
        return jax.lax.while_loop(lambda c: jnp.any(~done(c[0])), lambda c: body(*c), (lanes, shared))

    def phase(lanes, shared):
        width = jax.tree.leaves(lanes)[0].shape[0]
        narrow = width // factor
        if narrow < min_width:
            return run_all(lanes, shared)
        lanes, shared = jax.lax.while_loop(lambda c: jnp.sum(~done(c[0])) > narrow, lambda c: body(*c),
                                           (lanes, shared))
        order = live_first(~done(lanes))[0][:narrow]
        sub, shared = phase(jax.tree.map(lambda x: jnp.asarray(x)[order], lanes), shared)
        return jax.tree.map(lambda x, y: jnp.asarray(x).at[order].set(y, unique_indices=True), lanes, sub), shared

    return phase(lanes, shared)
