"""The path walks: a fixed-length scan over every lane, and the walk with ended
paths compacted away (Russian roulette and thinning that save time).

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
those of :func:`jaxvpt.integrator.trace` with the same key (to float
rounding of the sums); what a path gathered is moved back to its lane at the
end.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .integrator import anisotropic, bounce, initial_state, stratified
from .rng import stratified_uniforms, uniforms
from .thinning import THIN_FACTOR, choice, group_number, scatter_back, thin, thin_in_place, thinning_depths
from .vec import V3


BLOCK = 1024  # lanes per block (python experiments/bench.py --blocks: the fastest at 64x64)


def block_size(n: int, target: int) -> int:
    """The largest divisor of ``n`` not above ``target`` (the lanes of one block)."""
    b = max(1, min(n, target))
    while n % b:
        b -= 1
    return b


def bounce_uniforms(scene, seed_row, counters, k, may_stratify: bool):
    """Bounce ``k``'s uniforms for the paths ``counters``; with ``may_stratify`` (static)
    the first bounce's numbers form a Latin hypercube per pixel."""
    if not may_stratify:
        return uniforms(seed_row, counters)
    px = scene.width * scene.height
    with jax.named_scope("stratified"):
        return jax.lax.cond(k == 0, lambda: stratified_uniforms(seed_row, counters, px, scene.spp, scene.strata_groups),
                            lambda: uniforms(seed_row, counters))


def _live_first(alive):
    """Lane indices, live lanes first in order (a stable partition from prefix sums,
    O(n); a sort is far slower on the CPU), and the number of live lanes."""
    with jax.named_scope("compaction"):
        a = alive.astype(jnp.int32)
        live = jnp.sum(a)
        dest = jnp.where(a > 0, jnp.cumsum(a) - 1, live + jnp.cumsum(1 - a) - 1)
        order = jnp.zeros_like(dest).at[dest].set(jnp.arange(dest.shape[0], dtype=dest.dtype), unique_indices=True)
    return order, live


def trace_compacted(scene, origin, direction, seeds, index, derivatives: bool = False, block: int = BLOCK,
                    reversible: bool = True):
    """:func:`jaxvpt.integrator.trace` for scenes with Russian roulette, and for the
    one-pass derivatives: every bounce traces only the blocks of live paths (their
    lanes gathered, bounced and put back), so ended paths cost nothing.
    ``reversible=False`` runs the bounces and blocks as loops that end with the
    last live path (forward mode only).  With thinning as well, it ends
    paths in place (:func:`jaxvpt.thinning.thin_in_place`), so every depth runs
    the same compiled bounce.  (Thinning alone runs faster in :func:`trace_scan`'s
    narrowing scans: there each level is a full-width bounce, at the price of
    one compiled body per level, experiments/results/fit_settings.md.)"""
    n = jnp.shape(index)[0]
    b = block_size(n, block)
    steps = max(scene.max_depth, 1)
    scatter = scene.max_depth > 0
    dtype = jnp.result_type(direction.x)
    state = initial_state(origin, direction, derivatives, derivatives and anisotropic(scene))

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
        return (state,) + _live_first(state.alive), None

    if scene.checkpoint:  # reverse mode stores only the carry between bounces
        one_bounce = jax.checkpoint(one_bounce)
    carry = (state,) + _live_first(state.alive)
    if reversible:
        (state, _, _), _ = jax.lax.scan(one_bounce, carry, jnp.arange(steps))
    else:  # until every path has ended
        def body(c):
            return (c[0] + 1,) + one_bounce(c[1:], c[0])[0]

        _, state, _, _ = jax.lax.while_loop(lambda c: (c[0] < steps) & (c[3] > 0), body, (jnp.int32(0),) + carry)
    return state.gathered if derivatives else state.gathered.radiance


def trace_scan(scene, origin: V3, direction: V3, seeds, index, record: bool = False, derivatives: bool = False):
    """:func:`jaxvpt.integrator.trace` as fixed-length scans over every lane (ended paths included);
    with thinning, one scan per depth over a quarter of the previous lanes (the
    reference the compacted walk is tested against)."""
    scatter = scene.max_depth > 0
    steps = max(scene.max_depth, 1)
    dtype = jnp.result_type(direction.x)

    def walk(state, lanes, k0, k1):
        def advance(state, k, seed_row):
            u = bounce_uniforms(scene, seed_row, lanes, k, stratified(scene) and k0 == 0)
            return bounce(scene, state, u.astype(dtype), k, scatter)

        def step(state, xs):
            k, seed_row = xs
            if scene.rr_depth > 0:
                state = jax.lax.cond(jnp.any(state.alive), advance, lambda s, *_: s, state, k, seed_row)
            else:
                state = advance(state, k, seed_row)
            return state, (state.gathered.radiance if record else None)

        if scene.checkpoint:  # reverse mode stores only the carry between bounces
            step = jax.checkpoint(step)
        return jax.lax.scan(step, state, (jnp.arange(k0, k1), seeds[k0:k1]))

    state = initial_state(origin, direction, derivatives, derivatives and anisotropic(scene))
    cuts = () if record else thinning_depths(scene, jnp.shape(index)[0])

    def deeper(state, lanes, level):
        """What ``state``'s paths gather from bounce ``cuts[level - 1]`` (0 for level 0) on."""
        k0 = cuts[level - 1] if level else 0
        k1 = cuts[level] if level < len(cuts) else steps
        state, per_bounce = walk(state, lanes, k0, k1)
        if record:
            return per_bounce
        if level == len(cuts):
            return state.gathered
        with jax.named_scope("thinning"):
            sub, sub_lanes, pick = thin(state, lanes, seeds[k1, 0], level + 1)
        rest = deeper(sub, sub_lanes, level + 1)
        with jax.named_scope("thinning"):
            return scatter_back(state.gathered, rest, pick)

    out = deeper(state, index, 0)
    return out if record or derivatives else out.radiance


def trace_batched(scene, origin, direction, seeds, index, derivatives: bool = False):
    """:func:`trace_scan`'s walk with one thinning depth ``d`` as a single scan of one
    compiled bounce over ``n / THIN_FACTOR`` lanes.

    The first ``d`` bounces run batch by batch (each ``n / THIN_FACTOR``
    consecutive lanes, ``d`` bounces, then :func:`jaxvpt.thinning.thin`'s choice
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
        fresh = initial_state(jax.tree.map(lambda x: cut(x, q, b), origin), jax.tree.map(lambda x: cut(x, q, b), direction),
                              derivatives, derivatives and anisotropic(scene))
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

    empty = initial_state(jax.tree.map(lambda x: x[:b], origin), jax.tree.map(lambda x: x[:b], direction), derivatives,
                          derivatives and anisotropic(scene))
    bank = jax.tree.map(lambda x: jnp.zeros((n,), x.dtype), empty.gathered)
    c = (empty, index[:b], empty, index[:b], bank)
    (state, _, _, _, bank), _ = jax.lax.scan(step, c, jnp.arange(t0 + steps - d))
    # the survivors' lanes: lane i of the buffer is group i's chosen path
    home = f * jnp.arange(b) + choice(seeds[d, 0], group_number(index[::f], 1, f))
    out = jax.tree.map(lambda x, g: x.at[home].add(g), bank, state.gathered)
    return out if derivatives else out.radiance
