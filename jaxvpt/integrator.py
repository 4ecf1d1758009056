"""The path walk: one pure ``bounce`` per scattering event, run by ``lax.scan``.

Depth convention: ``max_depth`` is the largest number of scattering events
(surface reflections and medium scatterings together) on a path.

* ``max_depth = 0``: only emitters seen directly (attenuated by the fog).
* ``max_depth = 1``: plus direct lighting (single scattering) by NEE.
* ``max_depth = D``: paths with up to D scattering vertices.

Each vertex does next-event estimation to the lights (with analytic
transmittance on the shadow ray) and then samples a continuation direction
(cosine-weighted at surfaces, isotropic in the medium).  Direct light is
estimated by two strategies combined with multiple importance sampling
(``scene.mis``): the light sample of NEE, and the continuation ray when it
hits an emitter.  Without the second, NEE from fog points next to the light
(``cos / r^2``) has infinite variance; with it every weighted contribution
is bounded.  Each pdf is per solid angle and independent of the scene's
values.  The last vertex (``max_depth``) has no traced continuation, so its
NEE weight is 1; the camera segment's emitter hits have weight 1.  With the
equiangular estimators, medium vertices keep their own MIS (free flight
against equiangular, which already bounds the near-light terms) and their
continuation hits count nothing.  The scan runs ``max(max_depth, 1)`` steps;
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

from . import bsdf, geometry, light as light_mod, medium as medium_mod, phase, sampling
from .rng import can_stratify, hash_uniform, stratified_uniforms, uniforms
from .sampling import INV_4PI
from .stage import stage
from .vec import V3, dot, where

N_DIMS = 6  # uniforms per bounce: branch, distance, light (2), direction (2)
EQUIANGULAR_DIMS = 3  # equiangular estimators: light point (2), distance (1)


def uses_equiangular(scene) -> bool:
    """Static: whether this scene's program adds the equiangular in-scattering estimate."""
    return scene.medium is not None and scene.estimator in medium_mod.EQUIANGULAR


def stratified(scene) -> bool:
    """Static: whether the camera jitter and the first bounce use :func:`jaxvpt.rng.stratified_uniforms`
    (``sampler = "stratified"`` and spp a power of two up to 2^16; otherwise independent numbers)."""
    return scene.sampler == "stratified" and can_stratify(scene.spp)


def n_dims(scene) -> int:
    """Uniforms per bounce for this scene's (static) structure.

    The base 6, plus 3 for the equiangular estimate of in-scattering, plus 1
    for Russian roulette; the extra ones come last, so the base estimators
    draw the same numbers whatever is switched on.
    """
    n = N_DIMS
    if uses_equiangular(scene):
        n += EQUIANGULAR_DIMS
    if scene.rr_depth > 0:
        n += 1
    return n


class PathState(NamedTuple):
    origin: V3
    direction: V3
    throughput: V3  # RGB path weight
    radiance: V3  # RGB radiance gathered so far
    alive: Bool[Array, " n"]
    prim: Int[Array, " n"]  # primitive the ray leaves from (MISS: none)
    pdf: Float[Array, " n"]  # solid-angle pdf of the direction (0: its emitter hits count nothing)


def initial_state(origin: V3, direction: V3) -> PathState:
    n = jnp.shape(direction.x)
    one, zero = jnp.ones_like(direction.x), jnp.zeros_like(direction.x)
    return PathState(
        origin, direction, V3(one, one, one), V3(zero, zero, zero),
        jnp.ones(n, bool), jnp.full(n, geometry.MISS, jnp.int32), zero,
    )


