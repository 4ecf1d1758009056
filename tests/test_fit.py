"""The fit: parameterisation, recovery, uncertainty, hard inputs, CLI."""

import json
import math

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import importlib

import jaxvpt
from helpers import load, with_values
from jaxvpt import io

F = importlib.import_module("jaxvpt.fit")
TRUTH = {"sigma_s": 0.8e-3, "sigma_t": 1e-3}
SIZE, DEPTH = 16, 6


@pytest.fixture(scope="module")
def scene():
    return load("cornell_fog", width=SIZE, height=SIZE, max_depth=DEPTH)


@pytest.fixture(scope="module")
def target(scene):
    return np.asarray(jaxvpt.render(scene, key=jax.random.key(99), spp=512))


# ----------------------------------------------------------------------------- parameterisation


@settings(max_examples=60, deadline=None)
@given(st.floats(1e-7, 1.0), st.floats(0.0, 1.0))
def test_theta_roundtrip_keeps_constraints(sigma_t, albedo):
    ss = sigma_t * albedo
    for params in (F.PARAMS, ("sigma_t",), ("sigma_s",)):
        fixed_s, fixed_t = (ss * 0.5, sigma_t) if params == ("sigma_t",) else (ss, sigma_t)
        theta = F.to_theta(params, fixed_s if params == ("sigma_t",) else ss, sigma_t)
        s, t = (float(v) for v in F.from_theta(params, np.asarray(theta, np.float64), fixed_s, fixed_t))
        assert 0 <= s <= t and t > 0
        assert math.isclose(t, sigma_t, rel_tol=1e-6)
        a = min(max(albedo, F.ALBEDO_CLIP), 1 - F.ALBEDO_CLIP)
        if params != ("sigma_t",):
            assert math.isclose(s / t, a, rel_tol=1e-6)


# ----------------------------------------------------------------------------- recovery and uncertainty


@pytest.fixture(scope="module")
def fitted(scene, target):
    init = {"sigma_s": 4e-3, "sigma_t": 5e-3}  # 5x too dense
    return F.fit(scene, target, init=init, spp=16, max_depth=DEPTH, key=jax.random.key(1), max_steps=40)


def test_fit_recovers_within_its_error(fitted):
    """gn from a 5x-off start: the truth is within 4 total errors (the Monte Carlo error of
    the averaged estimate and the target's part of the sandwich covariance) of each fitted
    value, and those are small."""
    assert fitted.iterations > 0 and fitted.solver == "gn" and fitted.mc_stderr is not None
    for p in F.PARAMS:
        err = fitted.total_stderr[p]
        assert fitted.mc_stderr[p] <= err
        z = (fitted.values[p] - TRUTH[p]) / err
        assert abs(z) < 4, f"{p}: {fitted.values[p]:.4g} vs {TRUTH[p]:.4g} (z = {z:.1f})"
        assert err < 0.1 * TRUTH[p]


def test_gn_picks_its_estimator_from_the_optical_depth(fitted, scene):
    """gn renders with equiangular NEE and thinning below GN_DENSE_TAU (optical depth of the
    camera rays at its start) and with free flight without thinning above; here the truth's
    depth is 1.2, and the presearch lands within one grid step (2x) of it.  (Named settings
    are kept: test_fit_one_parameter.)"""
    thin = F.FIT_DEFAULTS["thin_depth"]
    assert F.gn_settings(0.5 * F.GN_DENSE_TAU) == dict(estimator="equiangular", thin_depth=thin, spp=F.GN_SPP)
    assert F.gn_settings(2.0 * F.GN_DENSE_TAU) == dict(estimator="freeflight", thin_depth=0,
                                                      spp=F.FIT_DEFAULTS["spp"])
    assert 2.0 * TRUTH["sigma_t"] * F.camera_fog_length(scene) < F.GN_DENSE_TAU
    assert (fitted.estimator, fitted.thin_depth, fitted.spp) == ("equiangular", thin, 16)  # (spp=16 named)


