"""One-sided quad area lights and their sampling for next-event estimation.

Light ``k`` is the parallelogram ``corner + u edge1 + v edge2`` emitting
constant RGB ``radiance`` from the side its normal ``edge1 x edge2`` points
to; its back side is black and its reflectance is 0 (paths end on it).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..numerics.sampling import sample_parallelogram
from ..numerics.vec import V3, dot, where


class QuadLights(eqx.Module):
    corner: Float[Array, "k 3"]
    edge1: Float[Array, "k 3"]
    edge2: Float[Array, "k 3"]
    radiance: Float[Array, "k 3"]

    @property
    def count(self) -> int:
        return self.corner.shape[0]

    def normal(self, k: int) -> V3:
        n = jnp.cross(self.edge1[k], self.edge2[k])
        return V3.of(n / jnp.sqrt(jnp.sum(n * n)))


def exposed(scene):
    """``scene`` with every light's radiance times the camera's exposure (a camera
    without one, the default, leaves the scene as it is: no multiply is traced)."""
    exposure = scene.camera.exposure
    if exposure is None:
        return scene
    return eqx.tree_at(lambda s: s.lights.radiance, scene, scene.lights.radiance * exposure)


class LightPoint(NamedTuple):
    """A point sampled on the lights, independent of any shading point."""

    point: V3
    normal: V3  # the emitting side
    radiance: V3
    pdf: Float[Array, "*b"]  # per unit area, including the 1/K light pick
    pick: Int[Array, "*b"]  # index of the light


def sample_light_point(lights: QuadLights, u1, u2) -> LightPoint:
    """A light picked uniformly among the K and a point uniform on it.

    ``u1`` picks the light (``floor(u1 K)``) and is then rescaled to [0, 1)
    for the position, so no extra dimension is used; with one light this is
    the identity.
    """
    K = lights.count
    if K == 1:
        y, pdf = sample_parallelogram(lights.corner[0], lights.edge1[0], lights.edge2[0], u1, u2)
        return LightPoint(y, lights.normal(0), V3.of(lights.radiance[0]), pdf, jnp.zeros(jnp.shape(u1), jnp.int32))
    fpick = jnp.minimum(jnp.floor(u1 * K), K - 1)
    u1 = u1 * K - fpick
    pick = fpick.astype(jnp.int32)
    y = n = rad = pdf = None
    for k in range(K):
        yk, pk = sample_parallelogram(lights.corner[k], lights.edge1[k], lights.edge2[k], u1, u2)
        nk, rk = lights.normal(k), V3.of(lights.radiance[k])
        if k == 0:
            y, pdf, n, rad = yk, pk, nk, rk
        else:
            sel = pick == k
            y, n, rad = where(sel, yk, y), where(sel, nk, n), where(sel, rk, rad)
            pdf = jnp.where(sel, pk, pdf)
    return LightPoint(y, n, rad, pdf / K, pick)


def connect(x: V3, lp: LightPoint):
    """``(wi, dist, geom)`` from ``x`` to the light point: unit direction, distance,
    ``cos_light / dist^2 / pdf_area`` (0 when ``x`` is behind the light)."""
    w = lp.point - x
    r2 = dot(w, w)
    ok = r2 > 0
    r2s = jnp.where(ok, r2, 1.0)
    dist = jnp.sqrt(r2s)
    wi = w / dist
    cos_l = -dot(wi, lp.normal)
    geom = jnp.where(ok & (cos_l > 0), cos_l / (r2s * lp.pdf), 0.0)
    return wi, dist, geom


def area_pdf(lights: QuadLights, pick):
    """Per-unit-area density with which :func:`sample_light_point` picks a point
    on light ``pick`` (traced int array): ``1 / (K area_pick)``."""
    K = lights.count
    n = jnp.cross(lights.edge1, lights.edge2)
    pdf = 1.0 / (K * jnp.sqrt(jnp.sum(n * n, axis=-1)))  # (K,)
    if K == 1:
        return jnp.full(jnp.shape(pick), pdf[0])
    return pdf[jnp.clip(pick, 0, K - 1)]


def front_segment(lp: LightPoint, o: V3, d: V3, a, b):
    """Clip the ray segment ``[a, b]`` to the side of the light's plane it emits to.

    Points behind a one-sided light receive nothing from it.  Returns
    ``(a', b')``; the clipped segment is empty where ``b' <= a'``.
    """
    h0 = dot(lp.normal, o - lp.point)  # height of the ray origin above the plane
    nd = dot(lp.normal, d)
    nd_safe = jnp.where(nd == 0, 1.0, nd)
    t_cross = -h0 / nd_safe
    a2 = jnp.where(nd > 0, jnp.maximum(a, t_cross), a)
    b2 = jnp.where(nd < 0, jnp.minimum(b, t_cross), b)
    b2 = jnp.where((nd == 0) & (h0 <= 0), a2, b2)
    return a2, b2