def next_event(scene, x: V3, hit: geometry.Hit, in_medium, u1, u2, mis_off, go=True):
    """Radiance per unit throughput arriving at ``x`` straight from a light.

    Surface vertices weigh it by the Lambertian BRDF and cosine; medium
    vertices by the phase function (sigma_s is already in the throughput).
    The light sample is weighted by MIS against sampling the BSDF/phase
    function toward it (:func:`light_sample_weight`), except where
    ``mis_off`` (weight 1).  Everything but the colours (albedo, light
    radiance) is one grey factor, computed as one stage (:mod:`jaxvpt.stage`)
    so that the shadow ray is traced once for the three channels.  Returns
    the radiance and the light point.
    """
    lp = light_mod.sample_light_point(scene.lights, u1, u2)
    grey = stage(go, lambda *args: _next_event_factor(scene, *args), x, hit.normal, hit.prim, in_medium, mis_off, lp)
    albedo = hit.albedo
    if scene.medium is not None:
        albedo = where(in_medium, 1.0, albedo)  # the phase function is grey
    return albedo * (grey * lp.radiance), lp


def _next_event_factor(scene, x, normal, prim, in_medium, mis_off, lp):
    """``f G V T w / pdf`` of NEE at ``x`` without the albedo and radiance."""
    wi, dist, geom = light_mod.connect(x, lp)
    f = bsdf.lambert_cosine(normal, wi)
    exclude = prim
    if scene.medium is not None:
        f = jnp.where(in_medium, phase.eval_phase(dist), f)
        exclude = jnp.where(in_medium, geometry.MISS, prim)
    blocked = geometry.occluded(scene.quads, scene.boxes, scene.lights, x, wi, dist, exclude, lp.pick)
    g = jnp.where(blocked, 0.0, geom)
    if scene.medium is not None:
        g = g * medium_mod.shadow_transmittance(scene.medium, x, wi, dist)
    # MIS against sampling the BSDF / phase function toward the light (off where mis_off)
    p_scatter = sampling.pdf_cosine_hemisphere(dot(normal, wi))
    if scene.medium is not None:
        p_scatter = jnp.where(in_medium, INV_4PI, p_scatter)
    p_scatter = jnp.where(mis_off, 0.0, p_scatter)
    return f * (g * light_sample_weight(scene.mis, geom, p_scatter))


def light_sample_weight(heuristic: str, geom, p_scatter):
    """MIS weight of a light sample with ``geom = cos_l / (r^2 pdf_area)``
    (= 1 / its solid-angle pdf) against a scattering pdf ``p_scatter``.

    Written with both pdfs multiplied by ``geom`` (``1 / (1 + q)``, ``q >= 0``),
    so nothing divides by 0.
    """
    q = p_scatter * geom
    return 1.0 / (1.0 + (q * q if heuristic == "power" else q))


def emitter_hit_weight(heuristic: str, lights, quads_count: int, hit: geometry.Hit, d: V3, p_scatter):
    """MIS weight of an emitter hit by a continuation ray sampled with solid-angle
    pdf ``p_scatter`` against NEE's light sample of the same point
    (``pdf_area t^2 / cos_l`` per solid angle)."""
    pick = hit.prim - quads_count
    pdf_area = light_mod.area_pdf(lights, pick)
    cos_l = jnp.abs(dot(hit.normal, d))
    t = jnp.where(jnp.isfinite(hit.t), hit.t, 0.0)
    return mis_weight(heuristic, p_scatter * cos_l, pdf_area * t * t)


def mis_weight(heuristic: str, p, q):
    """Weight of the strategy with density ``p`` against one with density ``q``
    (one sample each): balance ``p / (p + q)`` or power ``p^2 / (p^2 + q^2)``."""
    if heuristic == "power":
        p, q = p * p, q * q
    s = p + q
    return jnp.where(s > 0, p / jnp.where(s > 0, s, 1.0), 0.0)


def equiangular_next_event(scene, o: V3, d: V3, a, length, u, go=True) -> V3:
    """In-scattered light along the medium part ``[a, a + length]`` of a segment.

    One light point y, then one distance by equiangular sampling about y on
    the part of the segment in front of the light (Kulla and Fajardo 2012),
    then NEE from there.  Per unit throughput at the segment's start:
    ``T(t - a) sigma_s phase G T_shadow Le / (pdf_area pdf_t)`` times the MIS
    weight against free flight's medium sample (``equiangular``: weight 1).
    The distance pdf does not depend on sigma, so nothing here needs a
    detached sample.  The grey factor is one stage (:mod:`jaxvpt.stage`).
    """
    lp = light_mod.sample_light_point(scene.lights, u[0], u[1])
    return lp.radiance * stage(go, lambda *args: _equiangular_factor(scene, *args), o, d, a, length, u[2], lp)


