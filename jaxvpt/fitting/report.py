"""From a finished stochastic Gauss-Newton state to a :class:`FitResult`: error bars,
warnings in the user's terms, timings."""

from __future__ import annotations

import time

import equinox as eqx
import numpy as np

from . import goodness
from .build import dof
from .params import FitError
from .result import FitResult
from .solver import noise, uncertainty


@eqx.filter_jit
def _covariance(gn, sums, smoothed: bool = True):
    """One render's measured noise: smoothed as it weights the pixels, or each pixel's own (the smoothed one is too
    low where a bright, noisy pixel with a large Jacobian sits beside quieter ones)."""
    return noise.covariance(sums, gn.noise_smoothing if smoothed else None, gn.noise_shrink)


def check_brightness(s, residual) -> None:
    """After the first render: a target far darker than the render at the start is
    in other units (or the scene's light is wrong)."""
    w = np.asarray(s.args[1].weight)
    ok = (w > 0) & (s.mask > 0)
    render = np.where(ok, residual / np.where(ok, w, 1.0) + s.target, 0.0)
    r_mean = float(render.sum() / max(ok.sum(), 1))
    if s.target_mean <= 1e-6 * max(r_mean, 1e-30):
        raise FitError(f"{s.where}: the target is black or nearly so (mean {s.target_mean:.3g} against {r_mean:.3g} "
                       "rendered at the start): check its units/exposure and the scene's light")


def progress_text(params, estimate, stderr) -> str:
    """``sigma_t 0.001±0.5% ...`` (a chromatic coefficient ``r/g/b``; g's error absolute)."""
    fmt = lambda x, f: "/".join(f(a) for a in x) if isinstance(x, list) else f(x)  # noqa: E731
    if stderr is None:
        return " ".join(f"{p} {fmt(estimate[p], lambda a: f'{a:.4g}')}" for p in params) + " (burn-in)"

    def one(p):
        v, e = estimate[p], stderr[p]
        if p == "g":
            return f"g {v:.4g}±{e:.2g}"
        if isinstance(v, list):
            return f"{p} " + "/".join(f"{a:.4g}±{b / abs(a):.1%}" for a, b in zip(v, e))
        return f"{p} {v:.4g}±{e / abs(v):.1%}"

    return " ".join(one(p) for p in params)


# above this |r| the fit says two values are poorly separated (sigma_s/sigma_t: about 0.96 in a good fit)
STRONG_CORRELATION = 0.99


def correlation_warnings(params, correlation) -> list:
    """A warning per pair of fitted values whose errors are strongly correlated."""
    out = []
    for i in range(len(params)):
        for j in range(i + 1, len(params)):
            r = float(correlation[i][j])
            if abs(r) > STRONG_CORRELATION:
                out.append(f"{params[i]} and {params[j]} are strongly correlated (r = {r:+.3f}): the image "
                           "determines a combination of them far better than each; their error bars are large, "
                           "and holding one of them (a known value, left out of params) pins down the other")
    return out


def _errors(gn, s, state):
    """GN covariance (scene units), the target's part of the sandwich, and warnings."""
    dt = np.float64
    params = s.coordinates.params
    cov_one = np.asarray(_covariance(gn, state.noise), dt)
    pairs = int(state.pairs)
    L = uncertainty.whitening(cov_one / pairs, gn.noise_floor)
    n_res, n_jac = int(state.sums.residuals), int(state.sums.jacobians)
    r = np.asarray(state.sums.residual, dt) / n_res if n_res >= 2 else np.asarray(state.last.residual, dt)
    J = np.asarray(state.sums.jacobian, dt) / max(n_jac, 1) if n_jac else np.asarray(state.last.jacobian, dt)
    if n_res >= 2:  # the mean residual moved from the mean rendered point to the estimate (to first order)
        shift = np.asarray(s.coordinates.physical(state.estimate), dt) - np.asarray(state.sums.point, dt) / n_res
        r = r + np.einsum("j...,j->...", J, shift)
    rw, Jw = uncertainty.whiten(L, r), uncertainty.whiten(L[None], J)
    cov, singular = uncertainty.gauss_newton_covariance(Jw, rw, dof(s.mask))
    target = None
    if not singular and n_res >= 2:
        own = np.asarray(_covariance(gn, state.noise, False), dt)
        target = np.diag(uncertainty.target_covariance(Jw, rw, L, own, 2 * n_res * pairs))
    valid = (np.asarray(s.mask) > 0) & (np.asarray(s.args[1].weight) > 0)
    fit = goodness.misfit(rw, np.broadcast_to(valid, rw.shape), s.config.misfit_radius)
    return cov, singular, target, params, fit


