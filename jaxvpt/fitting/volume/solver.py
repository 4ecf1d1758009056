"""``DensityAdam``: the multi-view fit's optimiser, in optimistix's pattern (an immutable
Module of settings, a state Module, ``init``/``step``/``terminate``/``postprocess``).

Adam (Kingma and Ba 2015, as in optax, written out so that it runs under JAX's strict dtype
promotion) on the unconstrained parameters of :mod:`.objective`, its learning rate
decayed along a cosine to ``final_rate`` of itself at ``max_steps`` (the last iterates
average down the noise of the stochastic gradients), plus an optional smoothness prior on
the density (:func:`.objective.roughness`, weight ``smoothness``).  The defaults are those
measured in ``experiments/results/density_recovery.md``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import objective


class DensityAdamState(eqx.Module):
    mean: dict  # Adam's moving averages of the gradient and of its square
    square: dict
    step: jax.Array  # iterations done
    loss: jax.Array  # the last iteration's image loss (relative squared error)
    prior: jax.Array  # its smoothness term (weighted)


class DensityAdam(eqx.Module):
    """Adam with a cosine-decayed learning rate and an optional smoothness prior."""

    learning_rate: float = 0.1  # per step, in log density (10% of the density)
    final_rate: float = 0.1  # the learning rate at max_steps, as a fraction of the first
    b1: float = 0.9
    b2: float = 0.99
    eps: float = 1e-8
    smoothness: float = 0.0  # weight of the roughness term against the relative image loss
    max_steps: int = eqx.field(static=True, default=100)
    # coarse to fine: fit grids of 1/2^k the voxels per axis first, k = coarse_levels .. 1, each
    # stage resampled onto the next and given an equal share of max_steps (its own cosine)
    coarse_levels: int = eqx.field(static=True, default=2)

    def __check_init__(self):
        if not (self.learning_rate > 0 and 0 < self.final_rate <= 1):
            raise ValueError(f"DensityAdam: learning_rate must be > 0 and final_rate in (0, 1], got "
                             f"{self.learning_rate}, {self.final_rate}")
        if self.smoothness < 0:
            raise ValueError(f"DensityAdam: smoothness must be >= 0, got {self.smoothness}")
        if self.max_steps < 1:
            raise ValueError(f"DensityAdam: max_steps must be >= 1, got {self.max_steps}")
        if self.coarse_levels < 0:
            raise ValueError(f"DensityAdam: coarse_levels must be >= 0, got {self.coarse_levels}")

    def stages(self, shape: tuple) -> list:
        """The grid shapes fitted one after another, coarsest first, ending with ``shape``
        (a shape that a coarser level leaves unchanged is fitted once)."""
        shapes = [tuple(max(n >> k, 1) for n in shape) for k in range(self.coarse_levels, -1, -1)]
        return [s for i, s in enumerate(shapes) if i == len(shapes) - 1 or s != shapes[i + 1]]

    def stage_steps(self, n: int) -> list:
        """``max_steps`` split between ``n`` stages (the last ones get the remainder; with fewer
        steps than stages, the first get none and are skipped)."""
        q, r = divmod(self.max_steps, n)
        return [q + (1 if k >= n - r else 0) for k in range(n)]

    def rate(self, step):
        """The learning rate of iteration ``step`` (0-based): a cosine from ``learning_rate``
        down to ``final_rate`` of it at ``max_steps``."""
        f = jnp.minimum(step.astype(jnp.float32), float(self.max_steps)) / float(self.max_steps)
        return self.learning_rate * (self.final_rate + (1.0 - self.final_rate) * 0.5 * (1.0 + jnp.cos(jnp.pi * f)))

    def init(self, theta) -> DensityAdamState:
        z = jnp.zeros((), jnp.float32)
        zeros = jax.tree.map(jnp.zeros_like, theta)
        return DensityAdamState(zeros, zeros, jnp.zeros((), jnp.int32), z, z)

    def step(self, theta, state: DensityAdamState, loss, grad):
        """One update from the image loss's estimated value and gradient (summed over the views)."""
        prior, prior_grad = jax.value_and_grad(lambda th: self.smoothness * objective.roughness(th))(theta)
        grad = jax.tree.map(jnp.add, grad, prior_grad)
        mean = jax.tree.map(lambda m, g: self.b1 * m + (1.0 - self.b1) * g, state.mean, grad)
        square = jax.tree.map(lambda v, g: self.b2 * v + (1.0 - self.b2) * g * g, state.square, grad)
        n = (state.step + 1).astype(jnp.float32)
        c1, c2 = 1.0 - self.b1 ** n, 1.0 - self.b2 ** n  # bias corrections
        rate = self.rate(state.step)
        theta = jax.tree.map(lambda t, m, v: t - rate * (m / c1) / (jnp.sqrt(v / c2) + self.eps), theta, mean, square)
        return objective.clip(theta), DensityAdamState(mean, square, state.step + 1, jnp.asarray(loss, jnp.float32),
                                                       prior)

    def terminate(self, state: DensityAdamState):
        return state.step >= self.max_steps

    def postprocess(self, medium, theta) -> dict:
        return objective.values(medium, theta)
