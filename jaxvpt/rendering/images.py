"""Pixels from paths: sample generation, chunking and accumulation.

The ``H * W * spp`` paths of an image are numbered ``p = sample * H*W + pixel``
and processed in chunks of ``scene.chunk`` paths (or all of them, where there
are fewer), so memory is bounded by the chunk size, not by spp. Every random
number is a hash of (key, bounce, dimension, p), so an image depends only on
the key, never on the chunking.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..numerics.rng import seeds as make_seeds
from ..numerics.rng import stratified_uniforms, uniforms
from ..runtime.devices import local_copy, path_devices, spread
from ..scene.camera import generate_rays
from ..transport import derivatives as derivatives_mod
from ..transport.bounce import anisotropic, n_dims, stratified
from ..walks import trace
from ..walks.thinning import thinning_depths


class RenderStats(NamedTuple):
    """Per-pixel sample mean and its standard error (both ``H W 3``)."""

    mean: Float[Array, "h w 3"]
    stderr: Float[Array, "h w 3"]
    spp: int
    compile_s: Optional[float] = None  # set by render_progressive
    render_s: Optional[float] = None  # wall time after compilation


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


def chunk_paths(scene, seeds, start, pixels=None):
    """Path counters, validity, pixels and camera rays of the chunk starting at path ``start``
    (path ``p`` goes through pixel ``p mod H*W``, or ``pixels[p]``)."""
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
    return p, valid, pixel, o, d


def n_chunks(scene, pixels=None) -> int:
    return -(-n_paths(scene, pixels) // chunk_size(scene, pixels))


def range_sums(start, count: int, scene, seeds, pixels=None):
    """Per-pixel sum and sum of squares over the paths ``start .. start + count - 1``
    (``count`` static; ``start`` may be traced), in chunks of at most ``scene.chunk``."""
    hw = scene.width * scene.height
    dtype = scene.camera.eye.dtype
    whole = count == n_paths(scene, pixels)  # the whole image: every chunk lane below n_paths is in range
    local = scene if whole else scene.replace(chunk=min(scene.chunk, count))
    size = chunk_size(local, pixels)

    def body(i, acc):
        first = (start + i * size).astype(jnp.uint32) if not whole else (i * size).astype(jnp.uint32)
        p, valid, pixel, o, d = chunk_paths(local, seeds, first, pixels)
        if not whole:
            valid = valid & (p < jnp.asarray(start).astype(jnp.uint32) + jnp.uint32(count))
        radiance = trace(local, o, d, seeds[1:], p)
        radiance = jnp.where(valid[:, None], radiance.stack(axis=-1), 0.0)
        s = jax.ops.segment_sum(radiance, pixel, num_segments=hw)
        s2 = jax.ops.segment_sum(radiance * radiance, pixel, num_segments=hw)
        return acc[0] + s, acc[1] + s2

    if scene.checkpoint:  # reverse mode stores only the running sums between chunks
        body = jax.checkpoint(body)

    zero = jnp.zeros((hw, 3), dtype)
    return jax.lax.fori_loop(0, -(-count // size), body, (zero, zero))


def _sums(scene, key, pixels=None, devices=None):
    """Sums over all of the image's paths, spread over ``devices`` (one device: a plain call)."""
    if devices is None or len(devices) == 1:
        return range_sums(0, n_paths(scene, pixels), scene, path_seeds(scene, key), pixels)
    return spread(lambda start, count, scene, key: range_sums(start, count, scene, path_seeds(scene, key)),
                  devices, n_paths(scene), scene, key)


def finish_stats(scene, s, s2) -> RenderStats:
    n = scene.spp
    mean = s / n
    var = jnp.maximum(s2 / n - mean * mean, 0.0) * (n / max(n - 1, 1))
    shape = (scene.height, scene.width, 3)
    return RenderStats(mean.reshape(shape), jnp.sqrt(var / n).reshape(shape), n)


