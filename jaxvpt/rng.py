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


def hash_uniform(seed: UInt32[Array, ""], index: UInt32[Array, "*b"]) -> Float[Array, "*b"]:
    """Uniform float32 in [0, 1) from a 32-bit seed and a per-path counter."""
    h = _lowbias32(_lowbias32(index ^ seed) + seed)
    # top 24 bits -> exactly representable floats in [0, 1)
    return (h >> 8).astype(jnp.float32) * jnp.float32(1.0 / 16777216.0)


def seeds(key: jax.Array, shape: tuple[int, ...]) -> UInt32[Array, "..."]:
    """Independent 32-bit seeds, one per entry of ``shape``, from a JAX key."""
    return jax.random.bits(key, shape, dtype=jnp.uint32)


def uniforms(seed_row: UInt32[Array, " d"], index: UInt32[Array, "*b"]) -> Float[Array, "d *b"]:
    """``d`` uniforms per path: row ``i`` uses seed ``seed_row[i]``."""
    return jnp.stack([hash_uniform(seed_row[i], index) for i in range(seed_row.shape[0])])