def test_dense_fog_gets_free_flight_without_thinning_at_16_spp():
    """Above GN_DENSE_TAU gn switches to free flight, no thinning and 16 spp after its 4-spp
    presearch, and repeats the presearch at 16 spp (a smoke test of that path: 8x8, two
    iterations; the bias check in dense fog is experiments/fit_bias.py)."""
    sc = load("dense", width=8, height=8, max_depth=4)
    tgt = np.asarray(jaxvpt.render(sc, key=jax.random.key(98), spp=64))
    r = F.fit(sc, tgt, max_depth=4, key=jax.random.key(4), max_steps=2)
    assert 5e-3 * F.camera_fog_length(sc) >= F.GN_DENSE_TAU
    assert (r.estimator, r.thin_depth, r.spp) == ("freeflight", 0, 16)
    assert all(np.isfinite(v) and v > 0 for v in r.values.values())


def test_coarse_steps_move_the_start_toward_the_truth(fitted, scene, target):
    """gn's Gauss-Newton steps on the presearch's block grid (here the image itself: it is
    16x16), from albedo 0.5 and sigma_t 2x too dense, end far closer to the truth in theta
    on every key.  (The coarse steps' noise here is about 0.1 in theta; a sign error or a
    step that ignores the Jacobian would not close 70% of the gap on three keys.)"""
    import jax.numpy as jnp

    sc = scene.replace(spp=16, max_depth=DEPTH, thin_depth=F.FIT_DEFAULTS["thin_depth"],
                       sampler=F.FIT_DEFAULTS["sampler"])
    m = F._check_mask(None, sc)
    t_mean = float((target * m).sum() / m.sum())
    fixed = (TRUTH["sigma_s"], TRUTH["sigma_t"])
    problem = F._Problem(scene=sc, target=jnp.asarray(target), weight=jnp.asarray(F._relative_weights(target, m, t_mean)),
                         fixed=jnp.asarray(fixed, jnp.float32), params=F.PARAMS)
    coarse = F._coarse_problem(problem, target, m, sc.spp)
    truth = np.asarray(F.to_theta(F.PARAMS, *fixed), np.float64)
    start = np.asarray(F.to_theta(F.PARAMS, 1e-3, 2e-3), np.float64)
    gap = np.abs(start - truth).max()
    for k in range(3):
        th = F._coarse_gn(F.PARAMS, start, coarse, jax.random.key(k), F.camera_fog_length(sc), fixed)
        assert np.abs(th - truth).max() < 0.3 * gap, (k, th, truth)


def test_fit_result_is_complete_and_json(fitted, tmp_path):
    r = fitted
    assert set(r.values) == set(r.stderr) == set(F.PARAMS)
    c = np.asarray(r.correlation)
    assert c.shape == (2, 2) and np.allclose(np.diag(c), 1) and abs(c[0, 1]) <= 1
    assert len(r.loss_history) == len(r.value_history) == r.iterations
    assert r.renders >= r.iterations and r.wall_s > 0 and r.compile_s >= 0
    assert len(r.pairs_history) == r.iterations and r.pairs == r.pairs_history[-1]
    assert r.renders == 2 * sum(r.pairs_history) + 1  # two renders per pair, + the noise render at the init
    assert set(r.step_sd) == {"log sigma_t", "log albedo"} and all(v > 0 for v in r.step_sd.values())
    io.write_json(tmp_path / "r.json", r.to_json())
    back = json.loads((tmp_path / "r.json").read_text())
    assert back["values"] == r.values and back["result"] == r.result
    assert "sigma_t" in r.table()


