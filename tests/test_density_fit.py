"""Density-grid fits from several views (:mod:`jaxvpt.fitting.volume`): one view's gradient is
the pullback of one render weighted by an independent one; the mean gradient over keys is zero
at the truth (z-tests); a fit recovers a density from the
command line and from Python, keeps its grid when interrupted, and bad input gets named errors."""

import dataclasses
import json

import equinox as eqx
import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvpt
from jaxvpt import cli
from jaxvpt.fitting.volume import objective, replicas
from jaxvpt.fitting.volume.driver import prepare
from jaxvpt.io import files as io
from jaxvpt.scene.media import grid

CONFIG = jaxvpt.VolumeConfig(spp=4, max_depth=3)  # every fit here: one view program (the CLI's --spp 4 --max-depth 3)
SIZE = 16
GRID = (1, 1, 1)  # a constant density
VIEWS = [dict(eye=[278.0, 273.0, -900.0], look_at=[278.0, 273.0, 330.0]),
         dict(eye=[600.0, 350.0, -800.0], look_at=[278.0, 250.0, 300.0])]
TRUTH = 0.6  # the constant density of the targets (blobs' coefficients)


def _scene(rho):
    s = helpers.load("blobs", width=SIZE, height=SIZE)
    return eqx.tree_at(lambda s: s.medium.density, s, jnp.asarray(rho, jnp.float32))


def _targets(rho, spp):
    """The views' images of ``_scene(rho)`` at ``CONFIG``'s depth."""
    s = _scene(rho).replace(max_depth=CONFIG.max_depth, spp=spp)
    cams = jaxvpt.fitting.volume.views.view_cameras(s, VIEWS, SIZE, SIZE)
    return np.stack([np.asarray(jaxvpt.render(dataclasses.replace(s, camera=c), key=jax.random.key(50 + i)))
                     for i, c in enumerate(cams)])


@pytest.fixture(scope="module")
def setup():
    """(the fit's scene at the truth, targets at the truth (2048 spp), weights, cameras)."""
    start = np.full(GRID, TRUTH, np.float32)
    tg = _targets(start, 2048)
    s, imgs, w, cams, _ = prepare(_scene(start), list(tg), VIEWS, ("density",), CONFIG, None)
    return s, imgs, w, cams


def _gradients(setup, theta, keys):
    s, imgs, w, cams = setup
    run = jax.jit(lambda th, c, t, wv, k: objective.view_terms(s, th, c, t, wv, k, CONFIG.weighting_spp))
    out = []
    for k in keys:
        terms = [run(theta, c, jnp.asarray(t), jnp.asarray(wv), jax.random.fold_in(jax.random.key(k), v))
                 for v, (c, t, wv) in enumerate(zip(cams, imgs, w))]
        out.append(np.asarray(sum(t[1]["density"] for t in terms)).ravel())
    return np.stack(out)


def test_a_views_gradient_is_the_second_renders_pullback_weighted_by_the_first(setup):
    s, imgs, w, cams = setup
    theta = {"density": jnp.log(jnp.full(GRID, 0.9 * TRUTH, jnp.float32))}
    key = jax.random.key(3)
    loss, grad, image_a = objective.view_terms(s, theta, cams[0], jnp.asarray(imgs[0]), jnp.asarray(w[0]), key,
                                               CONFIG.weighting_spp)
    key_a, key_b = jax.random.split(key)
    seen = dataclasses.replace(s, camera=cams[0])
    fwd = dataclasses.replace(seen, medium=dataclasses.replace(seen.medium, gradients="forward"))
    direct_a = jaxvpt.render(objective.fitted(fwd, theta), key=key_a, spp=CONFIG.weighting_spp)
    np.testing.assert_allclose(image_a, direct_a, rtol=1e-5, atol=1e-9)  # the weighting render: key_a's
    v = {"density": jnp.asarray(np.random.default_rng(0).normal(size=GRID), jnp.float32)}
    image_b, tangent = jax.jvp(lambda th: jaxvpt.render(objective.fitted(fwd, th), key=key_b), (theta,), (v,))
    r = w[0] * (direct_a - imgs[0])
    np.testing.assert_allclose(float(jnp.vdot(grad["density"], v["density"])), float(jnp.sum(2 * r * tangent)),
                               rtol=2e-4)
    np.testing.assert_allclose(float(loss), float(jnp.sum(r * (image_b - imgs[0]))), rtol=1e-5)


