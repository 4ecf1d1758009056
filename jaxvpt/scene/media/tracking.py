"""Delta and ratio tracking along one ray through a density grid, with majorants walked cell by cell.

The medium has coefficients ``sigma_t rho(x)`` (``rho``: :func:`.grid.density`).  A
majorant grid (:func:`.grid.majorant_grid`) bounds ``rho`` per cell; the walk visits
its cells along the ray in order (a 3D DDA) and, inside each, draws tentative
collisions at the rate ``mu = sigma_t * majorant`` (pbrt-v4's ``SampleT_maj``):

* delta tracking (:func:`sample_distance`): a tentative collision at ``x`` is real
  with probability ``rho(x) sigma_t / mu``; the first real one is distributed as
  free flight in the true medium, ``T(t) sigma_t rho``;
* ratio tracking (:func:`transmittance`): every tentative collision multiplies the
  weight by ``1 - sigma_t rho / mu``; its mean is ``exp(-tau)`` exactly.

Neither truncates: each runs in a ``lax.while_loop`` until the ray leaves the segment
(or a real collision), so the count of null collisions has no bound and no bias.  The
``n``-th random number of a walk is ``fold_in(key, n)``: a walk can be replayed from its
key.  Sampling uses detached values; ratio tracking's weights hold the attached density,
so forward-mode derivatives are unbiased (a ``while_loop`` has no reverse mode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import grid

sg = jax.lax.stop_gradient


def _uniform(key, n):
    return jax.random.uniform(jax.random.fold_in(key, n), dtype=jnp.float32)


def _cells(o, d, t0, box_min, box_max, shape):
    """The DDA's start at ``o + t0 d``: the cell (z, y, x), each axis' next crossing ``t`` and its step."""
    cell, t_next, t_delta, step = [], [], [], []
    for axis, m in zip((2, 1, 0), shape):  # the grid is indexed [z, y, x]
        lo, hi = box_min[axis], box_max[axis]
        size = (hi - lo) / m
        p = o[axis] + t0 * d[axis]
        c = jnp.clip(jnp.floor((p - lo) / size), 0, m - 1).astype(jnp.int32)
        da = d[axis]
        moving = da != 0
        safe = jnp.where(moving, da, 1.0)
        bound = lo + (c.astype(p.dtype) + jnp.where(da > 0, 1.0, 0.0)) * size
        cell.append(c)
        t_next.append(jnp.where(moving, (bound - o[axis]) / safe, jnp.inf))
        t_delta.append(jnp.where(moving, size / jnp.abs(safe), jnp.inf))
        step.append(jnp.where(da > 0, 1, -1).astype(jnp.int32))
    return jnp.stack(cell), jnp.stack(t_next), jnp.stack(t_delta), jnp.stack(step)


def _walk(values, majorants, sigma_t, box_min, box_max, o, d, t0, t1, key, ratio: bool):
    """The tracking loop: ``(t, weight, hit)`` (``hit``: a real collision at ``t`` for delta
    tracking; ``weight``: ratio tracking's product)."""
    shape = majorants.shape
    cell, t_next, t_delta, step = _cells(o, d, t0, box_min, box_max, shape)
    tau = -jnp.log1p(-_uniform(key, 0))

    def cond(c):
        return ~c["done"]

    def body(c):
        cz, cy, cx = c["cell"][0], c["cell"][1], c["cell"][2]
        mu = sg(sigma_t) * majorants[cz, cy, cx]
        t_exit = jnp.minimum(jnp.min(c["t_next"]), t1)
        span = jnp.maximum(t_exit - c["t"], 0.0)
        collide = mu * span >= c["tau"]  # a tentative collision inside this cell
        t_c = c["t"] + c["tau"] / jnp.where(mu > 0, mu, 1.0)
        x = [o[k] + t_c * d[k] for k in range(3)]
        rho = grid.density(values, box_min, box_max, *x)
        p_real = sigma_t * rho / jnp.where(mu > 0, mu, 1.0)
        u = _uniform(key, c["n"])
        real = jnp.zeros_like(collide) if ratio else collide & (u < sg(p_real))
        weight = jnp.where(collide, c["weight"] * (1.0 - p_real), c["weight"]) if ratio else c["weight"]
        # no collision: the next cell (the axis whose boundary comes first), or the segment's end
        axis = jnp.argmin(c["t_next"])
        moved = c["cell"].at[axis].add(step[axis])
        outside = jnp.any((moved < 0) | (moved >= jnp.asarray(shape)))
        leave = ~collide & ((t_exit >= t1) | outside)
        return dict(
            t=jnp.where(collide, t_c, t_exit),
            tau=jnp.where(collide, -jnp.log1p(-_uniform(key, c["n"] + 1)), c["tau"] - mu * span),
            cell=jnp.where(collide, c["cell"], moved),
            t_next=jnp.where(collide, c["t_next"], c["t_next"].at[axis].add(t_delta[axis])),
            n=c["n"] + jnp.where(collide, 2, 0),
            weight=weight, hit=real, done=real | leave,  # (a zero weight goes on: its tangent need not be 0)
        )

    init = dict(t=jnp.asarray(t0, jnp.float32), tau=tau, cell=cell, t_next=t_next, n=jnp.int32(1),
                weight=jnp.ones((), jnp.result_type(sigma_t, values)), hit=jnp.array(False),
                done=jnp.asarray(t1 <= t0))
    out = jax.lax.while_loop(cond, body, init)
    return out["t"], out["weight"], out["hit"]


def sample_distance(values, majorants, sigma_t, box_min, box_max, o, d, t0, t1, key):
    """Delta tracking from ``t0``: ``(t, hit)``, the first real collision before ``t1`` (``hit``)
    or ``t1``.  Values are detached: the caller weights the sample."""
    t, _, hit = _walk(sg(values), sg(majorants), sg(sigma_t), box_min, box_max, o, d, t0, t1, key, ratio=False)
    return jnp.where(hit, t, t1), hit


def transmittance(values, majorants, sigma_t, box_min, box_max, o, d, t0, t1, key):
    """Ratio tracking over ``[t0, t1]``: an unbiased estimate of ``exp(-sigma_t int rho dt)``,
    attached to ``values`` and ``sigma_t``."""
    _, weight, _ = _walk(values, sg(majorants), sigma_t, box_min, box_max, o, d, t0, t1, key, ratio=True)
    return weight
