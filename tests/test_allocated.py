"""Chosen paths per pixel (``render_allocated``): the uniform table is ``render``; uneven
counts stay unbiased per pixel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load

import jaxvpt
from jaxvpt import render_allocated

SIZE, SPP = 16, 8


@pytest.fixture(scope="module")
def scene():
    return load("cornell_fog", width=SIZE, height=SIZE, spp=SPP, max_depth=6, thin_depth=2)


def _counts(seed, n_pixels, n_paths):
    """Uneven paths per pixel: half the pixels get none, the others 4 or more, summing to n_paths."""
    rng = np.random.default_rng(seed)
    on = rng.permutation(n_pixels)[: n_pixels // 2]
    c = np.zeros(n_pixels, np.int64)
    c[on] = 4
    extra = rng.multinomial(n_paths - c.sum(), rng.dirichlet(np.ones(on.size)))
    c[on] += extra
    return c


def test_uniform_table_reproduces_render(scene):
    """The ordinary render's table gives exactly render()'s image (same paths, same numbers)."""
    table = np.arange(SIZE * SIZE * SPP) % (SIZE * SIZE)
    a = np.asarray(render_allocated(scene, key=jax.random.key(3), pixels=table))
    b = np.asarray(jaxvpt.render(scene, key=jax.random.key(3)))
    np.testing.assert_array_equal(a, b)


def test_allocated_render_is_unbiased_per_pixel(scene):
    """Uneven counts (thinning on, so groups of four lanes share a pixel): every pixel with
    paths agrees with the ordinary render's mean (z-scores over independent renders), and
    pixels without paths are 0."""
    n = SIZE * SIZE
    c = _counts(0, n, n * SPP)
    table = jnp.asarray(np.repeat(np.arange(n), c))
    k = 48
    a = np.array([np.asarray(render_allocated(scene, key=jax.random.key(100 + i), pixels=table)) for i in range(k)])
    b = np.array([np.asarray(jaxvpt.render(scene, key=jax.random.key(900 + i), spp=4 * SPP)) for i in range(k)])
    has = c.reshape(SIZE, SIZE) > 0
    assert np.all(a[:, ~has] == 0)
    a, b = a[:, has].sum(-1), b[:, has].sum(-1)  # per pixel (its channels share paths)
    se = np.sqrt(a.var(0, ddof=1) / k + b.var(0, ddof=1) / k)
    ok = se > 0
    z = (a.mean(0) - b.mean(0))[ok] / se[ok]
    # (the mean of per-pixel z is not tested: with skewed radiance, a pixel's mean and its
    # variance estimate correlate, which biases z at this k)
    assert np.mean(z**2) < 1.5 and np.mean(np.abs(z) > 3.5) < 0.03, (np.mean(z**2), np.abs(z).max())
    # the image's total over the sampled pixels, whose z-score is not dominated by any pixel
    ta, tb = a.sum(1), b.sum(1)
    zt = (ta.mean() - tb.mean()) / np.sqrt(ta.var(ddof=1) / k + tb.var(ddof=1) / k)
    assert abs(zt) < 4, zt
