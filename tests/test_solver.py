"""StochasticGaussNewton on a synthetic problem whose answer is known, and its parts.

The problem: two independent replicas of a linear residual ``A (y - y*)`` with
Gaussian noise, and a Jacobian with noise of its own (``custom_jvp``), so the
fixed point, the iterates' spread and the Monte Carlo error are known.
"""

import dataclasses
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvpt.fitting.solver import Coordinates, StochasticGaussNewton, averaging, noise
from jaxvpt.fitting.solver import steps as gauss_newton

N, P = 300, 2
Y_STAR = np.array([0.3, -0.2], np.float32)


class Linear(eqx.Module):
    A: jax.Array
    y_star: jax.Array
    sd: float = 1.0
    jac_sd: float = 0.3


@jax.custom_jvp
def linear_residual(y, args):
    key, prob = args
    return jnp.stack([prob.A @ (y - prob.y_star)] * 2) + prob.sd * jax.random.normal(key, (2, N))


@linear_residual.defjvp
def _linear_jvp(primals, tangents):
    y, (key, prob) = primals
    noisy = prob.A[None] + prob.jac_sd * jax.random.normal(jax.random.fold_in(key, 1), (2, N, P))
    return linear_residual(y, (key, prob)), jnp.einsum("rnp,p->rn", noisy, tangents[0])


def problem():
    A = jnp.asarray(np.random.default_rng(0).normal(size=(N, P)), jnp.float32)
    return Linear(A, jnp.asarray(Y_STAR))


OPTIONS = {"coordinates": Coordinates()}


def solve(solver, key, y0=(2.0, -2.0), max_steps=48, options=OPTIONS):
    return optx.least_squares(linear_residual, solver, jnp.asarray(y0, jnp.float32), (key, problem()), options,
                              max_steps=max_steps, throw=False)


@pytest.mark.parametrize("error", ["rows", "model"])
def test_estimate_is_unbiased_and_its_monte_carlo_error_calibrated(error):
    """Over 40 keys (one compiled, vmapped fit), from a start far off: the estimate
    minus the truth, divided by the reported Monte Carlo error (from the landing rows'
    scatter, or from the renders' noise through the normal matrix), has mean ~0 and
    variance ~1 in both coordinates."""
    solver = StochasticGaussNewton(tol=0.0, history=48, step_noise=1e9, error=error)
    out = jax.vmap(lambda k: solve(solver, k))(jax.random.split(jax.random.key(0), 40))
    z = (np.asarray(out.value) - Y_STAR) / np.asarray(out.stats["mc_stderr"])
    assert np.all(np.isfinite(z))
    assert abs(z.mean()) < 4 / np.sqrt(z.size), z.mean(0)
    assert 0.55 < float(np.mean(z * z)) < 1.6, np.mean(z * z, 0)


def test_noisy_steps_are_damped_and_the_estimate_stays_calibrated():
    """Where one step is noisier than ``step_noise`` (and no more pairs are allowed), later
    steps are damped to ``min_gain``: over 40 keys the iterates of the final window
    scatter less than undamped ones (by about sqrt(a / (2 - a)) = 0.26), while the
    estimate stays unbiased and its Monte Carlo error calibrated."""
    keys = jax.random.split(jax.random.key(5), 40)
    damped = StochasticGaussNewton(tol=0.0, history=96, step_noise=1e-3, max_pairs=1)
    full = StochasticGaussNewton(tol=0.0, history=96, step_noise=1e-3, max_pairs=1, min_gain=1.0)
    out = {}
    for name, solver in (("damped", damped), ("full", full)):
        out[name] = jax.vmap(lambda k, s=solver: optx.least_squares(
            linear_residual, s, jnp.asarray((2.0, -2.0), jnp.float32), (k, problem()), OPTIONS, max_steps=96,
            throw=False))(keys)
    assert np.allclose(np.asarray(out["damped"].stats["gain"]), 0.125) and np.all(out["full"].stats["gain"] == 1)
    spread = {k: float(np.std(np.asarray(o.state.history)[:, -24:], axis=1).mean()) for k, o in out.items()}
    assert spread["damped"] < 0.5 * spread["full"], spread
    z = (np.asarray(out["damped"].value) - Y_STAR) / np.asarray(out["damped"].stats["mc_stderr"])
    assert np.all(np.isfinite(z)) and abs(z.mean()) < 4 / np.sqrt(z.size), z.mean(0)
    assert 0.5 < float(np.mean(z * z)) < 1.8, np.mean(z * z, 0)


