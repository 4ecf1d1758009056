"""The residual of a fog fit: weighted differences of renders and the target.

:func:`fog_residual` is the ``fn`` of :class:`.solver.StochasticGaussNewton`:
it renders two independent images at ``theta`` in one program (the samples
of each pixel split in two groups) and returns their weighted differences
from the target.  Its derivative with respect to ``theta`` comes from the
same pass (:func:`jaxvpt.render_derivatives`), so ``jax.jvp`` and
``jax.jacfwd`` of it trace no derivative of the renderer.
"""

from __future__ import annotations

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..rendering.derivatives import render_derivatives
from ..scene.media.homogeneous import chromatic
from .params import FogCoordinates


class Proposal(eqx.Module):
    """The free-flight distance proposal of the fit's renders: a frozen mixture of
    ``sigma_t / span`` (weight ``eps``) and ``sigma_t``, so distances do not follow
    the coefficients being differentiated and weights stay bounded for any
    ``sigma_t >= sigma_t / span``.  ``eps`` grows from ``eps[0]`` to ``eps[1]`` with
    the optical depth of the camera rays between ``tau[0]`` and ``tau[1]``: the
    thin component keeps the weights of paths that reach the walls bounded in
    dense fog."""

    span: float = eqx.field(static=True, default=8.0)
    eps: tuple = eqx.field(static=True, default=(0.1, 0.25))
    tau: tuple = eqx.field(static=True, default=(2.0, 6.0))

    def __call__(self, sigma_t, fog_length):
        tau = sigma_t * fog_length
        f = jnp.clip((tau - self.tau[0]) / (self.tau[1] - self.tau[0]), 0.0, 1.0)
        eps = self.eps[0] + f * (self.eps[1] - self.eps[0])
        return jax.lax.stop_gradient(jnp.stack([sigma_t / self.span, sigma_t, eps]))


class BoxBlur(eqx.Module):
    """Normalised box filter of ``radius`` pixels over the image ``axes`` of ``x``
    (linear in ``x``; near an edge a pixel averages the neighbours inside)."""

    radius: int = eqx.field(static=True, default=2)
    axes: tuple = eqx.field(static=True, default=(0, 1))

    def __call__(self, x):
        r = self.radius
        if r <= 0:
            return x
        win = tuple(2 * r + 1 if a in self.axes else 1 for a in range(x.ndim))
        total = jax.lax.reduce_window(x, 0.0, jax.lax.add, win, (1,) * x.ndim, "SAME")
        # neighbours inside the image: a product of 1-D counts, from the static shape (a
        # reduce_window over ones would be constant-folded by XLA, seconds per call)
        count = np.ones((1,) * x.ndim)
        for a in self.axes:
            i = np.arange(x.shape[a])
            c = np.minimum(i, r) + np.minimum(x.shape[a] - 1 - i, r) + 1.0
            count = count * c.reshape([-1 if k == a else 1 for k in range(x.ndim)])
        return total / jnp.asarray(count, x.dtype)


class FogProblem(eqx.Module):
    """Everything :func:`fog_residual` needs; arrays are traced, so a new target,
    mask or start does not recompile.  ``scene``: the fit's render settings (``spp``: one
    render's); ``weight``: per-pixel weights
    (mask / local brightness); ``fog_length``: mean medium length of the camera
    rays (for the proposal).  ``groups``: independent renders per
    call (2 for the stochastic solver, 1 for a fixed-key objective);
    ``frozen_sigma_t``: if set, distances are drawn from the proposal at this
    extinction whatever sigma is (a fixed key then gives a smooth objective)."""

    scene: object
    target: Float[Array, "h w 3"]
    weight: Float[Array, "h w 3"]
    coordinates: FogCoordinates
    fog_length: Float[Array, ""]
    proposal: Proposal = Proposal()
    groups: int = eqx.field(static=True, default=2)
    frozen_sigma_t: Optional[Float[Array, ""]] = None


def _channels(scene) -> int:
    return 3 if chromatic(scene.medium) else 1


