"""Host-driven rendering with a progress bar: chunk groups, each one program over the devices."""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp

from ..runtime.devices import local_copy, path_devices, replicated, spread
from . import tallies
from .accumulate import chunk_size, n_chunks, n_paths, path_seeds, range_sums
from .images import RenderStats, configure, finish_stats


def group_sums(scene, seeds, first, count: int, devices: tuple):
    """Sums over the paths of ``count`` consecutive chunks from chunk ``first``, shared by
    ``devices`` (each takes an equal range of them; their sums add up)."""
    size = chunk_size(scene)
    paths = min(count * size, n_paths(scene))  # the last group may be short of whole chunks

    def sums(start, n, scene, seeds, first):
        return range_sums(first * jnp.uint32(size) + start, n, scene, seeds, tallies.radiance,
                          tallies.radiance_zero(scene))

    return spread(sums, devices, paths, scene, seeds, first)


_group_jit = eqx.filter_jit(group_sums, donate="none")


def render_progressive(scene, *, key, spp=None, max_depth=None, estimator=None, progress=True,
                       callback=None, group: int = 8, devices=None) -> RenderStats:
    """Host-driven render with a progress bar, spread over ``devices``.

    Chunks are dispatched in groups of ``group``; each group is one program whose
    paths ``devices`` (default: every device, in every process of a distributed
    run) share (:mod:`jaxvpt.runtime.devices`).  Gives :func:`render`'s image for the
    same key (same paths, same random numbers; sums may differ in the last float
    bits).  ``callback(done, total, s, s2)`` is called after every group with the
    running per-pixel sums.
    """
    scene = configure(scene, spp, max_depth, estimator)
    seeds = path_seeds(scene, key)
    hw = scene.width * scene.height
    n, size = n_chunks(scene), chunk_size(scene)
    group = max(1, min(group, n))
    starts = list(range(0, n, group))
    counts = sorted({min(group, n - a) for a in starts})
    pool = tuple(jax.devices() if devices is None else devices)
    # each group size's devices: the most of the pool that split its paths evenly
    use = {c: path_devices(min(c * size, n_paths(scene)), pool) for c in counts}
    t0 = time.perf_counter()
    put = {c: (jax.device_put((scene, seeds), replicated(use[c]))) for c in counts}
    compiled = {c: _group_jit.lower(*put[c], jnp.uint32(0), c, use[c]).compile() for c in counts}
    t1 = time.perf_counter()
    bar = None
    if progress and jax.process_index() == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, unit="chunk", desc=f"{scene.width}x{scene.height} {scene.spp}spp", leave=False)
    s = jnp.zeros((hw, 3), scene.camera.eye.dtype)
    s2 = jnp.zeros_like(s)
    pending = []
    try:
        for j, a in enumerate(starts):
            c = min(group, n - a)
            pending.append((c, compiled[c](*put[c], jnp.uint32(a), c, use[c])))
            # keep the devices busy: wait only for the group before this one
            while len(pending) > 1 or (j == len(starts) - 1 and pending):
                done, (x, y) = pending.pop(0)
                x, y = local_copy((x, y))
                s, s2 = s + jax.device_put(x, s.devices().pop()), s2 + jax.device_put(y, s.devices().pop())
                if bar is not None:
                    bar.update(done)
                if callback is not None:
                    callback(done, n, s, s2)
    finally:
        if bar is not None:
            bar.close()
    out = finish_stats(scene, s, s2)
    jax.block_until_ready(out)
    return out._replace(compile_s=t1 - t0, render_s=time.perf_counter() - t1)
