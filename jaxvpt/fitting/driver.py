"""``fit``: recover sigma_s, sigma_t, g and the exposure (any subset) from a target image.

The default solver (``"gn"``) is :class:`.solver.StochasticGaussNewton`
driven step by step from the host, so every iteration can report progress,
call ``callback`` and be interrupted; each step runs two compiled programs,
the renders (render pair and derivatives) and the update (statistics, step),
compiled concurrently once per image size and settings and cached on disk
(:mod:`jaxvpt.runtime.cache`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional, Sequence

import equinox as eqx
import jax
import numpy as np

from ..rendering.images import spread_devices
from ..runtime import aot
from ..runtime.devices import local_copy, replicated
from ..runtime.timing import CompileTimer
from . import report
from .build import RESIDUAL, image_solver, setup
from .config import FitConfig
from .params import SIGMA, FitError, named
from .result import FitResult
from .solver.stochastic_gn import StochasticGaussNewton

SOLVERS = ("gn", "lm", "bfgs", "adam")


@eqx.filter_jit
def _init(solver, fn, y, args, options, f_struct):
    return solver.init(fn, y, args, options, f_struct, None, frozenset())


@eqx.filter_jit
def _render(solver, fn, y, args, options, step, pairs, shape):
    """The step's renders (the first half of ``solver.step``)."""
    return solver.render(fn, y, args, options, step, pairs, shape)


@eqx.filter_jit
def _update(solver, fn, y, args, options, state, renders):
    """The rest of the step, its stopping test, and the values of the iterate and estimate."""
    y, state, _ = solver.update(fn, y, args, options, state, renders)
    done, _ = solver.terminate(fn, y, args, options, state, frozenset())
    coords = options["coordinates"]
    return y, state, done, coords.values(y), coords.values(state.estimate)


def _programs(solver, y, args, options, state):
    """The step as two :mod:`jaxvpt.runtime.aot` jobs, renders and update (compiled concurrently
    the first time, on two cores in about the renders' time; loaded from disk later)."""
    shape = tuple(state.last.residual.shape)
    p, dt = y.shape[0], state.last.residual.dtype
    renders = (jax.ShapeDtypeStruct((2,) + shape, dt), jax.ShapeDtypeStruct((2, p) + shape, dt))
    sigma = jax.ShapeDtypeStruct(options["coordinates"].fixed.shape, y.dtype)
    spread = replicated(spread_devices(args[1].scene))  # (the renders' devices take the arguments whole)
    render = ("fit-render", _render, (solver, RESIDUAL, y, args, options, state.step, state.pairs, shape), renders,
              spread)
    update = ("fit-update", _update, (solver, RESIDUAL, y, args, options, state, renders),
              (y, state, jax.ShapeDtypeStruct((), bool), sigma, sigma))
    return render, update


def fit(scene, target, *, params: Sequence[str] = SIGMA, init: Optional[dict] = None, solver="gn",
        config: Optional[FitConfig] = None, key: Optional[jax.Array] = None, mask=None,
        max_steps: Optional[int] = None,
        callback: Optional[Callable[[dict], None]] = None, status: Optional[Callable[[str], None]] = None,
        progress: bool = False, views=None) -> FitResult:
    """Fit the fog of ``scene`` so that its render matches ``target``.

    With ``views`` (a list of ``{"eye", "look_at"[, "up", "fov"]}`` dicts or a views TOML
    file's path) or ``"density"`` in ``params``: a density-grid fit from several images,
    ``target`` a list of one image per view (:func:`.volume.reconstruct`: ``params`` any of
    ``density``, ``sigma_s``, ``g``; ``solver`` a :class:`.volume.DensityAdam`, ``config`` a
    :class:`.volume.VolumeConfig`, ``max_steps`` overrides the solver's), returning a
    :class:`.volume.VolumeFit` whose ``density`` is the grid instead of a :class:`FitResult`.

    ``target``: ``(h, w, 3)`` linear radiance or an EXR path; the fit renders
    at its size, which must have the scene camera's aspect.  ``params``: the
    values to fit, any of ``sigma_s``, ``sigma_t``, ``g`` (Henyey-Greenstein
    asymmetry) and ``exposure`` (the others are held at their start); a
    coloured medium's coefficients are fitted per channel (lists ``[r, g, b]``
    in the result).
    ``init``: start values in scene units (default: the scene's; ``g`` 0 and
    ``exposure`` 1 where it has none).
    ``solver``: ``"gn"`` (default, :func:`.build.image_solver`), a
    :class:`StochasticGaussNewton` with other settings, or a fixed-key
    baseline: ``"lm"``, ``"bfgs"``, ``"adam"`` or any optimistix least-squares
    solver or minimiser (:mod:`.baselines`).  ``config``: render and weighting
    settings (:class:`FitConfig`).  ``key``: the fit's PRNG key (use another
    than the one that rendered a synthetic target).  ``mask``: ``(h, w)`` or
    ``(h, w, 3)`` weights, 0 excludes.  ``max_steps``: iterations at most (None: 128, or 512 where ``g`` is fitted:
    :meth:`FitConfig.steps`).
    ``callback(info)`` after every iteration, with ``iteration``, ``loss``,
    ``values`` (the iterate), ``estimate``, ``stderr`` (its Monte Carlo error,
    None before averaging), ``pairs``, ``drifting`` (the averaging window
    still moves, so the fit goes on whatever ``stderr``) and ``averaged`` (the
    iterates in the window); ``status(message)`` when a phase
    begins (compiling, fitting); ``progress``: a progress bar.  Ctrl-C stops
    the fit and returns the estimate so far with ``interrupted=True``.
    """
    if views is not None or (not isinstance(params, str) and "density" in params) or params == "density":
        params = ("density",) if params is SIGMA else params  # (the default, with views: the grid)
        return _volume(scene, target, views, params, solver, config, key, mask, max_steps, callback, status,
                       progress)
    if max_steps is None:
        max_steps = (config or FitConfig()).steps(params)
    if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1:
        raise FitError(f"max_steps = {max_steps!r} must be a positive integer")
    t0 = time.perf_counter()
    baseline = not (isinstance(solver, str) and solver == "gn" or isinstance(solver, StochasticGaussNewton))
    with CompileTimer() as timer:
        s = setup(scene, target, params=params, init=init, config=config, key=key, mask=mask)
        if baseline:
            from . import baselines

            run = baselines.run(s, solver, max_steps, callback, status)
        else:
            gn = image_solver(s.coordinates.params) if isinstance(solver, str) else solver
            if gn.history < max_steps:
                gn = eqx.tree_at(lambda g: g.history, gn, max_steps)
            run = _run(gn, s, max_steps, callback, status, progress, t0, timer)
    if baseline:
        return baselines.finish(s, run, timer, t0)
    return report.finish(gn, s, run, timer, t0)