def test_landing_average_does_not_lean_toward_where_a_damped_window_opened():
    """A window of damped steps (a fraction ``a`` of each) that opens ``d`` off the fixed
    point: the mean of its ``K`` iterates leans toward where it opened by about
    ``d / (a K)``, while the estimate with ``average="landing"``, the mean of the points
    the whole Gauss-Newton steps land on, does not.  Over 40 keys: the estimate's z-scores have mean ~0 and variance
    ~1, the iterates' mean is many of its errors off.  (The Jacobian here is exact: a
    window's mean of a few noisy ones overshoots from far off.)"""
    # (error="rows": a window forced open at step 0 averages rows weighted by one or two pairs' noise, whose
    # scatter the latest step's noise model does not describe)
    solver = StochasticGaussNewton(tol=0.0, history=48, step_noise=1e9, drift_z=1e9, max_step=2.0, average="landing",
                                   error="rows")
    fn = lambda y, a: (linear_residual(y, a), None)  # noqa: E731
    d = np.array([1.0, -1.0], np.float32)
    y0 = jnp.asarray(Y_STAR + d)

    exact = Linear(problem().A, jnp.asarray(Y_STAR), jac_sd=0.0)

    def fit(key):
        args = (key, exact)
        state = solver.init(fn, y0, args, OPTIONS, jax.ShapeDtypeStruct((2, N), jnp.float32), None, frozenset())
        state = dataclasses.replace(state, start=jnp.zeros_like(state.start), window=jnp.zeros_like(state.window),
                                    step_noise=dataclasses.replace(state.step_noise, gain=jnp.float32(0.125)))

        def body(carry, _):
            y, st, _ = solver.step(fn, carry[0], args, OPTIONS, carry[1], frozenset())
            return (y, st), None

        return jax.lax.scan(body, (y0, state), None, length=48)[0][1]

    st = jax.jit(jax.vmap(fit))(jax.random.split(jax.random.key(11), 40))
    assert np.allclose(np.asarray(st.step_noise.gain), 0.125) and np.all(np.asarray(st.window) == 0)
    se = np.asarray(st.mc_stderr)
    z = (np.asarray(st.estimate) - Y_STAR) / se
    assert np.all(np.isfinite(z)) and abs(z.mean()) < 4 / np.sqrt(z.size), z.mean(0)
    assert 0.5 < float(np.mean(z * z)) < 1.8, np.mean(z * z, 0)
    lean = (np.asarray(st.history).mean(1) - Y_STAR) * np.sign(d) / se  # toward the start
    assert lean.mean() > 5.0, lean.mean(0)


@pytest.mark.parametrize("need, restarts", [(7, False), (13, True)])
def test_a_rise_in_pairs_restarts_the_window_only_where_it_halves_the_spread(need, restarts):
    """Damped steps at 6 pairs whose measured noise asks for ``need``: the pairs rise either
    way, but with ``restart = 2`` only a rise that halves the iterates' variance drops the
    window (a rise from 6 to 7 late in a fit drops most of it with the default, 1)."""
    solver = StochasticGaussNewton(tol=0.0, history=96, step_noise=0.1, restart=2.0)
    fn = lambda y, a: (linear_residual(y, a), None)  # noqa: E731
    y0 = jnp.asarray(Y_STAR)
    args = (jax.random.key(3), problem())
    least = solver.min_gain / (2.0 - solver.min_gain)
    var = (need - 0.5) * solver.step_noise**2 / least  # one pair's step variance asking for ``need``
    state = solver.init(fn, y0, args, OPTIONS, jax.ShapeDtypeStruct((2, N), jnp.float32), None, frozenset())
    sn = dataclasses.replace(state.step_noise, var=jnp.full((P,), 1000 * var, jnp.float32),
                             count=jnp.int32(1000), pairs=jnp.int32(6), gain=jnp.float32(solver.min_gain))
    state = dataclasses.replace(state, start=jnp.int32(0), window=jnp.int32(0), step=jnp.int32(20), step_noise=sn)
    _, after, _ = solver.step(fn, y0, args, OPTIONS, state, frozenset())
    assert int(after.step_noise.pairs) == need
    assert int(after.window) == (21 + int(np.ceil(solver.settle / solver.min_gain)) if restarts else 0)
    default = StochasticGaussNewton(tol=0.0, history=96, step_noise=0.1)
    _, every, _ = default.step(fn, y0, args, OPTIONS, state, frozenset())
    assert int(every.window) == 21 + int(np.ceil(solver.settle / solver.min_gain))  # (restart = 1: always)


