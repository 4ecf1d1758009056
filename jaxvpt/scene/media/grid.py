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


def corner_table(values):
    """Per cell between voxel centres ``(max(nz - 1, 1), max(ny - 1, 1), max(nx - 1, 1), 8)``, the
    values at its 8 corners (z, y, x bits, x fastest): a trilinear lookup is then one gather of
    8 contiguous values instead of 8 scattered ones (2x faster in a tracking loop)."""
    def corners(n, upper):
        return np.minimum(np.arange(max(n - 1, 1)) + upper, n - 1)
    nz, ny, nx = values.shape
    parts = [values[corners(nz, a)][:, corners(ny, b)][:, :, corners(nx, c)]
             for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    return jnp.stack(parts, -1)


def _cell(shape: tuple, box_min, box_max, x, y, z):
    """The lower corner voxel ``(iz, iy, ix)`` of the cell between voxel centres that holds
    ``(x, y, z)`` and the upper corners' weights ``(wz, wy, wx)``."""
    nz, ny, nx = shape
    fx, fy, fz = ((c - lo) / (hi - lo) for c, lo, hi in zip((x, y, z), box_min, box_max))
    ix, _, wx = _corners(voxel_coordinates(fx, nx), nx)
    iy, _, wy = _corners(voxel_coordinates(fy, ny), ny)
    iz, _, wz = _corners(voxel_coordinates(fz, nz), nz)
    return (iz, iy, ix), (wz, wy, wx)


def lookup(table, shape: tuple, box_min, box_max, x, y, z):
    """:func:`density` from a grid's :func:`corner_table` (``shape``: the grid's ``(nz, ny, nx)``)."""
    (iz, iy, ix), (wz, wy, wx) = _cell(shape, box_min, box_max, x, y, z)
    v = table[iz, iy, ix]  # (..., 8)
    c = v[..., 0::2] * (1 - wx[..., None]) + v[..., 1::2] * wx[..., None]
    c = c[..., 0::2] * (1 - wy[..., None]) + c[..., 1::2] * wy[..., None]
    return c[..., 0] * (1 - wz) + c[..., 1] * wz


def corner_cell(shape: tuple, box_min, box_max, x, y, z):
    """The row of the grid's :func:`corner_table` that a trilinear lookup at ``(x, y, z)``
    reads (flat index into its first three axes, ``(...,)``) and the upper corners' weights
    ``(wz, wy, wx)`` (:func:`corner_weights` makes the row's 8 weights: ``sum(w *
    table.reshape(-1, 8)[cell], -1)`` is :func:`density`): a derivative scatters one row of 8
    per lookup instead of 8 voxels."""
    nz, ny, nx = shape
    (iz, iy, ix), upper = _cell(shape, box_min, box_max, x, y, z)
    return (iz * max(ny - 1, 1) + iy) * max(nx - 1, 1) + ix, upper


def corner_weights(wz, wy, wx):
    """The 8 trilinear weights ``(..., 8)`` of a :func:`corner_table` row, in its order."""
    w = [(wz if a else 1 - wz) * (wy if b else 1 - wy) * (wx if c else 1 - wx)
         for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    return jnp.stack(w, -1)


def density(values, box_min, box_max, x, y, z):
    """The trilinear density at points ``(x, y, z)`` (any matching shapes) in the box
    ``box_min``..``box_max`` (3-sequences), clamped beyond the outermost cell centres."""
    return lookup(corner_table(values), values.shape, box_min, box_max, x, y, z)


def resample(values, shape: tuple):
    """The trilinear density of ``values`` at the voxel centres of a ``shape`` grid over the
    same box (coarse to fine: the coarse grid's field, as the renderer sees it)."""
    axes = [(jnp.arange(n, dtype=values.dtype) + 0.5) / n for n in shape]
    z, y, x = jnp.meshgrid(*axes, indexing="ij")
    return density(values, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), x, y, z)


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
