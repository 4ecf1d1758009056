"""Tallies: what one chunk of paths adds to a render's per-pixel sums
(:func:`.accumulate.range_sums`)."""

from __future__ import annotations

import jax.numpy as jnp

from ..transport import derivatives
from ..walks import trace
from .accumulate import Chunk, per_pixel


def pixels_of(scene) -> int:
    return scene.width * scene.height


def radiance(scene, seeds, c: Chunk):
    """The sum and the sum of squares of the radiance per pixel, ``(H*W, 3)`` each."""
    r = trace(scene, c.origin, c.direction, seeds[1:], c.p)
    r = jnp.where(c.valid[:, None], r.stack(axis=-1), 0.0)
    return per_pixel(r, c, pixels_of(scene)), per_pixel(r * r, c, pixels_of(scene))


def radiance_zero(scene):
    zero = jnp.zeros((pixels_of(scene), 3), scene.camera.eye.dtype)
    return zero, zero


def with_derivatives(groups: int, per_group: int):
    """The tally of the radiance and its one-pass derivatives (:mod:`jaxvpt.transport.derivatives`),
    per pixel of each of ``groups`` sets of ``per_group`` samples: ``(groups * H*W, 3 q)``."""

    def tally(scene, seeds, c: Chunk):
        hw = pixels_of(scene)
        g = derivatives.stack(trace(scene, c.origin, c.direction, seeds[1:], c.p, derivatives=True))
        group = (c.p // jnp.uint32(hw) // jnp.uint32(per_group)).astype(jnp.int32)
        return per_pixel(jnp.where(c.valid[:, None], g, 0.0), c, groups * hw, segment=c.pixel + hw * group)

    return tally


def depths(scene, seeds, c: Chunk):
    """Per depth ``(max_depth, H*W, 3)``: the sums of the radiance truncated at that depth,
    and of its difference from the full estimate (and that difference squared)."""
    per = trace(scene, c.origin, c.direction, seeds[1:], c.p, record=True).stack(axis=-1)  # (steps, chunk, 3)
    per = jnp.where(c.valid[None, :, None], per, 0.0)
    diff = per - per[-1][None]  # truncated minus full: small variance (same paths)
    hw = pixels_of(scene)
    return per_pixel(per, c, hw), per_pixel(diff, c, hw), per_pixel(diff * diff, c, hw)