def test_the_mean_gradient_is_zero_at_the_truth(setup):
    """With one render for both the weight and the derivative, the mean gradient would be
    ``2 sum w Cov(I, dI)``, not 0 (the target's own noise, at 2048 spp, shifts it by a small
    fraction of the standard error); the fit below shows that it points to the truth."""
    keys = range(48)
    at = _gradients(setup, {"density": jnp.log(jnp.full(GRID, TRUTH, jnp.float32))}, keys)[:, 0]
    z = at.mean() / (at.std(ddof=1) / np.sqrt(len(keys)))
    assert abs(z) < 3.3, z  # (0.1% two-sided)


def _views_file(tmp_path):
    text = "\n".join(f"[[view]]\neye = {v['eye']}\nlook_at = {v['look_at']}\n" for v in VIEWS)
    (tmp_path / "views.toml").write_text(text)
    return tmp_path / "views.toml"


def test_the_command_line_recovers_a_constant_density_and_writes_grid_and_history(tmp_path, capsys):
    tg = _targets(np.full(GRID, TRUTH), 1024)
    names = []
    for i, t in enumerate(tg):
        io.write_exr(tmp_path / f"v{i}.exr", t)
        names.append(str(tmp_path / f"v{i}.exr"))
    np.save(tmp_path / "start.npy", np.full(GRID, 2 * TRUTH, np.float32))  # a start 2x too dense
    text = (helpers.SCENES / "blobs.toml").read_text().replace('density = "blobs.npy"', 'density = "start.npy"')
    (tmp_path / "scene.toml").write_text(text)
    out, js = tmp_path / "fitted.npy", tmp_path / "fit.json"
    rc = cli.main(["fit", *names, "--scene", str(tmp_path / "scene.toml"), "--views", str(_views_file(tmp_path)),
                   "--params", "density", "--spp", "4", "--max-depth", "3", "--max-steps", "60",
                   "--out-density", str(out), "--json", str(js), "--no-progress"])
    assert rc == 0
    rho = np.load(out)
    assert rho.shape == GRID and rho.dtype == np.float32
    # at least half of the way from 2x (in log density); a gradient of the wrong sign ends above the start
    assert abs(np.log(float(rho.ravel()[0]) / TRUTH)) < 0.5 * np.log(2.0), rho
    report = json.loads(js.read_text())
    assert report["status"] == "done" and report["iterations"] == 60 and len(report["history"]["loss"]) == 60
    assert "density-grid fit" in capsys.readouterr().out


def test_an_interrupted_fit_returns_its_last_grid(setup):
    s, imgs, *_ = setup

    def stop(info):
        if info["iteration"] == 3:
            raise KeyboardInterrupt

    r = jaxvpt.fit(s, list(imgs), views=VIEWS, params=("density",), config=CONFIG, callback=stop,
                   solver=jaxvpt.DensityAdam(max_steps=10))
    assert r.interrupted and r.iterations == 3 and len(r.history["loss"]) == 3
    assert r.density.shape == GRID and np.all(np.isfinite(r.density)) and np.all(r.density > 0)