@pytest.mark.parametrize("solver", ["lm", "bfgs"])
def test_other_solvers_decrease_the_objective(scene, target, solver):
    """Same key, same deterministic objective: each solver ends below where it started."""
    init = {"sigma_s": 0.5e-3, "sigma_t": 1.5e-3}
    r = F.fit(scene, target, init=init, spp=16, max_depth=DEPTH, key=jax.random.key(1), solver=solver,
              presearch=False, max_steps=6 if solver == "lm" else 10)
    assert r.iterations > 0 and all(math.isfinite(v) for v in list(r.values.values()) + list(r.stderr.values()))
    assert r.loss_history[-1] < r.loss_history[0]
    assert min(r.loss_history) == r.loss_history[-1] or solver == "bfgs"


@pytest.mark.parametrize("solver", ["adam"])
def test_adam_runs_and_reports(scene, target, solver):
    """The Adam baseline runs and gives finite, complete results.

    It takes fixed-size steps and does not minimise the fixed-key loss, so no loss
    decrease is asserted; recovery is measured in experiments/fit_fog.py.
    """
    r = F.fit(scene, target, init={"sigma_s": 0.5e-3, "sigma_t": 1.5e-3}, spp=16, max_depth=DEPTH,
              key=jax.random.key(1), solver=solver, presearch=False, max_steps=8)
    assert r.iterations > 0 and r.solver == solver
    assert all(math.isfinite(v) for v in list(r.values.values()) + list(r.stderr.values()))
    assert len(r.loss_history) == r.iterations and all(math.isfinite(v) for v in r.loss_history)


def test_fit_one_parameter(scene, target):
    r = F.fit(scene, target, params=("sigma_t",), init={"sigma_s": 0.8e-3, "sigma_t": 2e-3}, spp=16,
              max_depth=DEPTH, key=jax.random.key(2), presearch=False, max_steps=10, estimator="freeflight",
              thin_depth=3)
    assert r.params == ("sigma_t",) and (r.estimator, r.thin_depth) == ("freeflight", 3)  # (named ones are kept)
    assert abs(r.values["sigma_t"] - TRUTH["sigma_t"]) < 4 * r.stderr["sigma_t"] + 0.05 * TRUTH["sigma_t"]


def test_mask_excludes_pixels(scene, target):
    """A corrupted region is ignored when masked out."""
    bad = target.copy()
    bad[:4] *= 50.0
    mask = np.ones((SIZE, SIZE), bool)
    mask[:4] = False
    kw = dict(init=TRUTH, spp=16, max_depth=DEPTH, key=jax.random.key(3), presearch=False, max_steps=12)
    a = F.fit(scene, bad, mask=mask, **kw)
    b = F.fit(scene, target, mask=mask, **kw)
    for p in F.PARAMS:
        assert math.isclose(a.values[p], b.values[p], rel_tol=1e-5)


def test_interrupt_returns_best_so_far(scene, target):
    seen = []

    def stop(info):
        seen.append(info)
        if info["iteration"] == 2:
            raise KeyboardInterrupt

    r = F.fit(scene, target, init={"sigma_s": 0.5e-3, "sigma_t": 1.5e-3}, spp=16, max_depth=DEPTH,
              key=jax.random.key(1), callback=stop, presearch=False)
    assert r.interrupted and not r.success
    assert r.values == seen[-1]["best_values"] or r.values == {p: seen[-1]["best_values"][p] for p in r.params}


# ----------------------------------------------------------------------------- hard inputs


def test_fog_free_target_reports_sigma_near_zero(scene):
    """A fog-free target: sigma_t heads to 0 and the fit warns (optical depth < NO_FOG_DEPTH)."""
    clear = np.asarray(jaxvpt.render(with_values(scene, sigma_s=0.0, sigma_t=0.0), key=jax.random.key(5), spp=256))
    r = F.fit(scene, clear, spp=16, max_depth=DEPTH, key=jax.random.key(6), max_steps=24)
    assert r.values["sigma_t"] < 0.3e-3  # well below the init (the scene's 1e-3), heading to 0
    assert any("no fog" in w for w in r.warnings)
    assert all(math.isfinite(v) for v in r.values.values())


