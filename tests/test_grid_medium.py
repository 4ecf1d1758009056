"""Density grid media in the renderer: a constant grid renders the homogeneous image (grey and
coloured, in a fog box smaller than the room with the camera outside it), single scattering in a
graded grid matches quadrature, forward-mode derivatives match the homogeneous one-pass ones,
hard grids stay finite, and bad grid files get named errors."""

import dataclasses
import math

import equinox as eqx
import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import single_scatter

import jaxvpt

BOX = ([40.0, 0.0, 0.0], [516.0, 548.8, 559.2])  # inside the room; the camera (z = -900) is outside
SIZE = dict(width=8, height=8, spp=256, max_depth=4)


def _dict(sigma_t, sigma_s, density=None, tmp=None):
    d = helpers.scene_dict("cornell_fog")
    d["medium"] = dict(sigma_t=sigma_t, sigma_s=sigma_s, box_min=BOX[0], box_max=BOX[1])
    if density is not None:
        path = tmp / "density.npy"
        np.save(path, np.asarray(density, np.float32))
        d["medium"]["density"] = str(path)
    return d


def _with_density(scene, values):
    return eqx.tree_at(lambda s: s.medium.density, scene, jnp.asarray(values, jnp.float32))


@pytest.fixture(scope="module")
def grey(tmp_path_factory):
    """(grid scene: density 2 and half cornell_fog's doubled coefficients; the homogeneous scene)."""
    tmp = tmp_path_factory.mktemp("grid")
    g = jaxvpt.scene_from_dict(_dict(1e-3, 0.8e-3, np.full((4, 4, 4), 2.0), tmp), "grid", **SIZE)
    h = jaxvpt.scene_from_dict(_dict(2e-3, 1.6e-3), "homogeneous", **SIZE)
    return g, h


def test_a_constant_grid_renders_the_homogeneous_image(grey):
    g, h = grey
    m, se = helpers.stats(g, 1)
    m2, se2 = helpers.stats(h, 2)
    helpers.assert_agree(m, se, m2, se2, alpha=1e-3, what="constant grid vs homogeneous")
    helpers.assert_agree(m.sum(), np.sqrt((se**2).sum()), m2.sum(), np.sqrt((se2**2).sum()), what="image totals")
    assert np.sqrt((se**2).sum()) < 0.06 * m.sum()  # (a test with power: the totals to 6%)


def test_hard_grids_render_finite(grey):
    """An all-zero grid renders the fog-free room; one voxel 1000x its neighbours and a grid
    of optical depth ~100 across the room render finite images (the same program)."""
    g, _ = grey
    zero = helpers.stats(_with_density(g, np.zeros((4, 4, 4))), 3)
    nofog = jaxvpt.scene_from_dict({k: v for k, v in _dict(0, 0).items() if k != "medium"}, "nofog", **SIZE)
    helpers.assert_agree(*zero, *helpers.stats(nofog, 4), alpha=1e-3, what="zero grid vs no fog")
    spike = np.full((4, 4, 4), 0.1)
    spike[2, 2, 1] = 100.0
    for values in (spike, np.full((4, 4, 4), 200.0)):
        m, se = helpers.stats(_with_density(g, values), 5)
        assert np.all(np.isfinite(m)) and np.all(np.isfinite(se)) and np.all(m >= 0)


def test_a_constant_coloured_grid_renders_the_homogeneous_image(tmp_path):
    st, ss = [0.9e-3, 1.3e-3, 1.8e-3], [0.7e-3, 1.1e-3, 1.6e-3]  # haze_rgb's
    half = lambda v: [x / 2 for x in v]  # noqa: E731
    g = jaxvpt.scene_from_dict(_dict(half(st), half(ss), np.full((2, 3, 2), 2.0), tmp_path), "grid", **SIZE)
    h = jaxvpt.scene_from_dict(_dict(st, ss), "homogeneous", **SIZE)
    m, se = helpers.stats(g, 6)
    helpers.assert_agree(m, se, *helpers.stats(h, 7), alpha=1e-3, what="coloured constant grid vs homogeneous")


@eqx.filter_jit
def _tangent(scene, key, t_sigma_t, t_density):
    """``jax.jvp`` of the render along ``(t_sigma_t, t_density)`` (one program for the tests)."""
    def f(st, rho):
        return jaxvpt.render(eqx.tree_at(lambda s: (s.medium.sigma_t, s.medium.density), scene, (st, rho)), key=key)
    return jax.jvp(f, (scene.medium.sigma_t, scene.medium.density), (t_sigma_t, t_density))[1]


def test_forward_mode_derivatives_match_the_homogeneous_ones(grey):
    """``dI / dsigma_t`` of the grid (differential delta and ratio tracking, by ``jax.jvp``)
    equals the homogeneous one-pass ``dI / dsigma_t`` times 1/2 (the grid's sigma_t is half),
    and scaling every voxel, ``dI / drho . rho``, equals ``sigma_t dI / dsigma_t + dI / dlog
    sigma_s`` (a denser grid is more of both), per pixel over 24 keys."""
    g, h = grey
    g = g.replace(spp=32)
    keys = jax.random.split(jax.random.key(8), 24)
    one, rho = jnp.ones_like(g.medium.sigma_t), g.medium.density
    dst = np.stack([_tangent(g, k, one, jnp.zeros_like(rho)) for k in keys]).astype(np.float64)
    drho = np.stack([_tangent(g, k, 0 * one, rho) for k in keys]).astype(np.float64)
    ref = [jaxvpt.render_derivatives(h.replace(spp=32), key=k) for k in jax.random.split(jax.random.key(9), 24)]
    ref_st = np.stack([np.asarray(r.d_sigma_t) for r in ref]) * 2.0  # d / d(sigma_t / 2)
    ref_rho = np.stack([np.asarray(2e-3 * r.d_sigma_t + r.d_log_sigma_s) for r in ref])
    mse = lambda a: (a.mean(0), a.std(0, ddof=1) / math.sqrt(len(a)))  # noqa: E731
    helpers.assert_agree(*mse(dst), *mse(ref_st), alpha=1e-3, what="dI/dsigma_t: grid vs homogeneous")
    helpers.assert_agree(*mse(drho), *mse(ref_rho), alpha=1e-3, what="dI/drho.rho: grid vs homogeneous")
    assert np.abs(ref_st.mean(0)).sum() > 5 * np.sqrt((mse(ref_st)[1] ** 2).sum())  # (a test with power)


