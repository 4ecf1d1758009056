"""Density grids: the trilinear lookup's convention (Mitsuba 3's gridvolume) and majorants
that bound it everywhere."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvpt.scene.media import grid

BOX_MIN, BOX_MAX = (-10.0, 0.0, 5.0), (30.0, 20.0, 13.0)


def _points(rng, n, margin=0.0):
    lo, hi = np.array(BOX_MIN) - margin, np.array(BOX_MAX) + margin
    return [jnp.asarray(c, jnp.float32) for c in (lo + (hi - lo) * rng.random((n, 3))).T]


def _centre(i, n, axis):
    return BOX_MIN[axis] + (i + 0.5) / n * (BOX_MAX[axis] - BOX_MIN[axis])


def test_cell_centres_hold_the_voxel_values_indexed_z_y_x():
    rng = np.random.default_rng(0)
    values = jnp.asarray(rng.random((3, 4, 5)), jnp.float32)
    iz, iy, ix = np.meshgrid(np.arange(3), np.arange(4), np.arange(5), indexing="ij")
    got = grid.density(values, BOX_MIN, BOX_MAX, jnp.asarray(_centre(ix, 5, 0), jnp.float32),
                       jnp.asarray(_centre(iy, 4, 1), jnp.float32), jnp.asarray(_centre(iz, 3, 2), jnp.float32))
    np.testing.assert_allclose(np.asarray(got), np.asarray(values), rtol=1e-5)


def test_trilinear_between_centres_and_clamped_beyond_them():
    """A linear field sampled at the centres is reproduced exactly between them; beyond the
    outermost centres (and outside the box) the lookup holds the face's value."""
    n = (4, 6, 8)  # z, y, x
    a = np.array([0.3, -0.2, 0.5])  # slope per unit x, y, z
    cz, cy, cx = (np.array([_centre(i, n[k], 2 - k) for i in range(n[k])]) for k in range(3))
    Z, Y, X = np.meshgrid(cz, cy, cx, indexing="ij")
    values = jnp.asarray(10.0 + a[0] * X + a[1] * Y + a[2] * Z, jnp.float32)
    x, y, z = _points(np.random.default_rng(1), 2000, margin=3.0)
    got = np.asarray(grid.density(values, BOX_MIN, BOX_MAX, x, y, z))
    xc, yc, zc = (np.clip(np.asarray(c), cc[0], cc[-1]) for c, cc in ((x, cx), (y, cy), (z, cz)))
    np.testing.assert_allclose(got, 10.0 + a[0] * xc + a[1] * yc + a[2] * zc, rtol=2e-5)


@pytest.mark.parametrize("shape,majorants", [((16, 16, 16), (4, 4, 4)), ((5, 7, 3), (3, 2, 5)),
                                             ((1, 1, 1), (2, 3, 1)), ((8, 8, 8), (16, 16, 16))])
def test_majorants_bound_the_density_everywhere(shape, majorants):
    """At many random points (box faces and cell boundaries included) the trilinear density
    is at most its majorant cell's value, for grids finer and coarser than the majorant grid,
    one voxel of 1000 times its neighbours included; the majorant is attained (tight at
    voxel resolution) where a cell contains a voxel centre."""
    rng = np.random.default_rng(2)
    values = rng.random(shape).astype(np.float32)
    values[tuple(s // 2 for s in shape)] = 1000.0
    values = jnp.asarray(values)
    maj = np.asarray(grid.majorant_grid(values, majorants))
    assert maj.shape == majorants
    x, y, z = _points(rng, 20000)
    # points on the majorant cells' boundaries, where rounding decides the cell
    edges = [BOX_MIN[k] + (BOX_MAX[k] - BOX_MIN[k]) * rng.integers(0, m + 1, 20000) / m
             for k, m in zip((0, 1, 2), majorants[::-1])]
    pick = rng.random((3, 20000)) < 0.3
    x, y, z = (jnp.where(p, jnp.asarray(e, jnp.float32), c) for p, e, c in zip(pick, edges, (x, y, z)))
    rho = np.asarray(grid.density(values, BOX_MIN, BOX_MAX, x, y, z))
    cell = [np.clip(np.floor((np.asarray(c) - lo) / (hi - lo) * m).astype(int), 0, m - 1)
            for c, lo, hi, m in zip((z, y, x), BOX_MIN[::-1], BOX_MAX[::-1], majorants)]
    for side in (0, -1):  # a boundary point belongs to both cells: each must bound it
        c = [np.clip(ci - (side and 1) * (np.isclose(np.asarray(v), lo + (hi - lo) * ci / m)), 0, m - 1)
             for ci, v, lo, hi, m in zip(cell, (z, y, x), BOX_MIN[::-1], BOX_MAX[::-1], majorants)]
        assert np.all(rho <= maj[c[0], c[1], c[2]] * (1 + 1e-6)), np.max(rho - maj[c[0], c[1], c[2]])
    assert maj.max() == 1000.0 and maj.min() >= float(values.min())


def test_a_constant_grid_has_the_constant_as_density_and_majorant():
    values = jnp.full((3, 2, 4), 0.25, jnp.float32)
    x, y, z = _points(np.random.default_rng(3), 100, margin=1.0)
    np.testing.assert_allclose(np.asarray(grid.density(values, BOX_MIN, BOX_MAX, x, y, z)), 0.25, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(grid.majorant_grid(values, (2, 2, 2))), 0.25)


def test_density_differentiates_in_every_voxel_and_point():
    """Reverse mode in the voxel values (the trilinear weights, summing to 1) and forward
    mode in the point are finite; at a cell centre only that voxel has weight."""
    values = jnp.asarray(np.random.default_rng(4).random((4, 4, 4)), jnp.float32)
    p = [jnp.float32(_centre(1, 4, k)) for k in range(3)]
    g = jax.grad(lambda v: grid.density(v, BOX_MIN, BOX_MAX, *p))(values)
    expected = np.zeros((4, 4, 4))
    expected[1, 1, 1] = 1.0
    np.testing.assert_allclose(np.asarray(g), expected, atol=1e-6)
    q = [jnp.float32(c + 0.37) for c in p]
    g = jax.grad(lambda v: grid.density(v, BOX_MIN, BOX_MAX, *q))(values)
    assert np.isclose(float(g.sum()), 1.0, rtol=1e-5) and np.count_nonzero(np.asarray(g)) == 8
    dx = jax.jacfwd(lambda x: grid.density(values, BOX_MIN, BOX_MAX, x, q[1], q[2]))(q[0])
    assert np.isfinite(float(dx))