def test_bad_targets_get_clear_errors(scene, target, tmp_path):
    with pytest.raises(F.FitError, match=r"\(8, 8, 3\).*\(16, 16, 3\)"):
        F.fit(scene, target[:8, :8], max_depth=DEPTH)
    nan = target.copy()
    nan[3, 4, 1] = np.nan
    path = tmp_path / "nan.exr"
    io.write_exr(path, nan)
    with pytest.raises(F.FitError, match=r"nan\.exr: 1 pixel\(s\) are NaN"):
        F.fit(scene, path, max_depth=DEPTH)
    with pytest.raises(F.FitError, match="black"):
        F.fit(scene, np.zeros_like(target), max_depth=DEPTH)
    with pytest.raises(F.FitError, match="cannot read"):
        F.fit(scene, tmp_path / "missing.exr", max_depth=DEPTH)


def test_bad_arguments_get_clear_errors(scene, target):
    with pytest.raises(F.FitError, match="exceeds"):
        F.fit(scene, target, init={"sigma_s": 2e-3, "sigma_t": 1e-3})
    with pytest.raises(F.FitError, match="must be > 0"):
        F.fit(scene, target, init={"sigma_s": 0.0, "sigma_t": 0.0})
    with pytest.raises(F.FitError, match="params"):
        F.fit(scene, target, params=("albedo",))
    with pytest.raises(F.FitError, match="solver"):
        F.fit(scene, target, solver="newton")
    with pytest.raises(F.FitError, match="no \\[medium\\]"):
        F.fit(load("nofog", width=SIZE, height=SIZE), target)
    with pytest.raises(F.FitError, match="mask"):
        F.fit(scene, target, mask=np.ones((3, 3)))
    with pytest.raises(F.FitError, match="coarse_steps"):
        F.fit(scene, target, coarse_steps=-1)


# ----------------------------------------------------------------------------- CLI


