"""The fit: recovery within its error bars, the one-program optimistix run, baselines,
hard inputs, clear errors, the target's size, the CLI."""

import dataclasses
import json
import math

import jax
import numpy as np
import optimistix as optx
import pytest
from helpers import DENSE4, FIT_CONFIG, FIT_SIZE, SCENES, load, with_values

import jaxvpt
from jaxvpt import io
from jaxvpt.fitting import FitConfig, FitError, fog_residual, image_solver, setup

TRUTH = {"sigma_s": 0.8e-3, "sigma_t": 1e-3}


def test_fit_recovers_within_its_error(fitted):
    """From a start 4x too dense: the truth is within 4 total errors of each fitted
    value, the errors are small, and the Monte Carlo part is part of the total."""
    r = fitted
    assert r.solver == "gn" and r.iterations > 0 and r.mc_stderr is not None
    for p in r.params:
        err = r.total_stderr[p]
        assert r.mc_stderr[p] <= err * (1 + 1e-9)
        z = (r.values[p] - TRUTH[p]) / err
        assert abs(z) < 4, f"{p}: {r.values[p]:.4g} vs {TRUTH[p]:.4g} (z = {z:.1f})"
        assert err < 0.1 * TRUTH[p]


def test_fit_result_is_complete_and_json(fitted, tmp_path):
    r = fitted
    assert set(r.values) == set(r.stderr) == set(r.total_stderr) == set(r.params)
    c = np.asarray(r.correlation)
    assert c.shape == (2, 2) and np.allclose(np.diag(c), 1) and abs(c[0, 1]) <= 1
    assert len(r.loss_history) == len(r.value_history) == len(r.estimate_history) == r.iterations
    assert len(r.pairs_history) == r.iterations and r.renders == 2 * sum(r.pairs_history)
    assert (r.width, r.height, r.spp, r.max_depth) == (16, 16, FIT_CONFIG.spp, FIT_CONFIG.max_depth)
    t = r.timings
    assert set(t) >= {"trace", "lower", "compile", "cache_load", "solve", "total"}
    assert all(v >= 0 for v in t.values()) and t["total"] >= t["solve"]
    io.write_json(tmp_path / "r.json", r.to_json())
    back = json.loads((tmp_path / "r.json").read_text())
    assert back["values"] == r.values and back["result"] == r.result
    assert "sigma_t" in r.table() and "solve" in r.table()


def test_one_program_least_squares_is_the_same_fit(scene, target, fitted):
    """``optx.least_squares`` with the same solver, start, key and settings runs the whole
    fit as one compiled program and stops at the same estimate as ``jaxvpt.fit``'s host
    loop (which calls the same step)."""
    s = setup(scene, target, init=DENSE4, config=FIT_CONFIG, key=jax.random.key(1))
    sol = optx.least_squares(fog_residual, image_solver(), s.y0, s.args, s.options, max_steps=64, throw=False)
    assert int(sol.stats["num_steps"]) == fitted.iterations
    sigma = np.asarray(s.coordinates.sigma(sol.value))
    np.testing.assert_allclose(sigma, [fitted.values["sigma_s"], fitted.values["sigma_t"]], rtol=1e-4)
    assert np.all(np.isfinite(np.asarray(sol.stats["mc_stderr"])))


def test_target_sets_the_size(scene, target):
    """The fit renders at the target's size when its aspect is the camera's; another
    aspect is refused naming both sizes."""
    big = load("cornell_fog")  # 256 x 256
    assert (setup(big, target).scene.width, setup(big, target).scene.height) == (16, 16)
    with pytest.raises(FitError, match=r"16x8 .* 256x256"):
        setup(big, np.asarray(target)[:8])
    wide = load("cornell_fog", width=32, height=16)
    assert setup(wide, np.concatenate([target, target], 1)).scene.width == 32


