"""A density grid: trilinear lookup and the majorants that bound it.

The grid is an array ``(nz, ny, nx)`` spanning the medium box, with values at
cell centres: the centre of cell ``i`` along an axis is at ``(i + 0.5) / n`` of
the box (Mitsuba 3's ``gridvolume`` convention, arrays indexed ``[z, y, x]``).
Between centres the density is trilinear; beyond the outermost centres it is
clamped to the face's values.

A majorant grid ``(mz, my, mx)`` splits the box into equal cells and holds, per
cell, the largest voxel value that the trilinear lookup can reach anywhere in
it: the maximum over the voxels whose centres lie within one voxel of the
cell.  The trilinear value is a convex combination of those voxels, so it never
exceeds the majorant (delta and ratio tracking need a bound, not a tight one).
The maximum is separable, so it is three gathers with static index tables.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

MARGIN = 1e-3  # voxels: a point that float32 rounding puts just outside its majorant cell is still bounded


def voxel_coordinates(u, n: int):
    """The continuous voxel coordinate of the box fraction ``u`` along an axis of ``n``
    voxels (voxel ``i``'s centre at ``i``), clamped to the outermost centres."""
    return jnp.clip(u * n - 0.5, 0.0, n - 1.0)


def _corners(v, n: int):
    """The two voxel indices that bracket ``v`` and the weight of the upper one."""
    i0 = jnp.clip(jnp.floor(v), 0, max(n - 2, 0)).astype(jnp.int32)
    w = jnp.clip(v - i0.astype(v.dtype), 0.0, 1.0) if n > 1 else jnp.zeros_like(v)
    return i0, jnp.minimum(i0 + 1, n - 1), w


def density(values, box_min, box_max, x, y, z):
    """The trilinear density at points ``(x, y, z)`` (any matching shapes) in the box
    ``box_min``..``box_max`` (3-sequences), clamped beyond the outermost cell centres."""
    nz, ny, nx = values.shape
    fx, fy, fz = ((c - lo) / (hi - lo) for c, lo, hi in zip((x, y, z), box_min, box_max))
    ix0, ix1, wx = _corners(voxel_coordinates(fx, nx), nx)
    iy0, iy1, wy = _corners(voxel_coordinates(fy, ny), ny)
    iz0, iz1, wz = _corners(voxel_coordinates(fz, nz), nz)

    def at(iz, iy, ix):
        return values[iz, iy, ix]

    c00 = at(iz0, iy0, ix0) * (1 - wx) + at(iz0, iy0, ix1) * wx
    c01 = at(iz0, iy1, ix0) * (1 - wx) + at(iz0, iy1, ix1) * wx
    c10 = at(iz1, iy0, ix0) * (1 - wx) + at(iz1, iy0, ix1) * wx
    c11 = at(iz1, iy1, ix0) * (1 - wx) + at(iz1, iy1, ix1) * wx
    return (c00 * (1 - wy) + c01 * wy) * (1 - wz) + (c10 * (1 - wy) + c11 * wy) * wz


def footprint(n: int, m: int) -> np.ndarray:
    """``(m, w)`` voxel indices along an axis of ``n`` voxels whose trilinear weights can be
    non-zero somewhere in each of ``m`` equal majorant cells (rows padded by repeating their
    first index: a maximum is unchanged by repeats)."""
    rows = []
    for j in range(m):
        lo = np.floor(j / m * n - 0.5 - MARGIN)
        hi = np.floor((j + 1) / m * n - 0.5 + MARGIN) + 1
        rows.append(np.arange(int(np.clip(lo, 0, n - 1)), int(np.clip(hi, 0, n - 1)) + 1))
    w = max(len(r) for r in rows)
    return np.stack([np.concatenate([r, np.full(w - len(r), r[0])]) for r in rows])


def majorant_grid(values, shape: tuple):
    """Per cell of a ``shape = (mz, my, mx)`` split of the box, an upper bound of the
    trilinear density anywhere in it (see the module docstring)."""
    out = values
    for axis, m in enumerate(shape):
        idx = footprint(values.shape[axis], m)  # (m, w), static
        out = jnp.max(jnp.take(out, jnp.asarray(idx), axis=axis), axis=axis + 1)
    return out