@pytest.mark.parametrize("step, rises", [(60, True), (70, False)])
def test_no_rise_in_pairs_so_late_that_the_restarted_window_would_be_short(step, rises):
    """Steps that ask for more pairs at step ``step`` of a 96-step history: the rise (and the
    restart it brings, opening the window ``settle / gain`` = 16 steps later) comes only where
    ``2 min_average`` = 16 rows remain to average after that (a late restart left a fixed-budget
    fit with no rows and the Gauss-Newton error bars)."""
    solver = StochasticGaussNewton(tol=0.0, history=96, step_noise=0.1)
    fn = lambda y, a: (linear_residual(y, a), None)  # noqa: E731
    y0 = jnp.asarray(Y_STAR)
    args = (jax.random.key(3), problem())
    var = 12.5 * solver.step_noise**2 / (solver.min_gain / (2.0 - solver.min_gain))  # asks for 13 pairs
    state = solver.init(fn, y0, args, OPTIONS, jax.ShapeDtypeStruct((2, N), jnp.float32), None, frozenset())
    sn = dataclasses.replace(state.step_noise, var=jnp.full((P,), 1000 * var, jnp.float32),
                             count=jnp.int32(1000), pairs=jnp.int32(6), gain=jnp.float32(solver.min_gain))
    state = dataclasses.replace(state, start=jnp.int32(0), window=jnp.int32(0), step=jnp.int32(step), step_noise=sn)
    _, after, _ = solver.step(fn, y0, args, OPTIONS, state, frozenset())
    assert int(after.step_noise.pairs) == (13 if rises else 6)
    assert int(after.window) == (step + 1 + int(np.ceil(solver.settle / solver.min_gain)) if rises else 0)


def test_pairs_rise_only_when_one_pairs_step_is_too_noisy():
    loud = solve(StochasticGaussNewton(tol=0.0, history=48, step_noise=1e-6, max_pairs=3), jax.random.key(1))
    quiet = solve(StochasticGaussNewton(tol=0.0, history=48, step_noise=1e6, max_pairs=3), jax.random.key(1))
    assert int(loud.stats["pairs"]) == 3 and int(quiet.stats["pairs"]) == 1
    assert np.all(np.abs(np.asarray(loud.value) - Y_STAR) < 0.05)


def test_stops_once_the_tolerance_is_met():
    sol = solve(StochasticGaussNewton(tol=0.05, history=200, step_noise=1e9), jax.random.key(2), max_steps=200)
    assert sol.result == optx.RESULTS.successful and int(sol.stats["num_steps"]) < 200
    assert np.all(np.asarray(sol.stats["mc_stderr"]) <= 0.05 * np.abs(np.asarray(sol.value)) + 1e-7)


def test_stops_only_once_the_error_bars_have_their_residuals():
    """Short steps from far off make the windows drift (each drift drops the older half
    of the iterates and restarts the residual sums the error bars are built from): a fit
    that stops has summed at least ``min_average`` residuals since (before the rule,
    most stopped with 3-7)."""
    # (error="rows": the steps here are clipped by the box, so the rows scatter less than the renders' noise
    # model says, and most fits stop within the budget)
    solver = StochasticGaussNewton(tol=0.05, history=160, step_noise=1e9, max_step=0.05, max_burn_in=8, drift_z=1.0,
                                   error="rows")
    out = jax.vmap(lambda k: solve(solver, k, max_steps=160))(jax.random.split(jax.random.key(7), 40))
    done, summed = np.asarray(out.state.converged), np.asarray(out.state.sums.residuals)
    assert done.sum() >= 30 and np.all(summed[done] >= solver.min_average), summed[done]