def _volume(scene, targets, views, params, solver, config, key, mask, max_steps, callback, status, progress):
    from . import volume

    solver = volume.DensityAdam() if isinstance(solver, str) and solver == "gn" else solver
    if not isinstance(solver, volume.DensityAdam):
        raise FitError(f"solver = {solver!r}: a density-grid fit takes a jaxvpt.fitting.volume.DensityAdam")
    if max_steps is not None:
        if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1:
            raise FitError(f"max_steps = {max_steps!r} must be a positive integer")
        solver = dataclasses.replace(solver, max_steps=max_steps)
    if config is not None and not isinstance(config, volume.VolumeConfig):
        raise FitError("config: a density-grid fit takes a jaxvpt.fitting.volume.VolumeConfig (spp, rr_depth, "
                       "max_depth)")
    if views is None:
        raise FitError("params includes density: give views (one eye and look_at per target image)")
    return volume.reconstruct(scene, targets, views, params=params, solver=solver, config=config, key=key,
                              mask=mask, callback=callback, status=status, progress=progress)


def _run(gn, s, max_steps, callback, status, progress, t0, timer) -> dict:
    """The host loop: the two compiled halves of a step per iteration, histories, Ctrl-C."""
    h, w = s.target.shape[:2]
    f_struct = jax.ShapeDtypeStruct((2, h, w, 3), s.y0.dtype)
    if status:
        status(f"compiling the fit's render program ({w}x{h}, {s.scene.spp} spp x 2, max_depth "
               f"{s.scene.max_depth}; once per size and settings, then cached)")
    state = _init(gn, RESIDUAL, s.y0, s.args, s.options, f_struct)
    y = s.y0
    render, update = _programs(gn, y, s.args, s.options, state)
    with timer.paused():  # (prepare measures its compile and load in wall seconds)
        programs = aot.prepare([render, update])
    hist = {k: [] for k in ("loss", "values", "estimates", "time", "pairs", "stderr")}
    home = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])  # where the update runs (in every process)
    interrupted, bar = False, None
    try:
        for i in range(max_steps):
            pairs = int(state.pairs)
            renders = aot.compiled(render[0], render[1], (gn, RESIDUAL, y, s.args, s.options, state.step,
                                                          state.pairs, render[2][-1]), render[3], render[4])
            renders = jax.device_put(local_copy(renders), home)  # (spread over the devices: jaxvpt.runtime.devices)
            y, state, done, sig, est = aot.compiled(update[0], update[1], (gn, RESIDUAL, y, s.args, s.options, state,
                                                                           renders), update[3])
            loss, sig, est, se, drifting, lo = jax.device_get((state.loss, sig, est, state.mc_stderr, state.drifting,
                                                                state.window))
            if i == 0:
                report.check_brightness(s, np.asarray(state.last.residual))
                if status:
                    status("fitting")
                if progress:
                    from tqdm.auto import tqdm

                    bar = tqdm(total=max_steps, unit="it", leave=False)
            vals, estimate = named(s.coordinates, sig), named(s.coordinates, est)
            stderr = s.coordinates.group(se) if np.all(np.isfinite(se)) else None
            for k, v in (("loss", float(loss)), ("values", vals), ("estimates", estimate),
                         ("time", time.perf_counter() - t0), ("pairs", pairs), ("stderr", stderr)):
                hist[k].append(v)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(report.progress_text(s.coordinates.params, estimate, stderr), refresh=False)
            if callback is not None:
                callback(dict(iteration=i + 1, loss=float(loss), values=vals, estimate=estimate, stderr=stderr,
                              pairs=pairs, drifting=bool(drifting), averaged=i + 1 - int(lo) if stderr else 0))
            if bool(done):
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    if not hist["loss"]:
        raise KeyboardInterrupt  # interrupted before the first iterate: nothing to report
    return dict(state=state, history=hist, interrupted=interrupted, converged=bool(state.converged), programs=programs)
