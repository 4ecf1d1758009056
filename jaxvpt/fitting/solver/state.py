"""The state of :class:`.solver.StochasticGaussNewton`: fixed-size buffers, so a
whole fit compiles as one program."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import noise


class GNState(eqx.Module):
    step: Int[Array, ""]
    history: Float[Array, "n p"]  # the iterate after each step
    start: Int[Array, ""]  # first averaged row (len(history) while burning in)
    window: Int[Array, ""]  # first row of the averaging window
    pairs: Int[Array, ""]  # render pairs per step
    gain: Float[Array, ""]  # the fraction of the Gauss-Newton step taken (1 until the steps are found noisy)
    noise: noise.NoiseSums
    jacobian: Float[Array, "p *f"]  # sum of replica-mean Jacobians in physical coordinates (window)
    gram: Float[Array, "p p"]  # sum of Grams of their whitened half-differences
    jacobians: Int[Array, ""]
    latest_jacobian: Float[Array, "p *f"]  # the last step's (physical coordinates)
    residual: Float[Array, "*f"]  # sum of replica-mean residuals at averaged iterates (window)
    residuals: Int[Array, ""]
    last_residual: Float[Array, "*f"]
    step_var: Float[Array, " p"]  # sum of one pair's step variance (noise coordinates)
    step_vars: Int[Array, ""]
    burn_noise: Float[Array, " p"]  # sum of squared half-difference steps (burn-in test)
    burn_noises: Int[Array, ""]
    first_sign: Float[Array, " p"]
    turned: Bool[Array, " p"]
    probe_loss: Float[Array, " k"]
    estimate: Float[Array, " p"]  # the window's mean (the current iterate before averaging)
    mc_stderr: Float[Array, " p"]  # its Monte Carlo error in physical coordinates
    loss: Float[Array, ""]
    drifting: Bool[Array, ""]
    converged: Bool[Array, ""]


def restart_window(state: GNState, when, row) -> GNState:
    """Move the window to start at ``row`` where ``when``: the window's mean Jacobian
    stays as one term (with its noise) and the residual sums restart."""
    dt = state.gram.dtype
    k = jnp.maximum(state.jacobians, 1).astype(dt)
    one = jnp.minimum(state.jacobians, 1)
    return eqx.tree_at(
        lambda s: (s.window, s.jacobian, s.gram, s.jacobians, s.residual, s.residuals),
        state,
        (jnp.where(when, row, state.window), jnp.where(when, state.jacobian / k, state.jacobian),
         jnp.where(when, state.gram / (k * k), state.gram), jnp.where(when, one, state.jacobians),
         jnp.where(when, 0.0, state.residual), jnp.where(when, 0, state.residuals)),
    )
