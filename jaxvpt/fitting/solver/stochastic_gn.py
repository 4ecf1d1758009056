"""``StochasticGaussNewton``: least squares on a residual known only up to Monte Carlo noise.

Every step renders two independent replicas of the residual with fresh keys
(one call of ``fn``), weights them by the noise measured so far
(:mod:`.noise`) and takes a Gauss-Newton step (:mod:`.steps`) that is
unbiased at the fixed point: there the *mean* residual is 0.  Once the
iterates have crossed the fixed point (burn-in), the step uses the mean
Jacobian of the averaging window and the estimate is the mean of the points
its whole steps land on (:mod:`.averaging`).  Where one pair's step is too noisy (heavy-
tailed renders), later steps are damped and, if need be, average more pairs.  Everything lives in
fixed-size buffers, so ``optx.least_squares`` runs a whole fit as one
compiled program and a host loop can drive the same ``step``.

Contract: ``fn(y, args)`` returns the residual's two replicas stacked on a
leading axis of length 2, and ``args = (key, data)``: step ``i`` calls
``fn(y, (fold_in(fold_in(key, i), j), data))`` for its pairs ``j``.
``options["coordinates"]`` (a :class:`.coordinates.Coordinates`) says what
is reported and how far a step may go; ``options["presearch"]`` (``(k, p)``
candidate starts, optional) makes the first ``k`` steps evaluate the mean
residual's mismatch at each and go on from the best.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from . import averaging, noise, steps
from .coordinates import Coordinates
from .replicas import eval_point, replica_pairs
from .state import BurnIn, GNState, StepNoise, WindowSums, initial_state, restart_window
from .steps import bounded_step, cross_step_terms, denoised, flat, inverse_small, solve_small, window_step_terms


class StochasticGaussNewton(optx.AbstractLeastSquaresSolver):
    """Stochastic Gauss-Newton with iterate averaging (see the module docstring).

    ``tol``: stop once the Monte Carlo error of the estimate is below ``tol`` relative to each physical value
    (``Coordinates.scale``) (after at least ``min_average`` averaged iterates and as many residuals summed since
    the window last restarted, which the error bars need, and no drift).  ``max_step``: the step box per
    coordinate. ``history``: iterates kept (the fit stops when it is full).  Burn-in ends when every coordinate's
    step has changed sign, when the step is within ``burn_in_z`` of its own noise, or after ``max_burn_in`` steps.
    ``drift_z``: a window whose halves differ by more is still converging (its older half is dropped).
    ``noise_floor``: the least noise sd assumed per residual component; ``noise_block``: the residual's last axis
    holds components whose noise is correlated (3 for RGB); ``noise_smoothing``: a linear map applied to the
    measured covariance (e.g. a box blur over pixels); ``noise_shrink``: prior weight of the diagonal, in pairs.
    ``min_shrink``: the noise correction of the normal matrix removes at most ``1 - min_shrink`` of it.
    ``jacobian_smoothing``: a linear map applied to each replica's Jacobian ``(p, *f)`` in burn-in, where one
    render's Jacobian is noisy (a blur biases it, which slows the approach to the fixed point but not the fixed
    point; after burn-in the window's unsmoothed mean is used). ``step_noise``: where one pair's step has a larger
    sd than this in the noise coordinates (``Coordinates.noise``; measured from ``pairs_after`` steps with the
    window's Jacobian on), later steps are damped (a fraction of the step, at least ``min_gain``; 1: never) and,
    where that is not enough, average more pairs, at most ``max_pairs``: the mean of noisy iterates leans where
    the image is curved, by about their variance times the curvature, and damping shrinks that variance at no cost
    in the mean's error.  None (default): ``0.28 sqrt(tol)`` within ``[0.02, 0.06]`` (0.02 at the default tol), so
    the lean stays a fixed fraction of ``tol`` (undamped, the grey fit leans +0.15%:
    ``fit_bias_grey_32_step_noise_1_truth.md``). ``average``: the estimate is the mean of the points the whole
    steps land on (``"landing"``: free of the damped approach) or of the iterates (``"iterates"``, whose Monte
    Carlo error takes ``1 - a`` as the least lag-1 autocorrelation).  ``settle``: after a change of damping or
    pairs, the window opens ``settle / a`` steps later (0: at once); ``restart``: only a change that cuts the
    iterates' variance by this factor restarts it (1: every change; 2 calibrates g's error bars better but lets
    coloured fits lean: ``docs/fitting.md``). ``error``: the landing mean's Monte Carlo error from the renders'
    measured noise through the window's normal matrix (``"model"``, :func:`.averaging.model_stderr`), from the
    rows' scatter (``"rows"``: too large where the normal matrix is noisy) or from the iterates (``"iterates"``:
    too small for g from a 2x start); ``docs/fitting.md``.
    """

    rtol: float = 0.0
    atol: float = 0.0
    norm: Callable = eqx.field(static=True, default=optx.max_norm)
    tol: float = 0.005
    max_step: float = 0.5
    min_average: int = 8
    history: int = 256
    max_burn_in: int = 32
    burn_in_z: float = 2.0
    drift_z: float = 3.0
    noise_floor: float = 0.01
    noise_block: int = 1
    noise_smoothing: Optional[Callable] = None
    noise_shrink: float = 2.0
    jacobian_smoothing: Optional[Callable] = None
    min_shrink: float = 0.25
    step_noise: Optional[float] = None
    max_pairs: int = 32
    pairs_after: int = 4
    min_gain: float = 0.125
    average: str = eqx.field(static=True, default="landing")
    settle: float = 2.0
    restart: float = 1.0
    error: str = eqx.field(static=True, default="model")

    def __check_init__(self):
        for name, allowed in (("average", ("landing", "iterates")), ("error", ("model", "rows", "iterates"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"StochasticGaussNewton: {name} must be one of {', '.join(map(repr, allowed))} "
                                 f"(got {getattr(self, name)!r})")

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> GNState:
        if f_struct.shape[0] != 2:
            raise ValueError("StochasticGaussNewton: fn must return two independent residual replicas "
                             f"stacked on a leading axis of length 2 (got shape {f_struct.shape})")
        k = 0 if options.get("presearch") is None else options["presearch"].shape[0]
        return initial_state(y, f_struct.shape[1:], f_struct.dtype, self.history, k, self.noise_block)

    def step(self, fn, y, args, options, state: GNState, tags):
        renders = self.render(fn, y, args, options, state.step, state.pairs, state.last.residual.shape)
        return self.update(fn, y, args, options, state, renders)

    def render(self, fn, y, args, options, step, pairs, shape: tuple):
        """The first half of :meth:`step`: the mean of ``pairs`` independent replica
        pairs of the residual (each of ``shape``) and their Jacobians, at the point
        step ``step`` evaluates (``(r, J)``, ``(2, *shape)`` and ``(2, p, *shape)``).
        A host loop may compile the halves as two programs (concurrently)."""
        return replica_pairs(fn, eval_point(y, options, step), args, step, pairs, shape)

    def update(self, fn, y, args, options, state: GNState, renders):
        """The second half of :meth:`step`: everything after the renders."""
        coords = options.get("coordinates", Coordinates())
        cands = options.get("presearch")
        n_probe = 0 if cands is None else cands.shape[0]
        i, n = state.step, self.history
        probing = i < n_probe
        y_eval = eval_point(y, options, i)
        m = self._measure(renders, y_eval, options, state, coords)
        gn_i = i - n_probe  # Gauss-Newton steps before this one
        y_step = y_eval + jnp.where(probing, 0.0, state.gain * m.step)
        state = self._probe(state, m, probing, i, n_probe)
        if n_probe:
            best = cands[jnp.argmin(state.probe_loss)]
            y_step = jnp.where(probing, jnp.where(i == n_probe - 1, best, y), y_step)
        state = self._accumulate(state, m, i, probing, gn_i, coords, y_eval)
        row = jnp.minimum(i, n - 1)
        y_land = jnp.where(probing, y_step, y_eval + m.step)
        state = dataclasses.replace(state, history=state.history.at[row].set(y_step),
                                    landing=state.landing.at[row].set(y_land))
        state = self._burn_in(state, m, i, gn_i, probing)
        state, y_next = self._quieten(state, i, y_step)
        state = self._window(state, i, coords, m)
        return y_next, dataclasses.replace(state, step=i + 1, loss=m.loss), None

    def noisy_step(self):
        """The step sd above which later steps average more pairs (see ``step_noise``)."""
        if self.step_noise is not None:
            return self.step_noise
        return jnp.clip(0.28 * jnp.sqrt(jnp.maximum(self.tol, 0.0)), 0.02, 0.06)

    def terminate(self, fn, y, args, options, state: GNState, tags):
        full = state.step >= self.history
        stuck = full & ~state.converged  # (the history is full: as many steps as it holds)
        result = optx.RESULTS.where(stuck, optx.RESULTS.nonlinear_max_steps_reached, optx.RESULTS.successful)
        return state.converged | full, result

    def postprocess(self, fn, y, aux, args, options, state: GNState, tags, result):
        return state.estimate, aux, {"mc_stderr": state.mc_stderr, "pairs": state.pairs, "gain": state.gain}

    # ------------------------------------------------------------------ pieces of a step

    def _measure(self, renders, y, options, state, coords) -> steps.Measured:
        """Whiten the step's renders at ``y`` and form the Gauss-Newton step."""
        dt = y.dtype
        r, J = renders  # (2, *f), (2, p, *f)
        T = jax.jacfwd(coords.physical)(y)  # d physical / d y
        cov = noise.covariance(state.noise, self.noise_smoothing, self.noise_shrink) / state.pairs.astype(dt)
        L = noise.factor(cov, self.noise_floor)
        white = lambda v: noise.whiten(L, v, self.noise_block)  # noqa: E731
        ra, rb = white(r[0]).ravel(), white(r[1]).ravel()
        smooth = self.jacobian_smoothing or (lambda x: x)
        gc = cross_step_terms(ra, rb, flat(white(smooth(J[0]))), flat(white(smooth(J[1]))))
        sums, k = state.sums, jnp.maximum(state.sums.jacobians, 1).astype(dt)
        j_bar, j_noise = (flat(white(jnp.einsum("k...,kj->j...", x / k, T)))
                          for x in (sums.jacobian, sums.jacobian_noise))  # (whitened alike, by today's weights)
        gw = window_step_terms(ra, rb, j_bar, j_noise.T @ j_noise)
        have = sums.jacobians > 0
        ga, gb, H, Hc = (jnp.where(have, w, c) for w, c in zip(gw, gc))
        H = denoised(H, Hc, self.min_shrink)
        g = 0.5 * (ga + gb)
        lo, hi = coords.step_box(y, self.max_step)
        ok = jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(g))
        s = jnp.where(ok, bounded_step(jnp.where(ok, H, 0.0), jnp.where(ok, g, 0.0), lo, hi), 0.0)
        half = 0.5 * solve_small(jnp.where(ok, H, 0.0), ga - gb)
        Jx = jnp.einsum("rj...,jk->rk...", J, inverse_small(T))  # Jacobians in physical coordinates
        loss = 0.25 * (ra @ ra + rb @ rb)
        step_cov = None if self.error != "model" else jnp.where(  # (each pixel's own noise, unsmoothed)
            have, steps.step_covariance(noise.whitened_covariance(L, noise.covariance(
                state.noise, None, self.noise_shrink) / state.pairs.astype(dt), self.noise_block), j_bar, H), jnp.inf)
        return steps.Measured(L, r, Jx, s, half, loss, step_cov)

    def _probe(self, state, m, probing, i, n_probe):
        """Record a presearch candidate's mismatch ``sum(r_a r_b) / 2`` (unbiased for
        the mean residual's, without the render's variance) and measure the noise."""
        pairs = state.pairs.astype(m.loss.dtype)
        new = noise.add(state.noise, m.residual[0] - m.residual[1], pairs)
        if n_probe:
            cross = 0.5 * jnp.sum(m.residual[0] * m.residual[1])
            loss = jnp.where(jnp.isfinite(cross), cross, jnp.inf)
            probe = jnp.where(probing, state.probe_loss.at[jnp.minimum(i, n_probe - 1)].set(loss), state.probe_loss)
            state = dataclasses.replace(state, probe_loss=probe)
        last = dataclasses.replace(state.last, residual=0.5 * (m.residual[0] + m.residual[1]))
        return dataclasses.replace(state, noise=new, last=last)

    def _accumulate(self, state, m, i, probing, gn_i, coords, y):
        """Window sums (renders at averaged iterates), step-noise statistics and the
        sign test of burn-in."""
        dt = m.loss.dtype
        acc = ((i >= state.start) & ~probing).astype(dt)
        rel = jax.jacfwd(coords.noise)(y) @ m.half_diff  # in the noise coordinates
        sums, sn, burn = state.sums, state.step_noise, state.burn_in
        use = ((sums.jacobians > 0) & ~probing).astype(dt)
        quiet = ((gn_i >= 1) & ~probing).astype(dt)
        first = (gn_i == 0) & ~probing
        sign = jnp.sign(m.step)
        mean_j = 0.5 * (m.jacobian_x[0] + m.jacobian_x[1])
        return dataclasses.replace(
            state,
            sums=WindowSums(
                jacobian=sums.jacobian + acc * mean_j,
                jacobian_noise=sums.jacobian_noise + acc * 0.5 * (m.jacobian_x[0] - m.jacobian_x[1]),
                jacobians=sums.jacobians + acc.astype(jnp.int32),
                residual=sums.residual + acc * 0.5 * (m.residual[0] + m.residual[1]),
                point=sums.point + acc * coords.physical(y),
                residuals=sums.residuals + acc.astype(jnp.int32)),
            last=dataclasses.replace(state.last, jacobian=mean_j),
            step_noise=dataclasses.replace(
                sn, var=sn.var + use * jnp.where(jnp.isfinite(rel), rel * rel, 0.0) * sn.pairs.astype(dt),
                count=sn.count + use.astype(jnp.int32)),
            burn_in=BurnIn(
                noise=burn.noise + quiet * m.half_diff**2, count=burn.count + quiet.astype(jnp.int32),
                first_sign=jnp.where(first, sign, burn.first_sign),
                turned=burn.turned | ((gn_i >= 1) & ~probing & (sign * burn.first_sign < 0))),
        )

    def _burn_in(self, state, m, i, gn_i, probing):
        """Burn-in ends once every coordinate's step has changed sign, once the step is
        within its noise, or after ``max_burn_in`` steps; rows after this one are averaged."""
        burn = state.burn_in
        k = jnp.maximum(burn.count, 1).astype(m.loss.dtype)
        quiet = (burn.count >= 2) & jnp.all(jnp.abs(m.step) < self.burn_in_z * jnp.sqrt(burn.noise / k))
        done = quiet | jnp.all(burn.turned) | (gn_i + 1 >= self.max_burn_in)
        end = (state.start >= self.history) & ~probing & done
        return dataclasses.replace(state, start=jnp.where(end, i + 1, state.start),
                                   window=jnp.where(end, i + 1, state.window))

    def _quieten(self, state, i, y_step):
        """Where one pair's step is noisier than ``step_noise``, take a fraction ``a`` of later steps (at least
        ``min_gain``) and, where that is not enough, average more pairs: the iterates then scatter by ``a / (2 - a)``
        of the variance of one step over the pairs, so the curvature leans less, while the estimate's error stays
        that of the renders averaged.  The noisier rows leave the window and the next step starts from their mean;
        no change comes so late that the restarted window would have fewer than ``2 min_average`` rows."""
        dt = y_step.dtype
        sn = state.step_noise
        var = jnp.max(sn.var / jnp.maximum(sn.count, 1).astype(dt))  # one pair's, one step
        allowed = self.noisy_step() ** 2
        least = self.min_gain / (2.0 - self.min_gain)  # a / (2 - a) at the least gain
        need = jnp.clip(jnp.ceil(var * least / allowed), 1, self.max_pairs).astype(jnp.int32)
        pairs = jnp.maximum(need, sn.pairs)
        q = allowed * pairs.astype(dt) / jnp.maximum(var, 1e-30)
        gain = jnp.clip(2.0 * q / (1.0 + q), self.min_gain, 1.0)
        # a restarted window opens once the damped approach from the rows' mean has decayed (settle / gain)
        opens = lambda a: i + 1 + jnp.ceil(self.settle / a).astype(jnp.int32)  # noqa: E731
        room = opens(jnp.minimum(gain, sn.gain)) + 2 * self.min_average <= self.history  # (rows left to average)
        measured = (state.start <= i) & (sn.count >= self.pairs_after) & room
        up = measured & (((need > sn.pairs) & (sn.pairs < self.max_pairs)) | (gain < 0.5 * sn.gain))
        gain = jnp.where(up, jnp.minimum(gain, sn.gain), sn.gain)
        spread = lambda a, k: a / ((2.0 - a) * k.astype(dt))  # noqa: E731  (the iterates' variance, relative)
        restart = up & (self.restart * spread(gain, pairs) <= spread(sn.gain, sn.pairs))
        y_next = jnp.where(restart & (i >= state.window),
                           averaging.window_mean(state.history, state.window, i + 1), y_step)
        state = restart_window(state, restart, opens(gain))
        sn = StepNoise(var=jnp.where(up, jnp.zeros_like(sn.var), sn.var), count=jnp.where(up, 0, sn.count),
                       pairs=jnp.where(up, pairs, sn.pairs), gain=gain)
        return dataclasses.replace(state, step_noise=sn), y_next

    def _window(self, state, i, coords, m):
        """Drift check, the estimate, its Monte Carlo error and the stopping test."""
        hi, lo = i + 1, state.window
        averaging_on = state.start <= i
        rows, rho_min = (state.landing, 0.0) if self.average == "landing" else (state.history, 1.0 - state.gain)
        T = jax.jacfwd(coords.physical)(averaging.window_mean(rows, lo, hi))
        se, drift, se_late = averaging.window(rows, lo, hi, T, self.min_average, self.drift_z, rho_min)
        if self.error == "iterates" and self.average == "landing":
            se = averaging.landing_stderr_from_iterates(state.history, lo, hi, T, state.gain)
            se_late = averaging.landing_stderr_from_iterates(state.history, lo + (hi - lo) // 2, hi, T, state.gain)
        if self.error == "model":
            se = averaging.model_stderr(m.step_cov, T, hi - lo)
            se_late = averaging.model_stderr(m.step_cov, T, hi - (lo + (hi - lo) // 2))
        drift = averaging_on & drift
        state = restart_window(state, drift, lo + (hi - lo) // 2)
        lo = state.window
        current = state.history[jnp.minimum(i, self.history - 1)]
        est = jnp.where(averaging_on & (hi > lo), averaging.window_mean(rows, lo, hi), current)
        se = jnp.where(averaging_on, jnp.where(drift, se_late, se), jnp.inf)
        enough = (hi - lo >= self.min_average) & (state.sums.residuals >= self.min_average)  # (the error bars' mean)
        ok = averaging_on & ~drift & enough & jnp.all(se <= self.tol * coords.scale(est))
        return dataclasses.replace(state, estimate=est, mc_stderr=se, drifting=drift, converged=ok)
