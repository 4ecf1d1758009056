"""A bounce's uniforms for a set of path counters (stratified at the first bounce where
the scene asks for it)."""

from __future__ import annotations

import jax

from ..numerics.rng import stratified_uniforms, uniforms


def bounce_uniforms(scene, seed_row, counters, k, may_stratify: bool):
    """Bounce ``k``'s uniforms for the paths ``counters``; with ``may_stratify`` (static)
    the first bounce's numbers form a Latin hypercube per pixel."""
    if not may_stratify:
        return uniforms(seed_row, counters)
    px = scene.width * scene.height
    with jax.named_scope("stratified"):
        return jax.lax.cond(k == 0, lambda: stratified_uniforms(seed_row, counters, px, scene.spp, scene.strata_groups),
                            lambda: uniforms(seed_row, counters))
