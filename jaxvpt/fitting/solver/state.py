"""The state of :class:`.stochastic_gn.StochasticGaussNewton`, in named parts: fixed-size
buffers, so a whole fit compiles as one program.  Every part is rebuilt by keyword
(``dataclasses.replace``)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import noise


class WindowSums(eqx.Module):
    """Running sums over the renders at averaged iterates (the averaging window)."""

    jacobian: Float[Array, "p *f"]  # sum of replica-mean Jacobians, physical coordinates
    jacobian_noise: Float[Array, "p *f"]  # sum of the replicas' half-differences (the mean's noise, whitened now)
    jacobians: Int[Array, ""]  # how many Jacobians are summed
    residual: Float[Array, "*f"]  # sum of replica-mean residuals
    point: Float[Array, " p"]  # sum of the points they were rendered at, physical coordinates
    residuals: Int[Array, ""]  # how many residuals are summed

    def restarted(self, when) -> WindowSums:
        """Where ``when``: the mean Jacobian stays as one term (with its noise) and the
        residual sums start again."""
        dt = self.jacobian.dtype
        k = jnp.maximum(self.jacobians, 1).astype(dt)
        return WindowSums(
            jacobian=jnp.where(when, self.jacobian / k, self.jacobian),
            jacobian_noise=jnp.where(when, self.jacobian_noise / k, self.jacobian_noise),
            jacobians=jnp.where(when, jnp.minimum(self.jacobians, 1), self.jacobians),
            residual=jnp.where(when, 0.0, self.residual),
            point=jnp.where(when, 0.0, self.point),
            residuals=jnp.where(when, 0, self.residuals),
        )


class LastStep(eqx.Module):
    """The latest step's replica means (what the report uses before the window has any)."""

    jacobian: Float[Array, "p *f"]  # physical coordinates
    residual: Float[Array, "*f"]


class StepNoise(eqx.Module):
    """How noisy one pair's step is, and the damping and pair count that answer it."""

    var: Float[Array, " p"]  # sum of one pair's step variance (noise coordinates)
    count: Int[Array, ""]  # steps summed in ``var``
    pairs: Int[Array, ""]  # render pairs per step
    gain: Float[Array, ""]  # the fraction of the Gauss-Newton step taken (1 until the steps are found noisy)


class BurnIn(eqx.Module):
    """The burn-in tests: the steps' own noise and whether each coordinate's step has turned."""

    noise: Float[Array, " p"]  # sum of squared half-difference steps
    count: Int[Array, ""]
    first_sign: Float[Array, " p"]  # the sign of the first Gauss-Newton step
    turned: Bool[Array, " p"]  # a later step had the other sign


class GNState(eqx.Module):
    step: Int[Array, ""]
    history: Float[Array, "n p"]  # the iterate after each step
    landing: Float[Array, "n p"]  # where each step's whole Gauss-Newton step lands (the averaged rows)
    start: Int[Array, ""]  # first averaged row (len(history) while burning in)
    window: Int[Array, ""]  # first row of the averaging window
    noise: noise.NoiseSums  # the residual's noise, from the replicas' differences
    sums: WindowSums
    last: LastStep
    step_noise: StepNoise
    burn_in: BurnIn
    probe_loss: Float[Array, " k"]  # each presearch candidate's mismatch
    estimate: Float[Array, " p"]  # the window's mean (the current iterate before averaging)
    mc_stderr: Float[Array, " p"]  # its Monte Carlo error in physical coordinates
    loss: Float[Array, ""]
    drifting: Bool[Array, ""]
    converged: Bool[Array, ""]

    @property
    def pairs(self):
        return self.step_noise.pairs

    @property
    def gain(self):
        return self.step_noise.gain


def initial_state(y, f: tuple, dt, history: int, presearch: int, noise_block: int) -> GNState:
    """The state before the first step at ``y`` (``p`` values), for residuals of shape ``f``."""
    p = y.shape[0]
    i0, zp = jnp.zeros((), jnp.int32), jnp.zeros((p,), dt)
    zj = jnp.zeros((p,) + f, dt)
    return GNState(
        step=i0, history=jnp.broadcast_to(y, (history, p)).astype(dt),
        landing=jnp.broadcast_to(y, (history, p)).astype(dt), start=jnp.array(history, jnp.int32),
        window=jnp.array(history, jnp.int32), noise=noise.empty(f, noise_block, dt),
        sums=WindowSums(jacobian=zj, jacobian_noise=zj, jacobians=i0, residual=jnp.zeros(f, dt),
                        point=zp, residuals=i0),
        last=LastStep(jacobian=zj, residual=jnp.zeros(f, dt)),
        step_noise=StepNoise(var=zp, count=i0, pairs=jnp.ones((), jnp.int32), gain=jnp.ones((), dt)),
        burn_in=BurnIn(noise=zp, count=i0, first_sign=zp, turned=jnp.zeros((p,), bool)),
        probe_loss=jnp.full((presearch,), jnp.inf, dt), estimate=y.astype(dt), mc_stderr=jnp.full((p,), jnp.inf, dt),
        loss=jnp.array(jnp.inf, dt), drifting=jnp.array(False), converged=jnp.array(False),
    )


def restart_window(state: GNState, when, row) -> GNState:
    """Move the window to start at ``row`` where ``when`` (:meth:`WindowSums.restarted`)."""
    return dataclasses.replace(state, window=jnp.where(when, row, state.window), sums=state.sums.restarted(when))