def _with_values(scene, v, proposal):
    """The scene at ``v = (sigma_s, sigma_t, g, exposure, scale_height)`` (flat, a coefficient
    per channel of a chromatic medium); ``g``, ``exposure`` and ``scale_height`` only where the
    scene has them (the fit's scene has them when they are fitted).  A chromatic medium samples by spectral
    MIS at the (detached) current coefficients instead of the grey proposal."""
    c = _channels(scene)
    ss, st = (v[0], v[1]) if c == 1 else (v[:c], v[c:2 * c])
    if c == 1:
        scene = eqx.tree_at(lambda s: s.medium.sigma_sample, scene, proposal, is_leaf=lambda x: x is None)
    scene = eqx.tree_at(lambda s: (s.medium.sigma_s, s.medium.sigma_t), scene, (ss, st))
    if scene.medium.g is not None:
        scene = eqx.tree_at(lambda s: s.medium.g, scene, v[2 * c])
    if scene.camera.exposure is not None:
        scene = eqx.tree_at(lambda s: s.camera.exposure, scene, v[2 * c + 1])
    if scene.medium.height_profile:
        scene = eqx.tree_at(lambda s: s.medium.scale_height, scene, v[2 * c + 2])
    return scene


@jax.custom_jvp
def fog_images(v, problem: FogProblem, key):
    """``problem.groups`` independent renders ``(groups, h, w, 3)`` at
    ``v = (sigma_s, sigma_t, g, exposure)``."""
    return _derivatives(v, problem, key).image


def _derivatives(v, problem, key):
    st = v[1] if problem.frozen_sigma_t is None else problem.frozen_sigma_t
    prop = problem.proposal(st, problem.fog_length) if _channels(problem.scene) == 1 else None
    scene = _with_values(problem.scene, v, prop)
    g = problem.groups  # independent renders of spp paths per pixel each, from one program
    d = render_derivatives(scene.replace(spp=g * scene.spp) if g > 1 else scene, key=key, groups=g)
    return d if problem.groups > 1 else jax.tree.map(lambda x: x[None], d)


@fog_images.defjvp
def _fog_images_jvp(primals, tangents):
    v, problem, key = primals
    (dv,) = tangents[:1]
    d = _derivatives(v, problem, key)
    c = _channels(problem.scene)
    per_channel = lambda x: x[:c] if c == 1 else x[:c].reshape((1,) * (d.image.ndim - 1) + (c,))  # noqa: E731
    ss, dss, dst = per_channel(v), per_channel(dv), per_channel(dv[c:])
    if c == 1:
        ss, dss, dst = ss[0], dss[0], dst[0]
    # a chromatic channel's image depends on its own coefficients only (the sampling is detached)
    ds = jnp.where(ss > 0, d.d_log_sigma_s / jnp.where(ss > 0, ss, 1.0), 0.0)  # dI / dsigma_s
    out = ds * dss + d.d_sigma_t * dst
    if d.d_g is not None:
        out = out + d.d_g * dv[2 * c]
    if problem.scene.camera.exposure is not None:  # the image is linear in the exposure
        out = out + d.image * (dv[2 * c + 1] / v[2 * c + 1])
    if d.d_scale_height is not None:
        out = out + d.d_scale_height * dv[2 * c + 2]
    return d.image, out


def fog_residual(theta, args):
    """``(render - target) * weight`` of ``problem.groups`` independent renders,
    ``(groups, h, w, 3)`` (two for :class:`.solver.StochasticGaussNewton`).

    ``args = (key, problem)``; the solver folds its step into the key.
    """
    key, problem = args
    v = problem.coordinates.values(theta)
    return (fog_images(v, problem, key) - problem.target[None]) * problem.weight[None]


def camera_fog_length(scene) -> float:
    """Length of the fog box along the camera's central ray, beyond the eye: the
    optical depth ``sigma_t * length`` sets the proposal's thin component
    (:class:`Proposal`; a heuristic for variance only, so a slab test on the host,
    without the scene's surfaces, is enough)."""
    eye, look = np.asarray(scene.camera.eye, np.float64), np.asarray(scene.camera.look_at, np.float64)
    d = (look - eye) / np.linalg.norm(look - eye)
    lo, hi = np.asarray(scene.medium.bounds.lo, np.float64), np.asarray(scene.medium.bounds.hi, np.float64)
    t0, t1 = 0.0, np.inf
    for k in range(3):
        if d[k] == 0.0:  # parallel to this slab: inside it or never
            if not lo[k] <= eye[k] <= hi[k]:
                return 0.0
            continue
        a, b = sorted(((lo[k] - eye[k]) / d[k], (hi[k] - eye[k]) / d[k]))
        t0, t1 = max(t0, a), min(t1, b)
    return float(max(t1 - t0, 0.0))
