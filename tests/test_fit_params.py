"""Fitting g and the exposure: recovery within the reported errors, the coordinates,
the strong-correlation warning, clear errors."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FIT_CONFIG

import jaxvpt
from jaxvpt.fitting import PARAMS, FitError, FogCoordinates, setup
from jaxvpt.fitting.params import named
from jaxvpt.fitting.report import correlation_warnings

TRUTH = {"sigma_s": 0.8e-3, "sigma_t": 1e-3}


@pytest.mark.parametrize("params", [("g",), ("exposure",), ("sigma_s", "g"), ("sigma_t", "exposure"),
                                    ("sigma_s", "sigma_t", "g", "exposure"), ("scale_height",),
                                    ("sigma_s", "sigma_t", "g", "exposure", "scale_height")])
def test_coordinates_map_back_to_the_start(params):
    """theta of a start gives the start back; held values stay at the start."""
    start = {"sigma_s": 0.7e-3, "sigma_t": 1.2e-3, "g": -0.4, "exposure": 2.5, "scale_height": 300.0}
    c = FogCoordinates(jnp.asarray([start[p] for p in PARAMS], jnp.float32), params)
    theta = c.theta(start)
    back = named(c, c.values(jnp.asarray(theta)))
    for p in ("sigma_s", "sigma_t") + tuple(p for p in params if p not in ("sigma_s", "sigma_t")):
        assert math.isclose(back[p], start[p], rel_tol=1e-5), (p, back[p], start[p])
    assert len(theta) == len(params)
    scale = dict(zip(params, np.asarray(c.scale(jnp.asarray(theta)), np.float64)))
    for p, v in scale.items():  # the tolerance is relative, but absolute for g (which may be 0)
        assert math.isclose(v, 1.0 if p == "g" else start[p], rel_tol=1e-5)


def test_g_stays_inside_minus_one_one_for_any_theta():
    c = FogCoordinates(jnp.asarray([0.8e-3, 1e-3, 0.0, 1.0], jnp.float32), ("g",))
    for t in (-1e6, -5.0, 0.0, 5.0, 1e6):
        g = float(c.values(jnp.asarray([t], jnp.float32))[2])
        assert -1 < g < 1 and math.isfinite(g)


@pytest.fixture(scope="module")
def hg_target(scene):
    """cornell_fog with g = 0.6 at the fit tests' size and depth, 512 spp (key 98)."""
    hg = eqx.tree_at(lambda s: s.medium.g, scene, jnp.float32(0.6), is_leaf=lambda x: x is None)
    return np.asarray(jaxvpt.render(hg, key=jax.random.key(98), spp=512, max_depth=FIT_CONFIG.max_depth))


def test_fit_recovers_g(scene, hg_target):
    """g from 0.2, sigma known, in an isotropic scene file: the fit renders with the
    Henyey-Greenstein program and lands within 4 reported errors of 0.6, ruling out the
    start.  (With sigma_s fitted too, g is poorly determined at this size: sigma_s and g
    trade off, experiments/results/fit_real_fog.md.)  Without ``max_steps`` a fit of g
    takes the config's ``max_steps_g`` (48 here; its ``max_steps`` for fits without g is 1)."""
    config = FIT_CONFIG.replace(max_steps=1, max_steps_g=48)
    r = jaxvpt.fit(scene, hg_target, params=("g",), init={"g": 0.2}, config=config, key=jax.random.key(2))
    assert 1 < r.iterations <= 48 and (r.iterations == 48 or r.success)
    assert r.params == ("g",) and set(r.values) == {"g"}
    err = r.total_stderr["g"]
    assert abs(r.values["g"] - 0.6) < 4 * err and abs(r.values["g"] - 0.2) > 4 * err, r.table()
    assert set(r.estimate_history[-1]) == {"sigma_s", "sigma_t", "g"} and "g " in r.table()


def test_fit_recovers_exposure_and_says_what_is_correlated(scene, target):
    """A target 1.7x as bright: sigma_s, sigma_t and the exposure come back within 4
    errors, and every pair correlated beyond 0.99 is named in a warning."""
    params = ("sigma_s", "sigma_t", "exposure")
    r = jaxvpt.fit(scene, 1.7 * np.asarray(target), params=params, init={"sigma_s": 1.6e-3, "sigma_t": 2e-3},
                   config=FIT_CONFIG, key=jax.random.key(2), max_steps=64)
    for p, v in (TRUTH | {"exposure": 1.7}).items():
        assert abs(r.values[p] - v) < 4 * r.total_stderr[p], r.table()
    assert abs(r.values["exposure"] - 1.0) > 4 * r.total_stderr["exposure"]  # the start (1) is ruled out
    assert [w for w in r.warnings if "strongly correlated" in w] == correlation_warnings(params, r.correlation)


