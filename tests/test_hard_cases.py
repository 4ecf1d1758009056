"""Hard cases render finite, non-negative images."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load, tiny, with_values

import jaxvpt
from jaxvpt.scene.settings import ESTIMATORS


def _ok(img):
    img = np.asarray(img)
    assert np.all(np.isfinite(img)), "non-finite pixels"
    assert np.all(img >= 0), "negative pixels"
    return img


@pytest.fixture(scope="module")
def base():
    return tiny()


@pytest.mark.parametrize("estimator", list(ESTIMATORS))
@pytest.mark.parametrize("sigma_t", [0.0, 1e-12, 1e-3, 10.0])
def test_sigma_extremes(base, estimator, sigma_t):
    s = with_values(base, sigma_t=sigma_t, sigma_s=0.8 * sigma_t)
    img = _ok(jaxvpt.render(s, key=jax.random.key(0), estimator=estimator))
    if sigma_t == 10.0:
        # optical depth ~1e4 to the room: only fog right at the camera scatters
        assert img.max() < 1e-3


@pytest.mark.parametrize("albedo", [0.0, 1.0])
def test_albedo_extremes(base, albedo):
    s = with_values(base, sigma_t=1e-3, sigma_s=albedo * 1e-3)
    s = eqx.tree_at(lambda s: s.quads.albedo, s, jnp.full_like(s.quads.albedo, albedo))
    s = eqx.tree_at(lambda s: s.boxes.albedo, s, jnp.full_like(s.boxes.albedo, albedo))
    _ok(jaxvpt.render(s, key=jax.random.key(1)))


@pytest.mark.parametrize("max_depth,rr_depth", [(0, 0), (1, 0), (64, 0), (64, 1)])
def test_depth_extremes(max_depth, rr_depth):
    s = load("cornell_fog", width=16, height=16, spp=16, max_depth=max_depth, rr_depth=rr_depth)
    img = _ok(jaxvpt.render(s, key=jax.random.key(2)))
    if max_depth == 0:
        # only the directly visible light (top centre) can be non-zero
        assert np.all(img[3:] == 0) and img.max() > 0


def test_one_sample_and_one_pixel():
    _ok(jaxvpt.render(load("cornell_fog", width=8, height=8, spp=1, max_depth=3), key=jax.random.key(3)))
    _ok(jaxvpt.render(load("cornell_fog", width=1, height=1, spp=3, max_depth=3), key=jax.random.key(3)))


@pytest.mark.parametrize(
    "eye,look_at",
    [
        ((278.0, 0.0, -100.0), (278.0, 0.0, 300.0)),  # along the floor plane
        ((556.0, 273.0, -100.0), (556.0, 273.0, 300.0)),  # along the red wall's plane
        ((185.5 + 83.0, 82.5, -100.0), (185.5 + 83.0, 82.5, 169.0)),  # toward a block's edge
        ((278.0, 273.0, -1100.0), (278.0, 273.0, 330.0)),  # camera outside the fog
        ((278.0, 273.0, 200.0), (278.0, 100.0, 500.0)),  # camera inside the room, in fog
    ],
    ids=["floor-grazing", "wall-grazing", "block-edge", "camera-out-of-fog", "camera-in-room"],
)
def test_grazing_and_camera_placement(base, eye, look_at):
    s = with_values(base, eye=eye, look_at=look_at)
    for est in ESTIMATORS:
        _ok(jaxvpt.render(s, key=jax.random.key(4), estimator=est))


@pytest.mark.parametrize("estimator", ["freeflight", "freeflight+equiangular"])
def test_nearly_degenerate_phase_functions(base, estimator):
    """Henyey-Greenstein with g = +-0.99 (nearly a delta forward or back)."""
    for g in (0.99, -0.99):
        s = eqx.tree_at(lambda s: s.medium.g, base, jnp.float32(g), is_leaf=lambda x: x is None)
        _ok(jaxvpt.render(s, key=jax.random.key(5), estimator=estimator))


def test_g_derivative_finite_when_nearly_degenerate(base):
    """The one-pass derivatives (the fit's renders), ``dI / dg`` included, stay finite at
    g = +-0.99 and at the fit's bound 0.999."""
    s = base.replace(estimator="freeflight+equiangular")
    for g in (0.99, -0.99, 0.999):
        s = eqx.tree_at(lambda s: s.medium.g, s, jnp.float32(g), is_leaf=lambda x: x is None)
        d = jaxvpt.render_derivatives(s, key=jax.random.key(6))
        _ok(d.image)
        for part in (d.d_sigma_t, d.d_log_sigma_s, d.d_g):
            assert np.all(np.isfinite(np.asarray(part))), f"g = {g}: non-finite derivative"
