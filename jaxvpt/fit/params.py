"""The fit's parameterisation: unconstrained ``theta`` and the fog coefficients.

* both coefficients: ``theta = (log sigma_t, logit(sigma_s / sigma_t))``, so
  ``sigma_t > 0`` and ``0 < sigma_s < sigma_t`` by construction;
* ``sigma_t`` alone: ``theta = log(sigma_t - sigma_s)`` (``sigma_s`` held);
* ``sigma_s`` alone: ``theta = logit(sigma_s / sigma_t)`` (``sigma_t`` held).

``log sigma_t`` is clipped to ``[LOG_SIGMA_T_MIN, LOG_SIGMA_T_MAX]`` so that no
step can reach inf, and a step keeps the logit within ``+-LOGIT_BOUND``
(albedo 6e-6 from 0 or 1), where float32 still resolves ``d albedo / d logit``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .coordinates import Coordinates

PARAMS = ("sigma_s", "sigma_t")
LOG_SIGMA_T_MIN, LOG_SIGMA_T_MAX = -40.0, 5.0
LOGIT_BOUND = 12.0


class FitError(ValueError):
    """A fit cannot start: bad target, init, mask or parameters."""


def check_params(params) -> tuple:
    """The fitted coefficients in canonical order; a :class:`FitError` names bad ones."""
    params = tuple(params)
    if not params or len(set(params)) != len(params) or any(p not in PARAMS for p in params):
        raise FitError(f"params = {params!r}: choose one or both of {', '.join(PARAMS)}, each once")
    return tuple(p for p in PARAMS if p in params)


class FogCoordinates(Coordinates):
    """``theta`` of the fitted ``params`` and the coefficients it stands for.

    ``fixed``: ``(sigma_s, sigma_t)`` of the start, the held value of a
    one-parameter fit.  ``physical(theta)`` is the fitted coefficients in
    scene units; ``logit_step`` and ``max_logit_step`` let a step of the
    logit grow with its distance from 0 (near albedo 0 or 1 the image hardly
    changes with it, so a fixed box would crawl there).
    """

    fixed: Float[Array, "2"]
    params: tuple = eqx.field(static=True, default=PARAMS)
    logit_step: float = eqx.field(static=True, default=0.5)
    max_logit_step: float = eqx.field(static=True, default=2.0)

    def sigma(self, theta) -> Float[Array, "2"]:
        """``(sigma_s, sigma_t)`` from theta (traced)."""
        clip = lambda x: jnp.exp(jnp.clip(x, LOG_SIGMA_T_MIN, LOG_SIGMA_T_MAX))  # noqa: E731
        if self.params == PARAMS:
            st = clip(theta[0])
            return jnp.stack([st * jax.nn.sigmoid(theta[1]), st])
        if self.params == ("sigma_t",):
            return jnp.stack([self.fixed[0], self.fixed[0] + clip(theta[0])])
        return jnp.stack([self.fixed[1] * jax.nn.sigmoid(theta[0]), self.fixed[1]])

    def physical(self, theta):
        sigma = self.sigma(theta)
        return jnp.stack([sigma[PARAMS.index(p)] for p in self.params])

    def noise(self, theta):
        """``(log sigma_t, log albedo)`` of the fitted coefficients (``sigma_t`` alone: log
        sigma_t; ``sigma_s`` alone: log albedo): the image is about as curved in log albedo
        at any albedo, and near albedo 1 it hardly changes with the logit."""
        s = self.sigma(theta)
        log_t, log_a = jnp.log(s[1]), jnp.log(s[0]) - jnp.log(s[1])
        if self.params == PARAMS:
            return jnp.stack([log_t, log_a])
        return jnp.stack([log_t if self.params == ("sigma_t",) else log_a])

    def noise_names(self) -> tuple:
        """The names of :meth:`noise`'s coordinates, for messages."""
        if self.params == PARAMS:
            return ("log sigma_t", "log albedo")
        return ("log sigma_t",) if self.params == ("sigma_t",) else ("log albedo",)

    def step_box(self, theta, max_step: float):
        lo, hi = -jnp.full_like(theta, max_step), jnp.full_like(theta, max_step)
        j = self.logit_index()
        if j is None:
            return lo, hi
        x = theta[j]
        m = jnp.minimum(jnp.maximum(max_step, self.logit_step * jnp.abs(x)), self.max_logit_step)
        lo = lo.at[j].set(jnp.maximum(-m, -LOGIT_BOUND - x))
        hi = hi.at[j].set(jnp.minimum(m, LOGIT_BOUND - x))
        return lo, hi

    def logit_index(self):
        """Index of the logit albedo in theta, or None."""
        return {PARAMS: 1, ("sigma_s",): 0}.get(self.params)

    def theta(self, sigma_s: float, sigma_t: float, albedo_clip: float = 1e-3) -> np.ndarray:
        """Unconstrained coordinates of ``(sigma_s, sigma_t)`` (host floats); the albedo is
        clipped into ``[albedo_clip, 1 - albedo_clip]``."""
        a = min(max(sigma_s / sigma_t, albedo_clip), 1 - albedo_clip)
        logit = math.log(a / (1 - a))
        if self.params == PARAMS:
            return np.array([math.log(sigma_t), logit], np.float32)
        if self.params == ("sigma_t",):
            return np.array([math.log(sigma_t - sigma_s)], np.float32)
        return np.array([logit], np.float32)


def values(coords: FogCoordinates, theta) -> dict:
    """``{"sigma_s": ..., "sigma_t": ...}`` as host floats."""
    s = np.asarray(coords.sigma(jnp.asarray(theta, jnp.float32)), np.float64)
    return {"sigma_s": float(s[0]), "sigma_t": float(s[1])}
