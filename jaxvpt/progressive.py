"""Host-driven rendering with a progress bar, spread over the local devices."""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp

from .render import RenderStats, configure, finish_stats, path_seeds, chunk_size, chunk_sums, n_chunks


def group_sums(scene, seeds, first, count: int):
    """Sums over ``count`` consecutive chunks starting at chunk ``first``."""
    hw = scene.width * scene.height
    dtype = scene.camera.eye.dtype

    def body(i, acc):
        a, b = chunk_sums(scene, seeds, ((first + i) * chunk_size(scene)).astype(jnp.uint32))
        return acc[0] + a, acc[1] + b

    zero = jnp.zeros((hw, 3), dtype)
    return jax.lax.fori_loop(0, count, body, (zero, zero))


_group_jit = eqx.filter_jit(group_sums, donate="none")


def render_progressive(scene, *, key, spp=None, max_depth=None, estimator=None, progress=True,
                       callback=None, group: int = 8, devices=None) -> RenderStats:
    """Host-driven render with a progress bar, spread over all local devices.

    Chunks are dispatched in groups of ``group`` (one jitted call each),
    round-robin over ``devices`` (default: ``jax.local_devices()``; on the
    CPU see the README for using both cores).  Gives the same image as
    :func:`render` for the same key (same paths, same random numbers; sums
    may differ in the last float bits).  ``callback(done, total, s, s2)`` is
    called after every group with the running per-pixel sums.
    """
    scene = configure(scene, spp, max_depth, estimator)
    seeds = path_seeds(scene, key)
    hw = scene.width * scene.height
    dtype = scene.camera.eye.dtype
    n = n_chunks(scene)
    group = max(1, min(group, n))
    devices = list(devices or jax.local_devices())
    starts = list(range(0, n, group))
    t0 = time.perf_counter()
    per_dev = [(jax.device_put(scene, d), jax.device_put(seeds, d)) for d in devices]
    compiled = {  # one executable per (device, group size)
        (i, cnt): _group_jit.lower(sc, se, jax.device_put(jnp.uint32(0), devices[i]), cnt).compile()
        for i, (sc, se) in enumerate(per_dev)
        for cnt in sorted({min(group, n - a) for a in starts})
    }
    t1 = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, unit="chunk", desc=f"{scene.width}x{scene.height} {scene.spp}spp", leave=False)
    s = jnp.zeros((hw, 3), dtype)
    s2 = jnp.zeros((hw, 3), dtype)
    pending = []
    try:
        for j, a in enumerate(starts):
            cnt = min(group, n - a)
            sc, se = per_dev[j % len(devices)]
            dev = devices[j % len(devices)]
            run = compiled[(j % len(devices), cnt)]
            pending.append((cnt, run(sc, se, jax.device_put(jnp.uint32(a), dev), cnt)))
            # keep every device busy: wait only for the oldest group
            while len(pending) > len(devices) or (j == len(starts) - 1 and pending):
                done, (x, y) = pending.pop(0)
                s, s2 = s + jax.device_put(x, devices[0]), s2 + jax.device_put(y, devices[0])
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
