"""``trace``: radiance estimates for a batch of camera rays, by the walk that suits the
scene's structure (fixed-length scan, compacted, or batched thinning)."""

from __future__ import annotations

import jax.numpy as jnp

from ..numerics.vec import V3
from ..scene import light as light_mod
from .batched import trace_batched
from .compacted import trace_compacted
from .scan import trace_scan
from .thinning import thinning_depths


def trace(scene, origin: V3, direction: V3, seeds, index, record: bool = False, derivatives: bool = False):
    """Radiance estimates for the rays ``(origin, direction)`` (a :class:`V3`).

    ``record=True`` returns the radiance gathered after each bounce instead
    (leading axis: bounce), i.e. the estimate truncated at every max_depth up
    to the scene's, from the same paths (without thinning).
    ``derivatives=True`` returns a :class:`jaxvpt.transport.derivatives.Gathered`: the
    radiance and its exact derivatives with respect to the medium's sigma_t
    and log sigma_s (and g, with a Henyey-Greenstein phase function), from the
    same paths (the scene must have a medium).  The camera's exposure scales
    the lights (:func:`jaxvpt.scene.light.exposed`).

    ``seeds``: uint32 ``(steps, n_dims(scene))``, one row per bounce (from
    the key); ``index``: uint32 per path, the counter the uniforms are hashed
    from.  With Russian roulette, and for ``derivatives=True``, the ended
    paths (escaped, or ended by roulette) are compacted away
    (:mod:`jaxvpt.walks.compacted`; the derivatives' walk is forward-mode only).
    With path thinning (:mod:`jaxvpt.walks.thinning`: after each thinning depth a
    random quarter of the paths goes on) deep bounces, which carry little of
    the image, cost a quarter, a sixteenth, ... of the first ones; with one
    thinning depth the derivatives' walk is one scan of one compiled bounce
    over a quarter of the lanes (:func:`jaxvpt.walks.batched.trace_batched`).
    """
    if derivatives and (record or scene.medium is None):
        raise ValueError("trace: derivatives need a scene with a medium and record=False")
    scene = light_mod.exposed(scene)
    thinning_only = scene.thin_depth > 0 and scene.rr_depth == 0
    if derivatives and thinning_only and len(thinning_depths(scene, jnp.shape(index)[0])) == 1:
        return trace_batched(scene, origin, direction, seeds, index, derivatives)
    if not record and (scene.rr_depth > 0 or (derivatives and not thinning_only)):
        # the one-pass derivatives are never differentiated again: their walk may use a
        # loop over the live paths only (forward mode), experiments/results/walks.md
        return trace_compacted(scene, origin, direction, seeds, index, derivatives, reversible=not derivatives)
    return trace_scan(scene, origin, direction, seeds, index, record, derivatives)
