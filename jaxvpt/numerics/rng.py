"""Counter-based random numbers drawn from explicit JAX keys.

A path tracer needs a handful of uniforms per path per bounce.  Drawing them
with ``jax.random.uniform`` (threefry) per bounce costs more than the whole
bounce's arithmetic on the CPU, so jaxvpt hashes counters instead: a JAX key
is turned into one 32-bit seed per (bounce, dimension) with ``jax.random``, and
each path's uniform is ``hash(seed, path_index)``.  The state is the key and
the counters; there is no global generator.  Same key, same numbers.

The hash is the 32-bit "lowbias32" integer finaliser published by C. Wellons,
applied twice with the seed mixed in between; the uniforms it gives pass the
chi-square tests of every sampler in ``tests/``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, UInt32


def _lowbias32(x: UInt32[Array, "*b"]) -> UInt32[Array, "*b"]:
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    x = x ^ (x >> 16)
    return x


def hash_bits(seed: UInt32[Array, ""], index: UInt32[Array, "*b"]) -> UInt32[Array, "*b"]:
    """32 uniform random bits from a 32-bit seed and a per-path counter."""
    return _lowbias32(_lowbias32(index ^ seed) + seed)


def hash_uniform(seed: UInt32[Array, ""], index: UInt32[Array, "*b"]) -> Float[Array, "*b"]:
    """Uniform float32 in [0, 1) from a 32-bit seed and a per-path counter."""
    # top 24 bits -> exactly representable floats in [0, 1)
    return (hash_bits(seed, index) >> 8).astype(jnp.float32) * jnp.float32(1.0 / 16777216.0)


MAX_STRATA_BITS = 16  # stratification for spp = 1, 2, 4, ..., 65536
STRATA_STREAM = 0x3C6EF372  # mixed into a dimension's seed for its per-pixel permutation
STRATA_STREAM2 = 0xA54FF53A  # ... and for the permutation's final xor


def _permute(s, h1, h2, m: int):
    """A bijection of ``[0, 2^m)`` applied to ``s``: multiply by an odd number, xorshift,
    multiply, add (parameters from the random bits ``h1``), then xor with ``h2 mod 2^m``.
    The last step makes ``permute(s)`` exactly uniform on ``[0, 2^m)`` for each
    ``s`` when ``h2`` is uniform and independent of ``h1``."""
    mask = jnp.uint32((1 << m) - 1)
    x = (s * (_lowbias32(h1 ^ jnp.uint32(0x9E3779B9)) | jnp.uint32(1))) & mask
    x = x ^ (x >> max(m // 2, 1))
    x = (x * (_lowbias32(h1 ^ jnp.uint32(0x85EBCA6B)) | jnp.uint32(1)) + h1) & mask
    return (x ^ h2) & mask


def can_stratify(spp: int) -> bool:
    """Static: whether :func:`stratified_uniforms` supports ``spp`` (a power of two up to 2^16)."""
    return spp & (spp - 1) == 0 and spp.bit_length() - 1 <= MAX_STRATA_BITS


def stratified_uniforms(seed_row: UInt32[Array, " d"], index: UInt32[Array, "*b"], pixels: int,
                        spp: int, groups: int = 1) -> Float[Array, "d *b"]:
    """Like :func:`uniforms`, but each pixel's ``spp`` paths (counter ``index``:
    pixel ``index % pixels``, sample ``index // pixels``) are a Latin hypercube
    in every dimension: dimension ``i`` puts sample ``s`` in stratum
    ``permute_i(s)`` of ``spp`` equal strata, with a random bijection per pixel
    and dimension, and jitters it inside with the path's own hash.

    Every path alone is still uniform on the unit cube (its strata are uniform
    and independent across dimensions, its jitter uniform), so every estimator
    stays unbiased; a pixel's samples cover each axis evenly.  ``groups``
    splits a pixel's samples into that many consecutive sets, each its own
    Latin hypercube with its own bijections, so the sets are independent
    estimates.  ``spp / groups`` must be a power of two up to 2^16
    (:func:`can_stratify`); 24-bit fixed point, so no value reaches 1.
    """
    per = spp // groups
    m = per.bit_length() - 1
    assert per * groups == spp and per == 1 << m and m <= MAX_STRATA_BITS, (spp, groups)
    s = index // jnp.uint32(pixels)
    cell = index % jnp.uint32(pixels)  # the pixel, and for groups > 1 its set of samples
    if groups > 1:
        cell = cell + jnp.uint32(pixels) * (s // jnp.uint32(per))
        s = s % jnp.uint32(per)
    rows = []
    for i in range(seed_row.shape[0]):
        h1 = hash_bits(seed_row[i] ^ jnp.uint32(STRATA_STREAM), cell)
        h2 = hash_bits(seed_row[i] ^ jnp.uint32(STRATA_STREAM2), cell)
        stratum = _permute(s, h1, h2, m)
        jitter = hash_bits(seed_row[i], index) >> (8 + m)
        bits = (stratum << (24 - m)) | jitter
        rows.append(bits.astype(jnp.float32) * jnp.float32(1.0 / 16777216.0))
    return jnp.stack(rows)


def seeds(key: jax.Array, shape: tuple[int, ...]) -> UInt32[Array, "..."]:
    """Independent 32-bit seeds, one per entry of ``shape``, from a JAX key."""
    return jax.random.bits(key, shape, dtype=jnp.uint32)


def uniforms(seed_row: UInt32[Array, " d"], index: UInt32[Array, "*b"]) -> Float[Array, "d *b"]:
    """``d`` uniforms per path: row ``i`` uses seed ``seed_row[i]``."""
    return jnp.stack([hash_uniform(seed_row[i], index) for i in range(seed_row.shape[0])])
