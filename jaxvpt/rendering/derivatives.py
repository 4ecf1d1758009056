"""The image and its exact derivatives with respect to the medium's coefficients, from
the same paths in one pass (:mod:`jaxvpt.transport.derivatives`): the derivatives tally
on the accumulation pipeline."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..runtime.devices import local_copy, spread
from ..transport.bounce import anisotropic, height_profile
from . import tallies
from .accumulate import n_paths, path_seeds, range_sums
from .images import spread_devices


class Derivatives(NamedTuple):
    """An image and its exact derivatives with respect to the medium's coefficients,
    from the same paths (:mod:`jaxvpt.transport.derivatives`); each ``(..., h, w, 3)``."""

    image: Float[Array, "*g h w 3"]
    d_sigma_t: Float[Array, "*g h w 3"]  # dI / dsigma_t
    d_log_sigma_s: Float[Array, "*g h w 3"]  # sigma_s dI / dsigma_s (= dI / dlog sigma_s)
    d_g: Optional[Float[Array, "*g h w 3"]] = None  # dI / dg (Henyey-Greenstein media; None: isotropic)
    d_scale_height: Optional[Float[Array, "*g h w 3"]] = None  # dI / dscale_height (height fog; None: others)


def render_derivatives(scene, *, key: jax.Array, groups: int = 1, devices=None) -> Derivatives:
    """The image and its derivatives with respect to ``scene.medium``'s sigma_t and
    log sigma_s (and ``g``, if the medium has a Henyey-Greenstein phase function, and
    ``scale_height`` in height fog) in one pass, at about the cost of :func:`render`.

    They equal ``jax.jacfwd`` of :func:`render` with the same key (to float
    rounding), without tracing a derivative of the bounce.  ``groups > 1``
    splits each pixel's ``spp`` samples into ``groups`` disjoint sets and
    returns one estimate per set (leading axis ``groups``): independent
    renders in one program, for estimators that pair them; with the
    stratified sampler each set is stratified alone, so the sets stay
    independent.  Needs a scene with a medium and ``spp`` divisible by
    ``groups``.  ``devices`` (default: the local devices) share the paths
    (:mod:`jaxvpt.runtime.devices`; the same image to float rounding).
    """
    if scene.medium is None:
        raise ValueError("render_derivatives: the scene has no medium, so there is nothing to differentiate")
    if scene.medium.tracked:
        raise ValueError("render_derivatives: a density grid medium has no one-pass derivatives; differentiate "
                         "render(scene, key=...) with jax.jvp instead")
    if groups < 1 or scene.spp % groups:
        raise ValueError(f"render_derivatives: spp = {scene.spp} must be a multiple of groups = {groups}")
    return local_copy(_render_derivatives(dataclasses.replace(scene, strata_groups=groups), key, groups,
                                          spread_devices(scene, devices)))


@eqx.filter_jit
def _render_derivatives(scene, key, groups: int, devices: tuple):
    hw = scene.width * scene.height
    per_group = scene.spp // groups
    names = ("image", "d_sigma_t", "d_log_sigma_s") + ("d_g",) * anisotropic(scene) \
        + ("d_scale_height",) * height_profile(scene)
    quantities = len(names)
    tally = tallies.with_derivatives(groups, per_group)

    def sums(start, count, scene, key):
        zero = jnp.zeros((groups * hw, 3 * quantities), scene.camera.eye.dtype)
        return range_sums(start, count, scene, path_seeds(scene, key), tally, zero)

    s = spread(sums, devices, n_paths(scene), scene, key) / per_group
    s = s.reshape(groups, scene.height, scene.width, quantities, 3)
    out = Derivatives(**{n: s[..., q, :] for q, n in enumerate(names)})  # (quantity, channel) per pixel
    return jax.tree.map(lambda x: x[0], out) if groups == 1 else out