def test_estimator_follows_the_starts_optical_depth(scene, target):
    """``estimator="auto"`` renders with equiangular NEE unless the start's optical depth
    along the camera's central ray reaches ``dense_depth``; a named estimator is kept."""
    from jaxvpt.fitting.problem import camera_fog_length

    dense = {"sigma_s": 0.5 * FIT_CONFIG.dense_depth / camera_fog_length(scene),
             "sigma_t": 1.01 * FIT_CONFIG.dense_depth / camera_fog_length(scene)}
    assert setup(scene, target, init=DENSE4, config=FIT_CONFIG).scene.estimator == "equiangular"
    assert setup(scene, target, init=dense, config=FIT_CONFIG).scene.estimator == "freeflight"
    named = FitConfig(spp=4, max_depth=6, estimator="seed")
    assert setup(scene, target, init=dense, config=named).scene.estimator == "seed"


@pytest.mark.parametrize("solver", ["lm", "bfgs"])
def test_fixed_key_baselines_decrease_their_objective(scene, target, solver):
    """Same key, same deterministic objective: each baseline ends below where it began
    (BFGS starts with an identity Hessian, so its line search halves the first step
    about ten times here)."""
    r = jaxvpt.fit(scene, target, init={"sigma_s": 0.5e-3, "sigma_t": 1.5e-3}, config=FIT_CONFIG,
                   key=jax.random.key(1), solver=solver, max_steps=8 if solver == "lm" else 16)
    assert r.iterations > 0 and r.solver == solver
    assert all(math.isfinite(v) for v in list(r.values.values()) + list(r.stderr.values()))
    assert min(r.loss_history) < r.loss_history[0]


def test_adam_baseline_runs_and_reports(scene, target):
    """The first-order baseline runs and gives finite, complete results (it takes
    fixed-size steps, so no decrease is asserted; experiments/fit_fog.py measures it)."""
    r = jaxvpt.fit(scene, target, init={"sigma_s": 0.5e-3, "sigma_t": 1.5e-3}, config=FIT_CONFIG,
                   key=jax.random.key(1), solver="adam", max_steps=6)
    assert r.iterations > 0 and r.solver == "adam" and all(math.isfinite(v) for v in r.loss_history)


def test_fit_one_parameter(scene, target):
    r = jaxvpt.fit(scene, target, params=("sigma_t",), init={"sigma_s": 0.8e-3, "sigma_t": 2e-3}, config=FIT_CONFIG,
                   key=jax.random.key(2), max_steps=40)
    assert r.params == ("sigma_t",)
    assert abs(r.values["sigma_t"] - TRUTH["sigma_t"]) < 4 * r.total_stderr["sigma_t"] + 0.02 * TRUTH["sigma_t"]


def test_a_step_too_noisy_at_the_most_pairs_is_reported(scene, target):
    """Where even the most render pairs leave one step noisier than ``step_noise``, the fit
    says so, naming where the solver measures it (same programs as the other fits)."""
    r = jaxvpt.fit(scene, target, init=TRUTH, config=FIT_CONFIG, key=jax.random.key(4), max_steps=16,
                   solver=image_solver(step_noise=1e-6))
    assert r.pairs == image_solver().max_pairs and set(r.step_sd) == {"log sigma_t", "log albedo"}
    most = image_solver().max_pairs
    assert any(f"still noisy at {most} render pairs" in w and "log " in w for w in r.warnings), r.warnings


def test_mask_excludes_pixels(scene, target):
    """A corrupted region is ignored when masked out (same keys: the same iterates)."""
    bad = np.asarray(target).copy()
    bad[:4] *= 50.0
    mask = np.ones((16, 16), bool)
    mask[:4] = False
    kw = dict(init=TRUTH, config=FIT_CONFIG, key=jax.random.key(3), max_steps=10, mask=mask)
    a, b = jaxvpt.fit(scene, bad, **kw), jaxvpt.fit(scene, target, **kw)
    for p in a.params:
        assert math.isclose(a.values[p], b.values[p], rel_tol=1e-5)


def test_interrupt_returns_the_estimate_so_far(scene, target):
    seen = []

    def stop(info):
        seen.append(info)
        if info["iteration"] == 3:
            raise KeyboardInterrupt

    r = jaxvpt.fit(scene, target, init=DENSE4, config=FIT_CONFIG, key=jax.random.key(1), callback=stop)
    assert r.interrupted and not r.success and r.iterations == 3
    assert r.values == {p: seen[-1]["estimate"][p] for p in r.params}