def test_bad_input_gets_named_errors(setup, tmp_path):
    s, imgs, *_ = setup
    fit = lambda **kw: jaxvpt.fit(**({"scene": s, "target": list(imgs), "views": VIEWS, "config": CONFIG} | kw))  # noqa: E731
    with pytest.raises(jaxvpt.FitError, match="2 target image.*1 view"):
        fit(views=VIEWS[:1])
    with pytest.raises(jaxvpt.FitError, match="different sizes"):
        fit(target=[imgs[0], imgs[1][:8, :8]])
    with pytest.raises(jaxvpt.FitError, match="takes any of density, sigma_s, g"):
        fit(params=("density", "sigma_t"))
    with pytest.raises(jaxvpt.FitError, match="view 1 has no look_at"):
        fit(views=[VIEWS[0], {"eye": [0.0, 0.0, -900.0]}])
    with pytest.raises(jaxvpt.FitError, match="unknown key 'target'"):
        fit(views=[VIEWS[0], {**VIEWS[1], "target": [0, 0, 0]}])
    with pytest.raises(jaxvpt.FitError, match="view 0: look_at equals eye"):
        fit(views=[{"eye": [1.0, 2.0, -900.0], "look_at": [1.0, 2.0, -900.0]}, VIEWS[1]])
    with pytest.raises(jaxvpt.FitError, match="needs a scene whose \\[medium\\] has a density grid"):
        jaxvpt.fit(helpers.tiny(), list(imgs), views=VIEWS, params=("density",))
    with pytest.raises(jaxvpt.FitError, match="DensityAdam"):
        fit(solver=jaxvpt.StochasticGaussNewton())
    (tmp_path / "bad.toml").write_text("[[camera]]\neye = [0, 0, 0]\n")
    with pytest.raises(jaxvpt.FitError, match="only \\[\\[view\\]\\] tables"):
        fit(views=str(tmp_path / "bad.toml"))
    with pytest.raises(ValueError, match="smoothness must be >= 0"):
        jaxvpt.DensityAdam(smoothness=-1.0)
    assert cli.main(["fit", "a.exr", "--scene", "blobs", "--params", "density"]) == 2  # no --views
    assert cli.main(["fit", "a.exr", "b.exr", "--scene", "cornell_fog"]) == 2  # two targets, no views


def test_coarse_to_fine_splits_the_steps_and_resamples_the_field():
    solver = jaxvpt.DensityAdam(max_steps=10, coarse_levels=2)
    assert solver.stages((16, 8, 4)) == [(4, 2, 1), (8, 4, 2), (16, 8, 4)]
    assert solver.stage_steps(3) == [3, 3, 4]
    rng = np.random.default_rng(1)
    coarse = jnp.asarray(rng.uniform(0.1, 2.0, (3, 4, 5)), jnp.float32)
    np.testing.assert_allclose(grid.resample(coarse, (3, 4, 5)), coarse, rtol=1e-6)  # the same centres
    x = (np.arange(4) + 0.5) / 4  # a field linear in x is resampled exactly between the outermost centres
    linear = jnp.asarray(np.broadcast_to(1.0 + 3.0 * x, (2, 2, 4)), jnp.float32)
    fine = np.asarray(grid.resample(linear, (2, 2, 8)))
    xf = (np.arange(8) + 0.5) / 8
    inside = (xf >= x[0]) & (xf <= x[-1])
    np.testing.assert_allclose(fine[0, 0, inside], 1.0 + 3.0 * xf[inside], rtol=1e-6)
    np.testing.assert_allclose(fine[0, 0, ~inside], np.where(xf[~inside] < 0.5, 1.0 + 3.0 * x[0], 1.0 + 3.0 * x[-1]),
                               rtol=1e-6)  # clamped beyond them
    assert solver.stages((1, 1, 1)) == [(1, 1, 1)] and solver.stages((2, 1, 8)) == [(1, 1, 2), (1, 1, 4), (2, 1, 8)]
    assert jaxvpt.DensityAdam(max_steps=2, coarse_levels=2).stage_steps(3) == [0, 1, 1]  # (the first is skipped)
    with pytest.raises(ValueError, match="coarse_levels"):
        jaxvpt.DensityAdam(coarse_levels=-1)


