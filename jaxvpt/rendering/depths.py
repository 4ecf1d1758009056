"""Images truncated at every depth from one set of paths: the depth-truncation bias."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..walks import trace
from .images import chunk_paths, chunk_size, configure, n_chunks, path_seeds


@eqx.filter_jit
def _depth_sums(scene, key):
    seeds = path_seeds(scene, key)
    hw = scene.width * scene.height
    steps = max(scene.max_depth, 1)
    dtype = scene.camera.eye.dtype

    def body(i, acc):
        p, valid, pixel, o, d = chunk_paths(scene, seeds, (i * chunk_size(scene)).astype(jnp.uint32))
        per = trace(scene, o, d, seeds[1:], p, record=True).stack(axis=-1)  # (steps, chunk, 3)
        per = jnp.where(valid[None, :, None], per, 0.0)
        last = per[-1]
        seg = jax.vmap(lambda x: jax.ops.segment_sum(x, pixel, num_segments=hw))
        diff = per - last[None]  # truncated minus full: small variance (same paths)
        return acc[0] + seg(per), acc[1] + seg(diff), acc[2] + seg(diff * diff)

    zero = jnp.zeros((steps, hw, 3), dtype)
    return jax.lax.fori_loop(0, n_chunks(scene), body, (zero, zero, zero))


def render_depths(scene, *, key, spp=None, max_depth=None, estimator=None):
    """Images truncated at every depth 1..max_depth, from the same paths.

    Returns ``(images, bias, bias_stderr)``, each ``(max_depth, H, W, 3)``:
    ``images[D-1]`` is the mean estimate with at most D scattering events;
    ``bias[D-1]`` is ``images[D-1] - images[-1]`` (the truncation bias of
    depth D relative to max_depth, estimated from the same paths, so with far
    less noise than a difference of two renders) and ``bias_stderr`` its
    per-pixel standard error.  ``max_depth`` must be at least 1.
    """
    scene = configure(scene, spp, max_depth, estimator)
    if scene.max_depth < 1:
        raise ValueError("render_depths needs max_depth >= 1")
    s, sd, sd2 = _depth_sums(scene, key)
    n = scene.spp
    shape = (scene.max_depth, scene.height, scene.width, 3)
    bias = sd / n
    var = jnp.maximum(sd2 / n - bias * bias, 0.0) * (n / max(n - 1, 1))
    return (s / n).reshape(shape), bias.reshape(shape), jnp.sqrt(var / n).reshape(shape)
