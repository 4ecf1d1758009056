"""The one accumulation pipeline: the paths of a range, in chunks, tallied per pixel.

The ``H * W * spp`` paths of an image are numbered ``p = sample * H*W + pixel`` and
traced in chunks of ``scene.chunk`` paths (or all of them, where there are fewer), so
memory is bounded by the chunk size, not by spp.  Every random number is a hash of
(key, bounce, dimension, p), so an image depends only on the key, never on the
chunking or on how ranges of paths are shared between devices.

A *tally* turns one chunk's paths into per-pixel sums (radiance and its square, the
one-pass derivatives, the images truncated at every depth); :func:`range_sums` adds
them up over a range of paths, and :func:`mean_and_stderr` finishes sums into
estimates.  Every render function is a tally and a finish on this pipeline.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int, UInt32

from ..numerics.rng import seeds as make_seeds
from ..numerics.rng import stratified_uniforms, uniforms
from ..numerics.vec import V3
from ..scene.camera import generate_rays
from ..transport.bounce import n_dims, stratified


class Chunk(NamedTuple):
    """One chunk's paths: their counters, which of them are in range, their pixels and
    camera rays."""

    p: UInt32[Array, " n"]
    valid: Bool[Array, " n"]
    pixel: Int[Array, " n"]
    origin: V3
    direction: V3


# tally(scene, seeds, chunk) -> a pytree of per-pixel sums of the chunk's valid paths
Tally = Callable[..., object]


def path_seeds(scene, key):
    """The uint32 seeds (bounce x dimension) of a render with ``key``."""
    steps = max(scene.max_depth, 1)
    return make_seeds(key, (steps + 1, n_dims(scene)))


def n_paths(scene, pixels=None) -> int:
    """Static: paths of one render (``H * W * spp``, or one per entry of ``pixels``)."""
    return scene.width * scene.height * scene.spp if pixels is None else pixels.shape[0]


def chunk_size(scene, pixels=None) -> int:
    """Paths per chunk: ``scene.chunk``, or the image's path count if smaller
    (a chunk traces all its lanes, so a small image must not pay for a big chunk)."""
    return min(scene.chunk, n_paths(scene, pixels))


def n_chunks(scene, pixels=None) -> int:
    return -(-n_paths(scene, pixels) // chunk_size(scene, pixels))


def chunk_paths(scene, seeds, start, pixels=None) -> Chunk:
    """The chunk of paths from counter ``start`` (path ``p`` goes through pixel
    ``p mod H*W``, or ``pixels[p]``)."""
    hw = scene.width * scene.height
    p = (start + jnp.arange(chunk_size(scene, pixels), dtype=jnp.uint32)).astype(jnp.uint32)
    valid = p < n_paths(scene, pixels)
    if pixels is None:
        pixel = (p % hw).astype(jnp.int32)
    else:
        pixel = pixels[jnp.minimum(p, n_paths(scene, pixels) - 1).astype(jnp.int32)].astype(jnp.int32)
    if stratified(scene):
        u = stratified_uniforms(seeds[0, :2], p, hw, scene.spp, scene.strata_groups).astype(scene.camera.eye.dtype)
    else:
        u = uniforms(seeds[0, :2], p).astype(scene.camera.eye.dtype)
    o, d = generate_rays(scene.camera, pixel, u[0], u[1])
    return Chunk(p, valid, pixel, o, d)


def range_sums(start, count: int, scene, seeds, tally: Tally, zero, pixels=None):
    """The sum of ``tally`` over the paths ``start .. start + count - 1`` (``count``
    static; ``start`` may be traced), in chunks of at most ``scene.chunk`` paths;
    ``zero``: the tally's empty sums."""
    whole = isinstance(start, int) and start == 0 and count == n_paths(scene, pixels)
    local = scene if whole else dataclasses.replace(scene, chunk=min(scene.chunk, count))
    size = chunk_size(local, pixels)

    def body(i, acc):
        if whole:  # every chunk lane below n_paths is in range
            c = chunk_paths(local, seeds, (i * size).astype(jnp.uint32), pixels)
        else:
            first = jnp.asarray(start).astype(jnp.uint32)
            c = chunk_paths(local, seeds, first + (i * size).astype(jnp.uint32), pixels)
            c = c._replace(valid=c.valid & (c.p < first + jnp.uint32(count)))
        return jax.tree.map(jnp.add, acc, tally(local, seeds, c))

    if scene.checkpoint:  # reverse mode stores only the running sums between chunks
        body = jax.checkpoint(body)
    return jax.lax.fori_loop(0, -(-count // size), body, zero)


def per_pixel(values, chunk: Chunk, segments: int, segment=None):
    """``values`` (``(n, c)``, or ``(k, n, c)``; 0 on the chunk's invalid paths, which the
    tally masks) summed per pixel, or per ``segment`` (an index per path below ``segments``)."""
    seg = chunk.pixel if segment is None else segment
    total = lambda x: jax.ops.segment_sum(x, seg, num_segments=segments)  # noqa: E731
    return jax.vmap(total)(values) if values.ndim == 3 else total(values)


def mean_and_stderr(s, s2, n: int, shape: tuple):
    """The mean of ``n`` samples from their sum and sum of squares, and its standard error,
    each reshaped to ``shape``."""
    mean = s / n
    var = jnp.maximum(s2 / n - mean * mean, 0.0) * (n / max(n - 1, 1))
    return mean.reshape(shape), jnp.sqrt(var / n).reshape(shape)
