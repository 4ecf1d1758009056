"""From a scene and a target to what a solver needs: ``fn``, ``y0``, ``args``, ``options``."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple, Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..scene.media.height import HeightFog
from ..scene.media.homogeneous import chromatic
from .checks import check_init, check_mask, load_target, relative_weights
from .config import FitConfig
from .params import SIGMA, FitError, FogCoordinates, check_params, flat_values
from .problem import BoxBlur, FogProblem, camera_fog_length, fog_residual
from .solver.stochastic_gn import StochasticGaussNewton


class WithNoAux(eqx.Module):
    """``fn`` as optimistix calls it inside a solver: ``(out, aux)`` with no aux."""

    fn: Callable = eqx.field(static=True)

    def __call__(self, y, args):
        return self.fn(y, args), None


RESIDUAL = WithNoAux(fog_residual)


class FitSetup(NamedTuple):
    """A fog fit ready for a solver: ``optx.least_squares(fog_residual, solver, y0, args,
    options)`` (with :func:`image_solver` or any optimistix least-squares solver on one
    fixed key).  ``coordinates.values(y)`` gives ``(sigma_s, sigma_t, g, exposure)`` of a
    solution."""

    y0: jax.Array
    args: tuple  # (key, FogProblem)
    options: dict
    coordinates: FogCoordinates
    target: np.ndarray
    mask: np.ndarray
    where: str
    target_mean: float
    start: dict  # sigma_s, sigma_t, g and exposure of the start
    scene: Any  # the fit's render settings (spp: one render's)
    config: FitConfig


# where g is fitted: its steps no longer set the pairs for sigma's, whose iterates then lean where the image is curved
# (+0.57% +- 0.13% in sigma_s from a 2x-dense start at 0.02, +0.02% +- 0.11% at this: docs/fitting.md)
STEP_NOISE_G = 0.014


def image_solver(params: Sequence[str] = (), **settings) -> StochasticGaussNewton:
    """:class:`StochasticGaussNewton` with the settings for images: the noise of a
    pixel's three channels measured as one block and smoothed over 2 pixels, and
    burn-in's one-render Jacobians smoothed over 2 pixels (the window's averaged
    Jacobian is not smoothed: that would bias the step's length).  ``params``: the
    fitted values; with ``g`` among them, ``step_noise`` defaults to 0.014."""
    if "g" in params:
        settings.setdefault("step_noise", STEP_NOISE_G)
    settings.setdefault("noise_block", 3)
    settings.setdefault("noise_smoothing", BoxBlur(2))
    settings.setdefault("jacobian_smoothing", BoxBlur(2, axes=(1, 2)))
    return StochasticGaussNewton(**settings)


def setup(scene, target, *, params: Sequence[str] = SIGMA, init: Optional[dict] = None,
          config: Optional[FitConfig] = None, key: Optional[jax.Array] = None, mask=None) -> FitSetup:
    """Check the inputs and build the fit's problem (no rendering, no compilation).

    The fit renders at the target's size (the scene camera's aspect); see
    :func:`jaxvpt.fit` for the arguments.
    """
    config = config or FitConfig()
    if scene.medium is None:
        raise FitError("the scene has no [medium]: there are no fog coefficients to fit")
    if scene.medium.tracked:
        raise FitError("the scene's medium is a density grid: fit it from images of several views (jaxvpt.fit with "
                       "views= and params=('density',); on the command line jaxvpt fit ... --views VIEWS.toml "
                       "--params density)")
    params = check_params(params)
    tgt, where = load_target(target, scene)
    h, w = tgt.shape[:2]
    m = check_mask(mask, tgt.shape)
    channels = 3 if chromatic(scene.medium) else 1
    start = check_init(init, scene, params, channels)
    st0 = float(np.max(start["sigma_t"]))
    if float((tgt * m).sum()) <= 0.0:
        raise FitError(f"{where}: the target is black where the mask selects pixels: check its units/exposure "
                       "and the scene's light")
    weight, t_mean = relative_weights(tgt, m, config.relative_floor)
    fog_length = camera_fog_length(scene)
    estimator = config.estimator
    if estimator == "auto":
        estimator = "freeflight" if st0 * fog_length >= config.dense_depth else "equiangular"
    fit_scene = scene.replace(width=w, height=h, **config.render_settings(estimator))
    dtype = scene.medium.sigma_t.dtype
    fit_scene = _with_fitted_effects(fit_scene, params, start, dtype)
    coords = FogCoordinates(jnp.asarray(flat_values(start, channels), dtype), params, channels)
    problem = FogProblem(scene=fit_scene, target=jnp.asarray(tgt), weight=jnp.asarray(weight), coordinates=coords,
                         fog_length=jnp.asarray(fog_length, dtype), proposal=config.proposal)
    y0 = coords.theta(start, config.albedo_clip)
    options: dict = {"coordinates": coords}
    if config.presearch and "sigma_t" in params:
        cands = [y0.copy() for _ in config.presearch]
        for c, scale in zip(cands, config.presearch):
            c[:channels] += math.log(scale)  # (log sigma_t or log sigma_a of every channel)
        options["presearch"] = jnp.asarray(np.stack(cands + [y0]))
    key = jax.random.key(0x5EED) if key is None else key
    return FitSetup(jnp.asarray(y0), (key, problem), options, coords, tgt, m, where, t_mean, start, fit_scene,
                    config)


def _with_fitted_effects(scene, params, start, dtype):
    """A fitted ``g`` needs the Henyey-Greenstein program and a fitted ``exposure`` a traced
    exposure, even where the scene has neither (isotropic, exposure 1); a start's
    ``scale_height`` makes homogeneous fog height fog (based at the fog box's floor)."""
    if "g" in params and scene.medium.g is None:
        scene = eqx.tree_at(lambda s: s.medium.g, scene, jnp.asarray(start["g"], dtype), is_leaf=lambda x: x is None)
    if "exposure" in params and scene.camera.exposure is None:
        scene = eqx.tree_at(lambda s: s.camera.exposure, scene, jnp.asarray(start["exposure"], dtype),
                            is_leaf=lambda x: x is None)
    m = scene.medium
    if start["scale_height"] is not None and not m.height_profile:  # homogeneous fog fitted as height fog
        scene = dataclasses.replace(scene, medium=HeightFog(
            m.sigma_s, m.sigma_t, m.bounds, jnp.asarray(start["scale_height"], dtype), m.bounds.lo[1],
            sigma_sample=m.sigma_sample, g=m.g))
    return scene


def dof(mask) -> int:
    """Residual components that count (unmasked pixel channels)."""
    return int(np.count_nonzero(np.asarray(mask)))
