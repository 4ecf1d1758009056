"""Inverse rendering: recover sigma_s and sigma_t from a target image.

The residual is ``(render(scene(theta), key) - target) * weight`` per pixel
and channel.  Solvers:

* ``gn`` (default): stochastic Gauss-Newton.  Every iteration renders twice
  with fresh independent keys, each with a forward-mode Jacobian; residuals
  are weighted by the per-pixel noise measured so far; after burn-in the
  step (the model's minimum over a box of allowed steps) uses the window's
  mean Jacobian, and the estimate is the mean of the iterates in the window,
  taken in theta (dropped in halves while they still drift).  It
  converges to the coefficients whose *mean* image matches the target.
  It starts from the best point of a grid presearch on 16x16 block means,
  refined by a few Gauss-Newton steps there (``coarse_steps``).
* ``lm``, ``bfgs``, ``adam``: optimistix's Levenberg-Marquardt, BFGS (on
  the L2 loss) and optax's Adam through ``optx.OptaxMinimiser``, each on one
  fixed-key objective.  Within one solve the key is fixed (common random
  numbers) and free-flight distances are drawn from the extinction the solve
  started at (``HomogeneousMedium.sigma_sample``), so the objective is a
  smooth, deterministic function of theta.  Its minimum is that of
  ``|mean - target|^2 + variance(theta)``, not the truth: these solvers are
  biased at low spp and kept for comparison.

Parameterisation (unconstrained ``theta``, values reported in scene units):

* both coefficients: ``theta = (log sigma_t, logit(sigma_s / sigma_t))``, so
  ``sigma_t > 0`` and ``0 < sigma_s < sigma_t`` by construction;
* ``sigma_t`` alone: ``theta = log(sigma_t - sigma_s)``;
* ``sigma_s`` alone: ``theta = logit(sigma_s / sigma_t)``.

Uncertainty: the Gauss-Newton covariance ``s^2 (J^T J)^-1``,
``s^2 = sum r^2 / (n - p)``, with J the Jacobian of the residual with respect
to the coefficients in scene units, gives ``stderr`` and the correlation
(for ``gn`` on the window's mean image and Jacobian).  ``gn`` also reports
``mc_stderr``, the Monte Carlo error of its averaged estimate, and
``total_stderr``, that combined with the target's part of the residual's
sandwich covariance (:func:`_target_covariance`; the residual behind
``stderr`` already holds the averaged renders' noise).  gn picks its
estimator and path thinning from the optical depth (:func:`gn_settings`)
and the render pairs it averages per iteration from its step's noise
(:data:`GN_STEP_NOISE`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import math
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import camera as camera_mod, geometry, medium as medium_mod
from .render import render

PARAMS = ("sigma_s", "sigma_t")
SOLVERS = ("lm", "gn", "bfgs", "adam")
ADAM_LR = 0.05  # Adam's step in log sigma_t / logit albedo (the baseline of experiments/fit_fog.py)
# Defaults chosen from the depth-truncation measurement in the README.
# thin_depth 6 (bounces 6-11 on a quarter of the paths, 12-17 on a sixteenth, ...): in cornell_fog
# a render of the fit costs 0.027 s against 0.039 s with stop 13's thin_depth 8, at the same
# one-render spread (python experiments/fit_parts.py --samplers --renders 256).  The stratified
# sampler changed that spread by less than its uncertainty there (3.46% against 3.43%), so the
# fit keeps independent numbers.
FIT_DEFAULTS = dict(spp=16, max_depth=24, thin_depth=6, sampler="independent")
# The estimator, thinning and spp of gn: unless ``fit(estimator=..., thin_depth=..., spp=...)`` names
# them, gn picks them from the optical depth tau of the camera rays at its start (after the presearch,
# which renders at GN_SPP), :func:`gn_settings`.
# Below GN_DENSE_TAU: "equiangular", whose NEE sample along the ray carries more information per
# second of rendering, and thin_depth 6; above: "freeflight", where equiangular NEE loses
# (python experiments/fit_parts.py --samplers --scene S --rows 0,1 --renders 256, 64x64, 16 spp,
# max_depth 24, thin_depth 6: rendering seconds for a 1% standard error; cornell_fog, tau 1.2:
# freeflight 0.28 s, equiangular 0.17 s; dense.toml with sigma 2.5e-3 / 2e-3, tau 3: 0.91 s against
# 0.89 s, the crossover; dense, tau 6: 0.37 s against 1.13 s), and no thinning: thinning's x4 and x16
# weights on the deep bounces that carry dense fog's light made the fit's errors heavy-tailed
# (python experiments/fit_bias.py --scene dense --keys 12 --max-depth 24 --target-per-key:
# +17.7% +- 7.9% / +9.6% +- 4.2% with thin_depth 6, +6.6% +- 3.3% / +4.7% +- 1.6% with 8,
# +4.7% +- 2.5% / +3.0% +- 1.2% without, the last with calibrated error bars).  The fixed-key solvers
# keep the scene's estimator and FIT_DEFAULTS' thinning.  With transmittance-branch gn failed in the
# recovery study (white fog from 5x too dense stopped at +19%).
GN_DENSE_TAU = 3.0
GN_SPP = 4  # gn's spp per render (its presearch's too), 16 above GN_DENSE_TAU (see gn_settings)


def gn_settings(tau: float) -> dict:
    """The ``estimator``, ``thin_depth`` and ``spp`` gn renders with after its presearch, at
    camera-ray optical depth ``tau`` (see GN_DENSE_TAU; above it :func:`fit` repeats the
    presearch at 16 spp).  Below it 4 spp (the presearch's too): over 32 keys from 5x too
    dense at 64x64 (python experiments/bench.py --fit gn --size 64 --spp 4 --fit-steps 96
    --fit-key 7 ... 38) the median fit settled within 1% after 0.74 s,
    against 1.05 s with 4 spp after a 16-spp presearch and (keys 7-22) 1.05 s at 16 spp; dense
    fog gets 16 spp, where the many-key bias check was made."""
    if tau < GN_DENSE_TAU:
        return dict(estimator="equiangular", thin_depth=FIT_DEFAULTS["thin_depth"], spp=GN_SPP)
    return dict(estimator="freeflight", thin_depth=0, spp=FIT_DEFAULTS["spp"])


NO_FOG_DEPTH = 0.2  # below this optical depth across the fog box's diagonal the fit warns "no fog"
ALBEDO_CLIP = 1e-3  # init albedos are clipped into [ALBEDO_CLIP, 1 - ALBEDO_CLIP]


class FitError(ValueError):
    """A fit cannot start: bad target, init, mask or parameters."""


@dataclasses.dataclass
class FitResult:
    """Fitted coefficients with their uncertainty and the history of the solve.

    ``values``/``stderr``: scene units; ``correlation``: p x p, ordered as
    ``params``.  ``restart_values``: one dict per solve (first from ``init``,
    then one per restart); ``values`` is their mean and ``spread`` their
    sample standard deviation (the Monte Carlo error of one fit; zero
    restarts give none).  ``mc_stderr`` (solver ``gn``): the Monte Carlo
    standard error of the averaged estimate, from the spread of its iterates
    (corrected for their autocorrelation).  ``total_stderr``: the error to
    quote.  For gn, ``stderr`` (the GN covariance ``s^2 (J^T J)^-1``) comes
    from the residual of the averaged image, which holds the averaged
    renders' noise (already in ``mc_stderr``) and the target's noise and any
    model mismatch; ``total_stderr`` is ``sqrt(mc_stderr^2 + c)``, ``c`` the
    target's part of the sandwich covariance of the residual
    (:func:`_target_covariance`); for the other solvers it is ``stderr``.
    ``renders`` counts renders (each
    with its Jacobian); ``pairs`` (gn): the render pairs averaged per
    iteration at the end (:data:`GN_STEP_NOISE`), ``pairs_history`` per
    iteration; ``step_sd`` (gn): the measured standard deviation of one
    iteration's step at the end, in log sigma_t and log albedo (``NOISE_NAMES``).  ``result`` is optimistix's result message
    ("successful" when it terminated normally; for gn: when ``tol`` was met).
    ``value_history``: the iterates; ``estimate_history``: the estimate
    after each iteration (gn: the running average after burn-in);
    ``time_history``: seconds since the fit started (compilation included).
    """

    params: tuple
    values: dict
    stderr: dict
    correlation: list
    iterations: int
    renders: int
    wall_s: float
    compile_s: float
    loss_history: list
    value_history: list
    result: str
    solver: str
    spp: int
    max_depth: int
    estimator: str
    restart_values: list = dataclasses.field(default_factory=list)
    spread: Optional[dict] = None
    mc_stderr: Optional[dict] = None
    estimate_history: list = dataclasses.field(default_factory=list)
    time_history: list = dataclasses.field(default_factory=list)
    interrupted: bool = False
    warnings: list = dataclasses.field(default_factory=list)
    total_stderr: Optional[dict] = None
    thin_depth: Optional[int] = None
    pairs: int = 1
    pairs_history: list = dataclasses.field(default_factory=list)
    step_sd: Optional[dict] = None

    @property
    def success(self) -> bool:
        return self.result == "successful" and not self.interrupted

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"success": self.success}

    def table(self) -> str:
        rows = [f"{'param':<8} {'value':>12} {'total err':>11} {'rel':>7} {'GN stderr':>11}"
                + ("  MC error" if self.mc_stderr else "") + ("  spread" if self.spread else "")]
        for p in self.params:
            v, e = self.values[p], (self.total_stderr or self.stderr)[p]
            rel = e / abs(v) if v else float("inf")
            line = f"{p:<8} {v:12.5g} {e:11.3g} {rel:7.2%} {self.stderr[p]:11.3g}"
            if self.mc_stderr:
                line += f"  {self.mc_stderr[p]:8.3g}"
            if self.spread:
                line += f"  {self.spread[p]:.3g}"
            rows.append(line)
        if len(self.params) == 2:
            rows.append(f"correlation {self.correlation[0][1]:+.3f}")
        rows.append(
            f"{self.solver}: {self.iterations} iterations, {self.renders} renders"
            + (f" (up to {self.pairs} pairs per iteration)" if self.pairs > 1 else "") + f", {self.wall_s:.2f} s "
            f"(+{self.compile_s:.2f} s compile), {self.result}" + (", interrupted" if self.interrupted else "")
        )
        rows += [f"warning: {w}" for w in self.warnings]
        return "\n".join(rows)


# ----------------------------------------------------------------------------- parameterisation


def _check_params(params) -> tuple:
    params = tuple(params)
    if not params or len(set(params)) != len(params) or any(p not in PARAMS for p in params):
        raise FitError(f"params = {params!r}: choose one or both of {PARAMS}, each once")
    return tuple(p for p in PARAMS if p in params)  # canonical order


def to_theta(params, sigma_s, sigma_t):
    """Unconstrained coordinates of (sigma_s, sigma_t) for the fitted ``params``."""
    c = ALBEDO_CLIP
    if params == PARAMS:
        a = min(max(sigma_s / sigma_t, c), 1 - c)
        return np.array([math.log(sigma_t), math.log(a / (1 - a))])
    if params == ("sigma_t",):
        return np.array([math.log(sigma_t - sigma_s)])
    a = min(max(sigma_s / sigma_t, c), 1 - c)
    return np.array([math.log(a / (1 - a))])


def from_theta(params, theta, fixed_s, fixed_t):
    """(sigma_s, sigma_t) from theta; works on traced arrays."""
    # log sigma_t is clipped to [-40, 5] (sigma_t below ~4e-18 or above ~148 per unit)
    # so that no solver step can reach inf and produce NaN
    if params == PARAMS:
        st = jnp.exp(jnp.clip(theta[0], -40.0, 5.0))
        return st * jax.nn.sigmoid(theta[1]), st
    if params == ("sigma_t",):
        return fixed_s, fixed_s + jnp.exp(jnp.clip(theta[0], -40.0, 5.0))
    return fixed_t * jax.nn.sigmoid(theta[0]), fixed_t


def _sigma_host(params, theta, fixed) -> tuple:
    """:func:`from_theta` in numpy on the host (no device dispatch per iteration)."""
    th = np.asarray(theta, np.float64)
    sig = lambda x: 1.0 / (1.0 + math.exp(-float(x)))  # noqa: E731
    fs, ft = fixed
    if params == PARAMS:
        st = math.exp(float(np.clip(th[0], -40.0, 5.0)))
        return st * sig(th[1]), st
    if params == ("sigma_t",):
        return float(fs), float(fs) + math.exp(float(np.clip(th[0], -40.0, 5.0)))
    return float(ft) * sig(th[0]), float(ft)


PROPOSAL_SPAN = 8.0  # the thin component of the distance proposal is sigma_t / PROPOSAL_SPAN
# Weight of the thin component against the optical depth tau of the camera rays' fog (their mean
# medium length to the first surface, times sigma_t): PROPOSAL_EPS[0] up to tau = PROPOSAL_TAU[0],
# PROPOSAL_EPS[1] from PROPOSAL_TAU[1] on, linear between.  Measured at 64x64, 16 spp, max_depth 24
# (rendering seconds for a 1% standard error, python experiments/fit_parts.py --compare --scene S):
# in cornell_fog (tau 1.4) weights 0.5 / 0.25 / 0.1 / 0 (plain free flight) need 2.3 / 1.6 / 1.2 /
# 1.0 s; in dense fog (tau 7) 5.7 / 5.5 / 9.4 / 14.3 s: the thin component pays where camera rays
# rarely reach the walls and costs information elsewhere.  With thinning (the fit's default since),
# 0.5 is the worst of them in dense fog: over 512 renders at 32x32, the image total's relative sd per
# render is 0.26 with 0.5 (as with plain free flight), 0.15 with 0.25, 0.13 with 0.1, and
# python experiments/fit_bias.py --scene dense --keys 12 --max-depth 24 --target-per-key gave
# +16.8% +- 2.9% / +8.2% +- 1.6% with 0.5 against +6.6% +- 3.3% / +4.7% +- 1.6% with 0.25.
PROPOSAL_EPS = (0.1, 0.25)
PROPOSAL_TAU = (2.0, 6.0)


def _proposal(sigma_t, fog_length: Optional[float] = None) -> np.ndarray:
    """Frozen free-flight proposal for a solve at ``sigma_t``: ``(sigma_t / 8, sigma_t, eps)``.

    A mixture of exponentials with ``sigma_t / 8`` (weight ``eps``) and
    ``sigma_t``: weights stay bounded for any true sigma_t >= sigma_t / 8,
    and the dense component keeps the variance near that of plain free
    flight.  ``eps`` grows with the optical depth of the camera rays
    (``sigma_t * fog_length``, see ``PROPOSAL_EPS``); without ``fog_length``
    it is 1/2 (the fixed-key solvers': with 0.1, ``lm`` did not move from its
    start in tests/test_fit.py, its Jacobian being from an independent key).
    """
    if fog_length is None:
        return np.array([sigma_t / PROPOSAL_SPAN, sigma_t, 0.5])
    tau = float(sigma_t) * fog_length
    f = min(max((tau - PROPOSAL_TAU[0]) / (PROPOSAL_TAU[1] - PROPOSAL_TAU[0]), 0.0), 1.0)
    eps = PROPOSAL_EPS[0] + f * (PROPOSAL_EPS[1] - PROPOSAL_EPS[0])
    return np.array([sigma_t / PROPOSAL_SPAN, sigma_t, eps])


def camera_fog_length(scene, n: int = 16) -> float:
    """Mean length of fog along camera rays through an n x n grid of pixel centres, up to
    their first surface (rays that leave the scene count their whole medium part)."""
    cam = dataclasses.replace(scene.camera, width=n, height=n)
    return float(_camera_fog_length(cam, scene.quads, scene.boxes, scene.lights, scene.medium))


@eqx.filter_jit
def _camera_fog_length(cam, quads, boxes, lights, medium):
    # compiled (op by op it took 0.1 s of every fit's start); the scene's parts only, so a
    # change of spp or max_depth does not recompile it
    n2 = cam.width * cam.height
    pix = jnp.arange(n2)
    half = jnp.full((n2,), 0.5, medium.sigma_t.dtype)
    o, d = camera_mod.generate_rays(cam, pix, half, half)
    hit = geometry.closest_hit(quads, boxes, lights, o, d, jnp.full((n2,), geometry.MISS))
    _, length = medium_mod.medium_segment(medium, o, d, hit.t)
    length = jnp.where(jnp.isfinite(length), length, 0.0)
    return jnp.mean(length)


def _with_sigma(scene, sigma_s, sigma_t, proposal):
    return eqx.tree_at(
        lambda s: (s.medium.sigma_s, s.medium.sigma_t, s.medium.sigma_sample),
        scene,
        (sigma_s, sigma_t, proposal),
        is_leaf=lambda x: x is None,
    )


# ----------------------------------------------------------------------------- residuals


class _Problem(eqx.Module):
    """Everything the residual needs; arrays are traced, so restarts do not recompile."""

    scene: Any
    target: jax.Array
    weight: jax.Array  # mask / scale
    fixed: jax.Array  # (sigma_s, sigma_t) of the scene, for one-parameter fits
    params: tuple = eqx.field(static=True)


def _render_at(sigma, scene, key, proposal):
    return render(_with_sigma(scene, sigma[0], sigma[1], proposal), key=key)


@jax.custom_jvp
def _image(sigma, scene, keys, proposal):
    """The render at ``sigma`` with ``keys[0]``; its derivative comes from ``keys[1]``.

    Decorrelating the Jacobian from the residual makes the Gauss-Newton
    equations ``J^T r = 0`` unbiased for the mean image.  With one key for
    both, the fit minimises ``|mean - target|^2 + variance(sigma)`` and drifts
    toward coefficients that render with less noise (measured: sigma_s 3x too
    low at 32x32, 16 spp, from a start at the truth).
    """
    return _render_at(sigma, scene, keys[0], proposal)


JACOBIAN_BLUR = 2  # box-filter radius (pixels) applied to the Jacobian images


def _box_blur(img, r: int):
    """Normalised box filter of radius r over the two image axes (linear in img)."""
    if r <= 0:
        return img
    ones = jnp.ones(img.shape[:2] + (1,), img.dtype)
    win = (2 * r + 1, 2 * r + 1, 1)

    def box(x):
        return jax.lax.reduce_window(x, 0.0, jax.lax.add, win, (1, 1, 1), "SAME")

    return box(img) / box(ones)


@_image.defjvp
def _image_jvp(primals, tangents):
    sigma, scene, keys, proposal = primals
    value = _render_at(sigma, scene, keys[0], proposal)
    _, d = jax.jvp(lambda s: _render_at(s, scene, keys[1], proposal), (sigma,), (tangents[0],))
    # dI/dsigma is smooth across the image (sigma is global); blurring it removes most of its
    # Monte Carlo noise, which would otherwise inflate J^T J and shrink every Gauss-Newton step.
    # Any Jacobian independent of keys[0] keeps J^T r = 0 unbiased at the truth.
    return value, _box_blur(d, JACOBIAN_BLUR)


def _residual_sigma(sigma, problem: _Problem, keys, proposal):
    return ((_image(sigma, problem.scene, keys, proposal) - problem.target) * problem.weight).ravel()


def _residual(theta, args):
    problem, key, proposal = args
    ss, st = from_theta(problem.params, theta, problem.fixed[0], problem.fixed[1])
    return _residual_sigma(jnp.stack([ss, st]), problem, key, proposal)


def _loss(theta, args):
    r = _residual(theta, args)
    return 0.5 * jnp.sum(r * r), None


NOISE_STREAM = 0x7FFFFFFF  # fold_in index of the key used for the noise estimate
NOISE_FLOOR = 0.01  # standard deviations are floored at this fraction of the mean target


def _pixel_noise(scene, ss, st, key, fog_length):
    """Mean and per-pixel standard deviation of one fit render at (ss, st).

    Estimated from an independent render (its own key) with ``scene.spp``
    samples per pixel; the sd is that of a ``scene.spp``-sample pixel mean.
    """
    from .render import render_stats

    dtype = scene.medium.sigma_t.dtype
    s = _with_sigma(scene, jnp.asarray(ss, dtype), jnp.asarray(st, dtype), jnp.asarray(_proposal(st, fog_length), dtype))
    stats = render_stats(s, key=key)
    return np.asarray(stats.mean, np.float64), np.asarray(stats.stderr, np.float64)


RELATIVE_FLOOR = 0.1


def _relative_weights(target, mask, t_mean):
    """``mask / (target + RELATIVE_FLOOR * mean)``: relative residuals (first solve)."""
    # normalised convolution: masked-out pixels do not leak into their neighbours' weights
    local = _blur(target * mask) / np.maximum(_blur(mask), 1e-12)
    return (mask / (local + RELATIVE_FLOOR * t_mean)).astype(np.float32)


def _blur(img, r: int = 1):
    """Box filter of radius r (edge-replicated): weights from a less noisy target."""
    p = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    out = np.zeros_like(img, dtype=np.float64)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out += p[dy:dy + img.shape[0], dx:dx + img.shape[1]]
    return out / (2 * r + 1) ** 2


def _weights(sd, mask, t_mean):
    """``mask / sd`` for weighted least squares, sd floored at NOISE_FLOOR * mean target."""
    return mask / np.sqrt(sd**2 + (NOISE_FLOOR * t_mean) ** 2)


# ----------------------------------------------------------------------------- stochastic Gauss-Newton


class GNRenders(NamedTuple):
    """Two independent renders at theta and their derivative images."""

    image_a: jax.Array  # (h, w, 3)
    image_b: jax.Array
    d_a: jax.Array  # d image / d theta_j, box-blurred: (p, h, w, 3)
    d_b: jax.Array
    dsigma: jax.Array  # d (sigma_s, sigma_t) / d theta: (2, p)


GN_MAX_STEP = 0.5  # largest step per coordinate of theta (log sigma_t, logit albedo) ...
# ... except logit albedo, whose step may reach GN_LOGIT_STEP * |logit|: near albedo 0 or 1 the image hardly
# changes with the logit, and 0.5 per step took 8 iterations from a presearch start at albedo 0.995 to 0.8
# (at most GN_LOGIT_MAX_STEP), and gn keeps the logit within +-GN_LOGIT_BOUND (albedo 6e-6 from 0 or 1), where
# float32 still resolves d albedo / d logit (a fog-free target drives it outward without limit)
GN_LOGIT_STEP, GN_LOGIT_MAX_STEP, GN_LOGIT_BOUND = 0.5, 2.0, 12.0


GN_VARIANCE_BLUR = 2  # box radius (pixels) over which the per-pixel variance is averaged
GN_SHRINK = 2.0  # channel correlations are shrunk by GN_SHRINK / (GN_SHRINK + pairs measured)
GN_MIN_AVERAGE = 8  # iterates averaged before the tolerance may stop a gn fit
# after burn-in, derivative images are rendered every GN_JACOBIAN_EVERY-th iteration only (the step uses
# the window's mean Jacobian); the others render the two images alone, at 0.66-0.71x the cost
# (64x64, 16 spp, max_depth 24: python experiments/fit_parts.py)
GN_JACOBIAN_EVERY = 4
# render pairs per iteration: a GN iterate's noise is that of one iteration's renders (full steps), and the
# average of noisy iterates is biased where the image is curved in theta, by about the iterates' variance
# times the curvature.  After each step with the window's Jacobian (from GN_PAIRS_AFTER such steps on),
# the step's noise is the mean of their half-differences^2 (fireflies included), measured in NOISE_NAMES
# (log sigma_t and log albedo: a logit step moves log albedo by (1 - albedo) times as much, and the image
# is about as curved in log albedo at any albedo, while near albedo 1 it hardly changes with the logit);
# where its sd exceeds GN_STEP_NOISE, gn raises the independent pairs averaged per iteration (at most
# GN_MAX_PAIRS) to what brings it below, drops the noisier iterates from the average and goes on from their
# mean.  One pair's step sd (python experiments/step_noise.py): cornell_fog 64x64 at 4 spp 0.022-0.033 /
# 0.018-0.027, 32x32 0.04 / 0.03 (unbiased at one pair, experiments/fit_bias.py); white 32x32 0.06-0.09 /
# 0.03-0.05; dense at 16 spp, 32x32 0.07-0.13 / 0.08-0.13 and 16x16 0.15-0.33 / 0.14-0.27 (leaned +1% and
# +3% in sigma_t at one pair).
# (0.05 in log albedo is stop 16's 0.25 in logit albedo at albedo 0.8, these scenes' albedo.)
GN_STEP_NOISE = (0.06, 0.05)
GN_MAX_PAIRS = 8
GN_PAIRS_AFTER = 4
PAIRS_STREAM = 0x7FFF0000  # fold_in index (plus the pair) of an iteration's further pairs' keys


def _logit_index(params):
    """Index of logit albedo in theta, or None."""
    return {PARAMS: 1, ("sigma_s",): 0}.get(tuple(params))


def _step_limits(params, theta) -> np.ndarray:
    """The box ``(lo, hi)`` (``(2, p)``) the step of each coordinate of theta must stay in:
    ``+-GN_MAX_STEP``, or more for a far-out logit, and for the logit no further than
    ``+-GN_LOGIT_BOUND``."""
    logit = _logit_index(params)
    lim = np.full(len(theta), GN_MAX_STEP)
    lo, hi = -lim, lim.copy()
    if logit is not None:
        x = float(theta[logit])
        m = min(max(GN_MAX_STEP, GN_LOGIT_STEP * abs(x)), GN_LOGIT_MAX_STEP)
        lo[logit], hi[logit] = max(-m, -GN_LOGIT_BOUND - x), min(m, GN_LOGIT_BOUND - x)
    return np.stack([lo, hi])


def _bounded_step(H, g, lo, hi):
    """The minimiser of the Gauss-Newton model ``g.s + s.H.s / 2`` over the box
    ``[lo, hi]`` (``-H^-1 g`` where that is inside): exactly, by trying every
    face (each coordinate free, at ``lo`` or at ``hi``, the free ones solved
    given the others; ``3^p`` cases, ``p <= 2``).

    Scaling the whole step down instead (direction kept) froze fits whose
    albedo reached 1: there the logit's column of J vanishes, its step is
    huge, and scaling it to the logit's bound left sigma_t's step at ~1e-5
    (dense fog at 16x16: the iterate stuck at +47% / +18% for 8 iterations;
    white fog, albedo 1: fits stopped 1-1.5% off, python experiments/fit_fog.py --truths white).
    """
    p = len(g)
    best, best_q = np.zeros(p), 0.0
    for faces in itertools.product((None, 0, 1), repeat=p):
        s = np.array([0.0 if f is None else (lo, hi)[f][j] for j, f in enumerate(faces)])
        free = np.array([f is None for f in faces])
        if free.any():
            fixed = ~free
            s[free] = -np.linalg.pinv(H[np.ix_(free, free)]) @ (g[free] + H[np.ix_(free, fixed)] @ s[fixed])
        s = np.clip(s, lo, hi)
        q = float(g @ s + 0.5 * s @ H @ s)
        if np.isfinite(q) and q < best_q:
            best, best_q = s, q
    return best


def _window_mean(derivs: list, w0: int):
    """Mean of the derivative images from index ``w0`` on (entries may be None:
    iterations without them); the latest one if the window has none; None if
    there is none at all."""
    have = [d for d in derivs[w0:] if d is not None]
    if not have:
        have = [d for d in derivs if d is not None][-1:]
    return np.mean(have, 0) if have else None


def _window_noise(derivs: list, dnoise: list, w0: int):
    """The half-differences matching :func:`_window_mean`'s derivative images."""
    have = [n for d, n in zip(derivs[w0:], dnoise[w0:]) if d is not None]
    if not have:
        have = [n for d, n in zip(derivs, dnoise) if d is not None][-1:]
    return have


def _sigma_of(problem: _Problem):
    """theta -> (sigma_s, sigma_t) as one array, for the fitted ``problem.params``."""
    return lambda th: jnp.stack(from_theta(problem.params, th, problem.fixed[0], problem.fixed[1]))


@eqx.filter_jit
def _gn_renders(theta, problem: _Problem, key, proposal) -> GNRenders:
    """Two renders with independent keys and their forward-mode Jacobians (one tangent
    per fitted coordinate of theta), the Jacobian images box-blurred: sigma is
    global, so dI/dsigma is smooth and the blur removes most of its noise.  The two
    renders are one program ``vmap``-ed over their keys (half the compile time of two)."""
    sigma_of = _sigma_of(problem)
    sigma = sigma_of(theta)
    dsig = jax.jacfwd(sigma_of)(theta)  # (2, p)

    def linearise(k):
        f = lambda s: _render_at(s, problem.scene, k, proposal)  # noqa: E731
        img, d = jax.vmap(lambda t: jax.jvp(f, (sigma,), (t,)), in_axes=1, out_axes=(None, 0))(dsig)
        return img, jax.vmap(lambda x: _box_blur(x, JACOBIAN_BLUR))(d)

    img, d = jax.vmap(linearise)(jax.random.split(key))
    return GNRenders(img[0], img[1], d[0], d[1], dsig)


@eqx.filter_jit
def _gn_images(theta, problem: _Problem, key, proposal) -> GNRenders:
    """:func:`_gn_renders` without the derivative images (``d_a = d_b = None``): the
    iterations after burn-in that reuse the window's mean Jacobian.  Same keys,
    so the images equal those of :func:`_gn_renders`."""
    sigma_of = _sigma_of(problem)
    sigma = sigma_of(theta)
    img = jax.vmap(lambda k: _render_at(sigma, problem.scene, k, proposal))(jax.random.split(key))
    return GNRenders(img[0], img[1], None, None, jax.jacfwd(sigma_of)(theta))


def _mean_renders(rs: list) -> GNRenders:
    """The mean of independent :class:`GNRenders` at one theta (render a with a, b with b)."""
    if len(rs) == 1:
        return rs[0]
    mean = lambda xs: None if xs[0] is None else sum(np.asarray(x, np.float64) for x in xs) / len(xs)  # noqa: E731
    return GNRenders(*(mean([getattr(r, f) for r in rs]) for f in ("image_a", "image_b", "d_a", "d_b")),
                     dsigma=rs[0].dsigma)


NOISE_NAMES = ("log sigma_t", "log albedo")  # where a step's noise is measured (GN_STEP_NOISE's order)


def _noise_coordinates(params) -> tuple:
    """Which of NOISE_NAMES each coordinate of theta moves (the one-parameter fits:
    ``sigma_t`` moves log sigma_t, ``sigma_s`` log albedo, sigma_t held)."""
    logit = _logit_index(params)
    return tuple(1 if j == logit else 0 for j in range(len(params)))


def _noise_scale(params, theta, fixed) -> np.ndarray:
    """d (its NOISE_NAMES coordinate) / d theta per coordinate of theta: 1 for log
    sigma_t, ``1 - albedo`` for logit albedo (d log a / d logit a) and for the
    ``sigma_t`` fit's log sigma_a (d log sigma_t / d log sigma_a)."""
    ss, st = _sigma_host(params, theta, fixed)
    one_minus_a = 1.0 - ss / st if st > 0 else 1.0
    if params == PARAMS:
        return np.array([1.0, one_minus_a])
    return np.array([one_minus_a])


def pairs_needed(params, step_var) -> int:
    """Render pairs per iteration that bring a step's noise below :data:`GN_STEP_NOISE`:
    ``step_var`` ``(k, p)`` holds ``k`` unbiased estimates of the variance of one
    pair's step (in the NOISE_NAMES coordinate each theta coordinate of ``params``
    moves, :func:`_noise_scale`); their mean is the variance
    (the rare fireflies of heavy-tailed renders included: they are what throws
    iterates far).  In ``[1, GN_MAX_PAIRS]``."""
    thr = np.asarray(GN_STEP_NOISE, np.float64)[list(_noise_coordinates(params))]
    var = np.mean(np.asarray(step_var, np.float64), axis=0)
    need = float(np.max(var / thr**2))
    return int(min(GN_MAX_PAIRS, max(1, math.ceil(need)))) if np.isfinite(need) else GN_MAX_PAIRS


def whiten(L, x):
    """``L @ x`` per pixel: ``L`` ``(h, w, 3, 3)``, ``x`` ``(..., h, w, 3)``."""
    return np.einsum("hwab,...hwb->...hwa", L, x)


GN_MIN_SHRINK = 0.25  # the noise correction of H removes at most this fraction ... (see _denoised)


def _denoised(H, Hc):
    """``Hc`` (an unbiased but noisy estimate of the noise-free ``J^T J``) kept within
    ``[GN_MIN_SHRINK, 1] * H`` in every direction (``H``: the noise-inflated one),
    by clipping the eigenvalues of ``H^-1/2 Hc H^-1/2``."""
    e, V = np.linalg.eigh(H)
    if not np.all(e > 0) or not np.all(np.isfinite(Hc)):
        return H
    S, Si = (V * np.sqrt(e)) @ V.T, (V / np.sqrt(e)) @ V.T
    mu, Q = np.linalg.eigh(Si @ Hc @ Si)
    return S @ (Q * np.clip(mu, GN_MIN_SHRINK, 1.0)) @ Q.T @ S


def _gn_step(r: GNRenders, target, L, d_mean_sigma=None, limits=None, d_noise=None):
    """The Gauss-Newton step in theta (numpy, float64), kept within the box ``limits``
    (``(lo, hi)`` per coordinate, default ``+-GN_MAX_STEP``; see :func:`_step_limits`
    and :func:`_bounded_step`).

    ``L``: ``(h, w, 3, 3)`` per-pixel whitening (``L^T L`` = the inverse of the
    covariance of a pixel's three channels: they share paths, so their noise
    is correlated; see :func:`_whitening`).  Residuals and derivative images
    are whitened per pixel (generalised least squares).
    Without ``d_mean_sigma``: ``g = (J_a^T r_b + J_b^T r_a) / 2`` pairs each
    residual with the other render's Jacobian (so ``E[g] = 0`` where the mean
    image equals the target) and ``H = (J_a^T J_a + J_b^T J_b) / 2``, which
    the Jacobians' noise inflates (shorter steps), so ``H`` is replaced by
    ``(J_a^T J_b + J_b^T J_a) / 2``, whose mean is the noise-free ``J^T J``
    (kept within ``[GN_MIN_SHRINK, 1]`` of ``H``, :func:`_denoised`).  With
    ``d_mean_sigma`` (the mean derivative images in scene units over earlier
    iterations, independent of these renders): ``J`` from it,
    ``g = J^T (r_a + r_b) / 2``, ``H = J^T J`` less the noise estimate from
    ``d_noise`` (the half-differences of each pair of derivative images behind the mean,
    scene units): a full Gauss-Newton step, and successive iterates are nearly
    independent.
    Returns ``(step, loss, half_diff)``: ``half_diff`` is half the difference
    of the (unclipped) steps that render a and render b alone give; its square
    is an unbiased estimate of the step's variance from the renders' noise.
    """
    f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
    t, L = f64(target), f64(L)
    ra, rb = whiten(L, f64(r.image_a) - t).ravel(), whiten(L, f64(r.image_b) - t).ravel()
    p = r.dsigma.shape[1]
    if d_mean_sigma is None:
        Ja = whiten(L, f64(r.d_a)).reshape(p, -1).T
        Jb = whiten(L, f64(r.d_b)).reshape(p, -1).T
        ga, gb = Jb.T @ ra, Ja.T @ rb
        H = _denoised(0.5 * (Ja.T @ Ja + Jb.T @ Jb), 0.5 * (Ja.T @ Jb + Jb.T @ Ja))
    else:
        cols = _fitted_rows(p, r)
        J = whiten(L, d_mean_sigma).reshape(p, -1).T @ f64(r.dsigma)[cols]  # scene units -> theta
        ga, gb = J.T @ ra, J.T @ rb
        H = J.T @ J
        if d_noise:  # the mean's noise: sum_k delta_k delta_k^T / n^2
            D = [whiten(L, dk).reshape(p, -1).T @ f64(r.dsigma)[cols] for dk in d_noise]
            H = _denoised(H, H - sum(x.T @ x for x in D) / len(D) ** 2)
    Hinv = np.linalg.pinv(H)
    half_diff = 0.5 * (Hinv @ (ga - gb))
    box = np.stack([np.full(p, -GN_MAX_STEP), np.full(p, GN_MAX_STEP)]) if limits is None else np.asarray(limits)
    if np.all(np.isfinite(H)) and np.all(np.isfinite(ga + gb)):
        step = _bounded_step(H, 0.5 * (ga + gb), box[0], box[1])
    else:
        step = np.zeros(p)
    return step, 0.25 * float(ra @ ra + rb @ rb), half_diff


def _fitted_rows(p: int, r: GNRenders):
    """Rows of dsigma for the fitted coefficients (both, or the one that moves)."""
    if p == 2:
        return [0, 1]
    ds = np.abs(np.asarray(r.dsigma, np.float64)[:, 0])
    return [int(np.argmax(ds))]


def _d_sigma(r: GNRenders, half_difference: bool = False):
    """Mean derivative images of the two renders in scene units of the fitted coefficients
    (None for renders without them); with ``half_difference``, half their difference
    (whose square estimates the mean's noise variance)."""
    if r.d_a is None:
        return None
    p = r.d_a.shape[0]
    ds = np.asarray(r.dsigma, np.float64)[_fitted_rows(p, r)]  # (p, p): d sigma_fitted / d theta
    da, db = np.asarray(r.d_a, np.float64), np.asarray(r.d_b, np.float64)
    d = 0.5 * (da - db) if half_difference else 0.5 * (da + db)
    return np.einsum("jhwc,jk->khwc", d, np.linalg.inv(ds))


def _target_covariance(J, r, L, cov_render, renders: int):
    """The covariance of the fitted coefficients from the target's noise and any model
    mismatch: the sandwich ``A^-1 (B - B_render) A^-1`` with ``A = J^T J``, ``B`` the
    sum over pixels of ``(J_p^T r_p)(J_p^T r_p)^T`` (heteroscedasticity-consistent:
    whatever the target's noise is per pixel, heavy tails included) and ``B_render``
    that sum's expectation from the averaged renders' own noise (already in
    ``mc_stderr``).  ``J``: whitened derivative images ``(p, h, w, 3)``; ``r``: the
    whitened residual of the averaged image ``(h, w, 3)``; ``L``: the whitening;
    ``cov_render``: one render's per-pixel channel covariance ``(h, w, 3, 3)``;
    ``renders``: how many renders the averaged image holds.  Clipped to be positive
    semi-definite.  Where the target's noise has the shape the weights assume,
    this is the GN covariance times the target's share of the residual; in dense
    fog it was not (16384-spp targets at 32x32: the GN part was 3x too small).
    It cannot see rare bright paths that the one target lacks: in dense fog at
    32x32 it is 1.4x short of the targets' responses (python
    experiments/fit_bias.py --scene dense --size 32 ... --reference-spp 262144)."""
    A = np.einsum("jhwc,khwc->jk", J, J)
    score = np.einsum("jhwc,hwc->hwj", J, r).reshape(-1, J.shape[0])
    M = np.einsum("hwab,hwbc,hwdc->hwad", L, cov_render, L) / max(renders, 1)  # L C L^T / renders
    B = score.T @ score - np.einsum("jhwa,hwab,khwb->jk", J, M, J)
    Ai = np.linalg.inv(A)
    e, V = np.linalg.eigh(Ai @ B @ Ai)
    return (V * np.clip(e, 0.0, None)) @ V.T


def _covariance_per_path(cs_sum, cs_n, spp: int, floor: float):
    """One path's 3x3 channel covariance per pixel, ``(h, w, 3, 3)``: the measured one
    box-blurred over the pixels measured, plus ``spp * floor^2`` on the diagonal (as
    if each pixel had ``spp`` paths and the sd floor of :func:`_weights`)."""
    h, w = cs_sum.shape[:2]
    n = _blur(cs_n.reshape(h, w, 1).astype(np.float64), GN_VARIANCE_BLUR)
    c = (_blur(cs_sum.reshape(h, w, 9), GN_VARIANCE_BLUR) / np.where(n > 0, n, 1.0)).reshape(h, w, 3, 3)
    # shrink the correlations toward 0 while few pairs are measured (a noisy 3x3 estimate
    # has near-singular directions, which whitening would amplify)
    lam = (GN_SHRINK / (GN_SHRINK + cs_n.reshape(h, w).astype(np.float64)))[..., None, None]
    diag = np.eye(3) * np.einsum("hwcc->hwc", c)[..., None, :]
    return (1 - lam) * c + lam * diag + spp * floor**2 * np.eye(3)


def _whitening(cs_sum, cs_n, counts, mask, t_mean, spp: int):
    """Per-pixel ``L`` with ``L^T L`` the inverse covariance of the pixel's mean over its
    ``counts`` paths (sd floored at ``NOISE_FLOOR * t_mean`` per channel), times the
    mask per channel; 0 without paths."""
    floor = NOISE_FLOOR * t_mean
    c = _covariance_per_path(cs_sum, cs_n, spp, 0.0) / np.maximum(counts, 1.0)[..., None] + floor**2 * np.eye(3)
    L = np.swapaxes(np.linalg.cholesky(np.linalg.inv(c)), -1, -2)  # L^T L = c^-1
    return np.where(counts[..., None] > 0, L * mask[..., None, :], 0.0)


def _diagonal_whitening(weight):
    """Diagonal ``L`` from per-channel weights ``(h, w, 3)``."""
    return np.eye(3) * np.asarray(weight, np.float64)[..., None, :]


GN_BURN_Z = 2.0  # burn-in also ends once every coordinate's step is within this many of its noise sds
# (measured from the two renders' separate steps, from the second iteration on)


def _burned_in(steps: list) -> bool:
    """Burn-in ends once every coordinate's step has changed sign (the iterate
    has crossed the fixed point and now moves by noise)."""
    if len(steps) < 2:
        return False
    s = np.sign(np.asarray(steps))
    return bool(np.all(np.any(s[1:] * s[0] < 0, axis=0)))


GN_DRIFT_Z = 3.0  # halves of the averaging window differing by more than this many errors: drift


def _drifting(window: np.ndarray) -> bool:
    """Whether the iterates still trend: the means of the window's two halves differ
    by more than ``GN_DRIFT_Z`` combined standard errors in some coordinate
    (a Geweke-style check; needs 8 iterates)."""
    k = window.shape[0]
    if k < GN_MIN_AVERAGE:
        return False
    a, b = window[: k // 2], window[k // 2:]
    se = np.hypot(_mc_stderr(a), _mc_stderr(b))
    return bool(np.any(np.abs(b.mean(0) - a.mean(0)) > GN_DRIFT_Z * se))


def _theta_average(params, window: np.ndarray, fixed) -> tuple:
    """The estimate from the window of iterates (rows of theta): the mean in theta,
    mapped to scene units, and its Monte Carlo standard error there (of the
    iterates linearised about the mean, so the delta method with the
    autocorrelation correction of :func:`_mc_stderr`).

    Averaging theta, not sigma: a GN iterate's noise is linear in the renders'
    noise, so it has mean 0 in theta; ``sigma = exp(log sigma_t)`` of a noisy
    iterate is biased up by about half its variance, which averaging does not
    remove (by that formula 0.03% at cornell_fog's 2.5% iterate noise, 2-5% at
    the 20-30% of dense fog at 16x16).
    """
    mean = window.mean(0)
    ss, st = _sigma_host(params, mean, fixed)
    est = {"sigma_s": ss, "sigma_t": st}
    at = lambda th: np.array([dict(zip(PARAMS, _sigma_host(params, th, fixed)))[p] for p in params])  # noqa: E731
    h = 1e-6
    jac = np.stack([(at(mean + h * e) - at(mean - h * e)) / (2 * h) for e in np.eye(len(params))], 1)
    return est, _mc_stderr(at(mean) + (window - mean) @ jac.T)


def _mc_stderr(samples: np.ndarray) -> np.ndarray:
    """Standard error of the mean of autocorrelated iterates (rows): sd / sqrt(K),
    inflated by (1 + rho) / (1 - rho), with rho the lag-1 autocorrelation
    corrected for its small-sample bias (``+ (1 + 3 rho) / K``, Kendall's
    approximation) and clipped to [0, 0.9]."""
    k = samples.shape[0]
    if k < 3:
        return np.full(samples.shape[1], np.inf)
    x = samples - samples.mean(0)
    var = (x * x).sum(0) / (k - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.nan_to_num((x[1:] * x[:-1]).sum(0) / (x * x).sum(0))
    rho = np.clip(rho + (1 + 3 * rho) / k, 0.0, 0.9)
    return np.sqrt(var / k * (1 + rho) / (1 - rho))


def _make_solver(name, rtol, atol):
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "adam":  # first-order baseline (what Mitsuba-style inverse rendering uses)
        import optax

        return optx.OptaxMinimiser(optax.adam(ADAM_LR), rtol=rtol, atol=atol)
    raise FitError(f"solver = {name!r}: expected one of {SOLVERS}")


def _result_message(result) -> str:
    msg = optx.RESULTS[result]
    return msg.strip().split(".")[0] if msg else "successful"


@eqx.filter_jit
def _covariance(sigma, problem, key, proposal):
    """J (scene units, only fitted columns), residual at sigma."""
    r = _residual_sigma(sigma, problem, key, proposal)
    J = jax.jacfwd(_residual_sigma)(sigma, problem, key, proposal)
    return r, J


# ----------------------------------------------------------------------------- input checks


def _load_target(target, scene):
    where = "target"
    if isinstance(target, (str, Path)):
        from .io import read_exr

        where = str(target)
        try:
            target = read_exr(target)
        except Exception as e:  # OpenEXR raises several kinds
            raise FitError(f"{where}: cannot read EXR ({e})") from None
    t = np.asarray(target, np.float32)
    if t.ndim == 3 and t.shape[-1] == 4:
        t = t[..., :3]
    want = (scene.height, scene.width, 3)
    if t.shape != want:
        raise FitError(
            f"{where}: image is {t.shape} (height, width, channels) but the scene's camera renders "
            f"{want}; set width/height to match"
        )
    bad = ~np.isfinite(t)
    if bad.any():
        n = int(bad.any(-1).sum())
        raise FitError(f"{where}: {n} pixel(s) are NaN or infinite; mask them out or repair the image")
    if (t < 0).any():
        raise FitError(f"{where}: {int((t < 0).any(-1).sum())} pixel(s) are negative")
    return t, where


def _check_mask(mask, scene):
    if mask is None:
        return np.ones((scene.height, scene.width, 3), np.float32)
    m = np.asarray(mask)
    if m.shape == (scene.height, scene.width):
        m = np.repeat(m[..., None], 3, -1)
    if m.shape != (scene.height, scene.width, 3):
        raise FitError(f"mask has shape {m.shape}; expected ({scene.height}, {scene.width}) or with 3 channels")
    m = m.astype(np.float32)
    if m.sum() < 3:
        raise FitError("mask selects no pixels")
    return m


def _check_init(init, scene, params):
    ss, st = float(scene.medium.sigma_s), float(scene.medium.sigma_t)
    init = dict(init or {})
    unknown = set(init) - set(PARAMS)
    if unknown:
        raise FitError(f"init has unknown key(s) {sorted(unknown)}; expected {PARAMS}")
    for k, v in init.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise FitError(f"init {k} = {v!r} must be a finite number")
    ss, st = float(init.get("sigma_s", ss)), float(init.get("sigma_t", st))
    if st <= 0:
        raise FitError(f"init sigma_t = {st:g} must be > 0 (the fit works with log sigma_t)")
    if ss < 0:
        raise FitError(f"init sigma_s = {ss:g} must be >= 0")
    if ss > st:
        raise FitError(f"init sigma_s = {ss:g} exceeds sigma_t = {st:g} (need sigma_s <= sigma_t)")
    if params == ("sigma_t",) and st <= ss:
        raise FitError(f"fitting sigma_t alone needs init sigma_t > sigma_s = {ss:g}")
    return ss, st


# ----------------------------------------------------------------------------- the fit


def _one_blas_thread(f):
    """Run ``f`` with numpy's BLAS limited to one thread (``threadpoolctl``, where installed).

    The fit's host-side algebra between renders (``J.T @ J`` over every pixel, ...)
    woke OpenBLAS's threads, which then spin-wait and took a core from the next
    render: in cornell_fog at 64x64 an image-only gn call took 0.112 s inside a
    fit against 0.078 s replayed alone, and 0.080 s inside a fit with one BLAS
    thread (40-iteration fit 5.9 -> 4.5 s; ad hoc trace of the compiled calls).
    """

    @functools.wraps(f)
    def wrapped(*args, **kwargs):
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # (optional: the fit is only slower without it)
            limits = contextlib.nullcontext()
        else:
            limits = threadpool_limits(limits=1, user_api="blas")
        with limits:
            return f(*args, **kwargs)

    return wrapped


@_one_blas_thread
def fit(
    scene,
    target,
    *,
    params: Sequence[str] = PARAMS,
    init: Optional[dict] = None,
    solver: str = "gn",
    spp: Optional[int] = None,
    max_depth: Optional[int] = None,
    estimator: Optional[str] = None,
    thin_depth: Optional[int] = None,
    sampler: Optional[str] = None,
    key: Optional[jax.Array] = None,
    mask=None,
    restarts: int = 0,
    presearch: bool = True,
    coarse_steps: Optional[int] = None,
    max_steps: int = 64,
    tol: float = 0.005,
    rtol: float = 1e-4,
    atol: float = 1e-8,
    callback: Optional[Callable[[dict], None]] = None,
) -> FitResult:
    """Fit the fog coefficients of ``scene`` so that its render matches ``target``.

    ``target``: ``(height, width, 3)`` linear radiance (array) or an EXR path;
    its size must match the scene's camera.  ``init``: starting values in
    scene units (default: the scene's own).  ``max_depth`` defaults to
    ``FIT_DEFAULTS`` (deep enough that depth truncation biases the fit less
    than its standard error; see the README); ``estimator``, ``thin_depth``
    and ``spp`` (``gn``, default: :func:`gn_settings` of the camera rays'
    optical depth at the start, after the presearch, which renders at 4 spp:
    ``"equiangular"``, thinning after every 6 bounces
    (:func:`jaxvpt.integrator.thin`) and 4 spp below ``GN_DENSE_TAU`` = 3,
    ``"freeflight"`` without thinning at 16 spp above; the other solvers:
    the scene's estimator, thin_depth 6 and 16 spp); ``sampler``
    (default ``"independent"``) is the renders' sampler.  ``key``: the fit's PRNG key
    (use a different one than any jaxvpt render that made the target).
    ``mask``: ``(h, w)`` or ``(h, w, 3)`` weights or booleans (0 excludes).
    ``presearch``: first evaluate the loss on a coarse grid around ``init``
    (sigma_t x 1/8 .. 8, several albedos) and start from the best point;
    measured necessary for starts 5x off (``gn``: the mismatch of the mean
    image, from two cheaper renders per point; the other solvers: their own
    fixed-key loss).  ``coarse_steps`` (``gn``, default ``GN_COARSE_STEPS`` = 6):
    Gauss-Newton steps on the presearch's 16x16 block grid before the full-size
    fit (images larger than 16x16 only; 0 skips them and their compilation,
    about 20 s at 64x64).  ``tol`` (``gn``): stop once the
    Monte Carlo error of the estimate is below ``tol`` relative for every
    coefficient (``max_steps`` bounds the iterations of every solver);
    where one render pair's step is noisier than ``GN_STEP_NOISE``, ``gn``
    averages more independent pairs per iteration (``FitResult.pairs``).
    ``callback(info)`` is called after every iteration with a dict of
    ``iteration``, ``solve``, ``loss``, ``values``, ``best_values``,
    ``best_loss`` (for ``gn``, ``best_values`` is the current estimate, and
    ``pairs`` the render pairs the iteration averaged, see ``GN_STEP_NOISE``).
    Ctrl-C stops the fit and returns the best values so far (``gn``: the
    current estimate) with ``interrupted=True``.
    """
    t_start = time.perf_counter()
    if scene.medium is None:
        raise FitError("the scene has no [medium]: there are no fog coefficients to fit")
    params = _check_params(params)
    if solver not in SOLVERS:
        raise FitError(f"solver = {solver!r}: expected one of {SOLVERS}")
    if not isinstance(max_steps, int) or max_steps < 1:
        raise FitError(f"max_steps = {max_steps!r} must be a positive integer")
    coarse_steps = GN_COARSE_STEPS if coarse_steps is None else coarse_steps
    if not isinstance(coarse_steps, int) or coarse_steps < 0:
        raise FitError(f"coarse_steps = {coarse_steps!r} must be a non-negative integer")
    if not isinstance(restarts, int) or restarts < 0:
        raise FitError(f"restarts = {restarts!r} must be a non-negative integer")
    scene = scene.replace(
        spp=spp or (GN_SPP if solver == "gn" else FIT_DEFAULTS["spp"]),
        max_depth=FIT_DEFAULTS["max_depth"] if max_depth is None else max_depth,
        estimator=estimator,
        thin_depth=FIT_DEFAULTS["thin_depth"] if thin_depth is None else thin_depth,
        sampler=sampler or FIT_DEFAULTS["sampler"],
    )
    tgt, where = _load_target(target, scene)
    m = _check_mask(mask, scene)
    ss0, st0 = _check_init(init, scene, params)
    key = jax.random.key(0x5EED) if key is None else key
    dtype = scene.medium.sigma_t.dtype

    # weights: 1 / (per-pixel Monte Carlo standard deviation of the fit's render), estimated
    # from an independent render at the start values (guarded: black targets fail clearly)
    t_init = time.perf_counter()
    fog_len = camera_fog_length(scene) if solver == "gn" else None
    init_mean, sd = _pixel_noise(scene, ss0, st0, jax.random.fold_in(key, NOISE_STREAM), fog_len)
    t_init = time.perf_counter() - t_init  # mostly compilation on a first fit
    t_mean = float((tgt * m).sum() / m.sum())
    r_mean = float((init_mean * m).sum() / m.sum())
    if t_mean <= 1e-6 * max(r_mean, 1e-30):
        raise FitError(
            f"{where}: the target is black or nearly so (mean {t_mean:.3g} against {r_mean:.3g} rendered "
            f"at the init): check its units/exposure and the scene's light"
        )
    problem = _Problem(
        scene=scene, target=jnp.asarray(tgt), weight=jnp.asarray(_relative_weights(tgt, m, t_mean)),
        fixed=jnp.asarray([ss0, st0], dtype), params=params,
    )
    opt = None if solver == "gn" else _make_solver(solver, rtol, atol)
    minimiser = solver in ("bfgs", "adam")
    fn = _loss if minimiser else _residual_aux
    tags = frozenset()
    step, terminate, covariance = _Timed(_step_jit), _Timed(_terminate_jit), _Timed(_covariance)

    gn_iter, gn_images, gn_coarse = _Timed(_gn_renders), _Timed(_gn_images), _Timed(_gn_renders)
    grid_loss, fixed_loss, grid_loss_dense = _Timed(_grid_loss), _Timed(_loss_jit), _Timed(_grid_loss)
    gn_out: dict = {}

    def solve_gn(theta0, solve_key, solve_index, history, best):
        """Stochastic Gauss-Newton: fresh keys every iteration, residuals whitened per pixel
        with the measured channel covariance, and the estimate averaged over the iterates
        after burn-in."""
        y = np.asarray(theta0, np.float64)
        L = _diagonal_whitening(problem.weight)
        counts = np.full((scene.height, scene.width, 1), float(scene.spp))  # paths per pixel
        cs_sum, cs_n = np.zeros(tgt.shape + (3,)), np.zeros(counts.shape)  # one path's channel covariance
        message = _result_message(optx.RESULTS.nonlinear_max_steps_reached)
        steps_seen, after, images, derivs, se, start, w0, noise, dnoise = [], [], [], [], None, None, 0, [], []
        pairs, step_var = 1, []  # render pairs per iteration; one pair's step variance after burn-in
        est = {"sigma_s": ss0, "sigma_t": st0}
        fixed = (ss0, st0)
        for i in range(max_steps):
            ss, st = _sigma_host(params, y, fixed)
            # burn-in pairs each render's residual with the other's Jacobian; afterwards the step uses
            # the window's mean Jacobian, refreshed every GN_JACOBIAN_EVERY-th iteration
            j_mean = None if start is None else _window_mean(derivs, w0)
            j_noise = None if j_mean is None else _window_noise(derivs, dnoise, w0)
            jac = j_mean is None or (i - start) % GN_JACOBIAN_EVERY == 0
            y_, key_, prop_ = jnp.asarray(y, dtype), jax.random.fold_in(solve_key, i), jnp.asarray(_proposal(st, fog_len), dtype)
            render = gn_iter if jac else gn_images
            rr = _mean_renders([render(y_, problem, key_ if j == 0 else jax.random.fold_in(key_, PAIRS_STREAM + j),
                                       prop_) for j in range(pairs)])
            used_pairs = pairs
            d_now = _d_sigma(rr)
            step, loss, half_diff = _gn_step(rr, tgt, L, j_mean, _step_limits(params, y), j_noise)
            if i >= 1:  # (the whitening is measured from iteration 1 on)
                noise.append(half_diff**2)
            if j_mean is not None:  # (one pair's step variance, in NOISE_NAMES at the renders' iterate)
                step_var.append((half_diff * _noise_scale(params, y, fixed))**2 * pairs)
            # the step is within its noise: the iterate has reached the fixed point
            quiet = len(noise) >= 2 and bool(np.all(np.abs(step) < GN_BURN_Z * np.sqrt(np.mean(noise, 0))))
            ia, ib = np.asarray(rr.image_a, np.float64), np.asarray(rr.image_b, np.float64)
            dab = ia - ib
            cs_sum += 0.5 * dab[..., :, None] * dab[..., None, :] * counts[..., None]  # one path's covariance
            cs_n += counts > 0
            # the next iteration's whitening, from the noise measured so far (independent of its keys)
            L = _whitening(cs_sum, cs_n, counts, m, t_mean, scene.spp)
            if start is not None:  # renders made at the previous (averaged-over) iterate
                images.append(0.5 * (ia + ib))
                derivs.append(d_now)
                dnoise.append(_d_sigma(rr, half_difference=True))
            y = np.asarray(y, np.float64) + step  # (the step box keeps the logit within +-GN_LOGIT_BOUND)
            ss, st = _sigma_host(params, y, fixed)
            vals = {"sigma_s": ss, "sigma_t": st}
            steps_seen.append(step)
            if start is None and (quiet or _burned_in(steps_seen) or i + 1 >= max_steps // 2):
                start = i + 1  # iterates from here on are averaged
            elif start is not None:
                after.append(np.array(y))
            est = dict(vals)
            if len(step_var) >= GN_PAIRS_AFTER and pairs < GN_MAX_PAIRS and i + 1 + 2 * GN_MIN_AVERAGE <= max_steps:
                need = pairs_needed(params, step_var)
                if need > pairs:  # more renders per iteration from now on: the noisier iterates are dropped,
                    if len(after) > w0:  # and the next starts from their mean (not a far, noisy one)
                        y = np.mean(after[w0:], 0)
                        est = dict(zip(("sigma_s", "sigma_t"), _sigma_host(params, y, fixed)))
                    pairs, step_var, w0 = need, [], len(after)
                    counts = np.full(counts.shape, float(scene.spp * pairs))
                    L = _whitening(cs_sum, cs_n, counts, m, t_mean, scene.spp)
            drifting = False
            if len(after) > w0:  # the mean of the iterates in the window (since burn-in, less any drift)
                if _drifting(np.asarray(after[w0:])):
                    w0 += (len(after) - w0) // 2  # still converging: forget the older half
                    drifting = True
                est, se = _theta_average(params, np.asarray(after[w0:]), fixed)
            history["loss"].append(loss)
            history["values"].append(vals)
            history["estimates"].append(est)
            history["time"].append(time.perf_counter() - t_start)
            history["pairs"].append(used_pairs)
            best.update(loss=loss, values=est)
            if callback is not None:
                callback(dict(iteration=len(history["loss"]), solve=solve_index, loss=loss, values=vals,
                              best_values=est, best_loss=loss, pairs=used_pairs))
            if se is not None and not drifting and len(after) - w0 >= GN_MIN_AVERAGE and all(
                    e <= tol * abs(est[p]) for p, e in zip(params, se)):
                message = "successful"
                break
        gn_out.update(
            mc_stderr=None if se is None else {p: float(e) for p, e in zip(params, se)},
            image=np.mean(images[w0:], 0) if len(images) - w0 >= 2 else None,
            d_sigma=_window_mean(derivs, w0) if len(images) - w0 >= 2 else None,
            whitening=L, averaged=len(after) - w0, pairs=pairs,
            step_sd=None if not step_var else {q: float(v) for q, v in zip(
                [NOISE_NAMES[c] for c in _noise_coordinates(params)],
                np.sqrt(np.mean(step_var, 0) / pairs))},
            cov_render=_covariance_per_path(cs_sum, cs_n, scene.spp, 0.0) / np.maximum(counts, 1.0)[..., None],
            # still trending at the end: the sign of the last step in log sigma_t (params' first
            # theta coordinate is log sigma_t or logit albedo; steps_seen holds theta steps)
            # (a fit that met tol stopped on an undrifting window: no warning)
            drifting=message != "successful" and (bool(_drifting(np.asarray(after[-2 * GN_MIN_AVERAGE:])))
                                                 if len(after) >= GN_MIN_AVERAGE else True),
            falling=bool(np.mean([st_ < 0 for st_ in np.asarray(steps_seen[-8:])[:, 0]]) > 0.5)
            if steps_seen and params != ("sigma_s",) else False,
        )
        return to_theta(params, est["sigma_s"], est["sigma_t"]), i + 1, message

    def solve_once(theta0, solve_key, proposal, solve_index, history, best):
        if solver == "gn":
            return solve_gn(theta0, solve_key, solve_index, history, best)
        if solver == "adam":  # optax mixes Python floats and int32 step counts
            with jax.numpy_dtype_promotion("standard"):
                return _solve_once(theta0, solve_key, proposal, solve_index, history, best)
        return _solve_once(theta0, solve_key, proposal, solve_index, history, best)

    def _solve_once(theta0, solve_key, proposal, solve_index, history, best):
        args = (problem, jax.random.split(solve_key), jnp.asarray(proposal, dtype))
        y = jnp.asarray(theta0, dtype)
        options: dict = {}
        f_struct, aux_struct = jax.eval_shape(lambda: fn(y, args))
        state = opt.init(fn, y, args, options, f_struct, aux_struct, tags)
        done, result = False, optx.RESULTS.successful
        steps = 0
        while steps < max_steps:
            y, state, _ = step(opt, fn, y, args, options, state, tags)
            steps += 1
            if solver == "adam":
                loss = float(state.f)  # the loss at the step's input point
            else:
                loss = float(state.f_info.f if minimiser else 0.5 * jnp.sum(state.f_info.residual**2))
            ss, st = (float(v) for v in from_theta(params, y, problem.fixed[0], problem.fixed[1]))
            vals = {"sigma_s": ss, "sigma_t": st}
            if steps > 1:  # step 1 only evaluates the start
                history["loss"].append(loss)
                history["values"].append(vals)
                history["estimates"].append(vals)
                history["time"].append(time.perf_counter() - t_start)
                if loss < best["loss"]:
                    best.update(loss=loss, values=vals)
            if callback is not None and steps > 1:
                callback(dict(iteration=len(history["loss"]), solve=solve_index, loss=loss, values=vals,
                              best_values=best["values"], best_loss=best["loss"]))
            done, result = terminate(opt, fn, y, args, options, state, tags)
            if bool(done):
                break
        if not bool(done):
            result = optx.RESULTS.nonlinear_max_steps_reached
        return np.asarray(y), steps, _result_message(result)

    history = {"loss": [], "values": [], "estimates": [], "time": [], "pairs": []}
    best = {"loss": math.inf, "values": {"sigma_s": ss0, "sigma_t": st0}}
    solves, total_steps, message, interrupted = [], 0, "successful", False
    try:
        theta = to_theta(params, ss0, st0)
        proposal = _proposal(st0, fog_len)
        searched, searched_spp = presearch is None or bool(presearch), scene.spp
        if searched and solver == "gn":  # the mean image's mismatch, cheaper renders
            coarse = _coarse_problem(problem, tgt, m, scene.spp)
            theta = _presearch(params, theta, (coarse, jax.random.split(key), jnp.asarray(proposal, dtype)), grid_loss)
        elif searched:  # fixed-key solvers: the best start for their own objective
            theta = _presearch(params, theta, (problem, jax.random.split(key), jnp.asarray(proposal, dtype)), fixed_loss)
        if solver == "gn" and None in (estimator, thin_depth, spp):  # (named ones are kept)
            auto = gn_settings(_sigma_host(params, theta, (ss0, st0))[1] * fog_len)  # at the start's depth
            scene = scene.replace(estimator=auto["estimator"] if estimator is None else None,
                                  thin_depth=auto["thin_depth"] if thin_depth is None else None,
                                  spp=auto["spp"] if spp is None else None)
            problem = _Problem(scene=scene, target=problem.target, weight=problem.weight, fixed=problem.fixed,
                               params=params)
            if searched and scene.spp > searched_spp:  # dense fog: the presearch again, at its 16 spp
                coarse = _coarse_problem(problem, tgt, m, scene.spp)
                theta = _presearch(params, to_theta(params, ss0, st0),
                                   (coarse, jax.random.split(key), jnp.asarray(proposal, dtype)), grid_loss_dense)
        if (searched and solver == "gn" and coarse_steps
                and _block_factor(scene.height) * _block_factor(scene.width) > 1):  # (else no cheaper)
            coarse = _coarse_problem(problem, tgt, m, scene.spp, max_depth=scene.max_depth)
            theta = _coarse_gn(params, theta, coarse, key, fog_len, (ss0, st0), gn_coarse, coarse_steps)
        for j in range(restarts + 1):
            k = key if j == 0 else jax.random.fold_in(key, j)
            theta_j, steps, msg = solve_once(theta if j == 0 else solves[0][0], k, proposal, j, history, best)
            total_steps += steps
            ss, st = (float(v) for v in from_theta(params, jnp.asarray(theta_j, dtype), problem.fixed[0], problem.fixed[1]))
            solves.append((theta_j, {"sigma_s": ss, "sigma_t": st}, k, proposal))
            message = msg if msg != "successful" else message
            if j == 0 and restarts and solver != "gn":  # (gn measures its weights as it goes)
                proposal = _proposal(st, fog_len)  # restarts sample distances near the estimate
                _, sd = _pixel_noise(scene, ss, st, jax.random.fold_in(key, NOISE_STREAM), fog_len)
                problem = eqx.tree_at(lambda p: p.weight, problem, jnp.asarray(_weights(sd, m, t_mean), np.float32))
    except KeyboardInterrupt:
        interrupted = True

    if solves:
        _, last_vals, last_key, last_prop = solves[-1]
        vals_list = [s[1] for s in solves]
    else:  # interrupted during the first solve: report the best iterate
        last_vals = best["values"]
        last_key, last_prop = key, _proposal(st0, fog_len)
        vals_list = [last_vals]
    values = {p: float(np.mean([v[p] for v in vals_list])) for p in ("sigma_s", "sigma_t")}
    spread = None
    if len(vals_list) > 1:
        spread = {p: float(np.std([v[p] for v in vals_list], ddof=1)) for p in params}

    cols = [PARAMS.index(p) for p in params]
    if gn_out.get("image") is not None:  # the averaged image and derivative of the last solve
        L = gn_out["whitening"]
        r = whiten(L, gn_out["image"] - tgt).ravel()
        J = whiten(L, gn_out["d_sigma"]).reshape(len(params), -1).T
    else:
        sigma = jnp.asarray([last_vals["sigma_s"], last_vals["sigma_t"]], dtype)
        r, J = covariance(sigma, problem, jax.random.split(last_key), jnp.asarray(last_prop, dtype))
        r, J = np.asarray(r, np.float64), np.asarray(J, np.float64)[:, cols]
    n = int(m.sum())
    dof = max(n - len(params), 1)
    s2 = float(r @ r) / dof
    JtJ = J.T @ J
    warnings = []
    try:
        cov = s2 * np.linalg.inv(JtJ)
        if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov = np.full((len(params), len(params)), np.inf)
        warnings.append("the Jacobian is singular at the optimum: the image does not determine these parameters")
    se = np.sqrt(np.diag(cov))
    if gn_out.get("image") is not None and gn_out.get("mc_stderr") is not None and np.all(np.isfinite(se)):
        c_t = np.diag(_target_covariance(J.T.reshape((len(params),) + tgt.shape), r.reshape(tgt.shape),
                                         gn_out["whitening"], gn_out["cov_render"], 2 * gn_out["averaged"]))
        total = {p: math.sqrt(gn_out["mc_stderr"][p] ** 2 + c) for p, c in zip(params, c_t)}
    else:
        total = {p: float(e) for p, e in zip(params, se)}
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)

    t_compile = step.compile_s + terminate.compile_s + gn_iter.compile_s + gn_images.compile_s + grid_loss.compile_s
    t_compile += gn_coarse.compile_s + grid_loss_dense.compile_s
    t_compile += fixed_loss.compile_s
    t_compile += (covariance.first or 0.0) - (np.mean(step.rest) if step.rest else 0.0)
    t_compile = max(t_compile, 0.0) + t_init
    fog_extent = float(np.linalg.norm(np.asarray(scene.medium.bounds.hi) - np.asarray(scene.medium.bounds.lo)))
    no_fog = values["sigma_t"] * fog_extent < NO_FOG_DEPTH
    if "sigma_t" in params:
        no_fog |= bool(se[params.index("sigma_t")] > values["sigma_t"])
    noisy = {c: v for c, v in (gn_out.get("step_sd") or {}).items()
             if v > GN_STEP_NOISE[NOISE_NAMES.index(c)]}
    if noisy:  # (even at GN_MAX_PAIRS, or raised too late to use more)
        warnings.append(
            "one iteration's step is noisier than GN_STEP_NOISE (sd " + ", ".join(f"{v:.2g} in {c}" for c, v in
                                                                     noisy.items())
            + f" at {gn_out['pairs']} render pairs): the estimate may lean by about the iterates' variance times "
              "the image's curvature, more than its error bars say (dense fog at 16x16: +1-2%); a larger image "
              "or more spp reduces it")
    if gn_out.get("drifting"):
        warnings.append(f"the estimate was still moving when the fit stopped after {max_steps} iterations: "
                        "it has not converged; raise max_steps")
        no_fog |= gn_out.get("falling", False) and values["sigma_t"] * fog_extent < 1.0
    if no_fog:
        warnings.append(
            f"the target shows little or no fog: sigma_t = {values['sigma_t']:.3g} gives optical depth "
            f"{values['sigma_t'] * fog_extent:.2g} across the fog box; the coefficients are near 0 "
            f"and poorly determined"
        )
    return FitResult(
        params=params,
        values={p: values[p] for p in params},
        stderr={p: float(e) for p, e in zip(params, se)},
        correlation=corr.tolist(),
        iterations=len(history["loss"]),
        # gn: two renders (with Jacobians) per pair per iteration; others: one per step, + the covariance Jacobian;
        # both + the init render
        renders=2 * sum(history["pairs"]) + 1 if solver == "gn" else total_steps + 2,
        wall_s=time.perf_counter() - t_start - t_compile,
        compile_s=t_compile,
        loss_history=history["loss"],
        value_history=history["values"],
        result=message,
        solver=solver,
        spp=scene.spp,
        max_depth=scene.max_depth,
        estimator=scene.estimator,
        thin_depth=scene.thin_depth,
        pairs=gn_out.get("pairs", 1),
        pairs_history=history["pairs"],
        step_sd=gn_out.get("step_sd"),
        restart_values=[{p: s[1][p] for p in params} for s in solves],
        spread=spread,
        mc_stderr=gn_out.get("mc_stderr"),
        estimate_history=history["estimates"],
        time_history=history["time"],
        interrupted=interrupted,
        warnings=warnings,
        total_stderr=total,
    )


PRESEARCH_SCALES = (1 / 8, 1 / 4, 1 / 2, 1.0, 2.0, 4.0, 8.0)
PRESEARCH_ALBEDOS = (0.1, 0.3, 0.5, 0.7, 0.9, 0.99)
# spp of each of the presearch's two renders per grid point: the signal-to-noise ratio of
# :func:`_grid_loss` grows like spp * sqrt(pixels), so spp = PRESEARCH_SPP_PIXELS / sqrt(h * w)
# (16 at 16x16), at most the fit's spp.  For the same signal-to-noise ratio, fewer and larger
# pixels need fewer paths (spp * pixels falls like sqrt(pixels)), so the presearch compares
# block means of PRESEARCH_SIZE x PRESEARCH_SIZE pixels with a render of that size: with the box
# pixel filter, a coarse pixel's expected value is exactly the mean of its block's.
PRESEARCH_SPP_PIXELS = 256
PRESEARCH_SIZE = 16  # the presearch renders at most about this many pixels across (whole blocks)
PRESEARCH_DEPTH = 8  # max_depth of the presearch renders (its bias, ~1.5% in sigma_t, is far below the grid's step)


def presearch_spp(scene, spp: int) -> int:
    """spp of each presearch render for this image size, at most ``spp``."""
    return int(min(spp, max(1, round(PRESEARCH_SPP_PIXELS / math.sqrt(scene.width * scene.height)))))


def _block_factor(n: int) -> int:
    """The largest divisor f of ``n`` with ``n / f >= PRESEARCH_SIZE`` (1 for small images)."""
    return max([f for f in range(1, n + 1) if n % f == 0 and n // f >= min(PRESEARCH_SIZE, n)])


def _block_mean(img, fy: int, fx: int):
    h, w = img.shape[:2]
    return img.reshape(h // fy, fy, w // fx, fx, *img.shape[2:]).mean((1, 3))


def _coarse_problem(problem: "_Problem", tgt, m, spp: int, max_depth: Optional[int] = None) -> "_Problem":
    """The presearch's problem: block means of the (masked) target against a render of the
    block grid's size (a mask is applied per block: blocks keep their unmasked pixels' mean
    and are weighted by their unmasked fraction, which only approximates the masked loss).
    ``max_depth``: default ``min(max_depth, PRESEARCH_DEPTH)`` (the presearch's; gn's coarse
    steps use the fit's own, see :func:`_coarse_gn`)."""
    scene = problem.scene
    fy, fx = _block_factor(scene.height), _block_factor(scene.width)
    cover = _block_mean(m, fy, fx)
    t = _block_mean(tgt * m, fy, fx) / np.maximum(cover, 1e-12)
    t_mean = float((t * cover).sum() / max(cover.sum(), 1e-12))
    coarse = scene.replace(width=scene.width // fx, height=scene.height // fy,
                           max_depth=min(scene.max_depth, PRESEARCH_DEPTH) if max_depth is None else max_depth)
    coarse = coarse.replace(spp=presearch_spp(coarse, spp))
    return _Problem(scene=coarse, target=jnp.asarray(t, problem.target.dtype),
                    weight=jnp.asarray(_relative_weights(t, cover, t_mean)), fixed=problem.fixed, params=problem.params)


@eqx.filter_jit
def _loss_jit(theta, args):
    """The fixed-key loss of ``lm``/``bfgs``/``adam`` (their presearch)."""
    return _loss(theta, args)[0]


@eqx.filter_jit
def _grid_loss(theta, args):
    """``sum (w (I_a - T)) (w (I_b - T)) / 2`` over two renders with independent keys.

    Its expectation is the squared mismatch of the *mean* image, without the
    variance term of a one-render loss, which favours coefficients that render
    with less noise (denser, darker fog) and grows as spp falls: with one
    4-spp render per point the presearch picked sigma_t 1.6x the truth in
    dense fog (experiments/fit_fog.py, dense from 5x too thin).
    """
    problem, keys, proposal = args
    ss, st = from_theta(problem.params, theta, problem.fixed[0], problem.fixed[1])
    sigma = jnp.stack([ss, st])
    img = jax.vmap(lambda k: _render_at(sigma, problem.scene, k, proposal))(keys)
    r = (img - problem.target[None]) * problem.weight[None]
    return 0.5 * jnp.sum(r[0] * r[1])


def _presearch(params, theta0, args, loss=_grid_loss):
    """Best grid point (by ``loss``) around theta0: log sigma_t shifts x logit albedo values.

    (A 3 x 3 refinement around the best point was tried: with the grid loss's noise at 16x16
    and 16 spp it moved the start further from the truth as often as closer, 8 keys.)"""
    shifts = [math.log(c) for c in PRESEARCH_SCALES]
    logits = [math.log(a / (1 - a)) for a in PRESEARCH_ALBEDOS]
    if params == PARAMS:
        grid = [np.array([theta0[0] + d, lg]) for d in shifts for lg in logits]
    elif params == ("sigma_t",):
        grid = [np.array([theta0[0] + d]) for d in shifts]
    else:
        grid = [np.array([lg]) for lg in logits]
    grid.append(np.asarray(theta0, np.float64))
    dtype = args[0].fixed.dtype
    losses = [float(loss(jnp.asarray(g, dtype), args)) for g in grid]
    losses = [v if math.isfinite(v) else math.inf for v in losses]
    return grid[int(np.argmin(losses))]


GN_COARSE_STEPS = 6  # Gauss-Newton steps on the presearch's block grid before the full-size fit
COARSE_STREAM = 0x7FFFFF00  # fold_in index (plus the step) of the coarse steps' keys


def _coarse_gn(params, theta0, coarse: "_Problem", key, fog_len, fixed, renders=_gn_renders,
               steps: int = GN_COARSE_STEPS):
    """Gauss-Newton steps on the presearch's block grid (``coarse``: block means of the target
    against a render of the block grid's size, at the fit's max_depth): from the grid's best
    point (within a factor of about 2) to within a few percent, at a small fraction of a
    full-size iteration's cost.  The start of the full-size fit is the mean (in theta) of the
    second half of the iterates.  (At the presearch's max_depth 8 the steps inherited its
    truncation bias, large in dense fog, and burn-in did not always remove it.)"""
    dtype = coarse.fixed.dtype
    L = _diagonal_whitening(coarse.weight)
    tgt = np.asarray(coarse.target, np.float64)
    y, ys = np.asarray(theta0, np.float64), []
    for i in range(steps):
        _, st = _sigma_host(params, y, fixed)
        rr = renders(jnp.asarray(y, dtype), coarse, jax.random.fold_in(key, COARSE_STREAM + i),
                     jnp.asarray(_proposal(st, fog_len), dtype))
        step, _, _ = _gn_step(rr, tgt, L, None, _step_limits(params, y))
        y = y + step
        ys.append(y)
    return np.mean(ys[len(ys) // 2:], 0) if ys else np.asarray(theta0, np.float64)


class _Timed:
    """Call a jitted function and estimate its compile time.

    Compile time = first call minus the mean of the later calls (zero when
    the executable was already cached from an earlier fit).
    """

    def __init__(self, f):
        self.f, self.first, self.rest = f, None, []

    def __call__(self, *a):
        t0 = time.perf_counter()
        out = jax.block_until_ready(self.f(*a))
        dt = time.perf_counter() - t0
        if self.first is None:
            self.first = dt
        else:
            self.rest.append(dt)
        return out

    @property
    def compile_s(self) -> float:
        if self.first is None:
            return 0.0
        typical = float(np.mean(self.rest)) if self.rest else 0.0
        return max(self.first - typical, 0.0)


@eqx.filter_jit
def _step_jit(opt, fn, y, args, options, state, tags):
    return opt.step(fn, y, args, options, state, tags)


@eqx.filter_jit
def _terminate_jit(opt, fn, y, args, options, state, tags):
    return opt.terminate(fn, y, args, options, state, tags)


def _residual_aux(theta, args):
    return _residual(theta, args), None