def test_presearch_goes_on_from_the_best_candidate():
    """The first k steps only evaluate the candidates; the iterate after them is the one
    whose mean residual is smallest (here the candidate next to the truth)."""
    solver = StochasticGaussNewton(tol=0.0, history=16)
    cands = jnp.asarray([[3.0, 3.0], [0.32, -0.21], [-4.0, 1.0]], jnp.float32)
    options = {"coordinates": Coordinates(), "presearch": cands}
    fn = lambda y, a: (linear_residual(y, a), None)  # noqa: E731
    args = (jax.random.key(3), problem())
    y = jnp.asarray([5.0, 5.0], jnp.float32)
    state = solver.init(fn, y, args, options, jax.ShapeDtypeStruct((2, N), jnp.float32), None, frozenset())
    for _ in range(3):
        y, state, _ = solver.step(fn, y, args, options, state, frozenset())
    np.testing.assert_allclose(np.asarray(y), [0.32, -0.21])


def test_step_covariance_of_colour_blocks_is_the_dense_sandwich():
    """Per-pixel 3x3 blocks of the replicas' covariance give ``H^-1 J^T M J H^-1 / 2`` with
    ``M`` the block-diagonal matrix, as one dense product does."""
    rng = np.random.default_rng(4)
    n, b, p = 5, 3, 2
    J = rng.normal(size=(n * b, p))
    R = rng.normal(size=(n, b, b))
    M = R @ np.swapaxes(R, -1, -2)
    H = J.T @ J + np.eye(p)
    dense = np.zeros((n * b, n * b))
    for i in range(n):
        dense[i * b:(i + 1) * b, i * b:(i + 1) * b] = M[i]
    Hi = np.linalg.inv(H)
    want = 0.5 * Hi @ J.T @ dense @ J @ Hi
    got = gauss_newton.step_covariance(jnp.asarray(M), jnp.asarray(J), jnp.asarray(H))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4)
    diag = gauss_newton.step_covariance(jnp.asarray(np.diagonal(dense)), jnp.asarray(J), jnp.asarray(H))
    np.testing.assert_allclose(np.asarray(diag), 0.5 * Hi @ J.T @ np.diag(np.diagonal(dense)) @ J @ Hi, rtol=1e-4)


def test_rejects_an_unknown_average():
    with pytest.raises(ValueError, match="average must be one of 'landing', 'iterates'"):
        StochasticGaussNewton(average="median")


def test_rejects_a_residual_without_two_replicas():
    fn = lambda y, a: (y, None)  # noqa: E731
    with pytest.raises(ValueError, match="two independent residual replicas"):
        StochasticGaussNewton().init(fn, jnp.zeros(2), None, {}, jax.ShapeDtypeStruct((3,), jnp.float32), None,
                                     frozenset())


# ----------------------------------------------------------------------------- its parts


def test_bounded_step_is_the_minimum_of_the_model_over_the_box():
    """For p = 1, 2 (closed form) and 3 (faces enumerated): no point of a fine grid over
    the box has a lower model value ``g.s + s.H.s / 2``."""
    rng = np.random.default_rng(0)
    for p, trials in ((1, 20), (2, 40), (3, 10)):
        for _ in range(trials):
            A = rng.normal(size=(p, p))
            H = A @ A.T + 1e-3 * np.eye(p)
            g = rng.normal(size=p) * 5
            lo, hi = -rng.uniform(0.1, 1, p), rng.uniform(0.1, 1, p)
            s = np.asarray(gauss_newton.bounded_step(*(jnp.asarray(x, jnp.float32) for x in (H, g, lo, hi))))
            assert np.all(s >= lo - 1e-6) and np.all(s <= hi + 1e-6)
            axes = np.meshgrid(*[np.linspace(lo[j], hi[j], 61 if p < 3 else 25) for j in range(p)])
            grid = np.stack([a.ravel() for a in axes], -1)
            qs = grid @ g + 0.5 * np.einsum("ni,ij,nj->n", grid, H, grid)
            assert g @ s + 0.5 * s @ H @ s <= min(qs.min(), 0.0) + 1e-3 * (1 + abs(qs.min()))