@eqx.filter_jit
def _render_stats(scene, key, devices=None):
    return finish_stats(scene, *_sums(scene, key, devices=devices))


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
    share the paths in one program (:mod:`jaxvpt.devices`; the same image to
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
    s, _ = _sums(scene, key, pixels)
    n = sample_counts(pixels, hw).astype(s.dtype)
    return (s / jnp.maximum(n, 1.0)[:, None]).reshape(scene.height, scene.width, 3)


def render_stats(scene, *, key, spp=None, max_depth=None, estimator=None, checkpoint=None,
                 devices=None) -> RenderStats:
    """Like :func:`render` but also returns the per-pixel standard error."""
    scene = configure(scene, spp, max_depth, estimator, checkpoint)
    return local_copy(_render_stats(scene, key, spread_devices(scene, devices)))


class Derivatives(NamedTuple):
    """An image and its exact derivatives with respect to the medium's coefficients,
    from the same paths (:mod:`jaxvpt.derivatives`); each ``(..., h, w, 3)``."""

    image: Float[Array, "*g h w 3"]
    d_sigma_t: Float[Array, "*g h w 3"]  # dI / dsigma_t
    d_log_sigma_s: Float[Array, "*g h w 3"]  # sigma_s dI / dsigma_s (= dI / dlog sigma_s)
    d_g: Optional[Float[Array, "*g h w 3"]] = None  # dI / dg (Henyey-Greenstein media; None: isotropic)


def render_derivatives(scene, *, key: jax.Array, groups: int = 1, devices=None) -> Derivatives:
    """The image and its derivatives with respect to ``scene.medium``'s sigma_t and
    log sigma_s (and ``g``, if the medium has a Henyey-Greenstein phase function)
    in one pass, at about the cost of :func:`render`.

    They equal ``jax.jacfwd`` of :func:`render` with the same key (to float
    rounding), without tracing a derivative of the bounce.  ``groups > 1``
    splits each pixel's ``spp`` samples into ``groups`` disjoint sets and
    returns one estimate per set (leading axis ``groups``): independent
    renders in one program, for estimators that pair them; with the
    stratified sampler each set is stratified alone, so the sets stay
    independent.  Needs a scene with a medium and ``spp`` divisible by
    ``groups``.  ``devices`` (default: the local devices) share the paths
    (:mod:`jaxvpt.devices`; the same image to float rounding).
    """
    if scene.medium is None:
        raise ValueError("render_derivatives: the scene has no medium, so there is nothing to differentiate")
    if groups < 1 or scene.spp % groups:
        raise ValueError(f"render_derivatives: spp = {scene.spp} must be a multiple of groups = {groups}")
    return local_copy(_render_derivatives(dataclasses.replace(scene, strata_groups=groups), key, groups,
                                          spread_devices(scene, devices)))


def spread_devices(scene, devices=None) -> tuple:
    """The devices a render of ``scene`` spreads its paths over (each gets whole
    groups of thinned lanes)."""
    return path_devices(n_paths(scene), devices, multiple=4 ** len(thinning_depths(scene, n_paths(scene))))


@eqx.filter_jit
def _render_derivatives(scene, key, groups: int, devices: tuple):
    hw = scene.width * scene.height
    per_group = scene.spp // groups
    quantities = 4 if anisotropic(scene) else 3  # image, dI/dsigma_t, dI/dlog sigma_s (, dI/dg)

    def sums(start, count, scene, key):
        seeds = path_seeds(scene, key)
        local = dataclasses.replace(scene, chunk=min(scene.chunk, count))  # chunks of this range
        start = jnp.asarray(start).astype(jnp.uint32)

        def body(i, acc):
            p, valid, pixel, o, d = chunk_paths(local, seeds, start + (i * local.chunk).astype(jnp.uint32))
            g = derivatives_mod.stack(trace(local, o, d, seeds[1:], p, derivatives=True))
            seg = pixel + hw * (p // jnp.uint32(hw) // jnp.uint32(per_group)).astype(jnp.int32)
            valid = valid & (p < start + jnp.uint32(count))
            return acc + jax.ops.segment_sum(jnp.where(valid[:, None], g, 0.0), seg, num_segments=groups * hw)

        zero = jnp.zeros((groups * hw, 3 * quantities), scene.camera.eye.dtype)
        return jax.lax.fori_loop(0, -(-count // local.chunk), body, zero)

    s = spread(sums, devices, n_paths(scene), scene, key) / per_group
    s = s.reshape(groups, scene.height, scene.width, quantities, 3)
    out = Derivatives(*(s[..., q, :] for q in range(quantities)))  # (quantity, channel) per pixel
    return jax.tree.map(lambda x: x[0], out) if groups == 1 else out
