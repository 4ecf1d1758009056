"""The multi-view objective: the fitted values as unconstrained parameters, and one view's
share of the image loss and of its gradient, estimated without bias.

Parameters (a dict with the fitted names only): ``density`` is the log of the grid (so it
stays positive), ``sigma_s`` the logit of the albedo (``sigma_t`` is held: the density
scales it), ``g`` the atanh of the Henyey-Greenstein asymmetry.

The loss is the mean squared relative error ``sum_v sum_px w (I_v - T_v)^2``, weights
``w = (mask / (local T + floor mean T))^2 / (views * pixels)``, the local brightness that of
the pixel's neighbours (:func:`jaxvpt.fitting.checks.relative_weights`: independent of the
pixel's own noise); a plain squared error would be all emitter pixels, which hold 95-99%
of the sum of squares in ``blobs``' views and say almost nothing of the fog.

One render ``I`` gives a biased gradient of the loss (``E[(I - T) dI] != (E[I] - T) E[dI]``:
the noise correlates with its own derivative), so
each view renders twice with independent keys: ``I_a`` (values only) weights the
reverse-mode derivative of ``I_b``, and the loss is estimated by ``w (I_a - T)(I_b - T)``;
both are unbiased (up to the target's own noise, a constant in the loss).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ...rendering.images import render

VOLUME_PARAMS = ("density", "sigma_s", "g")
LOG_DENSITY_MIN, LOG_DENSITY_MAX = -14.0, 7.0  # density e^-14 (invisible) to e^7 (over 1000)
LOGIT_BOUND, ATANH_G_BOUND = 12.0, 3.8  # albedo within 6e-6 of 0 and 1; |g| <= 0.999


def start(medium, params) -> dict:
    """The parameters of ``medium``'s values (its density, albedo and g)."""
    out = {}
    if "density" in params:
        rho = np.asarray(medium.density, np.float64)
        out["density"] = jnp.asarray(np.clip(np.log(np.maximum(rho, 1e-30)), LOG_DENSITY_MIN, LOG_DENSITY_MAX),
                                     medium.density.dtype)
    if "sigma_s" in params:
        albedo = np.clip(np.asarray(medium.sigma_s, np.float64) / np.asarray(medium.sigma_t, np.float64), 0, 1)
        logit = np.log(albedo) - np.log1p(-np.minimum(albedo, 1 - 1e-12))
        out["sigma_s"] = jnp.asarray(np.clip(logit, -LOGIT_BOUND, LOGIT_BOUND), medium.sigma_t.dtype)
    if "g" in params:
        out["g"] = jnp.asarray(np.arctanh(np.clip(float(medium.g if medium.g is not None else 0.0), -0.999, 0.999)),
                               medium.sigma_t.dtype)
    return out


def clip(theta: dict) -> dict:
    """The parameters within their bounds (the update keeps every value finite)."""
    bounds = {"density": (LOG_DENSITY_MIN, LOG_DENSITY_MAX), "sigma_s": (-LOGIT_BOUND, LOGIT_BOUND),
              "g": (-ATANH_G_BOUND, ATANH_G_BOUND)}
    return {k: jnp.clip(v, *bounds[k]) for k, v in theta.items()}


def values(medium, theta: dict) -> dict:
    """The physical values: ``density`` (grid), ``sigma_s`` and ``g`` where fitted."""
    out = {}
    if "density" in theta:
        out["density"] = jnp.exp(theta["density"])
    if "sigma_s" in theta:
        out["sigma_s"] = jax.nn.sigmoid(theta["sigma_s"]) * medium.sigma_t
    if "g" in theta:
        out["g"] = jnp.tanh(theta["g"])
    return out


def fitted(scene, theta: dict):
    """``scene`` with the medium's values from ``theta``."""
    return dataclasses.replace(scene, medium=dataclasses.replace(scene.medium, **values(scene.medium, theta)))


def view_terms(scene, theta, camera, target, weight, key, weight_spp=None):
    """One view's ``(loss share, gradient share, I_a)``: ``scene`` seen by ``camera``, the
    two independent renders of the module docstring (``scene``'s medium differentiates in
    reverse mode: :class:`jaxvpt.scene.media.heterogeneous.GridMedium`, ``gradients='reverse'``),
    ``I_a`` at ``weight_spp`` (None: ``scene.spp``)."""
    seen = dataclasses.replace(scene, camera=camera)
    key_a, key_b = jax.random.split(key)
    one = (jax.local_devices()[0],)  # (each view's program runs on one device: the driver spreads the views)
    image_a = jax.lax.stop_gradient(render(fitted(seen, jax.lax.stop_gradient(theta)), key=key_a, spp=weight_spp,
                                           devices=one))
    image_b, pullback = jax.vjp(lambda th: render(fitted(seen, th), key=key_b, devices=one), theta)
    r = weight * (image_a - target)
    (grad,) = pullback(2.0 * r)
    return jnp.sum(r * (image_b - target)), grad, image_a


def roughness(theta: dict):
    """The smoothness prior's term: the density's squared differences between neighbouring
    voxels over its squared values (scale-free; 0 for a constant grid)."""
    if "density" not in theta:
        return jnp.zeros(())
    rho = jnp.exp(theta["density"])
    diffs = sum(jnp.sum(jnp.diff(rho, axis=a) ** 2) for a in range(3) if rho.shape[a] > 1)
    return diffs / jnp.sum(rho * rho)