def test_bounded_step_in_six_coordinates_is_the_box_minimum():
    """p = 6 (a coloured medium's sigma_s and sigma_t): the batched faces give the box
    minimum of a float64 reference that solves every face by least squares, and no
    random point of the box has a lower model value."""
    rng = np.random.default_rng(1)
    for _ in range(5):
        A = rng.normal(size=(6, 6))
        H = A @ A.T + 1e-3 * np.eye(6)
        g = rng.normal(size=6) * 5
        lo, hi = -rng.uniform(0.1, 1, 6), rng.uniform(0.1, 1, 6)
        s = np.asarray(gauss_newton.bounded_step(*(jnp.asarray(x, jnp.float32) for x in (H, g, lo, hi))), np.float64)
        q = lambda x, g=g, H=H: x @ g + 0.5 * np.einsum("...i,ij,...j->...", x, H, x)  # noqa: E731
        best = 0.0
        for faces in itertools.product((None, 0, 1), repeat=6):
            x = np.array([0.0 if f is None else (lo, hi)[f][j] for j, f in enumerate(faces)])
            fr = [j for j, f in enumerate(faces) if f is None]
            if fr:
                fx = [j for j in range(6) if j not in fr]
                x[fr] = np.linalg.lstsq(H[np.ix_(fr, fr)], -(g[fr] + H[np.ix_(fr, fx)] @ x[fx]), rcond=None)[0]
            best = min(best, q(np.clip(x, lo, hi)))
        assert np.all(s >= lo - 1e-6) and np.all(s <= hi + 1e-6)
        assert q(s) <= best + 1e-4 * (1 + abs(best))
        pts = rng.uniform(lo, hi, size=(100_000, 6))
        assert q(s) <= q(pts).min() + 1e-4 * (1 + abs(best))


def test_saturated_albedo_does_not_freeze_the_other_coordinate():
    """A vanishing column of J (albedo 1) makes that coordinate's step huge; the other
    coordinate's step must be the one given it held at its bound, not scaled to ~0."""
    J = np.array([[1.0, 1e-6], [0.5, 2e-6], [0.2, 1e-6]])
    r = np.array([0.1, 0.05, 0.02])
    H, g = J.T @ J, J.T @ r
    lo, hi = np.array([-0.5, -0.5]), np.array([0.5, 0.01])
    s = np.asarray(gauss_newton.bounded_step(*(jnp.asarray(x, jnp.float32) for x in (H, g, lo, hi))))
    assert s[1] <= 0.01 + 1e-7 and abs(s[0] - (-(g[0] + H[0, 1] * s[1]) / H[0, 0])) < 1e-3 and abs(s[0]) > 0.09


def test_denoised_stays_between_a_quarter_and_all_of_h():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a = rng.normal(size=(2, 2))
        H = a @ a.T + 0.1 * np.eye(2)
        Hc = H - rng.normal(size=(2, 2)) @ rng.normal(size=(2, 2)).T * rng.uniform(0, 3)
        D = np.asarray(gauss_newton.denoised(jnp.asarray(H, jnp.float32), jnp.asarray(0.5 * (Hc + Hc.T), jnp.float32),
                                             0.25), np.float64)
        Li = np.linalg.inv(np.linalg.cholesky(H))
        mu = np.linalg.eigvalsh(Li @ D @ Li.T)
        assert np.all(mu >= 0.25 - 1e-4) and np.all(mu <= 1 + 1e-4)


@pytest.mark.parametrize("rho", [0.0, 0.3])
def test_mc_stderr_is_calibrated_on_ar1_iterates(rho):
    """mean / mc_stderr over 1000 AR(1) series of 24 iterates has variance ~1."""
    rng = np.random.default_rng(1)
    k, n = 24, 1000
    e = rng.standard_normal((n, k + 40, 2))
    x = np.zeros_like(e)
    for i in range(1, k + 40):
        x[:, i] = rho * x[:, i - 1] + e[:, i]
    f = jax.jit(jax.vmap(lambda s: averaging.mc_stderr(s, jnp.ones(k, bool))))
    mean, se = (np.asarray(a) for a in f(jnp.asarray(x[:, 40:], jnp.float32)))
    assert 0.75 < float(np.mean((mean / se) ** 2)) < 1.35


