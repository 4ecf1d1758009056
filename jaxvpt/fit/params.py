"""The fit's parameterisation: unconstrained ``theta`` and the values it stands for.

A fit recovers any subset of ``PARAMS`` (the others are held at the start).
``theta`` holds, in this order and only for the fitted ones:

* the fog coefficients: both ``(log sigma_t, logit(sigma_s / sigma_t))``, so
  ``sigma_t > 0`` and ``0 < sigma_s < sigma_t`` by construction; ``sigma_t``
  alone ``log(sigma_t - sigma_s)`` (``sigma_s`` held); ``sigma_s`` alone
  ``logit(sigma_s / sigma_t)`` (``sigma_t`` held);
* ``g``: ``atanh(g)``, so ``-1 < g < 1``;
* ``exposure``: ``log exposure``.

The logs are clipped (``LOG_SIGMA_T_MIN``... ``LOG_EXPOSURE_BOUND``) so that no
step can reach inf or ``|g| = 1``, and a step keeps the logit within
``+-LOGIT_BOUND`` (albedo 6e-6 from 0 or 1), where float32 still resolves
``d albedo / d logit``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .coordinates import Coordinates

PARAMS = ("sigma_s", "sigma_t", "g", "exposure")
SIGMA = ("sigma_s", "sigma_t")
LOG_SIGMA_T_MIN, LOG_SIGMA_T_MAX = -40.0, 5.0
LOGIT_BOUND = 12.0
ATANH_G_BOUND = 3.8  # |g| <= 0.999
LOG_EXPOSURE_BOUND = 30.0


class FitError(ValueError):
    """A fit cannot start: bad target, init, mask or parameters."""


def check_params(params) -> tuple:
    """The fitted values in canonical order; a :class:`FitError` names bad ones."""
    params = tuple([params] if isinstance(params, str) else params)
    if not params or len(set(params)) != len(params) or any(p not in PARAMS for p in params):
        raise FitError(f"params = {params!r}: choose any of {', '.join(PARAMS)}, each at most once")
    return tuple(p for p in PARAMS if p in params)


class FogCoordinates(Coordinates):
    """``theta`` of the fitted ``params`` and the values it stands for.

    ``fixed``: ``(sigma_s, sigma_t, g, exposure)`` of the start, the held
    values.  ``physical(theta)`` is the fitted values in scene units;
    ``logit_step`` and ``max_logit_step`` let a step of the logit grow with its
    distance from 0 (near albedo 0 or 1 the image hardly changes with it, so a
    fixed box would crawl there).
    """

    fixed: Float[Array, "4"]
    params: tuple = eqx.field(static=True, default=SIGMA)
    logit_step: float = eqx.field(static=True, default=0.5)
    max_logit_step: float = eqx.field(static=True, default=2.0)

    @property
    def sigma_params(self) -> tuple:
        return tuple(p for p in self.params if p in SIGMA)

    def _index(self, name):
        """Index of ``name``'s coordinate in theta (``sigma_s``/``sigma_t`` share the block)."""
        return len(self.sigma_params) + ("g" in self.params and name == "exposure")

    def sigma(self, theta) -> Float[Array, "2"]:
        """``(sigma_s, sigma_t)`` from theta (traced)."""
        clip = lambda x: jnp.exp(jnp.clip(x, LOG_SIGMA_T_MIN, LOG_SIGMA_T_MAX))  # noqa: E731
        sp = self.sigma_params
        if sp == SIGMA:
            st = clip(theta[0])
            return jnp.stack([st * jax.nn.sigmoid(theta[1]), st])
        if sp == ("sigma_t",):
            return jnp.stack([self.fixed[0], self.fixed[0] + clip(theta[0])])
        if sp == ("sigma_s",):
            return jnp.stack([self.fixed[1] * jax.nn.sigmoid(theta[0]), self.fixed[1]])
        return self.fixed[:2]

    def values(self, theta) -> Float[Array, "4"]:
        """``(sigma_s, sigma_t, g, exposure)`` from theta (traced)."""
        s = self.sigma(theta)
        g, e = self.fixed[2], self.fixed[3]
        if "g" in self.params:
            g = jnp.tanh(jnp.clip(theta[self._index("g")], -ATANH_G_BOUND, ATANH_G_BOUND))
        if "exposure" in self.params:
            e = jnp.exp(jnp.clip(theta[self._index("exposure")], -LOG_EXPOSURE_BOUND, LOG_EXPOSURE_BOUND))
        return jnp.stack([s[0], s[1], g, e])

    def physical(self, theta):
        v = self.values(theta)
        return jnp.stack([v[PARAMS.index(p)] for p in self.params])

    def scale(self, theta):
        """What the tolerance is relative to: each value, but 1 for ``g`` (absolute)."""
        v = self.values(theta)
        return jnp.stack([jnp.ones_like(v[2]) if p == "g" else jnp.abs(v[PARAMS.index(p)]) for p in self.params])

    def noise(self, theta):
        """``log sigma_t`` and ``log albedo`` of the fitted coefficients (the image is about as
        curved in log albedo at any albedo, and near albedo 1 it hardly changes with the
        logit), ``g`` and ``log exposure``."""
        v = self.values(theta)
        out = {"sigma_t": jnp.log(v[1]), "sigma_s": jnp.log(v[0]) - jnp.log(v[1]), "g": v[2],
               "exposure": jnp.log(v[3])}
        sp = self.sigma_params
        names = (("sigma_t", "sigma_s") if sp == SIGMA else sp) + tuple(p for p in self.params if p not in SIGMA)
        return jnp.stack([out[n] for n in names])

    def noise_names(self) -> tuple:
        """The names of :meth:`noise`'s coordinates, for messages."""
        name = {"sigma_t": "log sigma_t", "sigma_s": "log albedo", "g": "g", "exposure": "log exposure"}
        sp = self.sigma_params
        return tuple(name[n] for n in (("sigma_t", "sigma_s") if sp == SIGMA else sp)
                     + tuple(p for p in self.params if p not in SIGMA))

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
        return {SIGMA: 1, ("sigma_s",): 0}.get(self.sigma_params)

    def theta(self, start: dict, albedo_clip: float = 1e-3) -> np.ndarray:
        """Unconstrained coordinates of ``start`` (host floats by name; the fitted ones
        needed); the albedo is clipped into ``[albedo_clip, 1 - albedo_clip]``."""
        out = []
        sp = self.sigma_params
        if sp:
            ss, st = start["sigma_s"], start["sigma_t"]
            a = min(max(ss / st, albedo_clip), 1 - albedo_clip)
            logit = math.log(a / (1 - a))
            out += {SIGMA: [math.log(st), logit], ("sigma_t",): [math.log(st - ss)], ("sigma_s",): [logit]}[sp]
        if "g" in self.params:
            out.append(math.atanh(min(max(start["g"], -0.999), 0.999)))
        if "exposure" in self.params:
            out.append(math.log(start["exposure"]))
        return np.array(out, np.float32)


def named(coords: FogCoordinates, v) -> dict:
    """``values(theta)`` by name, as host floats: ``sigma_s``, ``sigma_t`` and the fitted others."""
    v = np.asarray(v, np.float64)
    keep = SIGMA + tuple(p for p in coords.params if p not in SIGMA)
    return {p: float(v[PARAMS.index(p)]) for p in keep}

