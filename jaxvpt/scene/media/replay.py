"""Reverse-mode derivatives of delta and ratio tracking, by replaying each walk from its seed.

A walk's weight is a product of factors, one per tentative collision
(:mod:`.tracking`): ``1 - a`` (ratio tracking), ``(1 - a) / (1 - p)`` (a null collision of
delta tracking, ``p`` detached) or ``sigma_s rho / (mu p)`` (its real collision), with
``a = sigma_t rho / mu``.  Its derivative with respect to ``rho`` at a collision is the
weight times that factor's log-derivative (``-(sigma_t / mu) / (1 - a)`` for a null one), and
``rho`` is a trilinear blend of 8 voxels.  The backward pass keeps nothing of the forward
walk but its inputs and final weight: it walks again from the same seed (the same events,
bit for bit), and every collision adds its 8 corners' share to one row of a cotangent of
the grid's corner table (a scatter-add of rows over the batch, which the corner table's own
derivative turns into the grid's once at the end), so memory does not grow with the number
of collisions.
:func:`walks` is a ``jax.custom_vjp`` over a batch of rays: ``jax.grad`` works through it,
``jax.jvp`` does not (use the plain walks of :mod:`.tracking` for forward mode).  The
majorants need headroom (``a < 1``): a null factor's log-derivative divides by ``1 - a``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from ...numerics.narrowing import narrowing_while
from ...numerics.stage import stage
from . import grid, tracking


def _forward(ratio, min_width, values, sigma_t, sigma_s, majorants, box_min, box_max, o, d, t0, t1, seed):
    out = tracking.walks(values, majorants, sigma_t, sigma_s, box_min, box_max, tuple(o.T), tuple(d.T), t0, t1, seed,
                         ratio, min_width)
    return jnp.where(out["hit"], out["t"], t1), out["weight"], out["hit"]


@partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def walks(ratio, min_width, values, sigma_t, sigma_s, majorants, box_min, box_max, o, d, t0, t1, seed):
    """``(t, weight, hit)`` of a batch of walks (``o``, ``d``: ``(n, 3)``; ``t0``, ``t1``, ``seed``:
    ``(n,)``): ratio tracking (``ratio``) or delta tracking, as :func:`.tracking.sample_distance`
    and :func:`.tracking.transmittance`, differentiable in reverse mode with respect to
    ``values``, ``sigma_t`` and ``sigma_s``; both loops narrow down to ``min_width`` lanes
    (:func:`.tracking.walks`)."""
    return _forward(ratio, min_width, values, sigma_t, sigma_s, majorants, box_min, box_max, o, d, t0, t1, seed)


def _fwd(ratio, min_width, values, sigma_t, sigma_s, majorants, box_min, box_max, o, d, t0, t1, seed):
    out = _forward(ratio, min_width, values, sigma_t, sigma_s, majorants, box_min, box_max, o, d, t0, t1, seed)
    return out, (values, sigma_t, sigma_s, majorants, box_min, box_max, o, d, t0, t1, seed, out[1])


def _bwd(ratio, min_width, res, cts):
    values, sigma_t, sigma_s, majorants, box_min, box_max, o, d, t0, t1, seed, weight = res
    ct = cts[1]  # (the distances and hits are detached)
    m = tracking.medium(values, majorants, sigma_t, sigma_s, box_min, box_max)
    rays, states = jax.vmap(lambda o_, d_, a, b, s: tracking.start(m, o_, d_, a, b, s))(tuple(o.T), tuple(d.T), t0, t1,
                                                                                           seed)
    step = jax.vmap(lambda r, c: tracking.step(m, r, c, ratio))
    table, to_values = jax.vjp(grid.corner_table, values)
    zero = dict(table=jnp.zeros((table.size // 8, 8), table.dtype), sigma_t=jnp.zeros_like(sigma_t),
                sigma_s=jnp.zeros_like(sigma_s), steps=jnp.int32(0))  # (steps: a stage's traced True)

    against = (lambda v: v[None]) if jnp.ndim(sigma_t) else (lambda v: v)  # a coefficient against (n, 3) weights
    st, ss = against(sigma_t), against(sigma_s)

    def terms(rays, c, run, ct, weight):
        """A step and its derivative terms per lane (a stage: the row scatter's ``(n, 8)``
        update would otherwise recompute the whole step for each of its 8 corners)."""
        new, ev = step(rays, c)
        new["weight"] = c["weight"]  # (the replay reads the final weight, not the running one)
        live = ev["collide"] & ~c["done"]
        chan = lambda v: v if jnp.ndim(sigma_t) == 0 else v[:, None]  # noqa: E731  (a per-ray value per channel)
        if ratio:
            null, real = live, jnp.zeros_like(live)
        else:
            null, real = live & ~ev["real"], live & ev["real"]
        one_minus = 1.0 - ev["a"]
        inv = jnp.where(one_minus > 0, 1.0 / jnp.where(one_minus > 0, one_minus, 1.0), 0.0)
        mu, rho = chan(ev["mu"]), chan(ev["rho"])
        mp = chan(jnp.where(ev["p"] > 0, ev["mu"] * ev["p"], 1.0))
        d_rho = jnp.where(chan(null), -weight * st / mu * inv, 0.0) + jnp.where(chan(real), run * ss / mp, 0.0)
        d_st = jnp.where(chan(null), -weight * rho / mu * inv, 0.0)
        d_ss = jnp.where(chan(real), run * rho / mp, 0.0)
        share = jnp.sum(ct * d_rho, axis=-1) if jnp.ndim(sigma_t) else ct * d_rho
        cell, upper = grid.corner_cell(values.shape, box_min, box_max, *ev["x"])
        if not ratio:  # the null factors so far (a real collision's derivative needs them)
            factor = one_minus / chan(jnp.where(ev["p"] < 1.0, 1.0 - ev["p"], 1.0))
            run = jnp.where(chan(null), run * factor, run)
        return (tracking.keep_done(c, new), run, share, cell, upper, jnp.sum(ct * d_st, axis=0),
                jnp.sum(ct * d_ss, axis=0))

    def body(lanes, g):
        rays, c, run, ct, weight = lanes
        c, run, share, cell, upper, d_st, d_ss = stage(g["steps"] >= 0, terms, rays, c, run, ct, weight)
        g = dict(table=g["table"].at[cell].add(share[:, None] * grid.corner_weights(*upper)),
                 sigma_t=g["sigma_t"] + d_st, sigma_s=g["sigma_s"] + d_ss, steps=g["steps"] + 1)
        return (rays, c, run, ct, weight), g

    lanes = (rays, states, jnp.ones_like(weight), ct, weight)
    _, g = narrowing_while(body, lambda lanes: lanes[1]["done"], lanes, zero, min_width=min_width)
    none = lambda x: jax.tree.map(jnp.zeros_like, x)  # noqa: E731
    return (to_values(g["table"].reshape(table.shape))[0], g["sigma_t"], g["sigma_s"], none(majorants), none(box_min),
            none(box_max), none(o), none(d), none(t0), none(t1), None)


walks.defvjp(_fwd, _bwd)