def test_mc_stderr_counts_anticorrelation_only_above_its_floor():
    """Rows of steps that overshoot are anti-correlated (here MA(1), ``e_i - 0.3 e_(i-1)``,
    lag-1 autocorrelation -0.28): over 1000 series of 24, with the floor at 0 the error of
    their mean is overstated (mean z^2 about 0.5); with the floor at -0.5 it is about right."""
    rng = np.random.default_rng(2)
    k, n = 24, 1000
    e = rng.standard_normal((n, k + 1, 2))
    x = e[:, 1:] - 0.3 * e[:, :-1]
    z2 = {}
    for floor in (0.0, -0.5):
        f = jax.jit(jax.vmap(lambda s, fl=floor: averaging.mc_stderr(s, jnp.ones(k, bool), fl)))
        mean, se = (np.asarray(a) for a in f(jnp.asarray(x, jnp.float32)))
        z2[floor] = float(np.mean((mean / se) ** 2))
    assert z2[0.0] < 0.65 and 0.7 < z2[-0.5] < 1.35, z2


def test_drift_is_found_in_a_trend_and_not_in_noise():
    rng = np.random.default_rng(3)
    noise_only = rng.normal(size=(64, 2)).astype(np.float32)
    trend = noise_only + np.linspace(0, 5, 64)[:, None].astype(np.float32)
    eye = jnp.eye(2)
    assert not bool(averaging.window(jnp.asarray(noise_only), 0, 64, eye, 8, 3.0)[1])
    assert bool(averaging.window(jnp.asarray(trend), 0, 64, eye, 8, 3.0)[1])
    assert not bool(averaging.window(jnp.asarray(trend), 0, 6, eye, 8, 3.0)[1])  # too few rows to tell


def test_whitening_inverts_the_measured_channel_covariance():
    """With many pairs, L^T L is the inverse of one replica's covariance plus the floor;
    off-diagonal terms are shrunk while few pairs are measured."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 3))
    C = a @ a.T + 0.1 * np.eye(3)
    chol = np.linalg.cholesky(C)
    sums = noise.empty((4, 4, 3), 3, jnp.float32)
    for _ in range(400):
        d = np.einsum("ab,hwb->hwa", chol, rng.normal(size=(4, 4, 3))) * np.sqrt(2.0)  # a - b of two replicas
        sums = noise.add(sums, jnp.asarray(d, jnp.float32), 1.0)
    cov = np.asarray(noise.covariance(sums, shrink=2.0))
    np.testing.assert_allclose(cov.mean((0, 1)), C, atol=0.15 * np.abs(C).max())
    L = np.asarray(noise.factor(jnp.asarray(cov, jnp.float32), 0.01))
    want = np.linalg.inv(cov[1, 1] + 1e-4 * np.eye(3))
    np.testing.assert_allclose(L[1, 1].T @ L[1, 1], want, rtol=2e-3, atol=1e-4 * np.abs(want).max())
    few = noise.add(noise.empty((1, 1, 3), 3, jnp.float32), jnp.ones((1, 1, 3)), 1.0)
    c1 = np.asarray(noise.covariance(few, shrink=2.0))[0, 0]
    assert np.allclose(c1[0, 1], 0.5 * (1 - 2 / 3)) and np.allclose(np.diag(c1), 0.5)


@settings(max_examples=30, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_solve_small_and_inverse_small_match_numpy(a, b):
    A = np.array([[2.0 + a * a, a * b], [a * b, 1.0 + b * b]])
    rhs = np.array([a, b + 1.0])
    np.testing.assert_allclose(np.asarray(gauss_newton.solve_small(jnp.asarray(A), jnp.asarray(rhs))),
                               np.linalg.solve(A, rhs), rtol=1e-4, atol=1e-5)
    M = np.array([[1.5, a], [b, 2.0 + abs(a * b)]])
    np.testing.assert_allclose(np.asarray(gauss_newton.inverse_small(jnp.asarray(M))), np.linalg.inv(M), rtol=1e-4,
                               atol=1e-5)
