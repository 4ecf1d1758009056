"""The fit's parameterisation: unconstrained ``theta`` and the values it stands for.

A fit recovers any subset of ``PARAMS`` (the others are held at the start).
``theta`` holds, in this order and only for the fitted ones:

* the fog coefficients, one per channel of a chromatic medium (3) or one for
  a grey one: both ``(log sigma_t, logit(sigma_s / sigma_t))``, so
  ``sigma_t > 0`` and ``0 < sigma_s < sigma_t`` by construction; ``sigma_t``
  alone ``log(sigma_t - sigma_s)`` (``sigma_s`` held); ``sigma_s`` alone
  ``logit(sigma_s / sigma_t)`` (``sigma_t`` held);
* ``g``: ``atanh(g)``, so ``-1 < g < 1``;
* ``exposure``: ``log exposure``;
* ``scale_height`` (height fog): ``log scale_height``.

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

from .solver.coordinates import Coordinates

PARAMS = ("sigma_s", "sigma_t", "g", "exposure", "scale_height")
SIGMA = ("sigma_s", "sigma_t")
LOG_SIGMA_T_MIN, LOG_SIGMA_T_MAX = -40.0, 5.0
LOGIT_BOUND = 12.0
ATANH_G_BOUND = 3.8  # |g| <= 0.999
LOG_EXPOSURE_BOUND = 30.0
LOG_SCALE_HEIGHT_MIN, LOG_SCALE_HEIGHT_MAX = -10.0, 40.0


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

    ``fixed``: ``(sigma_s, sigma_t, g, exposure, scale_height)`` of the start, the held
    values, flat (``channels`` entries each for the coefficients; ``scale_height`` 0 in
    homogeneous fog).
    ``physical(theta)`` is the fitted values in scene units, flat in
    ``params`` order (:meth:`labels` names them); ``logit_step`` and
    ``max_logit_step`` let a step of the logit grow with its distance from 0
    (near albedo 0 or 1 the image hardly changes with it, so a fixed box would
    crawl there).
    """

    fixed: Float[Array, " n"]
    params: tuple = eqx.field(static=True, default=SIGMA)
    channels: int = eqx.field(static=True, default=1)
    logit_step: float = eqx.field(static=True, default=0.5)
    max_logit_step: float = eqx.field(static=True, default=2.0)

    @property
    def sigma_params(self) -> tuple:
        return tuple(p for p in self.params if p in SIGMA)

    def _blocks(self) -> tuple:
        """The blocks of theta, in order: ``(name, size)``; the sigma ones are
        ``"log sigma_t"``, ``"logit"`` (albedo) and ``"log sigma_a"``."""
        c, sp = self.channels, self.sigma_params
        sig = {SIGMA: (("log sigma_t", c), ("logit", c)), ("sigma_t",): (("log sigma_a", c),),
               ("sigma_s",): (("logit", c),), (): ()}[sp]
        return sig + tuple((p, 1) for p in ("g", "exposure", "scale_height") if p in self.params)

    def _split(self, theta) -> dict:
        out, i = {}, 0
        for name, n in self._blocks():
            out[name] = theta[i:i + n]
            i += n
        return out

    def sigma(self, theta) -> Float[Array, "2 *c"]:
        """``(sigma_s, sigma_t)`` from theta (traced): shape ``(2,)`` for a grey medium,
        ``(2, 3)`` for a chromatic one."""
        c = self.channels
        clip = lambda x: jnp.exp(jnp.clip(x, LOG_SIGMA_T_MIN, LOG_SIGMA_T_MAX))  # noqa: E731
        b, ss, st = self._split(theta), self.fixed[:c], self.fixed[c:2 * c]
        if "log sigma_t" in b:
            st = clip(b["log sigma_t"])
            ss = st * jax.nn.sigmoid(b["logit"])
        elif "log sigma_a" in b:
            st = ss + clip(b["log sigma_a"])
        elif "logit" in b:
            ss = st * jax.nn.sigmoid(b["logit"])
        out = jnp.stack([ss, st])
        return out[:, 0] if c == 1 else out

    def values(self, theta) -> Float[Array, " n"]:
        """``(sigma_s, sigma_t, g, exposure, scale_height)`` from theta (traced), flat like ``fixed``."""
        c, b = self.channels, self._split(theta)
        g, e, h = self.fixed[2 * c:2 * c + 1], self.fixed[2 * c + 1:2 * c + 2], self.fixed[2 * c + 2:]
        if "g" in b:
            g = jnp.tanh(jnp.clip(b["g"], -ATANH_G_BOUND, ATANH_G_BOUND))
        if "exposure" in b:
            e = jnp.exp(jnp.clip(b["exposure"], -LOG_EXPOSURE_BOUND, LOG_EXPOSURE_BOUND))
        if "scale_height" in b:
            h = jnp.exp(jnp.clip(b["scale_height"], LOG_SCALE_HEIGHT_MIN, LOG_SCALE_HEIGHT_MAX))
        return jnp.concatenate([self.sigma(theta).reshape(-1), g, e, h])

    def _slices(self) -> dict:
        c = self.channels
        return {"sigma_s": slice(0, c), "sigma_t": slice(c, 2 * c), "g": slice(2 * c, 2 * c + 1),
                "exposure": slice(2 * c + 1, 2 * c + 2), "scale_height": slice(2 * c + 2, 2 * c + 3)}

    def physical(self, theta):
        v, sl = self.values(theta), self._slices()
        return jnp.concatenate([v[sl[p]] for p in self.params])

    def labels(self) -> tuple:
        """Names of :meth:`physical`'s entries: ``sigma_t`` or ``sigma_t[r]`` ...."""
        return tuple(f"{p}[{ch}]" if p in SIGMA and self.channels > 1 else p
                     for p in self.params for ch in ("rgb" if p in SIGMA and self.channels > 1 else "-"))

    def scale(self, theta):
        """What the tolerance is relative to: each value, but 1 for ``g`` (absolute)."""
        x = self.physical(theta)
        absolute = jnp.asarray([lab == "g" for lab in self.labels()])
        return jnp.where(absolute, 1.0, jnp.abs(x))

    def noise(self, theta):
        """``log sigma_t`` and ``log albedo`` of the fitted coefficients (the image is about as
        curved in log albedo at any albedo, and near albedo 1 it hardly changes with the
        logit), ``g``, ``log exposure`` and ``log scale_height``."""
        v, sl = self.values(theta), self._slices()
        log_t, log_a = jnp.log(v[sl["sigma_t"]]), jnp.log(v[sl["sigma_s"]]) - jnp.log(v[sl["sigma_t"]])
        part = {"log sigma_t": log_t, "logit": log_a, "log sigma_a": log_t, "g": v[sl["g"]],
                "exposure": jnp.log(v[sl["exposure"]]), "scale_height": jnp.log(v[sl["scale_height"]])}
        return jnp.concatenate([part[name] for name, _ in self._blocks()])

    def noise_names(self) -> tuple:
        """The names of :meth:`noise`'s coordinates, for messages."""
        name = {"log sigma_t": "log sigma_t", "logit": "log albedo", "log sigma_a": "log sigma_t", "g": "g",
                "exposure": "log exposure", "scale_height": "log scale_height"}
        return tuple(name[b] + (f"[{ch}]" if n > 1 else "") for b, n in self._blocks()
                     for ch in ("rgb" if n > 1 else "-"))

    def step_box(self, theta, max_step: float):
        lo, hi = -jnp.full_like(theta, max_step), jnp.full_like(theta, max_step)
        j = self.logit_index()
        if j is None:
            return lo, hi
        idx = jnp.arange(j, j + self.channels)
        x = theta[j:j + self.channels]
        m = jnp.minimum(jnp.maximum(max_step, self.logit_step * jnp.abs(x)), self.max_logit_step)
        lo = lo.at[idx].set(jnp.maximum(-m, -LOGIT_BOUND - x))
        hi = hi.at[idx].set(jnp.minimum(m, LOGIT_BOUND - x))
        return lo, hi

    def logit_index(self):
        """Index of the (first) logit albedo in theta, or None."""
        i = 0
        for name, n in self._blocks():
            if name == "logit":
                return i
            i += n
        return None

    def theta(self, start: dict, albedo_clip: float = 1e-3) -> np.ndarray:
        """Unconstrained coordinates of ``start`` (host values by name, the coefficients a
        float or one per channel); the albedo is clipped into ``[albedo_clip, 1 - albedo_clip]``."""
        c = self.channels
        ss, st = (np.broadcast_to(np.asarray(start[p], np.float64), (c,)) for p in SIGMA)
        a = np.clip(ss / st, albedo_clip, 1 - albedo_clip)
        block = {"log sigma_t": lambda: np.log(st), "logit": lambda: np.log(a / (1 - a)),
                 "log sigma_a": lambda: np.log(st - ss), "g": lambda: [math.atanh(min(max(start["g"], -0.999), 0.999))],
                 "exposure": lambda: [math.log(start["exposure"])],
                 "scale_height": lambda: [math.log(start["scale_height"])]}
        out = [np.asarray(block[name](), np.float64) for name, _ in self._blocks()]
        return np.concatenate(out).astype(np.float32) if out else np.zeros((0,), np.float32)

    def group(self, x) -> dict:
        """Flat entries in ``params`` order (``physical``'s layout) by name: a float, or a
        list per channel for a chromatic coefficient."""
        x, out, i = np.asarray(x, np.float64), {}, 0
        for p in self.params:
            n = self.channels if p in SIGMA else 1
            out[p] = float(x[i]) if n == 1 else [float(v) for v in x[i:i + n]]
            i += n
        return out


def flat_values(start: dict, channels: int) -> np.ndarray:
    """:class:`FogCoordinates`' ``fixed`` for the values ``start`` (by name)."""
    parts = [np.broadcast_to(np.asarray(start[p], np.float64), (channels,)) for p in SIGMA]
    return np.concatenate(parts + [[start["g"]], [start["exposure"]], [start.get("scale_height") or 0.0]])


def named(coords: FogCoordinates, v) -> dict:
    """``values(theta)`` by name, as host values: ``sigma_s``, ``sigma_t`` and the fitted
    others (a list per channel for a chromatic coefficient)."""
    v, sl = np.asarray(v, np.float64), coords._slices()
    keep = SIGMA + tuple(p for p in coords.params if p not in SIGMA)

    def one(p):
        x = v[sl[p]]
        return float(x[0]) if x.shape[0] == 1 else [float(a) for a in x]

    return {p: one(p) for p in keep}