def test_correlation_warning_names_the_pair():
    w = correlation_warnings(("sigma_s", "sigma_t", "exposure"), [[1, 0.2, 0.995], [0.2, 1, -0.98], [0.995, -0.98, 1]])
    assert len(w) == 1 and "sigma_s and exposure" in w[0] and "+0.995" in w[0]


def test_bad_g_and_exposure_get_clear_errors(scene, target):
    with pytest.raises(FitError, match="init g = 1 must be between -1 and 1"):
        setup(scene, target, params=("g",), init={"g": 1.0})
    with pytest.raises(FitError, match="init exposure = 0 must be > 0"):
        setup(scene, target, params=("exposure",), init={"exposure": 0.0})
    with pytest.raises(FitError, match="choose any of sigma_s, sigma_t, g, exposure"):
        setup(scene, target, params=("g", "g"))
    with pytest.raises(FitError, match="unknown key"):
        setup(scene, target, init={"albedo": 0.5})


RGB_TRUTH = {"sigma_s": [0.8e-3, 1.0e-3, 0.5e-3], "sigma_t": [1e-3, 1.6e-3, 0.6e-3]}


def _coloured(scene_values):
    from helpers import scene_dict

    d = scene_dict()
    d["medium"].update(scene_values)
    return jaxvpt.scene_from_dict(d, "coloured", width=16, height=16)


def test_fit_recovers_coloured_fog_per_channel():
    """A medium with coefficients per channel: the six values come back within 4 reported
    errors each, as lists, from a grey start 2x too dense (spectral MIS renders)."""
    target = np.asarray(jaxvpt.render(_coloured(RGB_TRUTH), key=jax.random.key(97), spp=512,
                                      max_depth=FIT_CONFIG.max_depth))
    start = _coloured({"sigma_s": [1.6e-3] * 3, "sigma_t": [2e-3] * 3})
    r = jaxvpt.fit(start, target, config=FIT_CONFIG, key=jax.random.key(2), max_steps=64)
    assert r.labels == [f"{p}[{c}]" for p in ("sigma_s", "sigma_t") for c in "rgb"]
    assert np.asarray(r.correlation).shape == (6, 6)
    for p, truth in RGB_TRUTH.items():
        v, e = np.asarray(r.values[p]), np.asarray(r.total_stderr[p])
        assert v.shape == (3,) and np.all(np.abs(v - truth) < 4 * e) and np.all(e < 0.1 * np.asarray(truth)), r.table()
    assert "sigma_t[b]" in r.table()


def test_coloured_init_takes_a_number_or_three():
    scene = _coloured({"sigma_s": [0.8e-3, 1e-3, 0.5e-3], "sigma_t": [1e-3, 1.6e-3, 0.6e-3]})
    target = np.full((16, 16, 3), 0.1, np.float32)
    s = setup(scene, target, init={"sigma_t": 2e-3, "sigma_s": [1e-3, 1.2e-3, 0.4e-3]})
    np.testing.assert_allclose(s.start["sigma_t"], [2e-3] * 3)
    assert s.coordinates.channels == 3 and s.y0.shape == (6,)
    with pytest.raises(FitError, match=r"init sigma_s\[1\] = 0.003 exceeds sigma_t\[1\]"):
        setup(scene, target, init={"sigma_s": [1e-4, 3e-3, 1e-4]})
    with pytest.raises(FitError, match="a number or 3 numbers"):
        setup(scene, target, init={"sigma_t": [1e-3, 2e-3]})
    with pytest.raises(FitError, match="grey media only"):
        jaxvpt.fit(scene, target, solver="lm")


def test_cli_init_reads_per_channel_values():
    from jaxvpt.cli import parse_init

    assert parse_init("sigma_t=9e-4/1.3e-3/1.8e-3,g=0.3") == {"sigma_t": [9e-4, 1.3e-3, 1.8e-3], "g": 0.3}
    with pytest.raises(ValueError, match="r/g/b"):
        parse_init("sigma_t=1e-3/x")


def test_the_default_solver_damps_harder_where_g_is_fitted():
    """Where g is fitted the image solver's step noise limit is 0.014 (its steps no longer set the pairs
    for sigma's, which then lean: docs/fitting.md); elsewhere the solver's own default, and a given one wins."""
    from jaxvpt.fitting import image_solver

    assert image_solver(("sigma_s", "sigma_t", "g")).step_noise == 0.014
    assert image_solver(("sigma_s", "sigma_t")).step_noise is None
    assert image_solver(("g",), step_noise=0.05).step_noise == 0.05