def finish(gn, s, run, timer, t0) -> FitResult:
    state, hist = run["state"], run["history"]
    cov, singular, target, params, (misfit, misfit_sd) = _errors(gn, s, state)
    coords = s.coordinates
    se = np.sqrt(np.diag(cov))  # (flat, in coords.labels() order)
    est = hist["estimates"][-1]
    mc_flat = np.asarray(state.mc_stderr, np.float64) if hist["stderr"][-1] is not None else None
    total_flat = uncertainty.total_stderr(mc_flat, target, se)
    mc, total = (None if mc_flat is None else coords.group(mc_flat)), coords.group(total_flat)
    step_sd = None
    if int(state.step_noise.count):
        sd = np.sqrt(np.asarray(state.step_noise.var) / int(state.step_noise.count) / int(state.pairs))
        step_sd = dict(zip(s.coordinates.noise_names(), map(float, sd)))
    correlation = uncertainty.correlation(cov).tolist()
    warnings = _warnings(gn, s, state, run, est, coords.group(se), singular, step_sd, len(hist["loss"]))
    warnings += [] if singular else correlation_warnings(coords.labels(), correlation)
    if misfit > 1.0 + s.config.misfit_z * misfit_sd:
        warnings.append(f"the model does not explain the target: the residual varies smoothly over the image "
                        f"(misfit {misfit:.3g}, where a matching model gives 1 +- {misfit_sd:.2g}), so the values "
                        "and their error bars describe the best compromise, not the fog; the fog may vary in space "
                        "(height fog), scatter otherwise (g), or the exposure or light may differ from the scene's "
                        "(docs/fitting.md, choosing a model)")
    timings = timer.report()
    for k, v in run["programs"].items():  # (wall seconds of the step's programs, compiled concurrently)
        timings[k] = timings.get(k, 0.0) + v
    total_s = time.perf_counter() - t0
    timings.update(total=total_s, solve=max(total_s - timings["trace"] - timings["lower"] - timings["compile"]
                                            - timings["cache_load"], 0.0))
    timings.pop("run", None)
    scene = s.scene
    return FitResult(
        params=params, values={p: est[p] for p in params}, stderr=coords.group(se),
        total_stderr=total, correlation=correlation, labels=list(coords.labels()), iterations=len(hist["loss"]),
        renders=2 * sum(hist["pairs"]), result="successful" if run["converged"] else "max_steps reached",
        solver="gn", spp=scene.spp, max_depth=scene.max_depth, estimator=scene.estimator, width=scene.width,
        height=scene.height, timings=timings, loss_history=hist["loss"], value_history=hist["values"],
        estimate_history=hist["estimates"], time_history=hist["time"], mc_stderr=mc, pairs=int(state.pairs),
        pairs_history=hist["pairs"], step_sd=step_sd, gain=float(state.gain),
        averaged=max(int(state.step) - int(state.window), 0),
        interrupted=run["interrupted"], warnings=warnings, misfit=misfit, misfit_sd=misfit_sd,
    )


# RMS of error / error bar of fits from a 2x-dense start in fog of optical depth 7.3 that ended at max_steps
# (8 keys: experiments/results/fit_bias_dense_32.md)
DENSE_UNFINISHED_RMS = 1.45


def unfinished_warning(tol: float, iterations: int, camera_depth: float, dense_depth: float) -> str:
    """What a fit that ended at max_steps without reaching ``tol`` (and without drifting) says."""
    msg = f"the Monte Carlo error did not reach tol = {tol:g} in {iterations} iterations"
    if camera_depth < dense_depth:
        return msg + "; the error bars are valid, raise max_steps for smaller ones"
    return (msg + f": in fog this dense (optical depth {camera_depth:.2g} along the camera's central ray) such fits "
            f"from a far start came out with errors up to {DENSE_UNFINISHED_RMS:g}x their error bars "
            "(docs/fitting.md); raise max_steps")


def _warnings(gn, s, state, run, est, se, singular, step_sd, iterations) -> list:
    out = []
    st = float(np.max(est["sigma_t"]))  # (chromatic: the densest channel)
    if singular:
        out.append("the Jacobian is singular at the estimate: the image does not determine these coefficients")
    a = float(state.gain)
    scatter = {k: v * np.sqrt(a / (2.0 - a)) for k, v in (step_sd or {}).items()}  # the iterates' sd
    if scatter and int(state.pairs) >= gn.max_pairs and max(scatter.values()) > float(gn.noisy_step()):
        worst = max(scatter, key=scatter.get)
        sd = f"{scatter[worst]:.3g}" if worst == "g" else f"{scatter[worst]:.1%}"  # (g: absolute, the others: logs)
        out.append(f"the iterates are still noisy at {int(state.pairs)} render pairs and steps of {a:.2g} (sd {sd} in "
                   f"{worst}): the estimate may lean by more than its error bars; a larger image or more spp helps")
    if not run["converged"] and not run["interrupted"]:
        if bool(state.drifting) or int(state.start) >= gn.history:
            out.append(f"the estimate was still moving when the fit ended after {iterations} iterations: it has "
                       "not converged; raise max_steps")
        else:
            out.append(unfinished_warning(gn.tol, iterations, st * float(s.args[1].fog_length), s.config.dense_depth))
    bounds = s.args[1].scene.medium.bounds
    extent = float(np.linalg.norm(np.asarray(bounds.hi) - np.asarray(bounds.lo)))
    depth = st * extent
    no_fog = depth < s.config.no_fog_depth or ("sigma_t" in se and np.all(np.asarray(se["sigma_t"]) >
                                                                          np.asarray(est["sigma_t"])))
    if no_fog:
        out.append(f"the target shows little or no fog: sigma_t = {st:.3g} gives optical depth {depth:.2g} "
                   "across the fog box; the coefficients are near 0 and poorly determined")
    return out
