"""Path thinning: deep bounces on a random quarter of the paths.

Every ``scene.thin_depth`` bounces, one path of each group of ``THIN_FACTOR``
consecutive lanes goes on with its throughput multiplied by ``THIN_FACTOR``;
the bounces after that run on a quarter of the lanes.  Deep bounces carry
little of the image, so they cost a quarter, a sixteenth, ... of the first.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..numerics.rng import hash_uniform

THIN_FACTOR = 4  # one path in THIN_FACTOR goes on at each thinning depth
THIN_STREAM = 0x7A3C91E5  # mixed into a bounce's seed for the thinning choice


def thinning_depths(scene, n: int) -> tuple:
    """Static: the bounce indices at which ``trace`` thins ``n`` lanes (``scene.thin_depth``,
    ``2 * thin_depth``, ... below max_depth, at most ``scene.thin_levels`` of them (0: no
    limit), while the lane count divides by THIN_FACTOR)."""
    d = scene.thin_depth
    if d <= 0 or scene.max_depth <= d:
        return ()
    out, lanes = [], n
    for k in range(d, scene.max_depth, d):
        if lanes % THIN_FACTOR or len(out) == scene.thin_levels > 0:
            break
        out.append(k)
        lanes //= THIN_FACTOR
    return tuple(out)


def choice(seed, groups, f: int = THIN_FACTOR):
    """Which of its ``f`` members each group keeps (uniform, from ``seed`` and the group's number)."""
    return jnp.minimum((hash_uniform(seed ^ jnp.uint32(THIN_STREAM), groups) * f).astype(jnp.int32), f - 1)


def group_number(counter, level, f: int = THIN_FACTOR):
    """The number of a path's group at thinning depth number ``level`` (1, 2, ...):
    its counter divided by ``f**level``.  Numbered by path counters, not lanes, the
    choice is the same however the paths are split into chunks or over devices
    (their first counters are multiples of ``f**level``)."""
    return counter.astype(jnp.uint32) // jnp.power(jnp.uint32(f), jnp.asarray(level, jnp.uint32))


def thin(state, index, seed, level: int = 1, f: int = THIN_FACTOR):
    """One path of each group of ``f`` consecutive lanes, chosen uniformly at random
    (hash of ``seed`` and the group's number, :func:`group_number`), goes on with
    throughput ``f``; what it has gathered restarts at 0.  ``index``: the lanes'
    path counters; ``level``: which thinning depth this is (1 for the first).
    Returns the thinned state, its path counters and the choice.

    Each path goes on with probability ``1/f`` independently of its own random
    numbers, so adding ``f`` times what the chosen paths gather later to what
    was gathered so far is unbiased for every pixel (the lanes of a group are
    consecutive pixels, so no pixel loses its samples' continuations
    systematically).
    """
    n = jnp.shape(index)[0]
    pick = choice(seed, group_number(index.reshape(n // f, f)[:, 0], level, f), f)
    take = lambda x: jnp.take_along_axis(x.reshape(n // f, f), pick[:, None], axis=1)[:, 0]  # noqa: E731
    sub = jax.tree.map(take, state)
    sub = sub._replace(throughput=sub.throughput * float(f), gathered=jax.tree.map(jnp.zeros_like, sub.gathered))
    return sub, take(index), pick


def thin_in_place(state, index, level, seed, f: int = THIN_FACTOR):
    """:func:`thin` without moving lanes, at thinning depth number ``level``
    (1, 2, ...; traced): of each group of paths (:func:`group_number`), whose
    ``f`` sub-groups hold one path each that went on at the previous depth, the
    one in the sub-group chosen by the same hash goes on with throughput ``f``;
    the others end, keeping what they gathered.  ``index``: the lanes' path
    counters.  The paths chosen are those :func:`thin` chooses from the same seed."""
    pick = choice(seed, group_number(index, level, f), f)
    chosen = (group_number(index, level - 1, f) % jnp.uint32(f)).astype(jnp.int32) == pick
    w = jnp.where(chosen, jnp.asarray(f, state.throughput.x.dtype), 0.0)
    return state._replace(alive=state.alive & chosen, throughput=state.throughput * w)


def scatter_back(gathered, sub, pick, f: int = THIN_FACTOR):
    """``gathered`` plus ``sub`` (both pytrees of per-lane arrays) at the lanes ``thin`` chose."""
    n = jnp.shape(jax.tree.leaves(gathered)[0])[0]
    hot = jnp.arange(f)[None, :] == pick[:, None]

    def add(full, part):
        return (full.reshape(n // f, f) + jnp.where(hot, part[:, None], 0.0)).reshape(n)

    return jax.tree.map(add, gathered, sub)
