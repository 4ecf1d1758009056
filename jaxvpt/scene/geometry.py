"""Analytic geometry: parallelogram quads, yawed boxes, axis-aligned slabs.

Rays are ``(origin, direction)`` pairs of :class:`~jaxvpt.numerics.vec.V3`; ``t`` is
measured in multiples of the direction (unit directions: distances).
Primitives are stacked per type (``Quads``, ``Boxes``) and tested with a
Python loop over the (static) primitive count, so the compiled program is
straight-line, fusible elementwise code with no gathers.

Self-intersection is avoided *without* an epsilon: a ray leaving a surface
carries the id of the primitive it leaves and ignores that primitive.  This
is exact for the primitives here: a quad is planar and a box is convex, so
a ray leaving either on the side it was hit from cannot hit it again.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..numerics.stage import stage
from ..numerics.vec import V3, dot, where

MISS = -1  # primitive id of "no primitive" (camera, medium vertices)


class Quads(eqx.Module):
    """Two-sided parallelograms ``corner + u edge1 + v edge2``, u, v in [0, 1]."""

    corner: Float[Array, "q 3"]
    edge1: Float[Array, "q 3"]
    edge2: Float[Array, "q 3"]
    albedo: Float[Array, "q 3"]

    @property
    def count(self) -> int:
        return self.corner.shape[0]


class Boxes(eqx.Module):
    """Boxes yawed about +y: local axes u = (cos a, 0, sin a), y, w = (-sin a, 0, cos a)."""

    center: Float[Array, "b 3"]
    size: Float[Array, "b 3"]  # full extents along (u, y, w)
    yaw: Float[Array, " b"]  # radians
    albedo: Float[Array, "b 3"]

    @property
    def count(self) -> int:
        return self.center.shape[0]


class AABB(eqx.Module):
    lo: Float[Array, "3"]
    hi: Float[Array, "3"]


class Hit(NamedTuple):
    t: Float[Array, "*b"]  # inf where nothing is hit
    normal: V3  # unit, facing the incoming ray
    albedo: V3
    prim: Int[Array, "*b"]  # MISS where nothing is hit
    emitted: V3  # radiance of an emitting light face (0 elsewhere)
    is_light: Bool[Array, "*b"]  # a light was hit (either side): the path ends


def _safe_recip(x):
    tiny = jnp.asarray(1e-30, jnp.result_type(x))
    return 1.0 / jnp.where(jnp.abs(x) > tiny, x, jnp.where(x >= 0, tiny, -tiny))


def quad_frame(corner, edge1, edge2):
    """Unit normal, plane offset and the dual vectors giving (u, v) of a point."""
    n = jnp.cross(edge1, edge2)
    nn = jnp.sum(n * n)
    w = n / nn
    un = n / jnp.sqrt(nn)
    return V3.of(un), jnp.dot(corner, un), V3.of(jnp.cross(edge2, w)), V3.of(jnp.cross(w, edge1))


def intersect_quad(corner, edge1, edge2, o: V3, d: V3):
    """Distance to one quad (inf on a miss) and its unit normal (constant V3)."""
    n, offset, au, av = quad_frame(corner, edge1, edge2)
    denom = dot(d, n)
    ok = denom != 0
    t = (offset - dot(o, n)) / jnp.where(ok, denom, 1.0)
    rel = o + d * t - V3.of(corner)
    u = dot(rel, au)
    v = dot(rel, av)
    hit = ok & (t > 0) & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    return jnp.where(hit, t, jnp.inf), n


def _box_local(center, yaw, v: V3, is_point: bool) -> V3:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    if is_point:
        v = v - V3.of(center)
    return V3(v.x * c + v.z * s, v.y, -v.x * s + v.z * c)


def intersect_box(center, size, yaw, o: V3, d: V3):
    """Entry distance into one yawed box (inf on a miss, or from inside).

    Returns ``(t, axis)`` with ``axis`` in {0, 1, 2} the local slab entered.
    """
    lo, ld = _box_local(center, yaw, o, True), _box_local(center, yaw, d, False)
    tnear = tfar = axis = None
    for k in range(3):
        inv = _safe_recip(ld[k])
        h = 0.5 * size[k]
        t1 = (-h - lo[k]) * inv
        t2 = (h - lo[k]) * inv
        a, b = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        if k == 0:
            tnear, tfar, axis = a, b, jnp.zeros(jnp.shape(a), jnp.int32)
        else:
            axis = jnp.where(a > tnear, k, axis)
            tnear, tfar = jnp.maximum(tnear, a), jnp.minimum(tfar, b)
    hit = (tnear <= tfar) & (tnear > 0)
    return jnp.where(hit, tnear, jnp.inf), axis


def box_normal(yaw, axis) -> V3:
    """World-space (unsigned) normal of the local slab ``axis``."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    nx = jnp.where(axis == 0, c, jnp.where(axis == 1, 0.0, -s))
    ny = jnp.where(axis == 1, 1.0, 0.0)
    nz = jnp.where(axis == 0, s, jnp.where(axis == 1, 0.0, c))
    return V3(nx, ny, nz)


def slab(box: AABB, o: V3, d: V3):
    """Parametric interval ``(t_enter, t_exit)`` of the line o + t d in an AABB.

    Empty when t_enter >= t_exit.  It does not clip to t > 0; callers clip to
    their segment.
    """
    t0 = t1 = None
    for k in range(3):
        inv = _safe_recip(d[k])
        a = (box.lo[k] - o[k]) * inv
        b = (box.hi[k] - o[k]) * inv
        lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
        t0 = lo if t0 is None else jnp.maximum(t0, lo)
        t1 = hi if t1 is None else jnp.minimum(t1, hi)
    return t0, t1