def test_fog_free_target_reports_sigma_near_zero(scene):
    """A fog-free target: sigma_t heads toward 0 and the fit says the target shows little fog."""
    clear = np.asarray(jaxvpt.render(with_values(scene, sigma_s=0.0, sigma_t=0.0), key=jax.random.key(5), spp=256,
                                     max_depth=FIT_CONFIG.max_depth))
    r = jaxvpt.fit(scene, clear, config=FIT_CONFIG, key=jax.random.key(6), max_steps=24)
    assert r.values["sigma_t"] < 0.3e-3
    assert any("little or no fog" in w for w in r.warnings)
    assert all(math.isfinite(v) for v in r.values.values())


def test_bad_targets_get_clear_errors(scene, target, tmp_path):
    t = np.asarray(target)
    nan = t.copy()
    nan[3, 4, 1] = np.nan
    io.write_exr(tmp_path / "nan.exr", nan)
    with pytest.raises(FitError, match=r"nan\.exr: 1 pixel\(s\) are NaN"):
        setup(scene, tmp_path / "nan.exr")
    with pytest.raises(FitError, match="black"):
        setup(scene, np.zeros_like(t))
    with pytest.raises(FitError, match="cannot read"):
        setup(scene, tmp_path / "missing.exr")
    with pytest.raises(FitError, match=r"\(height, width, 3\)"):
        setup(scene, t[..., 0])
    with pytest.raises(FitError, match="negative"):
        setup(scene, -t)


def test_bad_arguments_get_clear_errors(scene, target):
    with pytest.raises(FitError, match="exceeds"):
        setup(scene, target, init={"sigma_s": 2e-3, "sigma_t": 1e-3})
    with pytest.raises(FitError, match="must be > 0"):
        setup(scene, target, init={"sigma_s": 0.0, "sigma_t": 0.0})
    with pytest.raises(FitError, match="params"):
        setup(scene, target, params=("albedo",))
    with pytest.raises(FitError, match="no \\[medium\\]"):
        setup(load("nofog", width=16, height=16), target)
    with pytest.raises(FitError, match="mask"):
        setup(scene, target, mask=np.ones((3, 3)))
    with pytest.raises(FitError, match="solver"):
        jaxvpt.fit(scene, target, solver="newton")
    with pytest.raises(FitError, match="max_steps"):
        jaxvpt.fit(scene, target, max_steps=0)