def _equiangular_factor(scene, o, d, a, length, u, lp):
    med = scene.medium
    a2, b2 = light_mod.front_segment(lp, o, d, a, a + length)
    nonempty = b2 > a2
    t, pdf_t = sampling.sample_equiangular(o, d, lp.point, a2, jnp.where(nonempty, b2, a2), u)
    x = o + d * t
    wi, dist, geom = light_mod.connect(x, lp)
    blocked = geometry.occluded(scene.quads, scene.boxes, scene.lights, x, wi, dist, geometry.MISS, lp.pick)
    ok = nonempty & (pdf_t > 0) & ~blocked
    tr = medium_mod.transmittance(med, t - a) * medium_mod.shadow_transmittance(med, x, wi, dist)
    if scene.estimator == "equiangular":
        inv_pdf = 1.0 / jnp.where(ok, pdf_t, 1.0)
    else:  # MIS weight / pdf
        p_ff = medium_mod.freeflight_pdf(med, t - a)
        inv_pdf = mis_weight(scene.mis, pdf_t, p_ff) / jnp.where(ok, pdf_t, 1.0)
    return jnp.where(ok, med.sigma_s * phase.eval_phase(t) * geom * tr * inv_pdf, 0.0)


def _freeflight_nee_weight(scene, o, d, a, length, t, lp):
    """MIS weight of NEE at free flight's medium vertex ``t`` (light point ``lp``)."""
    if scene.estimator == "equiangular":
        return jnp.zeros_like(t)
    a2, b2 = light_mod.front_segment(lp, o, d, a, a + length)
    p_eq = sampling.pdf_equiangular(o, d, lp.point, a2, jnp.maximum(a2, b2), t)
    p_ff = medium_mod.freeflight_pdf(scene.medium, t - a)
    return mis_weight(scene.mis, p_ff, p_eq)


def russian_roulette(beta: V3, u):
    """Keep a path with probability q = min(1, max component of its throughput)
    (detached) and divide by q; returns ``(beta, survived)``."""
    m = jax.lax.stop_gradient(jnp.maximum(jnp.maximum(beta.x, beta.y), beta.z))
    q = jnp.minimum(m, 1.0)
    keep = u < q
    inv = jnp.where(keep, 1.0 / jnp.where(keep, q, 1.0), 0.0)
    return beta * inv, keep


def _segment_event(scene, o, d, t_surface, u_branch, u_dist):
    """The medium part ``(a, length)`` of the segment and the sampled event on it."""
    a, length = medium_mod.medium_segment(scene.medium, o, d, t_surface)
    return a, length, medium_mod.sample_event(scene.estimator, scene.medium, a, length, u_branch, u_dist)