def test_the_albedo_and_g_are_fitted_with_the_density(setup):
    s, imgs, *_ = setup
    r = jaxvpt.fit(s, list(imgs), views=VIEWS, params=("density", "sigma_s", "g"), config=CONFIG,
                   solver=jaxvpt.DensityAdam(max_steps=2))
    assert set(r.values) == {"density", "sigma_s", "g"} and np.all(np.isfinite(r.history["loss"]))
    assert 0 < float(r.values["sigma_s"]) < float(s.medium.sigma_t) and -1 < float(r.values["g"]) < 1
    assert abs(float(r.values["g"])) > 0  # it moved from the isotropic start


def test_replicas_return_the_mean_of_independent_fits_and_its_standard_error(setup):
    """``replicas = R``: the mean of the R fits that ``replica_key`` keys one by one, with
    ``std(ddof=1) / sqrt(R)`` per value; an interrupted replica after the first is left out."""
    s, imgs, *_ = setup
    solver, key = jaxvpt.DensityAdam(max_steps=3), jax.random.key(9)
    fit = lambda config, **kw: jaxvpt.fit(s, list(imgs), views=VIEWS, params=("density", "sigma_s"),  # noqa: E731
                                          config=config, solver=solver, **kw)
    r = fit(dataclasses.replace(CONFIG, replicas=3), key=key)
    one = [fit(CONFIG, key=replicas.replica_key(key, i)) for i in range(3)]
    assert r.replicas == 3 and r.iterations == 9 and r.history["replica"] == [0] * 3 + [1] * 3 + [2] * 3
    for k in ("density", "sigma_s"):
        each = np.stack([f.values[k] for f in one])
        np.testing.assert_allclose(r.values[k], each.mean(0), rtol=1e-6)
        np.testing.assert_allclose(r.stderr[k], each.std(0, ddof=1) / np.sqrt(3), rtol=1e-5)
        assert np.all(r.stderr[k] > 0)  # (independent keys: the replicas differ)
    np.testing.assert_allclose(r.density_stderr, r.stderr["density"])
    assert one[0].stderr is None and one[0].density_stderr is None

    def stop(info):
        if info["replica"] == 1 and info["iteration"] == 5:
            raise KeyboardInterrupt

    cut = fit(dataclasses.replace(CONFIG, replicas=3), key=key, callback=stop)
    assert cut.interrupted and cut.replicas == 1 and cut.stderr is None and cut.iterations == 5
    np.testing.assert_allclose(cut.values["density"], one[0].values["density"], rtol=1e-6)


def test_the_command_line_writes_the_replicas_error_grid(setup, tmp_path):
    s, imgs, *_ = setup
    names = []
    for i, t in enumerate(imgs):
        io.write_exr(tmp_path / f"v{i}.exr", t)
        names.append(str(tmp_path / f"v{i}.exr"))
    np.save(tmp_path / "start.npy", np.full(GRID, TRUTH, np.float32))
    text = (helpers.SCENES / "blobs.toml").read_text().replace('density = "blobs.npy"', 'density = "start.npy"')
    (tmp_path / "scene.toml").write_text(text)
    base = ["fit", *names, "--scene", str(tmp_path / "scene.toml"), "--views", str(_views_file(tmp_path)),
            "--spp", "4", "--max-depth", "3", "--max-steps", "2", "--no-progress"]
    se, js = tmp_path / "stderr.npy", tmp_path / "fit.json"
    assert cli.main(base + ["--out-density-stderr", str(se)]) == 2  # (one fit has no error bars)
    assert cli.main(base + ["--replicas", "2", "--out-density-stderr", str(se), "--json", str(js)]) == 0
    err = np.load(se)
    assert err.shape == GRID and err.dtype == np.float32 and np.all(np.isfinite(err)) and np.all(err > 0)
    report = json.loads(js.read_text())
    assert report["replicas"] == 2 and report["density_stderr_stats"]["median"] > 0
    with pytest.raises(ValueError, match="replicas = 0 must be a positive integer"):
        jaxvpt.VolumeConfig(replicas=0)