def test_cli_fit_at_the_targets_size_writes_json_and_plot(target, tmp_path, capsys):
    """``jaxvpt fit`` with the unmodified 256x256 scene file and a 16x16 target: it renders
    at 16x16, says what it is doing, prints the table and writes the JSON and plot."""
    from jaxvpt.cli import main

    t = tmp_path / "t.exr"
    io.write_exr(t, target)
    out, png = tmp_path / "fit.json", tmp_path / "fit.png"
    rc = main(["fit", str(t), "--scene", str(SCENES / "cornell_fog.toml"), "--init", "sigma_s=1.5e-3,sigma_t=3e-3",
               "--spp", str(FIT_CONFIG.spp), "--max-depth", str(FIT_CONFIG.max_depth), "--max-steps", "6",
               "--json", str(out), "--plot", str(png), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "compiling" in text and "sigma_t" in text and "wrote" in text
    r = json.loads(out.read_text())
    assert r["status"] == "done" and set(r["values"]) == {"sigma_s", "sigma_t"} and r["width"] == 16
    assert png.stat().st_size > 1000
    assert main(["fit", str(t), "--scene", "cornell_fog", "--init", "sigma_s=2e-3,sigma_t=1e-3"]) == 2
    assert main(["fit", str(t), "--scene", str(SCENES / "cornell_fog.toml"), "--init", "sigma_s"]) == 2


def test_fit_config_is_immutable():
    c = FitConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.spp = 3
    assert c.replace(spp=2).spp == 2 and c.spp == FitConfig().spp


def test_weights_leave_out_the_pixels_own_target():
    """A pixel's weight comes from its neighbours only, so it is independent of its own target
    noise (a weight that saw the pixel would bias the fit); masked pixels never leak in."""
    from jaxvpt.fitting.checks import relative_weights

    rng = np.random.default_rng(0)
    t = rng.uniform(0.5, 1.5, (6, 7, 3))
    mask = np.ones_like(t)
    mask[0, 3] = 0.0
    w, _ = relative_weights(t, mask, 0.0)  # (the floor's mean target sees every pixel, 1/N each)
    t2 = t.copy()
    t2[2, 4] *= 5.0
    w2, _ = relative_weights(t2, mask, 0.0)
    changed = np.abs(w2 - w).max(-1) > 0
    assert not changed[2, 4] and changed[1:4, 3:6].sum() == 8 and changed.sum() == 8
    t3 = t.copy()
    t3[0, 3] = 1e6  # masked: neither its value nor its mean counts
    w3, _ = relative_weights(t3, mask, 0.0)
    assert np.allclose(w3, w) and w3[0, 3].sum() == 0
    flat, _ = relative_weights(np.full((4, 4, 3), 2.0), np.ones((4, 4, 3)), 0.1)
    assert np.allclose(flat, 1.0 / 2.2)


HEIGHT_TRUTH = {"sigma_s": 1.2e-3, "sigma_t": 1.5e-3, "scale_height": 250.0}  # height_fog's


@pytest.fixture(scope="module")
def height_target():
    """A 512-spp render of height_fog at the fit tests' size and depth (key 98)."""
    height = load("height_fog", width=FIT_SIZE, height=FIT_SIZE)
    return np.asarray(jaxvpt.render(height, key=jax.random.key(98), spp=512, max_depth=FIT_CONFIG.max_depth))


def test_the_fit_says_when_its_model_cannot_explain_the_target(scene, fitted, height_target):
    """A homogeneous model fitted to height fog (its density 9x lower at the ceiling than at
    the floor) ends with a misfit many of its standard deviations above 1 and a warning that
    says so; the matching model's fit (the session's) stays within ``misfit_z`` of 1, silent."""
    wrong = jaxvpt.fit(scene, height_target, init=DENSE4, config=FIT_CONFIG, key=jax.random.key(2), max_steps=64)
    assert wrong.misfit > 1.0 + 2 * FIT_CONFIG.misfit_z * wrong.misfit_sd, (wrong.misfit, wrong.misfit_sd)
    assert any("does not explain the target" in w for w in wrong.warnings)
    assert "misfit" in wrong.table() and wrong.to_json()["misfit"] == wrong.misfit
    assert abs(fitted.misfit - 1.0) < FIT_CONFIG.misfit_z * fitted.misfit_sd, (fitted.misfit, fitted.misfit_sd)
    assert not any("does not explain" in w for w in fitted.warnings)


def test_homogeneous_fog_is_fitted_as_height_fog_from_a_start_scale_height(scene, height_target):
    """``init scale_height`` makes cornell_fog's fit height fog: from sigma 2x too dense and
    the scale height 2x too large, sigma_s, sigma_t and scale_height land within 4 of their
    reported errors of height_fog's, and the misfit is that of a matching model."""
    start = {"sigma_s": 2.4e-3, "sigma_t": 3e-3, "scale_height": 500.0}
    r = jaxvpt.fit(scene, height_target, params=("sigma_s", "sigma_t", "scale_height"), init=start,
                   config=FIT_CONFIG, key=jax.random.key(4), max_steps=64)
    for p, truth in HEIGHT_TRUTH.items():
        assert abs(r.values[p] - truth) < 4 * r.total_stderr[p], (p, r.values[p], r.total_stderr[p])
    assert r.total_stderr["scale_height"] < 0.2 * HEIGHT_TRUTH["scale_height"]  # (the test has power)
    assert abs(r.misfit - 1.0) < FIT_CONFIG.misfit_z * r.misfit_sd
    with pytest.raises(jaxvpt.FitError, match="fitting scale_height needs a start for it"):
        jaxvpt.fit(scene, height_target, params=("sigma_t", "scale_height"), config=FIT_CONFIG)
    with pytest.raises(jaxvpt.FitError, match="init scale_height = -5 must be > 0"):
        jaxvpt.fit(scene, height_target, init={"scale_height": -5.0}, config=FIT_CONFIG)
