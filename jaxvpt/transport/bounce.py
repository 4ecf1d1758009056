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

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..numerics import sampling
from ..numerics.rng import can_stratify
from ..numerics.stage import stage
from ..numerics.vec import V3, dot, where
from ..scene import geometry
from ..scene import light as light_mod
from ..scene.settings import EQUIANGULAR
from . import bsdf, derivatives
from .derivatives import Gathered
from .inscatter import equiangular_next_event, freeflight_nee_weight
from .mis import emitter_hit_weight, light_sample_weight

N_DIMS = 6  # uniforms per bounce: branch, distance, light (2), direction (2)
EQUIANGULAR_DIMS = 3  # equiangular estimators: light point (2), distance (1)


def uses_equiangular(scene) -> bool:
    """Static: whether this scene's program adds the equiangular in-scattering estimate."""
    return scene.medium is not None and scene.estimator in EQUIANGULAR


def stratified(scene) -> bool:
    """Static: whether the camera jitter and the first bounce use :func:`jaxvpt.numerics.rng.stratified_uniforms`
    (``sampler = "stratified"`` and spp, or each of ``scene.strata_groups`` sets of a pixel's
    samples, a power of two up to 2^16; otherwise independent numbers)."""
    per, rest = divmod(scene.spp, scene.strata_groups)
    return scene.sampler == "stratified" and rest == 0 and can_stratify(per)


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
    gathered: Gathered  # radiance gathered so far (and its sigma derivatives)
    alive: Bool[Array, " n"]
    prim: Int[Array, " n"]  # primitive the ray leaves from (MISS: none)
    pdf: Float[Array, " n"]  # solid-angle pdf of the direction (0: its emitter hits count nothing)
    # with derivatives (:mod:`jaxvpt.transport.derivatives`): medium length travelled and medium scatterings so far,
    # with a Henyey-Greenstein medium the phase score of the sampled directions, and in height fog
    # the scale-height derivative of the medium length and the sum of d log rho / dH at the scatterings
    length: Optional[Float[Array, " n"]] = None
    scatters: Optional[Float[Array, " n"]] = None
    score: Optional[Float[Array, " n"]] = None
    length_h: Optional[Float[Array, " n"]] = None
    density_h: Optional[Float[Array, " n"]] = None


def initial_state(origin: V3, direction: V3, derivatives_on: bool = False, phase_on: bool = False,
                  height_on: bool = False) -> PathState:
    """Paths at the camera; with ``derivatives_on``, ``phase_on``: also ``dI / dg``, ``height_on``:
    also ``dI / dscale_height``."""
    n = jnp.shape(direction.x)
    one, zero = jnp.ones_like(direction.x), jnp.zeros_like(direction.x)
    on = derivatives_on
    extra = (zero, zero, zero if phase_on else None) if on else (None, None, None)
    height = (zero, zero) if on and height_on else (None, None)
    return PathState(
        origin, direction, V3(one, one, one), derivatives.empty(zero, on, phase_on, on and height_on),
        jnp.ones(n, bool), jnp.full(n, geometry.MISS, jnp.int32), zero, *extra, *height,
    )


def initial_paths(scene, origin: V3, direction: V3, derivatives_on: bool) -> PathState:
    """:func:`initial_state` with the derivatives this scene's structure has."""
    return initial_state(origin, direction, derivatives_on, derivatives_on and anisotropic(scene),
                         derivatives_on and height_profile(scene))


def height_profile(scene) -> bool:
    """Static: the scene's medium is height fog (the derivatives include ``dI / dscale_height``)."""
    return scene.medium is not None and scene.medium.height_profile


def next_event(scene, x: V3, d: V3, hit: geometry.Hit, in_medium, u1, u2, mis_off, go=True,
               with_length: bool = False):
    """Radiance per unit throughput arriving at ``x`` straight from a light.

    Surface vertices weigh it by the Lambertian BRDF and cosine; medium
    vertices by the phase function (sigma_s is already in the throughput).
    The light sample is weighted by MIS against sampling the BSDF/phase
    function toward it (:func:`jaxvpt.transport.mis.light_sample_weight`), except where
    ``mis_off`` (weight 1); ``d`` is the direction the path arrived in (for an
    anisotropic phase function).  Everything but the colours (albedo, light
    radiance) is one grey factor, computed as one stage (:mod:`jaxvpt.numerics.stage`)
    so that the shadow ray is traced once for the three channels.  Returns
    the radiance and the light point, and with ``with_length`` the shadow
    ray's length inside the medium and (Henyey-Greenstein media) the phase score
    of the connection (the medium's ``phase_score``, 0 at surfaces).
    """
    lp = light_mod.sample_light_point(scene.lights, u1, u2)
    d = d if anisotropic(scene) else None  # (isotropic scenes' programs do not take it)
    out = stage(go, lambda *args: _next_event_factor(scene, *args, with_length),
                x, d, hit.normal, hit.prim, in_medium, mis_off, lp, u1, u2)
    grey, shadow, score = out if with_length else (out, None, None)
    albedo = hit.albedo
    if scene.medium is not None:
        albedo = where(in_medium, 1.0, albedo)  # the phase function is grey
    nee = albedo * (grey * lp.radiance)
    return (nee, lp, shadow, score) if with_length else (nee, lp, None)


