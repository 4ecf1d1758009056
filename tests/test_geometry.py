"""Analytic intersection against trimesh's ray-mesh intersection of the export."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load

from jaxvpt import io
from jaxvpt.numerics.vec import V3
from jaxvpt.scene import geometry
from jaxvpt.scene.validate import inside_box


@pytest.fixture(scope="module")
def scene():
    return load("cornell_fog")


@eqx.filter_jit
def _closest(scene, o, d, exclude):
    """The nearest hits of rays ``o, d`` (``(n, 3)`` arrays), compiled once per ray count."""
    return geometry.closest_hit(scene.quads, scene.boxes, scene.lights, V3.of(o.T), V3.of(d.T), exclude)


def _rays(n, seed):
    """Origins in and around the room (outside the solid blocks), uniform directions."""
    rng = np.random.default_rng(seed)
    sc = load("cornell_fog")
    o = rng.uniform([-50, -50, -300], [600, 600, 600], size=(2 * n, 3))
    inside = np.zeros(len(o), bool)
    centers, sizes, yaws = (np.asarray(a) for a in (sc.boxes.center, sc.boxes.size, sc.boxes.yaw))
    for j in range(sc.boxes.count):
        inside |= [inside_box(p, centers[j], sizes[j], float(yaws[j])) for p in o]
    o = o[~inside][:n]
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def test_closest_hit_matches_trimesh(scene):
    mesh = io.scene_mesh(scene)
    o, d = _rays(4000, 1)
    hit = _closest(scene, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), jnp.full(len(o), geometry.MISS))
    t = np.asarray(hit.t, np.float64)

    locs, ray_idx, _ = mesh.ray.intersects_location(o, d, multiple_hits=True)
    t_ref = np.full(len(o), np.inf)
    dist = np.einsum("ij,ij->i", locs - o[ray_idx], d[ray_idx])
    np.minimum.at(t_ref, ray_idx, np.where(dist > 0, dist, np.inf))

    ours, theirs = np.isfinite(t), np.isfinite(t_ref)
    disagree = ours != theirs
    # rays may legitimately differ only where they graze an edge (float rounding)
    assert disagree.sum() <= 2, f"{disagree.sum()} hit/miss disagreements"
    both = ours & theirs
    assert both.sum() > 1500 and (~ours & ~theirs).sum() > 500  # both cases well represented
    rel = np.abs(t[both] - t_ref[both]) / np.maximum(t_ref[both], 1.0)
    assert np.quantile(rel, 0.999) < 1e-4 and rel.max() < 1e-2


def test_occlusion_matches_closest_hit(scene):
    o, d = _rays(4000, 2)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    excl = jnp.full(o.shape[0], geometry.MISS)
    hit = _closest(scene, o, d, excl)
    tmax = jnp.asarray(np.random.default_rng(3).uniform(1, 1500, len(o)), jnp.float32)
    blocked = jax.jit(lambda o, d: geometry.occluded(scene.quads, scene.boxes, scene.lights, V3.of(o.T), V3.of(d.T),
                                                     tmax, excl, jnp.zeros(len(o), jnp.int32)))(o, d)
    # closest hits that are not the light and nearer than tmax are exactly the blockers
    expect = (hit.t < tmax) & ~hit.is_light
    # a ray whose nearest hit is the light can still be blocked behind it
    mismatch = np.asarray(blocked != expect) & ~np.asarray(hit.is_light)
    assert mismatch.sum() == 0


def test_exclusion_leaves_surface_without_epsilon(scene):
    # rays leaving points on the floor upward never re-hit the floor
    rng = np.random.default_rng(4)
    n = 4000  # (the ray count of the other tests: one compiled search)
    p = np.stack([rng.uniform(0, 556, n), np.zeros(n), rng.uniform(0, 559.2, n)], 1)
    d = rng.normal(size=(n, 3))
    d[:, 1] = np.abs(d[:, 1])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit = _closest(scene, jnp.asarray(p, jnp.float32), jnp.asarray(d, jnp.float32), jnp.zeros(n, jnp.int32))
    assert not np.any(np.asarray(hit.prim) == 0)
    assert np.all(np.isfinite(np.asarray(hit.t)) | (d[:, 2] < 0))  # only the open front lets rays out


def test_box_normal_is_unit_and_facing(scene):
    o, d = _rays(4000, 5)
    hit = _closest(scene, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), jnp.full(len(o), geometry.MISS))
    n = np.asarray(hit.normal.stack(axis=-1))
    ok = np.isfinite(np.asarray(hit.t))
    assert np.allclose(np.linalg.norm(n[ok], axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", n[ok], d[ok]) <= 1e-6)
