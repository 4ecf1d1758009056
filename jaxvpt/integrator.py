"""The path walk: one pure ``bounce`` per scattering event, run by ``lax.scan``.

Depth convention: ``max_depth`` is the largest number of scattering events
(surface reflections and medium scatterings together) on a path.

* ``max_depth = 0``: only emitters seen directly (attenuated by the fog).
* ``max_depth = 1``: plus direct lighting (single scattering) by NEE.
* ``max_depth = D``: paths with up to D scattering vertices.

Each vertex does next-event estimation to the lights (with analytic
transmittance on the shadow ray) and then samples a continuation direction
(cosine-weighted at surfaces, isotropic in the medium).  Emitters hit by a
continuation ray are *not* counted (NEE already counted them), so only the
camera segment adds emission.  The scan runs ``max(max_depth, 1)`` steps;
dead paths are masked with ``alive`` and stop contributing.

Only the effects the scene calls for are traced: without a medium the
program contains no slab test, transmittance or distance sampling (the
``scene.medium is None`` branches below are Python, resolved at trace time).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import bsdf, geometry, light as light_mod, medium as medium_mod, phase
from .rng import uniforms
from .vec import V3, where

N_DIMS = 6  # uniforms per bounce: branch, distance, light (2), direction (2)


class PathState(NamedTuple):
    origin: V3
    direction: V3
    throughput: V3  # RGB path weight
    radiance: V3  # RGB radiance gathered so far
    alive: Bool[Array, " n"]
    prim: Int[Array, " n"]  # primitive the ray leaves from (MISS: none)


def initial_state(origin: V3, direction: V3) -> PathState:
    n = jnp.shape(direction.x)
    one, zero = jnp.ones_like(direction.x), jnp.zeros_like(direction.x)
    return PathState(
        origin, direction, V3(one, one, one), V3(zero, zero, zero),
        jnp.ones(n, bool), jnp.full(n, geometry.MISS, jnp.int32),
    )


def next_event(scene, x: V3, hit: geometry.Hit, in_medium, u1, u2) -> V3:
    """Radiance per unit throughput arriving at ``x`` straight from a light.

    Surface vertices weigh it by the Lambertian BRDF and cosine; medium
    vertices by the phase function (sigma_s is already in the throughput).
    """
    wi, dist, geom, radiance, pick = light_mod.sample_light(scene.lights, x, u1, u2)
    f = bsdf.eval_lambert(hit.albedo, hit.normal, wi)
    exclude = hit.prim
    if scene.medium is not None:
        f = where(in_medium, phase.eval_phase(dist), f)
        exclude = jnp.where(in_medium, geometry.MISS, hit.prim)
    blocked = geometry.occluded(scene.quads, scene.boxes, scene.lights, x, wi, dist, exclude, pick)
    g = jnp.where(blocked, 0.0, geom)
    if scene.medium is not None:
        g = g * medium_mod.shadow_transmittance(scene.medium, x, wi, dist)
    return f * g * radiance


def bounce(scene, state: PathState, u: Float[Array, "6 n"], first, scatter: bool) -> PathState:
    """Advance every path by one segment and (if ``scatter``) one vertex.

    ``first`` (traced bool) marks the camera segment, the only one whose
    directly hit emitters are counted.  ``scatter`` (static) is False only
    for ``max_depth = 0``.
    """
    o, d, beta, L, alive, prim = state
    hit = geometry.closest_hit(scene.quads, scene.boxes, scene.lights, o, d, prim)
    has_surface = jnp.isfinite(hit.t)

    if scene.medium is None:
        in_medium = jnp.zeros_like(alive)
        t_event = hit.t
    else:
        a, length = medium_mod.medium_segment(scene.medium, o, d, hit.t)
        ev = medium_mod.sample_event(scene.estimator, scene.medium, a, length, u[0], u[1])
        in_medium = ev.in_medium
        t_event = jnp.where(in_medium, ev.t, hit.t)
        beta = beta * ev.weight

    at_surface = alive & ~in_medium & has_surface
    in_medium = alive & in_medium
    L = L + where(first & at_surface, beta * hit.emitted, 0.0)

    if not scatter:
        return PathState(o, d, beta, L, jnp.zeros_like(alive), prim)

    vertex = in_medium | (at_surface & ~hit.is_light)
    x = o + d * jnp.where(vertex, t_event, 0.0)
    L = L + where(vertex, beta * next_event(scene, x, hit, in_medium, u[2], u[3]), 0.0)

    wo, w = bsdf.sample_lambert(hit.albedo, hit.normal, u[4], u[5])
    if scene.medium is not None:
        wo_m, w_m = phase.sample_phase(u[4], u[5])
        wo, w = where(in_medium, wo_m, wo), where(in_medium, w_m, w)
    beta = where(vertex, beta * w, 0.0)
    new_prim = jnp.where(in_medium, geometry.MISS, hit.prim)
    return PathState(x, wo, beta, L, vertex, new_prim)


def trace(scene, origin: V3, direction: V3, seeds, index) -> V3:
    """Radiance estimates for the rays ``(origin, direction)``.

    ``seeds``: uint32 ``(steps, N_DIMS)``, one row per bounce (from the key);
    ``index``: uint32 per path, the counter the uniforms are hashed from.
    """
    scatter = scene.max_depth > 0
    steps = max(scene.max_depth, 1)
    dtype = jnp.result_type(direction.x)

    def step(state, xs):
        k, seed_row = xs
        u = uniforms(seed_row, index).astype(dtype)
        return bounce(scene, state, u, k == 0, scatter), None

    if scene.checkpoint:  # reverse mode stores only the carry between bounces
        step = jax.checkpoint(step)

    state, _ = jax.lax.scan(step, initial_state(origin, direction), (jnp.arange(steps), seeds[:steps]))
    return state.radiance