def nearest(quads: Quads, boxes: Boxes, lights, o: V3, d: V3, exclude):
    """``(t, prim)`` of the nearest primitive along the ray: distance (inf on a
    miss) and primitive id (:data:`MISS` on a miss).  ``exclude`` (int, per
    ray) is the id the ray leaves from."""
    shape = jnp.shape(d.x)
    t_best = jnp.full(shape, jnp.inf, jnp.result_type(d.x))
    prim = jnp.full(shape, MISS, jnp.int32)

    def take(t, pid):
        nonlocal t_best, prim
        closer = (t < t_best) & (exclude != pid)
        t_best = jnp.where(closer, t, t_best)
        prim = jnp.where(closer, pid, prim)

    for i in range(quads.count):
        take(intersect_quad(quads.corner[i], quads.edge1[i], quads.edge2[i], o, d)[0], i)
    for k in range(lights.count):
        take(intersect_quad(lights.corner[k], lights.edge1[k], lights.edge2[k], o, d)[0], quads.count + k)
    for j in range(boxes.count):
        take(intersect_box(boxes.center[j], boxes.size[j], boxes.yaw[j], o, d)[0], box_id(quads, lights, j))
    return t_best, prim


def box_face(center, size, yaw, p: V3):
    """Local slab (0, 1, 2) of the box face nearest to the surface point ``p``:
    the axis along which ``p`` lies farthest out relative to the half size."""
    lp = _box_local(center, yaw, p, True)
    r = [jnp.abs(lp[k]) / (0.5 * size[k]) for k in range(3)]
    axis = jnp.where(r[1] > r[0], 1, 0)
    return jnp.where(r[2] > jnp.maximum(r[0], r[1]), 2, axis).astype(jnp.int32)


def surface(quads: Quads, boxes: Boxes, lights, o: V3, d: V3, t, prim) -> Hit:
    """The hit record of primitive ``prim`` reached at ``t`` along the ray."""
    zero = jnp.zeros(jnp.shape(prim), jnp.result_type(d.x))
    nrm = alb = emitted = V3(zero, zero, zero)

    def pick(sel, n, a, e=None):
        nonlocal nrm, alb, emitted
        nrm = where(sel, n, nrm)
        alb = where(sel, a, alb)
        if e is not None:
            emitted = where(sel, e, emitted)

    for i in range(quads.count):
        pick(prim == i, quad_frame(quads.corner[i], quads.edge1[i], quads.edge2[i])[0], V3.of(quads.albedo[i]))
    black = V3(0.0, 0.0, 0.0)
    for k in range(lights.count):
        n = quad_frame(lights.corner[k], lights.edge1[k], lights.edge2[k])[0]
        front = dot(d, n) < 0
        pick(prim == quads.count + k, n, black, where(front, V3.of(lights.radiance[k]), 0.0))
    p = o + d * jnp.where(jnp.isfinite(t), t, 0.0)
    for j in range(boxes.count):
        axis = box_face(boxes.center[j], boxes.size[j], boxes.yaw[j], p)
        pick(prim == box_id(quads, lights, j), box_normal(boxes.yaw[j], axis), V3.of(boxes.albedo[j]))

    facing = jnp.where(dot(nrm, d) > 0, -1.0, 1.0).astype(zero.dtype)
    is_light = (prim >= quads.count) & (prim < quads.count + lights.count)
    return Hit(t, nrm * facing, alb, prim, emitted, is_light)


def closest_hit(quads: Quads, boxes: Boxes, lights, o: V3, d: V3, exclude, go=True) -> Hit:
    """Nearest surface along the ray: walls (quads), blocks (boxes), lights.

    Primitive ids: quads ``0..Q-1``, lights ``Q..Q+K-1``, boxes after them
    (see :func:`box_id`).  ``exclude`` (int, per ray) is the id the ray
    leaves from.  The search (:func:`nearest`) runs as its own stage
    (:func:`jaxvpt.numerics.stage.stage`, with ``go`` its always-true predicate), so
    the compiled program tests each primitive once, not once per field of
    the hit record.
    """
    t, prim = stage(go, lambda o, d, e: nearest(quads, boxes, lights, o, d, e), o, d, exclude)
    return surface(quads, boxes, lights, o, d, t, prim)


def box_id(quads: Quads, lights, j: int) -> int:
    return quads.count + lights.count + j


def occluded(quads: Quads, boxes: Boxes, lights, o: V3, d: V3, t_max, exclude, target) -> Bool[Array, "*b"]:
    """Whether any wall, block or light lies strictly between t = 0 and ``t_max``.

    ``target`` is the index of the light the shadow ray aims at; that light
    is skipped (the ray ends on it), the other lights occlude.
    """
    blocked = jnp.zeros(jnp.shape(d.x), bool)
    for i in range(quads.count):
        t, _ = intersect_quad(quads.corner[i], quads.edge1[i], quads.edge2[i], o, d)
        blocked = blocked | ((t < t_max) & (exclude != i))
    for k in range(lights.count if lights.count > 1 else 0):
        t, _ = intersect_quad(lights.corner[k], lights.edge1[k], lights.edge2[k], o, d)
        blocked = blocked | ((t < t_max) & (target != k))
    for j in range(boxes.count):
        t, _ = intersect_box(boxes.center[j], boxes.size[j], boxes.yaw[j], o, d)
        blocked = blocked | ((t < t_max) & (exclude != box_id(quads, lights, j)))
    return blocked
