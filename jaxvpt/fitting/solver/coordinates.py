"""How a solver's unconstrained ``y`` relates to the values a user reports.

:class:`StochasticGaussNewton` works in ``y`` (a 1-D array) but measures
relative errors, averages Jacobians and bounds its steps through a
:class:`Coordinates` object passed in ``options["coordinates"]``:

* ``physical(y)``: the values reported (elementwise nonzero near the
  solution), e.g. ``(sigma_s, sigma_t)``.  The Monte Carlo error of the
  estimate and the stopping tolerance are relative to them, and Jacobians
  from different iterates are averaged in them (they are closer to constant
  there than in ``y``).
* ``noise(y)``: where the noise of one step is measured (the solver averages
  more renders per step when its sd there exceeds ``step_noise``); by
  default the log of the physical values.
* ``step_box(y, max_step)``: the box ``(lo, hi)`` one step from ``y`` must
  stay in.
* ``scale(y)``: what the stopping tolerance is relative to (by default
  ``|physical(y)|``; 1 makes it absolute for a value that may be 0).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class Coordinates(eqx.Module):
    """The identity: ``y`` is what is reported, and a step moves each coordinate by at
    most ``max_step``."""

    def physical(self, y: Float[Array, " p"]) -> Float[Array, " p"]:
        return y

    def scale(self, y: Float[Array, " p"]) -> Float[Array, " p"]:
        return jnp.abs(self.physical(y))

    def noise(self, y: Float[Array, " p"]) -> Float[Array, " p"]:
        return jnp.log(jnp.abs(self.physical(y)))

    def step_box(self, y: Float[Array, " p"], max_step: float) -> tuple[Float[Array, " p"], Float[Array, " p"]]:
        lim = jnp.full_like(y, max_step)
        return -lim, lim
