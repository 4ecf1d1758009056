"""The narrowing loop: the same results as a full-width loop, lane by lane, and the tracking
walks that run on it the same as one walk per ray."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvpt
from jaxvpt.numerics.narrowing import live_first, narrowing_while
from jaxvpt.scene.media import tracking


def _countdown(lanes, total):
    n, x = lanes
    run = n > 0
    return (jnp.where(run, n - 1, n), jnp.where(run, 0.5 * x + 1.0, x)), total + jnp.sum(run)


def test_live_first_is_a_stable_partition():
    alive = jnp.asarray([False, True, True, False, True, False])
    order, live = live_first(alive)
    assert int(live) == 3
    assert np.asarray(order).tolist() == [1, 2, 4, 0, 3, 5]


@pytest.mark.parametrize("factor, min_width", [(4, 64), (2, 16), (4, 100000)])
def test_narrowing_loop_gives_every_lane_what_a_full_width_loop_gives(factor, min_width):
    rng = np.random.default_rng(0)
    n = rng.geometric(0.3, 4096).astype(np.int32)  # most lanes stop early, a few run long
    n[::997] = 60
    x = rng.normal(size=4096).astype(np.float32)
    done = lambda lanes: lanes[0] <= 0  # noqa: E731
    (n_out, x_out), total = jax.jit(lambda n, x: narrowing_while(_countdown, done, (n, x), jnp.int32(0), factor,
                                                                 min_width))(n, x)
    full = jax.jit(lambda n, x: jax.lax.while_loop(lambda c: jnp.any(~done(c[0])), lambda c: _countdown(*c),
                                                   ((n, x), jnp.int32(0))))
    (_, x_ref), total_ref = full(n, x)
    assert np.all(np.asarray(n_out) == 0)
    np.testing.assert_array_equal(np.asarray(x_out), np.asarray(x_ref))
    assert int(total) == int(total_ref) == int(n.sum())


def test_narrowing_loop_differentiates_in_forward_mode_and_maps():
    n = jnp.asarray(np.random.default_rng(1).integers(0, 9, 2048), jnp.int32)

    def final(scale):  # each lane: x -> 0.5 x + 1, n times, from x = scale
        lanes = (n, jnp.full(n.shape, scale))
        (_, x), _ = narrowing_while(_countdown, lambda lanes: lanes[0] <= 0, lanes, jnp.int32(0), min_width=64)
        return jnp.sum(x)

    expected = float(jnp.sum(0.5 ** n.astype(jnp.float32)))  # d x_n / d x_0 = 0.5^n
    assert float(jax.jvp(final, (1.0,), (1.0,))[1]) == pytest.approx(expected, rel=1e-6)
    batched = jax.vmap(final)(jnp.asarray([0.0, 1.0]))
    assert float(batched[1] - batched[0]) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("ratio", [True, False])
def test_batched_walks_are_the_single_walks(ratio):
    m = jaxvpt.load_scene("blobs").medium
    lo = tuple(float(m.bounds.lo[k]) for k in range(3))
    hi = tuple(float(m.bounds.hi[k]) for k in range(3))
    rng = np.random.default_rng(2)
    n = 8192
    o = rng.uniform(lo, hi, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t0, t1 = np.zeros(n, np.float32), np.full(n, 400.0, np.float32)
    seed = rng.integers(0, 2**32, n, dtype=np.uint32)
    maj = m.majorants()
    args = (m.density, maj, m.sigma_t, m.sigma_s, lo, hi)
    batched = jax.jit(lambda: tracking.walks(*args, tuple(o.T), tuple(d.T), t0, t1, seed, ratio))()
    one = lambda o_, d_, a, b, s: tracking.walk(*args, tuple(o_), tuple(d_), a, b, s, ratio)  # noqa: E731
    single = jax.jit(lambda: jax.vmap(one)(o, d, t0, t1, seed))()
    for k in ("t", "weight", "hit"):
        np.testing.assert_array_equal(np.asarray(batched[k]), np.asarray(single[k]))