def test_cli_fit_writes_json_and_plot(scene, target, tmp_path):
    from jaxvpt.cli import main

    t = tmp_path / "t.exr"
    io.write_exr(t, target)
    toml = tmp_path / "s.toml"
    toml.write_text(
        (load.__globals__["SCENES"] / "cornell_fog.toml").read_text()
        .replace("width = 256", f"width = {SIZE}").replace("height = 256", f"height = {SIZE}")
    )
    out, png = tmp_path / "fit.json", tmp_path / "fit.png"
    rc = main(["fit", str(t), "--scene", str(toml), "--init", "sigma_s=5e-4,sigma_t=1.5e-3", "--spp", "16",
               "--max-depth", str(DEPTH), "--max-steps", "6", "--json", str(out), "--plot", str(png)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["status"] == "done" and set(r["values"]) == set(F.PARAMS) and png.stat().st_size > 1000
    assert main(["fit", str(t), "--scene", str(toml), "--init", "sigma_s=2e-3,sigma_t=1e-3"]) == 2
    assert main(["fit", str(t), "--scene", str(toml), "--init", "sigma_s"]) == 2


# ----------------------------------------------------------------------------- gn's statistics


@pytest.mark.parametrize("rho", [0.0, 0.3])
def test_mc_stderr_is_calibrated_on_ar1_iterates(rho):
    """z = mean / _mc_stderr over 1000 AR(1) series of 24 iterates has variance ~1."""
    rng = np.random.default_rng(1)
    k, n = 24, 1000
    e = rng.standard_normal((n, k + 40, 2))
    x = np.zeros_like(e)
    for i in range(1, k + 40):
        x[:, i] = rho * x[:, i - 1] + e[:, i]
    z = np.array([s[40:].mean(0) / F._mc_stderr(s[40:]) for s in x])
    assert 0.75 < float(np.mean(z * z)) < 1.35


def test_theta_average_is_unbiased_and_calibrated_in_scene_units():
    """gn's estimate from iterates with symmetric noise in theta (log sigma_t, logit albedo):
    over 1000 windows of 24 iterates with 20% noise, the mean error of sigma_s and sigma_t
    is within 2 standard errors of 0 (the mean of sigma itself would be biased up by
    about half the iterates' variance, 2%; checked), and z = error / reported error has
    variance ~1 (delta method)."""
    rng = np.random.default_rng(2)
    truth = F.to_theta(F.PARAMS, 0.8e-3, 1e-3)
    ss_t, st_t = 0.8e-3, 1e-3
    errs, zs, naive = [], [], []
    for _ in range(1000):
        w = truth + 0.2 * rng.standard_normal((24, 2))
        est, se = F._theta_average(F.PARAMS, w, (ss_t, st_t))
        e = np.array([est["sigma_s"] / ss_t - 1, est["sigma_t"] / st_t - 1])
        errs.append(e)
        zs.append(e / (np.asarray(se) / np.array([ss_t, st_t])))
        naive.append(np.mean([F._sigma_host(F.PARAMS, th, (ss_t, st_t))[1] for th in w]) / st_t - 1)
    errs, zs = np.array(errs), np.array(zs)
    se_mean = errs.std(0, ddof=1) / np.sqrt(len(errs))
    assert np.all(np.abs(errs.mean(0)) < 2 * se_mean + 1e-3)  # + the delta method's O(var/24) curvature
    assert 0.75 < float(np.mean(zs[:, 1] ** 2)) < 1.35 and 0.75 < float(np.mean(zs[:, 0] ** 2)) < 1.35
    assert np.mean(naive) > 0.015  # averaging sigma, not theta: biased by about 0.2^2 / 2


def test_burn_in_waits_for_every_coordinate_to_turn():
    assert not F._burned_in([np.array([-0.5, 0.2])])
    assert not F._burned_in([np.array([-0.5, 0.2]), np.array([0.1, 0.3])])  # only the first turned
    assert F._burned_in([np.array([-0.5, 0.2]), np.array([0.1, 0.3]), np.array([-0.1, -0.2])])


def test_window_mean_skips_iterations_without_derivatives():
    """After burn-in only every GN_JACOBIAN_EVERY-th iteration renders derivative images;
    the window's mean uses those in the window, else the latest one before it."""
    a, b, c = (np.full((2, 1, 1, 3), v) for v in (1.0, 2.0, 4.0))
    assert F._window_mean([], 0) is None and F._window_mean([None, None], 0) is None
    assert np.allclose(F._window_mean([a, None, b, None], 0), 1.5)
    assert np.allclose(F._window_mean([a, None, b, None, c], 2), 3.0)
    assert np.allclose(F._window_mean([a, None, b, None, None], 3), 2.0)  # none in the window: the latest



@settings(max_examples=80, deadline=None)
@given(st.floats(1e-6, 10.0), st.floats(1e-6, 10.0), st.integers(1, 5))
def test_pairs_needed_is_the_fewest_that_bring_the_step_noise_below_its_threshold(v_log, v_logit, k):
    """Averaging n independent pairs divides a step's variance by n: pairs_needed is the
    smallest n (at most GN_MAX_PAIRS) with mean variance / n <= GN_STEP_NOISE^2 in every
    fitted coordinate (log sigma_t, log albedo; one-parameter fits use theirs)."""
    thr = np.asarray(F.GN_STEP_NOISE) ** 2
    rng = np.random.default_rng(k)
    var = rng.exponential(1.0, (k, 2)) * [v_log, v_logit]  # k noisy estimates
    mean = var.mean(0)
    for params, cols in ((F.PARAMS, [0, 1]), (("sigma_t",), [0]), (("sigma_s",), [1])):
        n = F.pairs_needed(params, var[:, cols])
        assert 1 <= n <= F.GN_MAX_PAIRS
        if n < F.GN_MAX_PAIRS:
            assert np.all(mean[cols] / n <= thr[cols] * (1 + 1e-9))
        if n > 1:
            assert np.any(mean[cols] / (n - 1) > thr[cols])
    assert F.pairs_needed(F.PARAMS, [[np.inf, 0.0]]) == F.GN_MAX_PAIRS


@settings(max_examples=60, deadline=None)
@given(st.floats(-9.0, -3.0), st.floats(-6.0, 6.0))
def test_noise_scale_is_the_derivative_of_the_noise_coordinates(log_st, logit):
    """A theta step of h moves each coordinate's NOISE_NAMES quantity (log sigma_t,
    log albedo) by _noise_scale * h: central differences through _sigma_host."""
    st_ = math.exp(log_st)
    ss_ = st_ / (1 + math.exp(-logit))
    for params in (F.PARAMS, ("sigma_t",), ("sigma_s",)):
        fixed = (ss_, st_)
        th = F.to_theta(params, ss_, st_)
        quantity = lambda t: [math.log(F._sigma_host(params, t, fixed)[1]),  # noqa: E731
                              math.log(F._sigma_host(params, t, fixed)[0] / F._sigma_host(params, t, fixed)[1])]
        scale = F._noise_scale(params, th, fixed)
        for j, c in enumerate(F._noise_coordinates(params)):
            h = 1e-5 * np.eye(len(th))[j]
            fd = (quantity(th + h)[c] - quantity(th - h)[c]) / 2e-5
            assert abs(fd - scale[j]) <= 1e-5 + 1e-4 * abs(scale[j])


def test_mean_renders_averages_each_render_with_its_own():
    a = F.GNRenders(*(np.full((1, 2, 3), v) for v in (1.0, 2.0, 3.0, 4.0)), dsigma=np.eye(2))
    b = F.GNRenders(*(np.full((1, 2, 3), v) for v in (3.0, 6.0, 5.0, 0.0)), dsigma=np.eye(2))
    m = F._mean_renders([a, b])
    assert [float(np.mean(x)) for x in m[:4]] == [2.0, 4.0, 4.0, 2.0] and np.all(m.dsigma == np.eye(2))
    assert F._mean_renders([a]) is a
    assert F._mean_renders([a._replace(d_a=None, d_b=None)] * 2).d_a is None


def test_gn_raises_its_pairs_when_a_step_is_noisier_than_allowed(scene, target, monkeypatch):
    """With a threshold no step meets, gn goes from one pair per iteration to GN_MAX_PAIRS
    (here 3) once GN_PAIRS_AFTER steps with the window's Jacobian have measured the noise
    (early enough to leave 2 GN_MIN_AVERAGE iterations), counts every render and warns that
    the step is still too noisy; with a threshold no step exceeds it keeps one pair and
    does not warn.  (Same settings as the module's fit: nothing new compiles.)"""
    kw = dict(init=TRUTH, spp=16, max_depth=DEPTH, key=jax.random.key(3), max_steps=40, tol=0.0)
    monkeypatch.setattr(F, "GN_MAX_PAIRS", 3)
    monkeypatch.setattr(F, "GN_STEP_NOISE", (1e-9, 1e-9))
    r = F.fit(scene, target, **kw)
    h = r.pairs_history
    assert h[0] == 1 and r.pairs == 3 and h == sorted(h) and set(h) == {1, 3}
    assert r.renders == 2 * sum(h) + 1 and all(np.isfinite(v) for v in r.values.values())
    assert any("noisier than GN_STEP_NOISE" in w for w in r.warnings)  # (still, at the cap)
    monkeypatch.setattr(F, "GN_STEP_NOISE", (1e9, 1e9))
    r = F.fit(scene, target, **kw)
    assert set(r.pairs_history) == {1} and r.renders == 2 * r.iterations + 1
    assert not any("GN_STEP_NOISE" in w for w in r.warnings)