def bounce(scene, state: PathState, u: Float[Array, "d n"], depth, scatter: bool) -> PathState:
    """Advance every path by one segment and (if ``scatter``) one vertex.

    ``depth`` (traced int) is the index of the segment, 0 for the camera
    segment, the only one whose directly hit emitters are counted.
    ``scatter`` (static) is False only for ``max_depth = 0``.
    """
    o, d, beta, L, alive, prim, pdf_dir = state
    first = depth == 0
    go = depth >= 0
    hit = geometry.closest_hit(scene.quads, scene.boxes, scene.lights, o, d, prim, go)
    has_surface = jnp.isfinite(hit.t)

    if scene.medium is None:
        in_medium = jnp.zeros_like(alive)
        t_event = hit.t
    else:
        a, length, ev = stage(go, lambda *args: _segment_event(scene, *args), o, d, hit.t, u[0], u[1])
        in_medium = ev.in_medium
        t_event = jnp.where(in_medium, ev.t, hit.t)
        beta_segment = beta
        beta = beta * ev.weight

    at_surface = alive & ~in_medium & has_surface
    in_medium = alive & in_medium
    w_hit = emitter_hit_weight(scene.mis, scene.lights, scene.quads.count, hit, d, pdf_dir)
    w_hit = jnp.where(first, 1.0, w_hit)
    L = L + where(at_surface & hit.is_light, beta * hit.emitted * w_hit, 0.0)

    if not scatter:
        return PathState(o, d, beta, L, jnp.zeros_like(alive), prim, pdf_dir)

    vertex = in_medium | (at_surface & ~hit.is_light)
    x = o + d * jnp.where(vertex, t_event, 0.0)
    mis_off = jnp.broadcast_to(depth + 1 >= scene.max_depth, jnp.shape(alive))  # no continuation traced
    if uses_equiangular(scene):  # medium vertices: free flight against equiangular instead
        mis_off = mis_off | in_medium
    nee, lp = next_event(scene, x, hit, in_medium, u[2], u[3], mis_off, go)
    if uses_equiangular(scene):
        with jax.named_scope("equiangular"):
            a = jnp.where(length > 0, a, 0.0)  # a is inf where the ray misses the fog box
            t_safe = jnp.where(in_medium, t_event, a)
            w = stage(go, lambda *args: _freeflight_nee_weight(scene, *args), o, d, a, length, t_safe, lp)
            nee = where(in_medium, nee * w, nee)
            eq = equiangular_next_event(scene, o, d, a, length, u[6:9], go)
            L = L + where(alive & (length > 0), beta_segment * eq, 0.0)
    L = L + where(vertex, beta * nee, 0.0)

    wo, w = bsdf.sample_lambert(hit.albedo, hit.normal, u[4], u[5])
    pdf_wo = sampling.pdf_cosine_hemisphere(dot(hit.normal, wo))
    if scene.medium is not None:
        wo_m, w_m = phase.sample_phase(u[4], u[5])
        wo, w = where(in_medium, wo_m, wo), where(in_medium, w_m, w)
        # equiangular estimators: a medium vertex's emitter hits are already in its two estimates
        pdf_m = 0.0 if uses_equiangular(scene) else INV_4PI
        pdf_wo = jnp.where(in_medium, pdf_m, pdf_wo)
    beta = where(vertex, beta * w, 0.0)
    if scene.rr_depth > 0:  # after the rr_depth-th vertex, paths may end
        with jax.named_scope("roulette"):
            beta_rr, keep = russian_roulette(beta, u[-1])
        roulette = depth + 1 >= scene.rr_depth
        beta = where(roulette, beta_rr, beta)
        vertex = vertex & (keep | ~roulette)
    new_prim = jnp.where(in_medium, geometry.MISS, hit.prim)
    return PathState(x, wo, beta, L, vertex, new_prim, pdf_wo)


THIN_FACTOR = 4  # path thinning: one path in THIN_FACTOR goes on at each thinning depth
THIN_STREAM = 0x7A3C91E5  # mixed into a bounce's seed for the thinning choice


def thinning_depths(scene, n: int) -> tuple:
    """Static: the bounce indices at which ``trace`` thins ``n`` lanes (``scene.thin_depth``,
    ``2 * thin_depth``, ... below max_depth, while the lane count divides by THIN_FACTOR)."""
    d = scene.thin_depth
    if d <= 0 or scene.max_depth <= d:
        return ()
    out, lanes = [], n
    for k in range(d, scene.max_depth, d):
        if lanes % THIN_FACTOR:
            break
        out.append(k)
        lanes //= THIN_FACTOR
    return tuple(out)


