"""Delta and ratio tracking along one ray through a density grid, with majorants walked cell by cell.

The medium has coefficients ``sigma_t rho(x)`` (``rho``: :func:`.grid.density`; ``sigma_t``
grey or per channel).  A majorant grid (:func:`.grid.majorant_grid`) bounds ``rho`` per
cell; the walk visits its cells along the ray in order (a 3D DDA) and, inside each, draws
tentative collisions at the rate ``mu = max(sigma_t) * majorant`` (pbrt-v4's ``SampleT_maj``).
At a tentative collision at ``x`` let ``a = sigma_t rho(x) / mu`` (per channel, at most 1):

* delta tracking (:func:`sample_distance`): the collision is real with probability
  ``p = mean(a)`` (detached); a null one multiplies the weight by ``(1 - a) / (1 - p)``, a
  real one by ``sigma_s rho / (mu p)``.  Grey, the weights are 1 and ``sigma_s / sigma_t`` in
  value, and the first real collision is distributed as free flight in the true medium;
  coloured, every channel is unbiased (spectral tracking).  The weights are attached, so
  their derivatives are those of differential delta tracking (Nimier-David et al. 2022).
* ratio tracking (:func:`transmittance`): every tentative collision multiplies the weight
  by ``1 - a``; its mean is ``exp(-tau)`` exactly, per channel.

Neither truncates: each runs in a ``lax.while_loop`` until the ray leaves the segment
(or a real collision), so the count of null collisions has no bound and no bias.  The
``n``-th random number of a walk is ``hash(seed, n)`` (:func:`jaxvpt.numerics.rng.hash_uniform`):
a walk replays from its 32-bit seed.  Distances use detached values; forward-mode
derivatives are unbiased (a ``while_loop`` has no reverse mode).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...numerics.narrowing import narrowing_while
from ...numerics.rng import hash_bits, hash_uniform
from . import grid

sg = jax.lax.stop_gradient
STREAM = 0x2545F491  # mixed into a tracking seed made of a path's uniforms


def seed_from_uniforms(u1, u2, stream: int = 0):
    """A 32-bit walk seed from two of a path's 24-bit uniforms (``stream`` tells the walks of
    one vertex apart)."""
    b1 = (u1 * 16777216.0).astype(jnp.uint32)
    b2 = (u2 * 16777216.0).astype(jnp.uint32)
    return hash_bits(b1 ^ jnp.uint32(STREAM ^ stream), b2 << 8)


def _uniform(seed, n):
    return hash_uniform(seed, n.astype(jnp.uint32))


def _cells(o, d, t0, box_min, box_max, shape):
    """The DDA's start at ``o + t0 d``, per axis (z, y, x): the cell, the next crossing's ``t``
    and the step (each a tuple of three: elementwise state, no axis reductions in the loop)."""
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
    return tuple(cell), tuple(t_next), tuple(t_delta), tuple(step)


class Medium(NamedTuple):
    """What every walk through one grid reads (closed over, not batched)."""

    table: jax.Array  # the density's corner table (:func:`.grid.corner_table`)
    shape: tuple  # the density grid's (nz, ny, nx), static
    majorants: jax.Array  # detached
    peak: jax.Array  # the largest channel's sigma_t, detached
    sigma_t: jax.Array
    sigma_s: jax.Array
    box_min: tuple
    box_max: tuple


class Ray(NamedTuple):
    """One walk's ray and its DDA constants."""

    o: tuple
    d: tuple
    t1: jax.Array
    seed: jax.Array
    t_delta: jax.Array
    step: jax.Array


def medium(values, majorants, sigma_t, sigma_s, box_min, box_max) -> Medium:
    return Medium(grid.corner_table(values), values.shape, majorants, sg(jnp.max(sigma_t)), sigma_t, sigma_s,
                  box_min, box_max)


def start(m: Medium, o, d, t0, t1, seed):
    """``(ray, state)``: a walk over ``[t0, t1]`` before its first step."""
    cell, t_next, t_delta, step = _cells(o, d, t0, m.box_min, m.box_max, m.majorants.shape)
    dtype = jnp.result_type(m.sigma_t, m.sigma_s, m.table)
    state = dict(t=jnp.asarray(t0, jnp.float32), tau=-jnp.log1p(-_uniform(seed, jnp.uint32(0))), cell=cell,
                 t_next=t_next, n=jnp.int32(1), weight=jnp.ones(jnp.shape(m.sigma_t), dtype), hit=jnp.array(False),
                 done=jnp.asarray(t1 <= t0))
    return Ray(o, d, t1, seed, t_delta, step), state


