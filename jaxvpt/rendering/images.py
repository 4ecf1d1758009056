"""Images from paths: :func:`render`, :func:`render_stats` and :func:`render_allocated`,
each the radiance tally on the accumulation pipeline (:mod:`.accumulate`), its paths
spread over the devices (:mod:`jaxvpt.runtime.devices`)."""

from __future__ import annotations

from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..runtime.devices import local_copy, path_devices, spread
from ..walks.thinning import thinning_depths
from . import tallies
from .accumulate import mean_and_stderr, n_paths, path_seeds, range_sums


class RenderStats(NamedTuple):
    """Per-pixel sample mean and its standard error (both ``H W 3``)."""

    mean: Float[Array, "h w 3"]
    stderr: Float[Array, "h w 3"]
    spp: int
    compile_s: Optional[float] = None  # set by render_progressive
    render_s: Optional[float] = None  # wall time after compilation


def radiance_sums(scene, key, pixels=None, devices=None):
    """Per-pixel sums of the radiance and its square over all of the image's paths,
    spread over ``devices`` (one device: a plain call)."""
    def sums(start, count, scene, key):
        return range_sums(start, count, scene, path_seeds(scene, key), tallies.radiance, tallies.radiance_zero(scene),
                          pixels)

    if devices is None or len(devices) == 1:
        return sums(0, n_paths(scene, pixels), scene, key)
    return spread(sums, devices, n_paths(scene), scene, key)


def finish_stats(scene, s, s2) -> RenderStats:
    return RenderStats(*mean_and_stderr(s, s2, scene.spp, (scene.height, scene.width, 3)), scene.spp)


@eqx.filter_jit
def _render_stats(scene, key, devices=None):
    return finish_stats(scene, *radiance_sums(scene, key, devices=devices))


def lower_render(scene, key):
    """:func:`render_stats`'s program lowered for ``scene``'s structure: ``.compile()``
    it to time compilation apart from rendering, and call the result with
    ``(scene, key)`` (a benchmark's entry point)."""
    return _render_stats.lower(scene, key)


def configure(scene, spp, max_depth, estimator, checkpoint=None):
    return scene.replace(spp=spp, max_depth=max_depth, estimator=estimator, checkpoint=checkpoint)


def render(scene, *, key: jax.Array, spp: Optional[int] = None, max_depth: Optional[int] = None,
           estimator: Optional[str] = None, checkpoint: Optional[bool] = None,
           devices=None) -> Float[Array, "h w 3"]:
    """Render linear RGB radiance, ``(height, width, 3)``.

    ``key`` is a JAX PRNG key (same key, same image).  ``spp``, ``max_depth``
    and ``estimator`` override the scene's settings (None keeps them).  Pure
    and jittable; vmap over scene *values* (e.g. a batch of sigma_t) works.
    ``jax.grad``/``jax.jacfwd``/``jax.jvp`` with respect to any value leaf
    work; ``checkpoint=True`` makes reverse mode recompute each bounce and
    chunk instead of storing them (memory independent of spp and depth).
    ``devices`` (default: every device, in every process of a distributed run)
    share the paths in one program (:mod:`jaxvpt.runtime.devices`; the same image to
    float rounding, whatever their number).
    """
    return render_stats(scene, key=key, spp=spp, max_depth=max_depth, estimator=estimator, checkpoint=checkpoint,
                        devices=devices).mean


def sample_counts(pixels, n_pixels: int):
    """Paths per pixel of a ``pixels`` table (see :func:`render_allocated`), ``(n_pixels,)``."""
    return jax.ops.segment_sum(jnp.ones(pixels.shape, jnp.int32), pixels, num_segments=n_pixels)


def render_allocated(scene, *, key: jax.Array, pixels) -> Float[Array, "h w 3"]:
    """Render with a chosen number of paths per pixel: path ``p`` goes through
    pixel ``pixels[p]`` (flat index ``row * width + col``; int32, any length).

    Each pixel is the mean of its own paths, so it is unbiased whatever the
    counts; pixels without paths are 0.  ``scene.spp`` is ignored and the
    sampler is always independent (stratification needs equal counts).  The
    table is a traced value: changing it does not recompile.  The table
    ``arange(H*W*spp) % (H*W)`` gives exactly :func:`render`'s image.  For
    adaptive-sampling experiments (e.g. spending a fit's paths where the image
    says most about the coefficients); the fit itself does not use it yet.
    """
    if scene.sampler != "independent":
        scene = scene.replace(sampler="independent")
    return _render_allocated(scene, key, jnp.asarray(pixels, jnp.int32))


@eqx.filter_jit
def _render_allocated(scene, key, pixels):
    hw = scene.width * scene.height
    s, _ = radiance_sums(scene, key, pixels)
    n = sample_counts(pixels, hw).astype(s.dtype)
    return (s / jnp.maximum(n, 1.0)[:, None]).reshape(scene.height, scene.width, 3)


def render_stats(scene, *, key, spp=None, max_depth=None, estimator=None, checkpoint=None,
                 devices=None) -> RenderStats:
    """Like :func:`render` but also returns the per-pixel standard error."""
    scene = configure(scene, spp, max_depth, estimator, checkpoint)
    return local_copy(_render_stats(scene, key, spread_devices(scene, devices)))


def spread_devices(scene, devices=None) -> tuple:
    """The devices a render of ``scene`` spreads its paths over (each gets whole
    groups of thinned lanes)."""
    return path_devices(n_paths(scene), devices, multiple=4 ** len(thinning_depths(scene, n_paths(scene))))