def thin(state: PathState, index, seed, f: int = THIN_FACTOR):
    """One path of each group of ``f`` consecutive lanes, chosen uniformly at random
    (hash of ``seed`` and the group), goes on with throughput ``f``; its radiance
    restarts at 0.  Returns the thinned state, its path counters and the choice.

    Each path goes on with probability ``1/f`` independently of its own random
    numbers, so adding ``f`` times what the chosen paths gather later to the
    radiance gathered so far is unbiased for every pixel (the lanes of a group
    are consecutive pixels, so no pixel loses its samples' continuations
    systematically).
    """
    n = jnp.shape(index)[0]
    groups = jnp.arange(n // f, dtype=jnp.uint32)
    pick = jnp.minimum((hash_uniform(seed ^ jnp.uint32(THIN_STREAM), groups) * f).astype(jnp.int32), f - 1)
    take = lambda x: jnp.take_along_axis(x.reshape(n // f, f), pick[:, None], axis=1)[:, 0]  # noqa: E731
    sub = jax.tree.map(take, state)
    zero = jnp.zeros_like(sub.alive, dtype=sub.radiance.x.dtype)
    sub = sub._replace(throughput=sub.throughput * float(f), radiance=V3(zero, zero, zero))
    return sub, take(index), pick


def _scatter_back(radiance: V3, sub: V3, pick, f: int = THIN_FACTOR) -> V3:
    """``radiance`` plus ``sub`` at the lanes ``thin`` chose."""
    n = jnp.shape(radiance.x)[0]
    hot = jnp.arange(f)[None, :] == pick[:, None]

    def add(full, part):
        return (full.reshape(n // f, f) + jnp.where(hot, part[:, None], 0.0)).reshape(n)

    return V3(add(radiance.x, sub.x), add(radiance.y, sub.y), add(radiance.z, sub.z))


def trace(scene, origin: V3, direction: V3, seeds, index, record: bool = False) -> V3:
    """Radiance estimates for the rays ``(origin, direction)``.

    ``record=True`` returns the radiance gathered after each bounce instead
    (leading axis: bounce), i.e. the estimate truncated at every max_depth up
    to the scene's, from the same paths (without thinning).

    ``seeds``: uint32 ``(steps, n_dims(scene))``, one row per bounce (from
    the key); ``index``: uint32 per path, the counter the uniforms are hashed
    from.  With Russian roulette on, a bounce is skipped (``lax.cond``) once
    every path of the batch has ended, which is where roulette saves time.
    With ``scene.thin_depth`` set, the bounces after each thinning depth run on
    a quarter of the lanes (:func:`thin`): deep bounces, which carry little of
    the image, cost a quarter, a sixteenth, ... of the first ones.
    """
    scatter = scene.max_depth > 0
    steps = max(scene.max_depth, 1)
    dtype = jnp.result_type(direction.x)

    def walk(state, lanes, k0, k1):
        def advance(state, k, seed_row):
            if stratified(scene) and k0 == 0:  # the first bounce's numbers: a Latin hypercube per pixel
                pixels = scene.width * scene.height
                with jax.named_scope("stratified"):
                    u = jax.lax.cond(k == 0, lambda: stratified_uniforms(seed_row, lanes, pixels, scene.spp),
                                     lambda: uniforms(seed_row, lanes))
            else:
                u = uniforms(seed_row, lanes)
            return bounce(scene, state, u.astype(dtype), k, scatter)

        def step(state, xs):
            k, seed_row = xs
            if scene.rr_depth > 0:
                state = jax.lax.cond(jnp.any(state.alive), advance, lambda s, *_: s, state, k, seed_row)
            else:
                state = advance(state, k, seed_row)
            return state, (state.radiance if record else None)

        if scene.checkpoint:  # reverse mode stores only the carry between bounces
            step = jax.checkpoint(step)
        return jax.lax.scan(step, state, (jnp.arange(k0, k1), seeds[k0:k1]))

    state = initial_state(origin, direction)
    cuts = () if record else thinning_depths(scene, jnp.shape(index)[0])
    if not cuts:
        state, per_bounce = walk(state, index, 0, steps)
        return per_bounce if record else state.radiance

    def deeper(state, lanes, level):
        """Radiance of ``state``'s paths from bounce ``cuts[level - 1]`` (0 for level 0) on."""
        k0 = cuts[level - 1] if level else 0
        k1 = cuts[level] if level < len(cuts) else steps
        state, _ = walk(state, lanes, k0, k1)
        if level == len(cuts):
            return state.radiance
        with jax.named_scope("thinning"):
            sub, sub_lanes, pick = thin(state, lanes, seeds[k1, 0])
        rest = deeper(sub, sub_lanes, level + 1)
        with jax.named_scope("thinning"):
            return _scatter_back(state.radiance, rest, pick)

    return deeper(state, index, 0)