def anisotropic(scene) -> bool:
    """Static: the scene's medium has a Henyey-Greenstein phase function."""
    return scene.medium is not None and scene.medium.anisotropic


def _next_event_factor(scene, x, d, normal, prim, in_medium, mis_off, lp, u1, u2, with_length):
    """``f G V T w / pdf`` of NEE at ``x`` without the albedo and radiance
    (and the shadow ray's medium length and the phase score, with ``with_length``);
    ``u1``, ``u2``: the light sample's uniforms (a tracked medium's shadow walk's seed)."""
    wi, dist, geom = light_mod.connect(x, lp)
    f = bsdf.lambert_cosine(normal, wi)
    exclude = prim
    cos_phase = dot(d, wi) if d is not None else dist  # (isotropic: any array of the batch shape)
    if scene.medium is not None:
        f = jnp.where(in_medium, scene.medium.phase(cos_phase), f)
        exclude = jnp.where(in_medium, geometry.MISS, prim)
    blocked = geometry.occluded(scene.quads, scene.boxes, scene.lights, x, wi, dist, exclude, lp.pick)
    g = jnp.where(blocked, 0.0, geom)
    shadow = None
    if scene.medium is not None and scene.medium.tracked:  # (blocked rays walk no distance)
        g = g * scene.medium.shadow_transmittance(x, wi, jnp.where(blocked, 0.0, dist), u1, u2)
    elif scene.medium is not None:
        shadow = scene.medium.shadow_length(x, wi, dist)
        g = g * scene.medium.transmittance(shadow)
    # MIS against sampling the BSDF / phase function toward the light (off where mis_off)
    p_scatter = sampling.pdf_cosine_hemisphere(dot(normal, wi))
    if scene.medium is not None:
        p_scatter = jnp.where(in_medium, scene.medium.phase_pdf(cos_phase), p_scatter)
    p_scatter = jnp.where(mis_off, 0.0, p_scatter)
    factor = f * (g * light_sample_weight(scene.mis, geom, p_scatter))
    if not with_length:
        return factor
    score = None if d is None else jnp.where(in_medium, scene.medium.phase_score(cos_phase), 0.0)
    return factor, shadow, score


def _segment_event(scene, o, d, t_surface, u_branch, u_dist):
    """The medium part ``(a, length)`` of the segment and the sampled event on it."""
    a, length = scene.medium.segment(o, d, t_surface)
    return a, length, scene.medium.sample_event(scene.estimator, o, d, a, length, u_branch, u_dist)