def test_reverse_mode_is_forward_mode_through_the_render(grey):
    """With ``gradients = "reverse"`` (walks replayed in the backward pass) the render is the
    same image, and ``jax.grad`` of a weighted image sum dotted with random tangents (every
    voxel and sigma_t) equals ``jax.jvp`` of the forward-mode render with the same key."""
    g = grey[0].replace(spp=32)
    rev = dataclasses.replace(g, medium=dataclasses.replace(g.medium, gradients="reverse"))
    rng = np.random.default_rng(3)
    c = jnp.asarray(rng.normal(size=(8, 8, 3)), jnp.float32)
    key = jax.random.key(12)

    def loss(st, rho):
        scene = eqx.tree_at(lambda s: (s.medium.sigma_t, s.medium.density), rev, (st, rho))
        return jnp.sum(c * jaxvpt.render(scene, key=key))

    grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(rev.medium.sigma_t, rev.medium.density)
    t_st, t_rho = jnp.float32(1e-4), jnp.asarray(rng.normal(size=(4, 4, 4)), jnp.float32)
    forward = float(jnp.sum(c * _tangent(g, key, t_st, t_rho)))
    reverse = float(grads[0] * t_st + jnp.sum(grads[1] * t_rho))
    assert abs(forward) > 1e-2 and np.isclose(reverse, forward, rtol=1e-4), (reverse, forward)
    with pytest.raises(ValueError, match="gradients must be"):
        dataclasses.replace(g.medium, gradients="backward")


# ----------------------------------------------------------------------------- single scattering

RHO_Y = np.array([3.0, 2.2, 0.4, 1.5, 0.8, 0.1, 2.5, 1.0])  # a density graded in y only, (1, 8, 1)
CENTRES = -200.0 + (np.arange(8) + 0.5) * 280.0 / 8  # the voxel centres' heights (the box is y -200..80)


def _rho(y):
    return np.interp(y, CENTRES, RHO_Y)  # trilinear in y, clamped beyond the outer centres


def test_single_scattering_in_a_graded_grid_matches_quadrature(tmp_path):
    """One ray rising through a grid whose density varies in y (piecewise linear between the
    voxel centres, so the quadrature integrates it exactly per piece) under a square light."""
    np.save(tmp_path / "rho.npy", RHO_Y.reshape(1, 8, 1).astype(np.float32))
    scene = single_scatter.scene("grid_single_scatter", base_dir=tmp_path, density="rho.npy")
    m, se = helpers.trace_ray(scene, tuple(single_scatter.O1), tuple(single_scatter.D1), 1 << 18, jax.random.key(21))
    ref = single_scatter.reference(_rho, n_ray=400, n_light=24, n_depth=200)
    z = (m - ref) / se
    assert np.all(np.abs(z) < 4.0), (m, ref, z)
    assert np.all(se < 0.02 * ref)  # the test has power: 2% resolution


# ----------------------------------------------------------------------------- errors

BAD = {
    "missing": (None, "no such file"),
    "float64": (np.ones((2, 2, 2)), "save it as float32"),
    "rank 2": (np.ones((2, 2), np.float32), "three non-empty axes"),
    "negative": (np.array([[[1.0, -0.5]]], np.float32), "negative values"),
    "nan": (np.array([[[1.0, np.nan]]], np.float32), "non-finite values"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_density_files_get_named_errors(tmp_path, case):
    values, message = BAD[case]
    d = _dict(1e-3, 0.8e-3)
    d["medium"]["density"] = "rho.npy"
    if values is not None:
        np.save(tmp_path / "rho.npy", values)
    with pytest.raises(jaxvpt.SceneError, match=message):
        jaxvpt.scene_from_dict(d, "grid.toml", base_dir=tmp_path)


def test_grid_scenes_refuse_what_they_do_not_support(tmp_path):
    d = _dict(1e-3, 0.8e-3, np.ones((2, 2, 2)), tmp_path)
    for k, v in (("scale_height", 100.0), ("base_y", 0.0)):
        bad = helpers.deep(d)
        bad["medium"][k] = v
        with pytest.raises(jaxvpt.SceneError, match="exclude each other"):
            jaxvpt.scene_from_dict(bad, "grid.toml")
    with pytest.raises(jaxvpt.SceneError, match="rendered with estimator = 'freeflight'"):
        jaxvpt.scene_from_dict(d, "grid.toml", estimator="equiangular")
    scene = jaxvpt.scene_from_dict(d, "grid.toml", **helpers.TINY)
    with pytest.raises(ValueError, match="jax.jvp"):
        jaxvpt.render_derivatives(scene, key=jax.random.key(0))
    with pytest.raises(jaxvpt.FitError, match="density grid"):
        jaxvpt.fit(scene, np.ones((8, 8, 3), np.float32))
