"""Images truncated at every depth from one set of paths: the depth-truncation bias
(the depths tally on the accumulation pipeline)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from . import tallies
from .accumulate import mean_and_stderr, n_paths, path_seeds, range_sums
from .images import configure


@eqx.filter_jit
def _depth_sums(scene, key):
    zero = jnp.zeros((max(scene.max_depth, 1), scene.width * scene.height, 3), scene.camera.eye.dtype)
    return range_sums(0, n_paths(scene), scene, path_seeds(scene, key), tallies.depths, (zero, zero, zero))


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
    shape = (scene.max_depth, scene.height, scene.width, 3)
    return ((s / scene.spp).reshape(shape),) + mean_and_stderr(sd, sd2, scene.spp, shape)