def bounce(scene, state: PathState, u: Float[Array, "d n"], depth, scatter: bool) -> PathState:
    """Advance every path by one segment and (if ``scatter``) one vertex.

    ``depth`` (traced int) is the index of the segment, 0 for the camera
    segment, the only one whose directly hit emitters are counted.
    ``scatter`` (static) is False only for ``max_depth = 0``.  A state with
    ``length`` set also gathers the sigma derivatives (and with ``score`` set the
    g derivative: :mod:`jaxvpt.transport.derivatives`).
    """
    o, d, beta, acc, alive, prim, pdf_dir, ell, n_sc, score, ell_h, rho_h = state
    derivs = ell is not None
    heights = ell_h is not None
    first = depth == 0
    go = depth >= 0
    hit = geometry.closest_hit(scene.quads, scene.boxes, scene.lights, o, d, prim, go)
    has_surface = jnp.isfinite(hit.t)

    if scene.medium is None:
        in_medium = jnp.zeros_like(alive)
        t_event = hit.t
        length = travelled = 0.0
    else:
        a, length, ev = stage(go, lambda *args: _segment_event(scene, *args), o, d, hit.t, u[0], u[1])
        in_medium = ev.in_medium
        t_event = jnp.where(in_medium, ev.t, hit.t)
        beta_segment = beta
        beta = beta * ev.weight
        travelled = scene.medium.medium_length(o, d, a, jnp.where(in_medium, ev.t - a, length)) if derivs else 0.0
        if heights:
            ell_h = ell_h + scene.medium.d_medium_length(o, d, a, jnp.where(in_medium, ev.t - a, length))

    at_surface = alive & ~in_medium & has_surface
    in_medium = alive & in_medium
    w_hit = emitter_hit_weight(scene.mis, scene.lights, scene.quads.count, hit, d, pdf_dir)
    w_hit = jnp.where(first, 1.0, w_hit)
    emitted = beta * hit.emitted * w_hit
    h_score = (lambda x, lh, dh: scene.medium.height_score(x, lh, dh)) if heights else (lambda *_: None)
    acc = derivatives.add(acc, at_surface & hit.is_light, emitted, *((ell + travelled, n_sc, score) if derivs else ()),
                          h_score(o, ell_h, rho_h))

    if not scatter:
        return state._replace(throughput=beta, gathered=acc, alive=jnp.zeros_like(alive))

    vertex = in_medium | (at_surface & ~hit.is_light)
    x = o + d * jnp.where(vertex, t_event, 0.0)
    mis_off = jnp.broadcast_to(depth + 1 >= scene.max_depth, jnp.shape(alive))  # no continuation traced
    if uses_equiangular(scene):  # medium vertices: free flight against equiangular instead
        mis_off = mis_off | in_medium
    nee, lp, shadow, *nee_score = next_event(scene, x, d, hit, in_medium, u[2], u[3], mis_off, go,
                                             with_length=derivs)
    nee_score = _plus(score, nee_score[0] if nee_score else None)
    if derivs:
        ell_v, n_v = ell + travelled, n_sc + in_medium.astype(ell.dtype)  # at the vertex
    if heights:
        rho_h = rho_h + jnp.where(in_medium, scene.medium.d_log_density(x), 0.0)
        wi_light, dist_light, _ = light_mod.connect(x, lp)
        nee_h = h_score(x, ell_h + scene.medium.d_shadow_length(x, wi_light, dist_light), rho_h)
    if uses_equiangular(scene):
        with jax.named_scope("equiangular"):
            a = jnp.where(length > 0, a, 0.0)  # a is inf where the ray misses the fog box
            t_safe = jnp.where(in_medium, t_event, a)
            w = stage(go, lambda *args: freeflight_nee_weight(scene, *args), o, d, a, length, t_safe, lp)
            nee = where(in_medium, nee * w, nee)
            eq = equiangular_next_event(scene, o, d, a, length, u[6:9], go, with_length=derivs)
            eq, eq_len, eq_score, *eq_h = eq if derivs else (eq, None, None)
            acc = derivatives.add(acc, alive & (length > 0), beta_segment * eq,
                                  *((ell + eq_len, n_sc + 1.0, _plus(score, eq_score)) if derivs else ()),
                                  h_score(o, state.length_h + eq_h[0], state.density_h + eq_h[1]) if heights else None)
    acc = derivatives.add(acc, vertex, beta * nee, *((ell_v + shadow, n_v, nee_score) if derivs else ()),
                          nee_h if heights else None)

    wo, beta, pdf_wo, vertex, score = _continuation(scene, hit, d, u, in_medium, vertex, beta, score, depth)
    new_prim = jnp.where(in_medium, geometry.MISS, hit.prim)
    new = PathState(x, wo, beta, acc, vertex, new_prim, pdf_wo)
    if heights:
        new = new._replace(length_h=ell_h, density_h=rho_h)
    return new._replace(length=ell_v, scatters=n_v, score=score) if derivs else new


def _continuation(scene, hit, d, u, in_medium, vertex, beta, score, depth):
    """The direction a path goes on in (BSDF or phase sampling), its weight and pdf, the
    vertices that go on (roulette) and the phase score with the continuation's."""
    wo, w = bsdf.sample_lambert(hit.albedo, hit.normal, u[4], u[5])
    pdf_wo = sampling.pdf_cosine_hemisphere(dot(hit.normal, wo))
    if scene.medium is not None:
        wo_m, w_m, pdf_m, score_m = scene.medium.sample_phase(d, u[4], u[5], with_score=True)
        if score is not None:  # the continuation's phase score, for what the path gathers later
            score = score + jnp.where(in_medium, score_m, 0.0)
        wo, w = where(in_medium, wo_m, wo), where(in_medium, w_m, w)
        # equiangular estimators: a medium vertex's emitter hits are already in its two estimates
        pdf_m = 0.0 if uses_equiangular(scene) else pdf_m
        pdf_wo = jnp.where(in_medium, pdf_m, pdf_wo)
    beta = where(vertex, beta * w, 0.0)
    if scene.rr_depth > 0:  # after the rr_depth-th vertex, paths may end
        with jax.named_scope("roulette"):
            beta_rr, keep = sampling.russian_roulette(beta, u[-1])
        roulette = depth + 1 >= scene.rr_depth
        beta = where(roulette, beta_rr, beta)
        vertex = vertex & (keep | ~roulette)
    return wo, beta, pdf_wo, vertex, score


def _plus(a, b):
    """``a + b`` where both exist (phase scores: None when isotropic)."""
    return None if a is None or b is None else a + b
