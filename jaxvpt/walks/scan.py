"""The fixed-length walk: one ``lax.scan`` of the bounce over every lane, with thinning one
narrower scan per thinning depth (the reference the other walks are tested against)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..numerics.vec import V3
from ..transport.bounce import bounce, initial_paths, stratified
from .thinning import scatter_back, thin, thinning_depths
from .uniforms import bounce_uniforms


def trace_scan(scene, origin: V3, direction: V3, seeds, index, record: bool = False, derivatives: bool = False):
    """:func:`jaxvpt.walks.trace` as fixed-length scans over every lane (ended paths included);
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

    state = initial_paths(scene, origin, direction, derivatives)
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
