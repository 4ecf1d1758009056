"""Fixed-key baselines: any optimistix solver on one deterministic objective.

With one key and distances drawn from a proposal frozen at the start, the
render is a smooth, deterministic function of the coefficients, so
optimistix's Levenberg-Marquardt, BFGS or optax's Adam minimise it like any
objective (its Jacobian is the same key's exact derivative).  Its minimum is
that of ``|mean - target|^2 + variance(theta)``, not the truth: these solvers
are biased at low spp, which is why the default is the stochastic solver.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .build import WithNoAux, dof
from .params import FitError, named
from .problem import fog_residual
from .result import FitResult
from .solver import uncertainty

ADAM_LEARNING_RATE = 0.05  # in theta: log sigma_t / logit albedo


def make_solver(name, rtol: float = 1e-4, atol: float = 1e-8):
    """An optimistix solver from a name (``lm``, ``bfgs``, ``adam``) or as given."""
    if not isinstance(name, str):
        if isinstance(name, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
            return name
        raise FitError(f"solver = {name!r}: expected 'gn', 'lm', 'bfgs', 'adam' or an optimistix solver")
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "adam":
        import optax

        return optx.OptaxMinimiser(optax.adam(ADAM_LEARNING_RATE), rtol=rtol, atol=atol)
    raise FitError(f"solver = {name!r}: expected one of gn, lm, bfgs, adam")


class _Loss(eqx.Module):
    def __call__(self, y, args):
        r = fog_residual(y, args)
        return 0.5 * jnp.sum(r * r), None


@eqx.filter_jit
def _init(solver, fn, y, args):
    f_struct, aux_struct = jax.eval_shape(lambda: fn(y, args))
    return solver.init(fn, y, args, {}, f_struct, aux_struct, frozenset())


@eqx.filter_jit
def _advance(solver, fn, y, args, state):
    y, state, _ = solver.step(fn, y, args, {}, state, frozenset())
    done, result = solver.terminate(fn, y, args, {}, state, frozenset())
    loss, _ = _Loss()(y, args)
    return y, state, done, result, loss, args[1].coordinates.values(y)


def _fixed_problem(s):
    """One render per call, distances from the proposal at the start."""
    key, problem = s.args
    return key, dataclasses.replace(problem, groups=1,
                                    frozen_sigma_t=problem.coordinates.sigma(s.y0)[1])


def run(s, solver, max_steps, callback, status) -> dict:
    if s.coordinates.channels > 1:
        raise FitError("the fixed-key baselines (lm, bfgs, adam) fit grey media only; use the default solver (gn) "
                       "for a medium with coefficients per channel")
    opt = make_solver(solver)
    name = solver if isinstance(solver, str) else type(opt).__name__
    fn = _Loss() if isinstance(opt, optx.AbstractMinimiser) else WithNoAux(fog_residual)
    args = _fixed_problem(s)
    if status:
        status(f"compiling {name} on a fixed-key objective")
    # optax mixes Python floats and int32 step counts (refused under strict promotion)
    optax_solver = isinstance(opt, optx.OptaxMinimiser)
    promotion = jax.numpy_dtype_promotion("standard") if optax_solver else contextlib.nullcontext()
    with promotion:
        return _loop(s, opt, fn, args, name, max_steps, callback)


def _loop(s, opt, fn, args, name, max_steps, callback) -> dict:
    y, state = s.y0, _init(opt, fn, s.y0, args)
    hist = {k: [] for k in ("loss", "values", "time")}
    result, interrupted, t0 = optx.RESULTS.nonlinear_max_steps_reached, False, time.perf_counter()
    try:
        for i in range(max_steps):
            y, state, done, res, loss, sig = _advance(opt, fn, y, args, state)
            vals = named(s.coordinates, jax.device_get(sig))
            hist["loss"].append(float(loss))
            hist["values"].append(vals)
            hist["time"].append(time.perf_counter() - t0)
            if callback is not None:
                callback(dict(iteration=i + 1, loss=float(loss), values=vals, estimate=vals, stderr=None, pairs=1,
                              drifting=False, averaged=0))
            if bool(done):
                result = res
                break
    except KeyboardInterrupt:
        interrupted = True
    return dict(name=name, y=y, args=args, history=hist, result=result, interrupted=interrupted)


@eqx.filter_jit
def _linearise(y, args):
    f = lambda z: fog_residual(z, args)[0]  # noqa: E731
    sigma_of = args[1].coordinates.physical
    r, J = jax.vmap(lambda t: jax.jvp(f, (y,), (t,)), out_axes=(None, 0))(jnp.eye(y.shape[0], dtype=y.dtype))
    return r, jnp.einsum("j...,jk->k...", J, jnp.linalg.inv(jax.jacfwd(sigma_of)(y)))


def finish(s, run, timer, t0) -> FitResult:
    hist, params = run["history"], s.coordinates.params
    if not hist["loss"]:
        raise KeyboardInterrupt
    best = int(np.argmin(hist["loss"]))
    y = jnp.asarray(s.coordinates.theta(hist["values"][best]))
    r, J = (np.asarray(a, np.float64) for a in _linearise(y, run["args"]))
    cov, singular = uncertainty.gauss_newton_covariance(J, r, dof(s.mask))
    se = {p: float(e) for p, e in zip(params, np.sqrt(np.diag(cov)))}
    timings = timer.report()
    total = time.perf_counter() - t0
    timings.update(total=total, solve=max(total - timings["trace"] - timings["lower"] - timings["compile"]
                                          - timings["cache_load"], 0.0))
    timings.pop("run", None)
    msg = optx.RESULTS[run["result"]]
    return FitResult(
        params=params, values={p: hist["values"][best][p] for p in params}, stderr=se, total_stderr=dict(se),
        correlation=uncertainty.correlation(cov).tolist(), iterations=len(hist["loss"]), renders=len(hist["loss"]),
        result=msg.strip().split(".")[0] if msg else "successful", solver=run["name"], spp=s.scene.spp,
        max_depth=s.scene.max_depth, estimator=s.scene.estimator, width=s.scene.width, height=s.scene.height,
        timings=timings, loss_history=hist["loss"], value_history=hist["values"],
        estimate_history=hist["values"], time_history=hist["time"], interrupted=run["interrupted"],
        warnings=["the Jacobian is singular at the optimum"] if singular else [],
    )