@jax.named_scope("density_grid")
def step(m: Medium, r: Ray, c: dict, ratio: bool):
    """One step of a walk: a tentative collision in the current majorant cell, or the move to
    the next cell (or the end).  Returns the new state and the step's event: ``collide``,
    ``real``, the point ``x``, ``rho``, ``mu``, ``a`` and ``p`` (what replay differentiates)."""
    cz, cy, cx = c["cell"]
    mu = m.peak * m.majorants[cz, cy, cx]
    mu_safe = jnp.where(mu > 0, mu, 1.0)
    tz, ty, tx = c["t_next"]
    t_cross = jnp.minimum(jnp.minimum(tz, ty), tx)
    t_exit = jnp.minimum(t_cross, r.t1)
    span = jnp.maximum(t_exit - c["t"], 0.0)
    collide = mu * span >= c["tau"]  # a tentative collision inside this cell
    t_c = c["t"] + c["tau"] / mu_safe
    x = tuple(r.o[k] + t_c * r.d[k] for k in range(3))
    rho = grid.lookup(m.table, m.shape, m.box_min, m.box_max, *x)
    a = m.sigma_t * rho / mu_safe  # per channel
    if ratio:
        real, p = jnp.zeros_like(collide), jnp.zeros_like(mu)
        weight = jnp.where(collide, c["weight"] * (1.0 - a), c["weight"])
    else:
        p = sg(jnp.mean(a))
        real = collide & (_uniform(r.seed, c["n"]) < p)
        null = (1.0 - a) / jnp.where(p < 1.0, 1.0 - p, 1.0)
        scatter = m.sigma_s * rho / jnp.where(p > 0, mu * p, 1.0)
        weight = jnp.where(collide, c["weight"] * jnp.where(real, scatter, null), c["weight"])
    # no collision: the next cell (the axis whose boundary comes first; z before y before x
    # where two tie), or the segment's end
    first_z = tz == t_cross
    first_y = ~first_z & (ty == t_cross)
    first = (first_z, first_y, ~first_z & ~first_y)
    moved = tuple(cc + jnp.where(f, st, 0) for cc, f, st in zip(c["cell"], first, r.step))
    outside = jnp.zeros_like(collide)
    for mv, n_axis in zip(moved, m.majorants.shape):
        outside = outside | (mv < 0) | (mv >= n_axis)
    leave = ~collide & ((t_exit >= r.t1) | outside)
    new = dict(
        t=jnp.where(collide, t_c, t_exit),
        tau=jnp.where(collide, -jnp.log1p(-_uniform(r.seed, c["n"] + 1)), c["tau"] - mu * span),
        cell=tuple(jnp.where(collide, cc, mv) for cc, mv in zip(c["cell"], moved)),
        t_next=tuple(jnp.where(collide | ~f, tn, tn + dt) for tn, f, dt in zip(c["t_next"], first, r.t_delta)),
        n=c["n"] + jnp.where(collide, 2, 0),
        weight=weight, hit=real, done=real | leave,  # (a zero weight goes on: its tangent need not be 0)
    )
    return new, dict(collide=collide, real=real, x=x, rho=rho, mu=mu_safe, a=a, p=p)


def keep_done(c: dict, new: dict) -> dict:
    """A batch's state after a step: ``new``, except in the lanes that were already done."""
    return jax.tree.map(lambda a, b: jnp.where(c["done"].reshape((-1,) + (1,) * (a.ndim - 1)), a, b), c, new)


def walks(values, majorants, sigma_t, sigma_s, box_min, box_max, o, d, t0, t1, seed, ratio: bool,
          min_width: int = 256):
    """The tracking loops' final states over a batch of rays (``o``, ``d``: 3-tuples of
    ``(n,)`` arrays; ``t0``, ``t1``, ``seed``: ``(n,)``): ``t``, ``weight`` (each walk's
    product, ``(n,) + shape(sigma_t)``) and ``hit`` (a real collision at ``t``: delta
    tracking).  The loop narrows to the lanes still walking as the others finish, down to
    ``min_width`` lanes (:func:`jaxvpt.numerics.narrowing.narrowing_while`; faster than a
    full-width loop through ``blobs``, ``narrowing_cost.md``)."""
    m = medium(values, majorants, sigma_t, sigma_s, box_min, box_max)
    rays, states = jax.vmap(lambda o_, d_, a, b, s: start(m, o_, d_, a, b, s))(o, d, t0, t1, seed)
    one_step = jax.vmap(lambda r, c: step(m, r, c, ratio)[0])

    def body(lanes, shared):
        r, c = lanes
        with jax.named_scope("density_grid"):  # (batch level: under vmap the step's own scope reads vmap(...))
            return (r, keep_done(c, one_step(r, c))), shared

    (_, out), _ = narrowing_while(body, lambda lanes: lanes[1]["done"], (rays, states), min_width=min_width)
    return out


def walk(values, majorants, sigma_t, sigma_s, box_min, box_max, o, d, t0, t1, seed, ratio: bool):
    """One ray's :func:`walks` (a plain loop: what ``jax.vmap`` of it runs is a full-width loop)."""
    m = medium(values, majorants, sigma_t, sigma_s, box_min, box_max)
    ray, state = start(m, o, d, t0, t1, seed)
    return jax.lax.while_loop(lambda c: ~c["done"], lambda c: step(m, ray, c, ratio)[0], state)


def sample_distance(values, majorants, sigma_t, sigma_s, box_min, box_max, o, d, t0, t1, seed):
    """Delta tracking from ``t0``: ``(t, weight, hit)``, the first real collision before ``t1``
    (``hit``) or ``t1``, and the walk's Monte Carlo weight (attached; see the module docstring)."""
    out = walk(values, sg(majorants), sigma_t, sigma_s, box_min, box_max, o, d, t0, t1, seed, ratio=False)
    return jnp.where(out["hit"], out["t"], t1), out["weight"], out["hit"]


def transmittance(values, majorants, sigma_t, box_min, box_max, o, d, t0, t1, seed):
    """Ratio tracking over ``[t0, t1]``: an unbiased estimate of ``exp(-sigma_t int rho dt)``
    (per channel), attached to ``values`` and ``sigma_t``."""
    return walk(values, sg(majorants), sigma_t, jnp.zeros_like(sigma_t), box_min, box_max, o, d, t0, t1, seed,
                 ratio=True)["weight"]
